//! The camera ray caster (colour + dense depth) and the 64-beam scanner.

use super::texture::{mix, smoothstep, Rgb};
use super::world::{Hit, World, GROUND};
use nalgebra::{Matrix3, Vector3};
use vo_geometry::Se3;

/// Pinhole camera of the rendered (rectified colour) images.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Camera {
    /// Focal length x (px).
    pub fx: f64,
    /// Focal length y (px).
    pub fy: f64,
    /// Principal point x (px, integer pixel centres).
    pub cx: f64,
    /// Principal point y (px).
    pub cy: f64,
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
}

/// One rendered frame.
#[derive(Debug, Clone)]
pub(crate) struct Frame {
    /// sRGB, row-major, 3 bytes per pixel.
    pub rgb: Vec<u8>,
    /// KITTI depth convention: camera z · 256, 0 = none (sky).
    pub depth: Vec<u16>,
}

/// Nothing farther than this is rendered (fits the 16-bit depth PNG: 255.99 m).
pub(crate) const MAX_DEPTH: f64 = 200.0;
/// Sun direction (world, unit, towards the sun).
const SUN: [f64; 3] = [0.4523, -0.3015, 0.8393];
const HORIZON: Rgb = [0.70, 0.76, 0.86];
const ZENITH: Rgb = [0.28, 0.43, 0.75];
const TILE: usize = 16;

/// Sky colour for a unit world direction: a gradient with the height of the direction only, so
/// it is consistent across frames as a scene at infinity.
fn sky(d: &[f64; 3]) -> Rgb {
    let e = d[2] as f32;
    mix(HORIZON, ZENITH, smoothstep(0.0, 0.6, e))
}

/// Lambert shading under the fixed sun with sky ambient, then haze towards the horizon colour.
fn shade(albedo: Rgb, hit: &Hit, dist: f64) -> Rgb {
    let n = hit.normal;
    let lambert = (n[0] * SUN[0] + n[1] * SUN[1] + n[2] * SUN[2]).max(0.0) as f32;
    let light = 0.42 + 0.78 * lambert;
    let c = [
        albedo[0] * light,
        albedo[1] * light * 0.99,
        albedo[2] * light * 0.96,
    ];
    // Haze: weak everywhere, complete at the render limit so that the far cut is invisible.
    let fog =
        (1.0 - (-dist / 600.0).exp()).max(smoothstep(130.0, MAX_DEPTH as f32, dist as f32) as f64);
    mix(c, HORIZON, fog as f32)
}

/// Linear [0, 1] → sRGB byte (gamma 2.2).
#[inline]
fn to_byte(x: f32) -> u8 {
    (x.clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0 + 0.5) as u8
}

