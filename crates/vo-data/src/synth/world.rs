//! The scene: a road plane with a lateral-offset map, buildings, walls, parked cars and poles,
//! and exact ray intersection with each of them.

use super::path::Path;
use super::texture::{self, Facade, FacadeStyle, Rgb};
use vo_geometry::rng::Pcg32;

/// What a primitive is made of (its texture).
#[derive(Debug, Clone, Copy)]
pub(crate) enum Material {
    /// A building: textured facades, flat roof.
    Building(Facade),
    /// A concrete wall.
    Wall { seed: u32 },
    /// A parked car.
    Car { body: Rgb, seed: u32 },
    /// A pole or post.
    Pole { seed: u32 },
}

/// A box standing on the ground, rotated about the vertical axis.
#[derive(Debug, Clone, Copy)]
pub(crate) struct OBox {
    /// Centre of the footprint.
    pub cx: f64,
    /// Centre of the footprint.
    pub cy: f64,
    /// Unit local x axis (along the road) in the world.
    pub ux: f64,
    /// Unit local x axis, y component.
    pub uy: f64,
    /// Half length along local x.
    pub hx: f64,
    /// Half width along local y.
    pub hy: f64,
    /// Bottom height.
    pub z0: f64,
    /// Top height.
    pub z1: f64,
}

/// A vertical cylinder.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Cyl {
    /// Axis position.
    pub cx: f64,
    /// Axis position.
    pub cy: f64,
    /// Radius.
    pub r: f64,
    /// Bottom height.
    pub z0: f64,
    /// Top height.
    pub z1: f64,
}

/// Geometry of a primitive.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Shape {
    /// Oriented box.
    Box(OBox),
    /// Vertical cylinder.
    Cyl(Cyl),
}

/// One scene object.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Prim {
    /// Geometry.
    pub shape: Shape,
    /// Texture.
    pub material: Material,
}

/// A ray hit: ray parameter, world normal, and surface texture coordinates.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Hit {
    /// Ray parameter of the hit.
    pub t: f64,
    /// Outward unit normal (world).
    pub normal: [f64; 3],
    /// Index of the primitive, `GROUND` for the road plane.
    pub prim: u32,
    /// Texture coordinate along the surface (m).
    pub u: f64,
    /// Texture coordinate up the surface (m), or world y on horizontal faces.
    pub v: f64,
    /// True on horizontal top faces.
    pub top: bool,
}

/// `Hit::prim` of the road plane.
pub(crate) const GROUND: u32 = u32::MAX;

