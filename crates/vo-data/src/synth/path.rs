//! Road centre lines and car-like camera trajectories along them.
//!
//! World frame: x, y horizontal, z up, the road surface is z = 0. A path is parameterised by arc
//! length `s` (metres) with piecewise-linear curvature (straights, clothoid ramps, arcs), so
//! headings are smooth; the camera's pose is a function of `s` only, so a stopped car gives
//! exactly repeated frames.

use nalgebra::{Matrix3, Vector3};
use vo_geometry::rng::Pcg32;
use vo_geometry::Se3;

/// Arc-length step of the sampled centre line (m).
pub(crate) const PATH_STEP: f64 = 0.5;
/// Camera height above the road (m), KITTI's colour camera.
pub(crate) const CAMERA_HEIGHT: f64 = 1.65;

/// A sampled road centre line.
#[derive(Debug, Clone)]
pub(crate) struct Path {
    /// Arc length of sample 0 (negative: the road starts behind the first frame).
    pub s_begin: f64,
    /// Sample positions and headings.
    pub x: Vec<f64>,
    /// Sample y positions.
    pub y: Vec<f64>,
    /// Sample headings (rad, from the x axis, counter-clockwise).
    pub psi: Vec<f64>,
}

impl Path {
    /// Generates a centre line from `s_begin` to `s_end` through the origin (s = 0) heading +x.
    pub(crate) fn generate(rng: &mut Pcg32, s_begin: f64, s_end: f64) -> Path {
        // Curvature program: (start s, length, kappa at start, kappa at end).
        let mut segs: Vec<(f64, f64, f64, f64)> = Vec::new();
        let mut s = s_begin;
        let first = -s_begin + rng.range(5.0, 35.0);
        segs.push((s, first, 0.0, 0.0));
        s += first;
        let mut sign = if rng.uniform() < 0.5 { 1.0 } else { -1.0 };
        let ramp = 8.0;
        while s < s_end {
            let radius = rng.range(14.0, 60.0);
            let angle = rng.range(25.0, 95.0).to_radians();
            let kappa = sign / radius;
            let arc = (angle * radius - ramp).max(0.0);
            segs.push((s, ramp, 0.0, kappa));
            s += ramp;
            segs.push((s, arc, kappa, kappa));
            s += arc;
            segs.push((s, ramp, kappa, 0.0));
            s += ramp;
            let straight = rng.range(15.0, 80.0);
            segs.push((s, straight, 0.0, 0.0));
            s += straight;
            // Mostly alternate, so that every sequence turns both ways.
            if rng.uniform() < 0.8 {
                sign = -sign;
            }
        }
        let kappa_at = |s: f64, cursor: &mut usize| -> f64 {
            while *cursor + 1 < segs.len() && s >= segs[*cursor + 1].0 {
                *cursor += 1;
            }
            let (s0, len, k0, k1) = segs[*cursor];
            let a = if len > 0.0 {
                ((s - s0) / len).clamp(0.0, 1.0)
            } else {
                1.0
            };
            k0 + (k1 - k0) * a
        };
        // Integrate forward from s = 0 and backward to s_begin so that s = 0 is the origin.
        let i0 = (-s_begin / PATH_STEP).ceil() as usize;
        let s_begin = -(i0 as f64) * PATH_STEP;
        let n = ((s_end - s_begin) / PATH_STEP).ceil() as usize + 1;
        let mut x = vec![0.0; n];
        let mut y = vec![0.0; n];
        let mut psi = vec![0.0; n];
        let mut cursor = 0;
        let kappas: Vec<f64> = (0..n)
            .map(|i| kappa_at(s_begin + i as f64 * PATH_STEP, &mut cursor))
            .collect();
        for i in i0 + 1..n {
            // Midpoint rule on heading keeps arcs accurate at this step.
            let dpsi = 0.5 * (kappas[i - 1] + kappas[i]) * PATH_STEP;
            let mid = psi[i - 1] + 0.5 * dpsi;
            psi[i] = psi[i - 1] + dpsi;
            x[i] = x[i - 1] + mid.cos() * PATH_STEP;
            y[i] = y[i - 1] + mid.sin() * PATH_STEP;
        }
        for i in (0..i0).rev() {
            let dpsi = 0.5 * (kappas[i] + kappas[i + 1]) * PATH_STEP;
            let mid = psi[i + 1] - 0.5 * dpsi;
            psi[i] = psi[i + 1] - dpsi;
            x[i] = x[i + 1] - mid.cos() * PATH_STEP;
            y[i] = y[i + 1] - mid.sin() * PATH_STEP;
        }
        Path { s_begin, x, y, psi }
    }