/// Primitive indices per screen tile whose projected bounding box overlaps the tile.
fn tile_lists(
    world: &World,
    cam: &Camera,
    rot: &Matrix3<f64>,
    o: &Vector3<f64>,
) -> (usize, Vec<Vec<u32>>) {
    let tx = cam.width.div_ceil(TILE);
    let ty = cam.height.div_ceil(TILE);
    let mut tiles = vec![Vec::new(); tx * ty];
    let rt = rot.transpose();
    const NEAR: f64 = 0.05;
    const EDGES: [(usize, usize); 12] = [
        (0, 1),
        (1, 2),
        (2, 3),
        (3, 0),
        (4, 5),
        (5, 6),
        (6, 7),
        (7, 4),
        (0, 4),
        (1, 5),
        (2, 6),
        (3, 7),
    ];
    for (i, p) in world.prims.iter().enumerate() {
        let (c, r) = p.sphere();
        let dc = Vector3::new(c[0], c[1], c[2]) - o;
        if dc.norm() - r > MAX_DEPTH {
            continue;
        }
        let cam_pts: Vec<Vector3<f64>> = p
            .corners()
            .iter()
            .map(|q| rt * (Vector3::new(q[0], q[1], q[2]) - o))
            .collect();
        let (mut umin, mut umax, mut vmin, mut vmax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        let mut add = |q: &Vector3<f64>| {
            let u = cam.fx * q.x / q.z + cam.cx;
            let v = cam.fy * q.y / q.z + cam.cy;
            umin = umin.min(u);
            umax = umax.max(u);
            vmin = vmin.min(v);
            vmax = vmax.max(v);
        };
        let mut any = false;
        for q in &cam_pts {
            if q.z >= NEAR {
                add(q);
                any = true;
            }
        }
        // Where an edge crosses the near plane the clipped box reaches its crossing point.
        for &(a, b) in &EDGES {
            let (pa, pb) = (&cam_pts[a], &cam_pts[b]);
            if (pa.z - NEAR) * (pb.z - NEAR) < 0.0 {
                let t = (NEAR - pa.z) / (pb.z - pa.z);
                add(&(pa + (pb - pa) * t));
                any = true;
            }
        }
        if !any {
            continue;
        }
        let (w, h) = (cam.width as f64, cam.height as f64);
        if umax < -1.0 || vmax < -1.0 || umin > w || vmin > h {
            continue;
        }
        let u0 = ((umin - 1.0).max(0.0) as usize / TILE).min(tx - 1);
        let u1 = ((umax + 1.0).min(w - 1.0).max(0.0) as usize / TILE).min(tx - 1);
        let v0 = ((vmin - 1.0).max(0.0) as usize / TILE).min(ty - 1);
        let v1 = ((vmax + 1.0).min(h - 1.0).max(0.0) as usize / TILE).min(ty - 1);
        for tj in v0..=v1 {
            for ti in u0..=u1 {
                tiles[tj * tx + ti].push(i as u32);
            }
        }
    }
    (tx, tiles)
}

/// Surface identity of a sample (primitive and face), to find pixels on edges.
fn surface_key(hit: &Option<Hit>) -> u64 {
    match hit {
        None => u64::MAX,
        Some(h) => {
            let q = |x: f64| ((x * 2.0).round() + 2.0) as u64;
            ((h.prim as u64) << 8) | (q(h.normal[0]) * 25 + q(h.normal[1]) * 5 + q(h.normal[2]))
        }
    }
}

/// Renders the colour image and dense depth seen by a camera at `t_world_cam`. Depth is the
/// pixel centre's; colour is anti-aliased by texture filtering everywhere and, on pixels whose
/// neighbours see another surface, by averaging a rotated 4-sample pattern.
pub(crate) fn render(world: &World, cam: &Camera, t_world_cam: &Se3) -> Frame {
    let rot: Matrix3<f64> = t_world_cam.rotation;
    let o = t_world_cam.translation;
    let (tx, tiles) = tile_lists(world, cam, &rot, &o);
    let (w, h) = (cam.width, cam.height);
    let pixel_angle = 1.0 / cam.fx.min(cam.fy);
    let oa = [o.x, o.y, o.z];
    // One ray through image point (x, y); the candidates are those of pixel (u, v)'s tile,
    // which were gathered with a one-pixel margin.
    let sample = |x: f64, y: f64, u: usize, v: usize| -> (Rgb, Option<Hit>) {
        let dw = rot * Vector3::new((x - cam.cx) / cam.fx, (y - cam.cy) / cam.fy, 1.0);
        let d = [dw.x, dw.y, dw.z];
        let len = dw.norm();
        let cand = &tiles[(v / TILE) * tx + u / TILE];
        // The camera ray has unit z in camera coordinates: its parameter is the depth.
        let hit = world.trace(&oa, &d, MAX_DEPTH, cand);
        let colour = match &hit {
            Some(hit) => {
                let dist = hit.t * len;
                let n = hit.normal;
                let cos = ((n[0] * d[0] + n[1] * d[1] + n[2] * d[2]) / len).abs();
                // A filter 1.5 pixels wide: sharp texture edges stay smooth enough to resample.
                let fp = 1.5 * dist * pixel_angle / cos.max(0.04).sqrt();
                shade(world.albedo(hit, fp), hit, dist)
            }
            None => sky(&[d[0] / len, d[1] / len, d[2] / len]),
        };
        (colour, hit)
    };
    let mut colour = vec![[0.0f32; 3]; w * h];
    let mut keys = vec![0u64; w * h];
    let mut depth = vec![0u16; w * h];
    for v in 0..h {
        for u in 0..w {
            let (c, hit) = sample(u as f64, v as f64, u, v);
            let i = v * w + u;
            colour[i] = c;
            keys[i] = surface_key(&hit);
            if let Some(hit) = hit {
                depth[i] = (hit.t * 256.0).round().clamp(1.0, 65535.0) as u16;
            }
        }
    }
    const PATTERN: [(f64, f64); 4] = [
        (-0.125, -0.375),
        (0.375, -0.125),
        (0.125, 0.375),
        (-0.375, 0.125),
    ];
    let mut rgb = vec![0u8; w * h * 3];
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            let k = keys[i];
            let edge = (u > 0 && keys[i - 1] != k)
                || (u + 1 < w && keys[i + 1] != k)
                || (v > 0 && keys[i - w] != k)
                || (v + 1 < h && keys[i + w] != k);
            let c = if edge {
                let mut acc = [0.0f32; 3];
                for &(dx, dy) in &PATTERN {
                    let (s, _) = sample(u as f64 + dx, v as f64 + dy, u, v);
                    for ch in 0..3 {
                        acc[ch] += 0.25 * s[ch];
                    }
                }
                acc
            } else {
                colour[i]
            };
            rgb[3 * i] = to_byte(c[0]);
            rgb[3 * i + 1] = to_byte(c[1]);
            rgb[3 * i + 2] = to_byte(c[2]);
        }
    }
    Frame { rgb, depth }
}