impl Prim {
    /// The eight corners of a bounding box (world).
    pub(crate) fn corners(&self) -> [[f64; 3]; 8] {
        let (pts, z0, z1) = match self.shape {
            Shape::Box(b) => {
                let ax = [b.ux * b.hx, b.uy * b.hx];
                let ay = [-b.uy * b.hy, b.ux * b.hy];
                let mut p = [[0.0; 2]; 4];
                for (k, (sx, sy)) in [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)]
                    .iter()
                    .enumerate()
                {
                    p[k] = [
                        b.cx + sx * ax[0] + sy * ay[0],
                        b.cy + sx * ax[1] + sy * ay[1],
                    ];
                }
                (p, b.z0, b.z1)
            }
            Shape::Cyl(c) => (
                [
                    [c.cx - c.r, c.cy - c.r],
                    [c.cx + c.r, c.cy - c.r],
                    [c.cx + c.r, c.cy + c.r],
                    [c.cx - c.r, c.cy + c.r],
                ],
                c.z0,
                c.z1,
            ),
        };
        std::array::from_fn(|k| [pts[k % 4][0], pts[k % 4][1], if k < 4 { z0 } else { z1 }])
    }

    /// Bounding sphere (centre, radius).
    pub(crate) fn sphere(&self) -> ([f64; 3], f64) {
        match self.shape {
            Shape::Box(b) => {
                let hz = 0.5 * (b.z1 - b.z0);
                (
                    [b.cx, b.cy, b.z0 + hz],
                    (b.hx * b.hx + b.hy * b.hy + hz * hz).sqrt(),
                )
            }
            Shape::Cyl(c) => {
                let hz = 0.5 * (c.z1 - c.z0);
                ([c.cx, c.cy, c.z0 + hz], (c.r * c.r + hz * hz).sqrt())
            }
        }
    }

    /// Nearest hit with parameter in (t_min, t_max) of the ray `o + t·d`.
    #[inline]
    pub(crate) fn intersect(
        &self,
        o: &[f64; 3],
        d: &[f64; 3],
        t_min: f64,
        t_max: f64,
        idx: u32,
    ) -> Option<Hit> {
        match self.shape {
            Shape::Box(b) => {
                let dx = o[0] - b.cx;
                let dy = o[1] - b.cy;
                let lo = [dx * b.ux + dy * b.uy, -dx * b.uy + dy * b.ux, o[2]];
                let ld = [d[0] * b.ux + d[1] * b.uy, -d[0] * b.uy + d[1] * b.ux, d[2]];
                let lo_b = [-b.hx, -b.hy, b.z0];
                let hi_b = [b.hx, b.hy, b.z1];
                let mut t_near = f64::NEG_INFINITY;
                let mut t_far = f64::INFINITY;
                let mut axis = 0;
                let mut neg = false;
                for a in 0..3 {
                    if ld[a].abs() < 1e-15 {
                        if lo[a] < lo_b[a] || lo[a] > hi_b[a] {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / ld[a];
                    let (t0, t1) = ((lo_b[a] - lo[a]) * inv, (hi_b[a] - lo[a]) * inv);
                    let (ta, tb, entering_low) = if t0 < t1 {
                        (t0, t1, true)
                    } else {
                        (t1, t0, false)
                    };
                    if ta > t_near {
                        t_near = ta;
                        axis = a;
                        neg = entering_low;
                    }
                    t_far = t_far.min(tb);
                }
                if t_near > t_far || t_near <= t_min || t_near >= t_max {
                    return None;
                }
                let t = t_near;
                let s = if neg { -1.0 } else { 1.0 };
                let (normal, u, v, top) = match axis {
                    0 => (
                        [s * b.ux, s * b.uy, 0.0],
                        lo[1] + t * ld[1],
                        o[2] + t * d[2],
                        false,
                    ),
                    1 => (
                        [-s * b.uy, s * b.ux, 0.0],
                        lo[0] + t * ld[0],
                        o[2] + t * d[2],
                        false,
                    ),
                    _ => ([0.0, 0.0, s], o[0] + t * d[0], o[1] + t * d[1], true),
                };
                Some(Hit {
                    t,
                    normal,
                    prim: idx,
                    u,
                    v,
                    top,
                })
            }
            Shape::Cyl(c) => {
                let dx = o[0] - c.cx;
                let dy = o[1] - c.cy;
                let a = d[0] * d[0] + d[1] * d[1];
                if a > 1e-18 {
                    let bh = dx * d[0] + dy * d[1];
                    let cc = dx * dx + dy * dy - c.r * c.r;
                    let disc = bh * bh - a * cc;
                    if disc < 0.0 {
                        return None;
                    }
                    let t = (-bh - disc.sqrt()) / a;
                    if t > t_min && t < t_max {
                        let z = o[2] + t * d[2];
                        if z >= c.z0 && z <= c.z1 {
                            let nx = (dx + t * d[0]) / c.r;
                            let ny = (dy + t * d[1]) / c.r;
                            let u = ny.atan2(nx) * c.r;
                            return Some(Hit {
                                t,
                                normal: [nx, ny, 0.0],
                                prim: idx,
                                u,
                                v: z,
                                top: false,
                            });
                        }
                    }
                }
                if d[2] < 0.0 && o[2] > c.z1 {
                    let t = (c.z1 - o[2]) / d[2];
                    let (px, py) = (dx + t * d[0], dy + t * d[1]);
                    if t > t_min && t < t_max && px * px + py * py <= c.r * c.r {
                        return Some(Hit {
                            t,
                            normal: [0.0, 0.0, 1.0],
                            prim: idx,
                            u: o[0] + t * d[0],
                            v: o[1] + t * d[1],
                            top: true,
                        });
                    }
                }
                None
            }
        }
    }
}

/// Signed lateral offset (left positive) and arc length of the nearest centre-line point, on a
/// regular grid (bilinear lookups are exact on straights, where both are linear).
#[derive(Debug, Clone)]
pub(crate) struct RoadMap {
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    lat: Vec<f32>,
    s: Vec<f32>,
}

/// Lateral offset reported far from any road.
const FAR_LAT: f32 = 1.0e3;
/// How far from the centre line the road map is filled (m).
const ROAD_MAP_REACH: f64 = 24.0;

impl RoadMap {
    /// Rasterises the nearest-sample offsets of `path` within `ROAD_MAP_REACH`.
    pub(crate) fn new(path: &Path, cell: f64) -> RoadMap {
        let margin = ROAD_MAP_REACH + 2.0 * cell;
        let (mut xmin, mut xmax, mut ymin, mut ymax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for (&x, &y) in path.x.iter().zip(&path.y) {
            xmin = xmin.min(x);
            xmax = xmax.max(x);
            ymin = ymin.min(y);
            ymax = ymax.max(y);
        }
        let x0 = xmin - margin;
        let y0 = ymin - margin;
        let nx = ((xmax + margin - x0) / cell).ceil() as usize + 1;
        let ny = ((ymax + margin - y0) / cell).ceil() as usize + 1;
        let mut best = vec![f64::MAX; nx * ny];
        let mut lat = vec![FAR_LAT; nx * ny];
        let mut s = vec![0.0f32; nx * ny];
        let reach = (ROAD_MAP_REACH / cell).ceil() as isize;
        for i in 0..path.x.len() {
            let (px, py, psi) = (path.x[i], path.y[i], path.psi[i]);
            let si = path.s_begin + i as f64 * super::path::PATH_STEP;
            let (tx, ty) = (psi.cos(), psi.sin());
            let gi = ((px - x0) / cell).round() as isize;
            let gj = ((py - y0) / cell).round() as isize;
            for j in (gj - reach).max(0)..(gj + reach + 1).min(ny as isize) {
                for k in (gi - reach).max(0)..(gi + reach + 1).min(nx as isize) {
                    let cx = x0 + k as f64 * cell - px;
                    let cy = y0 + j as f64 * cell - py;
                    let d2 = cx * cx + cy * cy;
                    let idx = j as usize * nx + k as usize;
                    if d2 < best[idx] && d2 <= ROAD_MAP_REACH * ROAD_MAP_REACH {
                        best[idx] = d2;
                        lat[idx] = (-cx * ty + cy * tx) as f32;
                        s[idx] = (si + cx * tx + cy * ty) as f32;
                    }
                }
            }
        }
        RoadMap {
            x0,
            y0,
            cell,
            nx,
            ny,
            lat,
            s,
        }
    }

    /// (lateral offset, arc length) at a ground point; far from the road the offset is huge.
    #[inline]
    pub(crate) fn lookup(&self, x: f64, y: f64) -> (f32, f32) {
        let fx = (x - self.x0) / self.cell;
        let fy = (y - self.y0) / self.cell;
        if fx < 0.0 || fy < 0.0 || fx >= (self.nx - 1) as f64 || fy >= (self.ny - 1) as f64 {
            return (FAR_LAT, 0.0);
        }
        let (i, j) = (fx as usize, fy as usize);
        let (a, b) = ((fx - i as f64) as f32, (fy - j as f64) as f32);
        let idx = j * self.nx + i;
        let l = [
            self.lat[idx],
            self.lat[idx + 1],
            self.lat[idx + self.nx],
            self.lat[idx + self.nx + 1],
        ];
        if l.iter().any(|v| v.abs() >= FAR_LAT) {
            return (FAR_LAT, 0.0);
        }
        let s = [
            self.s[idx],
            self.s[idx + 1],
            self.s[idx + self.nx],
            self.s[idx + self.nx + 1],
        ];
        let bil = |v: [f32; 4]| {
            (v[0] * (1.0 - a) + v[1] * a) * (1.0 - b) + (v[2] * (1.0 - a) + v[3] * a) * b
        };
        (bil(l), bil(s))
    }
}

/// A whole scene: the road plane and its objects.
#[derive(Debug, Clone)]
pub(crate) struct World {
    /// Objects.
    pub prims: Vec<Prim>,
    /// Road layout on the ground plane.
    pub road: RoadMap,
    /// Texture seed of the ground.
    pub ground_seed: u32,
}

/// Lateral band kept free of buildings and walls: road and sidewalks (m, left positive).
const CLEAR_BUILDINGS: (f32, f32) = (-7.2, 8.2);

/// Colours of facades, cars.
const FACADE_COLOURS: [Rgb; 8] = [
    [0.45, 0.22, 0.15],
    [0.55, 0.45, 0.32],
    [0.62, 0.60, 0.55],
    [0.35, 0.33, 0.32],
    [0.60, 0.52, 0.40],
    [0.40, 0.28, 0.22],
    [0.50, 0.55, 0.58],
    [0.70, 0.66, 0.58],
];
const CAR_COLOURS: [Rgb; 7] = [
    [0.60, 0.05, 0.04],
    [0.05, 0.12, 0.40],
    [0.75, 0.75, 0.72],
    [0.08, 0.08, 0.09],
    [0.35, 0.36, 0.38],
    [0.10, 0.30, 0.12],
    [0.80, 0.65, 0.10],
];

impl World {
    /// Populates the roadside of `path` between arc lengths `s_from` and `s_to`.
    pub(crate) fn generate(rng: &mut Pcg32, path: &Path, s_from: f64, s_to: f64) -> World {
        let road = RoadMap::new(path, 0.5);
        let mut scene = Roadside {
            path,
            road: &road,
            prims: Vec::new(),
        };
        // The draw order is the world: each step consumes `rng` in a fixed sequence.
        for side in [1.0f64, -1.0] {
            scene.buildings_and_walls(rng, side, s_from, s_to);
        }
        scene.parked_cars(rng, s_from, s_to);
        for lat in [6.1f64, -5.0] {
            scene.poles(rng, lat, s_from, s_to);
        }
        let prims = scene.prims;
        let ground_seed = rng.next_u32();
        World {
            prims,
            road,
            ground_seed,
        }
    }

    /// Nearest hit along `o + t·d` among the ground and the listed primitives.
    #[inline]
    pub(crate) fn trace(
        &self,
        o: &[f64; 3],
        d: &[f64; 3],
        t_max: f64,
        candidates: &[u32],
    ) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut t_best = t_max;
        if d[2] < 0.0 {
            let t = -o[2] / d[2];
            if t > 0.0 && t < t_best {
                t_best = t;
                best = Some(Hit {
                    t,
                    normal: [0.0, 0.0, 1.0],
                    prim: GROUND,
                    u: o[0] + t * d[0],
                    v: o[1] + t * d[1],
                    top: true,
                });
            }
        }
        for &i in candidates {
            if let Some(h) = self.prims[i as usize].intersect(o, d, 1e-6, t_best, i) {
                t_best = h.t;
                best = Some(h);
            }
        }
        best
    }

    /// Albedo at a hit; `fp` is the world-space pixel footprint (m).
    pub(crate) fn albedo(&self, hit: &Hit, fp: f64) -> Rgb {
        let fp = fp.max(1e-4) as f32;
        if hit.prim == GROUND {
            let (lat, s) = self.road.lookup(hit.u, hit.v);
            return texture::ground(hit.u as f32, hit.v as f32, lat, s, fp, self.ground_seed);
        }
        let p = &self.prims[hit.prim as usize];
        let (u, v) = (hit.u as f32, hit.v as f32);
        match p.material {
            Material::Building(f) => {
                if hit.top {
                    texture::roof(u, v, fp, f.seed)
                } else {
                    texture::facade(&f, u, v, fp)
                }
            }
            Material::Wall { seed } => texture::wall(u, v, fp, seed),
            Material::Car { body, seed } => {
                if hit.top {
                    body
                } else {
                    texture::car(body, u, v, fp, seed)
                }
            }
            Material::Pole { seed } => texture::pole(u, v, fp, seed),
        }
    }
}

/// The objects placed so far along a path, and what placing one needs.
struct Roadside<'a> {
    path: &'a Path,
    road: &'a RoadMap,
    prims: Vec<Prim>,
}