    /// Arc length at the last sample.
    #[cfg(test)]
    pub(crate) fn s_end(&self) -> f64 {
        self.s_begin + (self.x.len() - 1) as f64 * PATH_STEP
    }

    /// Position and heading at arc length `s` (linear interpolation, clamped to the ends).
    pub(crate) fn at(&self, s: f64) -> (f64, f64, f64) {
        let f = ((s - self.s_begin) / PATH_STEP).clamp(0.0, (self.x.len() - 1) as f64);
        let i = (f.floor() as usize).min(self.x.len() - 2);
        let a = f - i as f64;
        (
            self.x[i] + (self.x[i + 1] - self.x[i]) * a,
            self.y[i] + (self.y[i + 1] - self.y[i]) * a,
            self.psi[i] + (self.psi[i + 1] - self.psi[i]) * a,
        )
    }
}

/// Settings of the speed profile.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SpeedSettings {
    /// Expected frames between stops (a sequence gets `frames / stop_spacing` stops on average).
    pub stop_spacing: f64,
    /// Frames to slow down (and to speed up again).
    pub stop_ramp: usize,
    /// Frames standing still (inclusive range).
    pub stop_hold: (usize, usize),
}

/// Small periodic pose disturbance (a function of arc length, so it freezes when stopped).
#[derive(Debug, Clone, Copy)]
struct Wobble {
    amp: [f64; 2],
    wavelength: [f64; 2],
    phase: [f64; 2],
}

impl Wobble {
    fn new(rng: &mut Pcg32, amp: f64) -> Wobble {
        Wobble {
            amp: [amp * rng.range(0.6, 1.0), amp * rng.range(0.2, 0.5)],
            wavelength: [rng.range(25.0, 60.0), rng.range(5.0, 12.0)],
            phase: [rng.range(0.0, 6.3), rng.range(0.0, 6.3)],
        }
    }

    fn at(&self, s: f64) -> f64 {
        let tau = std::f64::consts::TAU;
        self.amp[0] * (tau * s / self.wavelength[0] + self.phase[0]).sin()
            + self.amp[1] * (tau * s / self.wavelength[1] + self.phase[1]).sin()
    }
}

/// A camera trajectory: per frame, the colour camera's pose in the world.
#[derive(Debug, Clone)]
pub(crate) struct Trajectory {
    /// `T_world_cam` of the colour camera per frame (camera x right, y down, z forward).
    pub t_world_cam: Vec<Se3>,
}

/// Per-frame travelled distances (m per frame), in [0, 1.5], with stops.
pub(crate) fn speed_profile(rng: &mut Pcg32, frames: usize, cfg: &SpeedSettings) -> Vec<f64> {
    let tau = std::f64::consts::TAU;
    let base = rng.range(0.7, 1.15);
    let (a1, p1, f1) = (
        rng.range(0.15, 0.35),
        rng.range(60.0, 200.0),
        rng.range(0.0, 6.3),
    );
    let (a2, p2, f2) = (
        rng.range(0.05, 0.15),
        rng.range(15.0, 40.0),
        rng.range(0.0, 6.3),
    );
    let mut v: Vec<f64> = (0..frames)
        .map(|k| {
            let k = k as f64;
            (base + a1 * (tau * k / p1 + f1).sin() + a2 * (tau * k / p2 + f2).sin()).clamp(0.3, 1.5)
        })
        .collect();
    let expected = frames as f64 / cfg.stop_spacing;
    let mut stops = expected.floor() as usize;
    if rng.uniform() < expected.fract() {
        stops += 1;
    }
    let r = cfg.stop_ramp;
    for _ in 0..stops {
        let hold =
            cfg.stop_hold.0 + rng.below((cfg.stop_hold.1 - cfg.stop_hold.0 + 1) as u64) as usize;
        let span = 2 * r + hold;
        if span + 2 > frames {
            continue;
        }
        let b = 1 + rng.below((frames - span - 1) as u64) as usize;
        for (k, vk) in v.iter_mut().enumerate().skip(b).take(span) {
            let i = k - b;
            let e = if i < r {
                0.5 * (1.0 + (std::f64::consts::PI * (i + 1) as f64 / (r + 1) as f64).cos())
            } else if i < r + hold {
                0.0
            } else {
                let j = i - r - hold;
                0.5 * (1.0 - (std::f64::consts::PI * (j + 1) as f64 / (r + 1) as f64).cos())
            };
            *vk *= e;
        }
    }
    v
}

