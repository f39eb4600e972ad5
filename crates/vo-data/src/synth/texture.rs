//! Procedural, world-fixed textures with analytic (box-filter) anti-aliasing.
//!
//! Every pattern is a function of surface coordinates in metres, so a surface point has the same
//! albedo in every frame (photometric warping works), and every pattern is filtered by the
//! pixel's world-space footprint `fp`, so distant surfaces fade to their mean colour instead of
//! aliasing into per-frame noise.

/// Linear RGB albedo in [0, 1].
pub(crate) type Rgb = [f32; 3];

/// Integer lattice hash → [0, 1).
#[inline]
pub(crate) fn hash2(x: i32, y: i32, seed: u32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0x9e37_79b9).wrapping_add(0x632b_e5ab);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297a_2d39);
    h ^= h >> 15;
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// Smooth 2-D value noise in [0, 1) with unit lattice spacing.
#[inline]
fn value_noise(x: f32, y: f32, seed: u32) -> f32 {
    let xf = x.floor();
    let yf = y.floor();
    let (ix, iy) = (xf as i32, yf as i32);
    let (fx, fy) = (x - xf, y - yf);
    let sx = fx * fx * (3.0 - 2.0 * fx);
    let sy = fy * fy * (3.0 - 2.0 * fy);
    let a = hash2(ix, iy, seed);
    let b = hash2(ix + 1, iy, seed);
    let c = hash2(ix, iy + 1, seed);
    let d = hash2(ix + 1, iy + 1, seed);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

/// Weight of a pattern of wavelength `lambda` seen through a footprint `fp`: 1 when well
/// resolved, 0 once it would alias (footprint above half the wavelength).
#[inline]
pub(crate) fn resolve(fp: f32, lambda: f32) -> f32 {
    let r = fp / lambda;
    ((0.5 - r) / (0.5 - 0.125)).clamp(0.0, 1.0)
}

/// Multi-octave value noise, zero mean, roughly in [-0.5, 0.5]; octaves finer than the footprint
/// are replaced by their mean (zero), which is what a box filter of that size would give.
pub(crate) fn fbm(x: f32, y: f32, seed: u32, base_wavelength: f32, octaves: u32, fp: f32) -> f32 {
    let mut sum = 0.0;
    let mut amp = 0.5;
    let mut lambda = base_wavelength;
    for o in 0..octaves {
        let w = resolve(fp, lambda);
        if w <= 0.0 {
            break;
        }
        let inv = 1.0 / lambda;
        // Per-octave offsets decorrelate the lattices.
        let n = value_noise(
            x * inv + 17.31 * o as f32,
            y * inv - 9.77 * o as f32,
            seed.wrapping_add(o),
        );
        sum += amp * w * (n - 0.5);
        amp *= 0.62;
        lambda *= 0.5;
    }
    sum
}

/// Box-filtered indicator of `|x - center| <= half_width` for a filter of width `fp`.
#[inline]
pub(crate) fn band(x: f32, center: f32, half_width: f32, fp: f32) -> f32 {
    let lo = (x - 0.5 * fp).max(center - half_width);
    let hi = (x + 0.5 * fp).min(center + half_width);
    ((hi - lo) / fp).clamp(0.0, 1.0)
}

/// Integral of the periodic indicator "on in [a, b) of every period `p`" from 0 to `x`.
#[inline]
fn pulse_integral(x: f32, p: f32, a: f32, b: f32) -> f32 {
    let k = (x / p).floor();
    let r = x - k * p;
    k * (b - a) + (r - a).clamp(0.0, b - a)
}

/// Box-filtered periodic pulse train: on in [a, b) of each period `p`.
#[inline]
pub(crate) fn pulses(x: f32, p: f32, a: f32, b: f32, fp: f32) -> f32 {
    let h = 0.5 * fp;
    ((pulse_integral(x + h, p, a, b) - pulse_integral(x - h, p, a, b)) / fp).clamp(0.0, 1.0)
}

/// Linear blend `a + (b - a) * t` per channel.
#[inline]
pub(crate) fn mix(a: Rgb, b: Rgb, t: f32) -> Rgb {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// Adds `d` to every channel.
#[inline]
pub(crate) fn offset(c: Rgb, d: f32) -> Rgb {
    [c[0] + d, c[1] + d, c[2] + d]
}

/// Hermite smoothstep from `e0` to `e1`.
#[inline]
pub(crate) fn smoothstep(e0: f32, e1: f32, x: f32) -> f32 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Road, sidewalks and verges on the ground plane; `lat` is the signed offset from the lane
/// centre (positive to the left), `s` the arc length along the road, both in metres.
pub(crate) fn ground(x: f32, y: f32, lat: f32, s: f32, fp: f32, seed: u32) -> Rgb {
    let n = fbm(x, y, seed, 6.0, 7, fp);
    let grain = fbm(x, y, seed ^ 0x55, 0.15, 3, fp);
    // Asphalt with patches and fine grain.
    // Repaired patches: darker tar with sharp-ish borders at metre scale.
    let tar = smoothstep(0.04, 0.12, fbm(x, y, seed ^ 0x2f, 3.0, 3, fp));
    let g = 0.18 + 0.16 * n + 0.10 * grain - 0.06 * tar;
    let mut asphalt = [g, g, g * 1.04];
    let lines = band(lat, -1.9, 0.075, fp)
        + band(lat, 5.3, 0.075, fp)
        + band(lat, 1.8, 0.06, fp) * pulses(s, 9.0, 0.0, 3.0, fp);
    asphalt = mix(asphalt, [0.78, 0.78, 0.74], lines.min(1.0));
    // Paving slabs: light stone with darker joints.
    let joints =
        1.0 - (1.0 - pulses(s, 0.6, 0.0, 0.03, fp)) * (1.0 - pulses(lat, 0.6, 0.0, 0.03, fp));
    let slab_var = 0.05
        * (hash2((s / 0.6).floor() as i32, (lat / 0.6).floor() as i32, seed) - 0.5)
        * resolve(fp, 0.6);
    let paving = offset([0.44, 0.42, 0.39], 0.06 * n + slab_var - 0.18 * joints);
    // Verge: grass with dirt patches.
    let patch = smoothstep(-0.1, 0.15, fbm(x, y, seed ^ 0xa1, 10.0, 3, fp));
    let grass = mix([0.10, 0.19, 0.06], [0.27, 0.21, 0.13], patch);
    let verge = offset(grass, 0.12 * n + 0.08 * grain);
    let w_asphalt = band(lat, 0.5, 5.1, fp);
    let w_paving = band(lat, -5.8, 1.2, fp) + band(lat, 6.8, 1.2, fp);
    let w_verge = (1.0 - w_asphalt - w_paving).max(0.0);
    std::array::from_fn(|i| asphalt[i] * w_asphalt + paving[i] * w_paving + verge[i] * w_verge)
}

/// Facade styles of buildings.
#[derive(Debug, Clone, Copy)]
pub(crate) enum FacadeStyle {
    /// Bricks with mortar joints.
    Brick,
    /// Plaster with coarse stains.
    Plaster,
    /// Concrete panels with joints.
    Panels,
}

/// Parameters of one building's facade, fixed per building.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Facade {
    /// Texture style.
    pub style: FacadeStyle,
    /// Base wall colour.
    pub colour: Rgb,
    /// Window glass colour.
    pub glass: Rgb,
    /// Storey height (m).
    pub floor_height: f32,
    /// Horizontal window period (m).
    pub window_period: f32,
    /// Window width (m).
    pub window_width: f32,
    /// Building height (m), windows stop below the roof line.
    pub height: f32,
    /// Texture seed.
    pub seed: u32,
}

/// Facade albedo at face coordinate `u` (along the face) and height `z` (above the road).
pub(crate) fn facade(f: &Facade, u: f32, z: f32, fp: f32) -> Rgb {
    let n = fbm(u, z, f.seed, 5.0, 6, fp);
    let mut c = offset(f.colour, 0.10 * n);
    match f.style {
        FacadeStyle::Brick => {
            let row = (z / 0.075).floor() as i32;
            let u2 = u + if row & 1 == 1 { 0.11 } else { 0.0 };
            let mh = pulses(z, 0.075, 0.0, 0.012, fp);
            let mv = pulses(u2, 0.22, 0.0, 0.012, fp);
            let mortar = 1.0 - (1.0 - mh) * (1.0 - mv);
            let var =
                (hash2(row, (u2 / 0.22).floor() as i32, f.seed) - 0.5) * 0.12 * resolve(fp, 0.2);
            c = offset(c, var);
            c = mix(c, [0.62, 0.60, 0.56], mortar * 0.8);
        }
        FacadeStyle::Plaster => {
            let stain = fbm(u, z, f.seed ^ 0x77, 1.2, 4, fp);
            c = offset(c, 0.12 * stain);
        }
        FacadeStyle::Panels => {
            let joints =
                1.0 - (1.0 - pulses(u, 2.4, 0.0, 0.04, fp)) * (1.0 - pulses(z, 1.6, 0.0, 0.04, fp));
            c = offset(c, -0.15 * joints);
        }
    }
    // Windows: a grid per storey, stopping below the roof.
    let in_body = band(z, 0.5 * f.height, 0.5 * f.height - 0.6, fp);
    let wz = pulses(z, f.floor_height, 0.9, 0.9 + 0.5 * f.floor_height, fp);
    let wu = pulses(u, f.window_period, 0.4, 0.4 + f.window_width, fp);
    let w = wz * wu * in_body;
    if w > 0.0 {
        let cell = hash2(
            (u / f.window_period).floor() as i32,
            (z / f.floor_height).floor() as i32,
            f.seed ^ 0x3c,
        );
        let glass = offset(f.glass, 0.10 * (cell - 0.5) * resolve(fp, f.window_period));
        // Sills under each window.
        let sill = pulses(z, f.floor_height, 0.78, 0.9, fp) * wu * in_body;
        c = mix(c, [0.75, 0.74, 0.70], sill * 0.7);
        c = mix(c, glass, w);
    }
    // Darker near the ground (dirt, contact shadow), fixed to the world.
    let ao = 0.7 + 0.3 * smoothstep(0.0, 1.5, z);
    [c[0] * ao, c[1] * ao, c[2] * ao]
}

/// Flat roof albedo.
pub(crate) fn roof(x: f32, y: f32, fp: f32, seed: u32) -> Rgb {
    offset([0.22, 0.21, 0.20], 0.1 * fbm(x, y, seed, 3.0, 5, fp))
}

/// Concrete wall albedo with vertical joints every 2.5 m.
pub(crate) fn wall(u: f32, z: f32, fp: f32, seed: u32) -> Rgb {
    let n = fbm(u, z, seed, 3.0, 6, fp);
    let joints = pulses(u, 2.5, 0.0, 0.05, fp);
    let ao = 0.75 + 0.25 * smoothstep(0.0, 0.6, z);
    let g = (0.48 + 0.12 * n - 0.18 * joints) * ao;
    [g, g * 0.98, g * 0.94]
}

/// Parked-car albedo: body colour, a dark window band and dark wheels at the bottom; `h` is
/// the height above the car's bottom.
pub(crate) fn car(body: Rgb, u: f32, h: f32, fp: f32, seed: u32) -> Rgb {
    let n = fbm(u, h, seed, 1.0, 4, fp);
    let mut c = offset(body, 0.05 * n);
    let glass = band(h, 1.15, 0.2, fp);
    c = mix(c, [0.05, 0.06, 0.08], glass);
    let wheels = band(h, 0.17, 0.17, fp) * pulses(u, 2.6, 0.2, 0.9, fp);
    mix(c, [0.03, 0.03, 0.03], wheels)
}

/// Pole albedo: galvanised metal with a painted band.
pub(crate) fn pole(u: f32, z: f32, fp: f32, seed: u32) -> Rgb {
    let n = fbm(u, z, seed, 0.8, 4, fp);
    let g = 0.42 + 0.12 * n;
    let band_w = band(z, 2.2, 0.3, fp);
    mix([g, g, g * 1.03], [0.75, 0.62, 0.12], band_w)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pulses_match_brute_force_box_filter() {
        for &(x, fp) in &[(0.13f32, 0.05f32), (2.9, 0.7), (-4.2, 1.9), (8.95, 0.2)] {
            let n = 20_000;
            let mut acc = 0.0f64;
            for i in 0..n {
                let t = x - 0.5 * fp + fp * (i as f32 + 0.5) / n as f32;
                let r = t - (t / 9.0).floor() * 9.0;
                acc += if (0.0..3.0).contains(&r) { 1.0 } else { 0.0 };
            }
            let brute = (acc / n as f64) as f32;
            assert!(
                (pulses(x, 9.0, 0.0, 3.0, fp) - brute).abs() < 1e-3,
                "x {x} fp {fp}"
            );
        }
    }

    #[test]
    fn band_is_exact_box_filter_and_fbm_fades_with_footprint() {
        assert!((band(0.0, 0.0, 1.0, 0.5) - 1.0).abs() < 1e-6);
        assert!((band(1.0, 0.0, 1.0, 0.5) - 0.5).abs() < 1e-6);
        assert_eq!(band(3.0, 0.0, 1.0, 0.5), 0.0);
        // A huge footprint leaves only the mean.
        assert_eq!(fbm(1.3, 2.7, 5, 6.0, 7, 100.0), 0.0);
        let fine = fbm(1.3, 2.7, 5, 6.0, 7, 0.001);
        assert!(fine.abs() < 1.0 && fine != 0.0);
    }
}