impl Roadside<'_> {
    /// Buildings, now and then a run of wall instead, on one side (`side` ±1, left positive).
    fn buildings_and_walls(&mut self, rng: &mut Pcg32, side: f64, s_from: f64, s_to: f64) {
        let mut s = s_from;
        while s < s_to {
            if rng.uniform() < 0.2 {
                let len = rng.range(15.0, 45.0);
                if rng.uniform() < 0.6 {
                    self.wall(rng, side, s, len);
                }
                s += len;
                continue;
            }
            let len = self.building(rng, side, s);
            s += len + rng.range(0.5, 8.0);
        }
    }

    /// A low wall from arc length `s` over `len`, in pieces of at most 8 m along the curve.
    fn wall(&mut self, rng: &mut Pcg32, side: f64, s: f64, len: f64) {
        let lat = side * rng.range(8.8, 10.0);
        let height = rng.range(0.8, 2.4);
        let wall_seed = rng.next_u32();
        let mut a = s;
        while a < s + len {
            let piece = (s + len - a).min(8.0);
            let b = place_box(
                self.path,
                a + 0.5 * piece,
                lat,
                0.5 * piece + 0.05,
                0.15,
                0.0,
                height,
            );
            if clear_of(self.road, &b, CLEAR_BUILDINGS) {
                self.prims.push(Prim {
                    shape: Shape::Box(b),
                    material: Material::Wall { seed: wall_seed },
                });
            }
            a += piece;
        }
    }

    /// A building starting at arc length `s`; returns its length along the road.
    fn building(&mut self, rng: &mut Pcg32, side: f64, s: f64) -> f64 {
        let len = rng.range(8.0, 28.0);
        let depth = rng.range(8.0, 14.0);
        let height = rng.range(5.0, 20.0);
        let front = if side > 0.0 { 8.7 } else { 7.7 } + rng.range(0.0, 7.0);
        let lat = side * (front + 0.5 * depth);
        let facade = random_facade(rng, height);
        let b = place_box(
            self.path,
            s + 0.5 * len,
            lat,
            0.5 * len,
            0.5 * depth,
            0.0,
            height,
        );
        if clear_of(self.road, &b, CLEAR_BUILDINGS) {
            self.prims.push(Prim {
                shape: Shape::Box(b),
                material: Material::Building(facade),
            });
        }
        len
    }

    /// Parked cars on the right shoulder, now and then one on the far side of the road.
    fn parked_cars(&mut self, rng: &mut Pcg32, s_from: f64, s_to: f64) {
        let mut s = s_from + rng.range(0.0, 10.0);
        while s < s_to {
            let len = rng.range(3.9, 4.7);
            let lat = if rng.uniform() < 0.12 { 3.7 } else { -3.5 };
            let b = place_box(
                self.path,
                s + 0.5 * len,
                lat,
                0.5 * len,
                rng.range(0.85, 0.95),
                0.0,
                rng.range(1.4, 1.6),
            );
            let body = CAR_COLOURS[rng.below(CAR_COLOURS.len() as u64) as usize];
            let car_seed = rng.next_u32();
            if clear_of(self.road, &b, (-2.4, 2.6)) {
                self.prims.push(Prim {
                    shape: Shape::Box(b),
                    material: Material::Car {
                        body,
                        seed: car_seed,
                    },
                });
            }
            s += len
                + if rng.uniform() < 0.3 {
                    rng.range(12.0, 40.0)
                } else {
                    rng.range(0.8, 3.0)
                };
        }
    }

    /// Poles and posts along the sidewalk at lateral offset `lat`.
    fn poles(&mut self, rng: &mut Pcg32, lat: f64, s_from: f64, s_to: f64) {
        let mut s = s_from + rng.range(0.0, 10.0);
        while s < s_to {
            let (x, y, psi) = self.path.at(s);
            let (cx, cy) = (x - lat * psi.sin(), y + lat * psi.cos());
            let (r, h) = if rng.uniform() < 0.3 {
                (rng.range(0.05, 0.08), rng.range(0.8, 1.2))
            } else {
                (rng.range(0.08, 0.14), rng.range(4.0, 8.0))
            };
            let (l, _) = self.road.lookup(cx, cy);
            // Where the road map puts the spot off this sidewalk (another stretch of road is
            // nearer) the pole is left out, and its texture seed is not drawn.
            if (l as f64 - lat).abs() < 0.5 {
                self.prims.push(Prim {
                    shape: Shape::Cyl(Cyl {
                        cx,
                        cy,
                        r,
                        z0: 0.0,
                        z1: h,
                    }),
                    material: Material::Pole {
                        seed: rng.next_u32(),
                    },
                });
            }
            s += rng.range(10.0, 35.0);
        }
    }
}