/// Total arc length a speed profile covers (frame 0 at s = 0).
pub(crate) fn arc_lengths(speeds: &[f64]) -> Vec<f64> {
    let mut s = Vec::with_capacity(speeds.len());
    let mut acc = 0.0;
    for &v in speeds {
        s.push(acc);
        acc += v;
    }
    s
}

/// Builds the camera poses along `path` at arc lengths `s`: heading follows the road, with small
/// yaw, pitch, roll and height disturbances.
pub(crate) fn trajectory(rng: &mut Pcg32, path: &Path, s: Vec<f64>) -> Trajectory {
    let yaw = Wobble::new(rng, 0.3f64.to_radians());
    let pitch = Wobble::new(rng, 0.8f64.to_radians());
    let roll = Wobble::new(rng, 0.5f64.to_radians());
    let bump = Wobble::new(rng, 0.02);
    let t_world_cam = s
        .iter()
        .map(|&si| {
            let (x, y, psi) = path.at(si);
            let h = psi + yaw.at(si);
            let forward = Vector3::new(h.cos(), h.sin(), 0.0);
            let right = Vector3::new(h.sin(), -h.cos(), 0.0);
            let down = Vector3::new(0.0, 0.0, -1.0);
            let base = Matrix3::from_columns(&[right, down, forward]);
            let (p, r) = (pitch.at(si), roll.at(si));
            let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, p.cos(), -p.sin(), 0.0, p.sin(), p.cos());
            let rz = Matrix3::new(r.cos(), -r.sin(), 0.0, r.sin(), r.cos(), 0.0, 0.0, 0.0, 1.0);
            let rot = base * rx * rz;
            Se3::new(rot, Vector3::new(x, y, CAMERA_HEIGHT + bump.at(si)))
        })
        .collect();
    Trajectory { t_world_cam }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_passes_origin_heading_x_and_is_continuous() {
        let mut rng = Pcg32::new(3, 1);
        let path = Path::generate(&mut rng, -40.0, 500.0);
        let (x, y, psi) = path.at(0.0);
        assert!(x.abs() < 1e-12 && y.abs() < 1e-12 && psi.abs() < 1e-12);
        for i in 1..path.x.len() {
            let step = (path.x[i] - path.x[i - 1]).hypot(path.y[i] - path.y[i - 1]);
            assert!((step - PATH_STEP).abs() < 1e-3, "step {step} at {i}");
        }
        assert!(path.s_end() >= 500.0);
    }

    #[test]
    fn speeds_stay_in_range_and_stops_reach_zero() {
        let cfg = SpeedSettings {
            stop_spacing: 200.0,
            stop_ramp: 15,
            stop_hold: (8, 12),
        };
        let mut rng = Pcg32::new(9, 2);
        let v = speed_profile(&mut rng, 800, &cfg);
        assert!(v.iter().all(|&x| (0.0..=1.5).contains(&x)));
        assert!(v.iter().filter(|&&x| x == 0.0).count() >= 8);
        assert!(v.iter().any(|&x| x > 1.0));
    }

    #[test]
    fn camera_rotation_is_orthonormal_and_upright() {
        let mut rng = Pcg32::new(1, 1);
        let path = Path::generate(&mut rng, -10.0, 200.0);
        let traj = trajectory(&mut rng, &path, vec![0.0, 50.0, 120.0]);
        for t in &traj.t_world_cam {
            let r = t.rotation;
            assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
            assert!((r.determinant() - 1.0).abs() < 1e-12);
            // Camera y (down) stays within a few degrees of world -z.
            assert!(r[(2, 1)] < -0.99);
            assert!((t.translation.z - CAMERA_HEIGHT).abs() < 0.05);
        }
    }
}