/// A 64-beam rotating scanner (HDL-64E-like beam elevations).
#[derive(Debug, Clone)]
pub(crate) struct Scanner {
    /// Beam elevations (rad), top to bottom.
    pub elevations: Vec<f64>,
    /// Firings per revolution.
    pub azimuth_steps: usize,
    /// Maximum range (m).
    pub max_range: f64,
    /// Minimum range (m).
    pub min_range: f64,
}

impl Scanner {
    /// 32 beams from +2° to −8.33° in 1/3° steps, 32 from −8.83° to −24.33° in 1/2° steps.
    pub(crate) fn hdl64(azimuth_steps: usize) -> Scanner {
        let mut elevations = Vec::with_capacity(64);
        for i in 0..32 {
            elevations.push((2.0 - i as f64 / 3.0).to_radians());
        }
        for i in 0..32 {
            elevations.push((-8.83 - 0.5 * i as f64).to_radians());
        }
        Scanner {
            elevations,
            azimuth_steps,
            max_range: 120.0,
            min_range: 0.9,
        }
    }

    /// One revolution from `t_world_velo` (velodyne x forward, y left, z up): float32 quadruples
    /// (x, y, z, reflectance) in velodyne coordinates, azimuth-major.
    pub(crate) fn scan(&self, world: &World, t_world_velo: &Se3) -> Vec<f32> {
        let rot: Matrix3<f64> = t_world_velo.rotation;
        let o = t_world_velo.translation;
        let n = self.azimuth_steps;
        let step = std::f64::consts::TAU / n as f64;
        // Azimuth bins: a ray hits a sphere only if its ground-plane projection hits the disk.
        let mut bins: Vec<Vec<u32>> = vec![Vec::new(); n];
        let rt = rot.transpose();
        for (i, p) in world.prims.iter().enumerate() {
            let (c, r) = p.sphere();
            let cv = rt * (Vector3::new(c[0], c[1], c[2]) - o);
            let dxy = cv.x.hypot(cv.y);
            if dxy - r > self.max_range {
                continue;
            }
            if dxy <= r {
                bins.iter_mut().for_each(|b| b.push(i as u32));
                continue;
            }
            let centre = cv.y.atan2(cv.x);
            let half = (r / dxy).asin();
            let j0 = ((centre - half) / step).floor() as i64;
            let j1 = ((centre + half) / step).ceil() as i64;
            for j in j0..=j1 {
                bins[j.rem_euclid(n as i64) as usize].push(i as u32);
            }
        }
        let oa = [o.x, o.y, o.z];
        let mut out = Vec::with_capacity(n * self.elevations.len() * 4);
        for (j, bin) in bins.iter().enumerate() {
            let az = j as f64 * step;
            for &el in &self.elevations {
                let dv = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
                let dw = rot * dv;
                let d = [dw.x, dw.y, dw.z];
                if let Some(hit) = world.trace(&oa, &d, self.max_range, bin) {
                    if hit.t < self.min_range {
                        continue;
                    }
                    let a = world.albedo(&hit, hit.t * step);
                    let refl = if hit.prim == GROUND { 0.8 } else { 1.0 }
                        * (0.3 * a[0] + 0.59 * a[1] + 0.11 * a[2]);
                    let p = dv * hit.t;
                    out.extend_from_slice(&[
                        p.x as f32,
                        p.y as f32,
                        p.z as f32,
                        refl.clamp(0.0, 1.0),
                    ]);
                }
            }
        }
        out
    }
}