/// A facade of random style, colour and window layout for a building `height` m tall.
fn random_facade(rng: &mut Pcg32, height: f64) -> Facade {
    Facade {
        style: match rng.below(3) {
            0 => FacadeStyle::Brick,
            1 => FacadeStyle::Plaster,
            _ => FacadeStyle::Panels,
        },
        colour: FACADE_COLOURS[rng.below(FACADE_COLOURS.len() as u64) as usize],
        glass: [
            0.06 + 0.06 * rng.uniform() as f32,
            0.09,
            0.12 + 0.06 * rng.uniform() as f32,
        ],
        floor_height: rng.range(2.9, 3.6) as f32,
        window_period: rng.range(2.4, 4.0) as f32,
        window_width: rng.range(1.0, 1.8) as f32,
        height: height as f32,
        seed: rng.next_u32(),
    }
}

/// A box aligned with the road tangent at arc length `s`, centred at lateral offset `lat`.
fn place_box(path: &Path, s: f64, lat: f64, hx: f64, hy: f64, z0: f64, z1: f64) -> OBox {
    let (x, y, psi) = path.at(s);
    let (ux, uy) = (psi.cos(), psi.sin());
    OBox {
        cx: x - lat * uy,
        cy: y + lat * ux,
        ux,
        uy,
        hx,
        hy,
        z0,
        z1,
    }
}

/// True when no point of the box's footprint (sampled every ≤ 1 m) lies in the lateral band.
fn clear_of(road: &RoadMap, b: &OBox, band: (f32, f32)) -> bool {
    let nx = (2.0 * b.hx).ceil() as usize + 1;
    let ny = (2.0 * b.hy).ceil() as usize + 1;
    for i in 0..=nx {
        for j in 0..=ny {
            let a = -b.hx + 2.0 * b.hx * i as f64 / nx as f64;
            let c = -b.hy + 2.0 * b.hy * j as f64 / ny as f64;
            let (x, y) = (b.cx + a * b.ux - c * b.uy, b.cy + a * b.uy + c * b.ux);
            let (lat, _) = road.lookup(x, y);
            if lat > band.0 && lat < band.1 {
                return false;
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_box() -> Prim {
        let a = 0.3f64;
        Prim {
            shape: Shape::Box(OBox {
                cx: 10.0,
                cy: 2.0,
                ux: a.cos(),
                uy: a.sin(),
                hx: 2.0,
                hy: 1.0,
                z0: 0.0,
                z1: 3.0,
            }),
            material: Material::Wall { seed: 1 },
        }
    }

    #[test]
    fn box_hit_lies_on_surface_and_normal_faces_ray() {
        let b = unit_box();
        let o = [0.0, 0.0, 1.5];
        let c = [10.0, 2.0, 1.5];
        let d = [c[0] - o[0], c[1] - o[1], 0.2];
        let h = b.intersect(&o, &d, 0.0, 1e9, 0).expect("hit");
        let p = [o[0] + h.t * d[0], o[1] + h.t * d[1], o[2] + h.t * d[2]];
        // The hit is on the boundary: local |x| = hx or |y| = hy.
        let Shape::Box(bx) = b.shape else {
            unreachable!()
        };
        let (dx, dy) = (p[0] - bx.cx, p[1] - bx.cy);
        let lx = dx * bx.ux + dy * bx.uy;
        let ly = -dx * bx.uy + dy * bx.ux;
        let on_x = (lx.abs() - bx.hx).abs() < 1e-9 && ly.abs() <= bx.hy + 1e-9;
        let on_y = (ly.abs() - bx.hy).abs() < 1e-9 && lx.abs() <= bx.hx + 1e-9;
        assert!(on_x || on_y);
        let dot = h.normal[0] * d[0] + h.normal[1] * d[1] + h.normal[2] * d[2];
        assert!(dot < 0.0);
        // A ray pointing away misses.
        assert!(b.intersect(&o, &[-d[0], -d[1], 0.0], 0.0, 1e9, 0).is_none());
    }

    #[test]
    fn cylinder_hit_is_at_radius() {
        let c = Prim {
            shape: Shape::Cyl(Cyl {
                cx: 5.0,
                cy: 0.3,
                r: 0.2,
                z0: 0.0,
                z1: 4.0,
            }),
            material: Material::Pole { seed: 2 },
        };
        let o = [0.0, 0.0, 1.0];
        let d = [1.0, 0.05, 0.1];
        let h = c.intersect(&o, &d, 0.0, 1e9, 0).expect("hit");
        let p = [o[0] + h.t * d[0], o[1] + h.t * d[1]];
        assert!(((p[0] - 5.0).hypot(p[1] - 0.3) - 0.2).abs() < 1e-9);
        // Above the top, looking level: miss.
        assert!(c
            .intersect(&[0.0, 0.0, 5.0], &[1.0, 0.06, 0.0], 0.0, 1e9, 0)
            .is_none());
    }

    #[test]
    fn road_map_is_exact_on_a_straight() {
        let mut rng = Pcg32::new(0, 0);
        let path = Path::generate(&mut rng, -40.0, 60.0);
        let road = RoadMap::new(&path, 0.5);
        // The generated path starts with a straight along +x through the origin.
        let (lat, s) = road.lookup(2.3, -3.1);
        assert!(
            (lat + 3.1).abs() < 1e-3 && (s - 2.3).abs() < 1e-3,
            "lat {lat} s {s}"
        );
        assert_eq!(road.lookup(2.3, 400.0).0, FAR_LAT);
    }
}
