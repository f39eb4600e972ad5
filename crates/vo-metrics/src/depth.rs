//! Eigen-split depth metrics (docs/protocols.md §7): mask `min < gt < max`, Garg crop, median
//! scaling, clipping (each switchable; the defaults are the published protocol), the seven metrics,
//! their mean over images, and OpenCV-style bilinear resizing of a prediction to the GT size.
//! Implements eq. (16) of docs/protocols.md.

use serde::Serialize;

use crate::error::{MetricsError, Result};
use crate::stats::median;

/// Which steps of the depth protocol run, and its depth range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthEvalOptions {
    /// GT pixels with depth ≤ this are invalid; predictions are clipped up to it (1e-3).
    pub min_depth: f64,
    /// GT pixels with depth ≥ this are invalid; predictions are clipped down to it (80).
    pub max_depth: f64,
    /// Keep only the Garg crop (rows 0.408..0.992 of H, columns 0.036..0.964 of W).
    pub garg_crop: bool,
    /// Multiply the prediction by `median(gt) / median(pred)` over the mask (monocular).
    pub median_scaling: bool,
    /// Clip the (scaled) prediction to `[min_depth, max_depth]`.
    pub clip: bool,
}

impl Default for DepthEvalOptions {
    fn default() -> Self {
        DepthEvalOptions {
            min_depth: 1e-3,
            max_depth: 80.0,
            garg_crop: true,
            median_scaling: true,
            clip: true,
        }
    }
}

/// The seven Eigen metrics of one image (or their mean over images).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DepthErrors {
    /// mean(|g − p| / g).
    pub abs_rel: f64,
    /// mean((g − p)² / g).
    pub sq_rel: f64,
    /// sqrt(mean((g − p)²)).
    pub rmse: f64,
    /// sqrt(mean((ln g − ln p)²)).
    pub rmse_log: f64,
    /// Fraction with max(g/p, p/g) < 1.25.
    pub a1: f64,
    /// Fraction with max(g/p, p/g) < 1.25².
    pub a2: f64,
    /// Fraction with max(g/p, p/g) < 1.25³.
    pub a3: f64,
    /// Number of evaluated pixels (summed over images for a mean).
    pub pixels: usize,
    /// Median-scaling factor applied (1 without scaling; the mean factor over images).
    pub scale: f64,
}

/// Garg crop `(row0, row1, col0, col1)`, half-open, int-truncated as in the published code.
pub fn garg_crop_bounds(height: usize, width: usize) -> (usize, usize, usize, usize) {
    let h = height as f64;
    let w = width as f64;
    (
        (0.408_108_11 * h) as usize,
        (0.991_891_89 * h) as usize,
        (0.035_947_71 * w) as usize,
        (0.964_052_29 * w) as usize,
    )
}

/// Depth metrics of one image; `gt` and `pred` are row-major `height × width`.
pub fn depth_errors(
    gt: &[f32],
    pred: &[f32],
    height: usize,
    width: usize,
    opts: &DepthEvalOptions,
) -> Result<DepthErrors> {
    let n = height * width;
    if gt.len() != n || pred.len() != n {
        return Err(MetricsError::input(format!(
            "depth maps must both be {height}×{width} = {n} values; got GT {} and prediction {}",
            gt.len(),
            pred.len()
        )));
    }
    let (r0, r1, c0, c1) = if opts.garg_crop {
        garg_crop_bounds(height, width)
    } else {
        (0, height, 0, width)
    };
    let mut idx = Vec::new();
    for r in r0..r1 {
        for c in c0..c1 {
            let g = gt[r * width + c] as f64;
            if g > opts.min_depth && g < opts.max_depth {
                idx.push(r * width + c);
            }
        }
    }
    if idx.is_empty() {
        return Err(MetricsError::NoValidDepth {
            min_depth: opts.min_depth,
            max_depth: opts.max_depth,
        });
    }
    let g: Vec<f64> = idx.iter().map(|&i| gt[i] as f64).collect();
    let mut p: Vec<f64> = idx.iter().map(|&i| pred[i] as f64).collect();
    let mut scale = 1.0;
    if opts.median_scaling {
        let mp = median(&p);
        if !(mp.is_finite() && mp > 0.0) {
            return Err(MetricsError::input(format!(
                "cannot median-scale: the median predicted depth is {mp}"
            )));
        }
        scale = median(&g) / mp;
        p.iter_mut().for_each(|v| *v *= scale);
    }
    if opts.clip {
        p.iter_mut()
            .for_each(|v| *v = v.clamp(opts.min_depth, opts.max_depth));
    }
    if let Some(k) = p.iter().position(|v| !(v.is_finite() && *v > 0.0)) {
        let i = idx[k];
        return Err(MetricsError::input(format!(
            "predicted depth {} at row {}, column {} is not a positive finite number \
             (enable clipping)",
            p[k],
            i / width,
            i % width
        )));
    }
    let m = g.len() as f64;
    let (mut abs_rel, mut sq_rel, mut se, mut se_log) = (0.0, 0.0, 0.0, 0.0);
    let (mut a1, mut a2, mut a3) = (0usize, 0usize, 0usize);
    for (&g, &p) in g.iter().zip(&p) {
        let d = g - p;
        abs_rel += d.abs() / g;
        sq_rel += d * d / g;
        se += d * d;
        se_log += (g.ln() - p.ln()).powi(2);
        let ratio = (g / p).max(p / g);
        a1 += usize::from(ratio < 1.25);
        a2 += usize::from(ratio < 1.25 * 1.25);
        a3 += usize::from(ratio < 1.25 * 1.25 * 1.25);
    }
    Ok(DepthErrors {
        abs_rel: abs_rel / m,
        sq_rel: sq_rel / m,
        rmse: (se / m).sqrt(),
        rmse_log: (se_log / m).sqrt(),
        a1: a1 as f64 / m,
        a2: a2 as f64 / m,
        a3: a3 as f64 / m,
        pixels: g.len(),
        scale,
    })
}

/// Averages per-image metrics over a set of images (the published "mean over images").
#[derive(Debug, Clone, Default)]
pub struct DepthAccumulator {
    sum: [f64; 8],
    images: usize,
    pixels: usize,
}

impl DepthAccumulator {
    /// An empty accumulator.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one image's metrics.
    pub fn add(&mut self, e: &DepthErrors) {
        let v = [
            e.abs_rel, e.sq_rel, e.rmse, e.rmse_log, e.a1, e.a2, e.a3, e.scale,
        ];
        for (s, x) in self.sum.iter_mut().zip(v) {
            *s += x;
        }
        self.images += 1;
        self.pixels += e.pixels;
    }

    /// Number of images added.
    pub fn images(&self) -> usize {
        self.images
    }

    /// Mean metrics over the images (None before any image); `pixels` is the total.
    pub fn mean(&self) -> Option<DepthErrors> {
        if self.images == 0 {
            return None;
        }
        let n = self.images as f64;
        let s = self.sum.map(|x| x / n);
        Some(DepthErrors {
            abs_rel: s[0],
            sq_rel: s[1],
            rmse: s[2],
            rmse_log: s[3],
            a1: s[4],
            a2: s[5],
            a3: s[6],
            pixels: self.pixels,
            scale: s[7],
        })
    }
}

/// Bilinear resize with half-pixel centres (OpenCV `INTER_LINEAR`): output pixel `d` samples
/// input coordinate `(d + 0.5)·in/out − 0.5`, clamped to the border. Row-major `f32` maps.
pub fn resize_bilinear(
    src: &[f32],
    in_h: usize,
    in_w: usize,
    out_h: usize,
    out_w: usize,
) -> Result<Vec<f32>> {
    if in_h == 0 || in_w == 0 || out_h == 0 || out_w == 0 {
        return Err(MetricsError::input(format!(
            "cannot resize {in_h}×{in_w} to {out_h}×{out_w}: sizes must be positive"
        )));
    }
    if src.len() != in_h * in_w {
        return Err(MetricsError::input(format!(
            "resize input has {} values, expected {in_h}×{in_w} = {}",
            src.len(),
            in_h * in_w
        )));
    }
    let taps = |out: usize, inp: usize| -> Vec<(usize, usize, f64)> {
        let ratio = inp as f64 / out as f64;
        (0..out)
            .map(|d| {
                let x = ((d as f64 + 0.5) * ratio - 0.5).clamp(0.0, (inp - 1) as f64);
                let x0 = x.floor() as usize;
                let x1 = (x0 + 1).min(inp - 1);
                (x0, x1, x - x0 as f64)
            })
            .collect()
    };
    let ys = taps(out_h, in_h);
    let xs = taps(out_w, in_w);
    let mut out = Vec::with_capacity(out_h * out_w);
    for &(y0, y1, b) in &ys {
        for &(x0, x1, a) in &xs {
            let at = |y: usize, x: usize| src[y * in_w + x] as f64;
            let top = (1.0 - a) * at(y0, x0) + a * at(y0, x1);
            let bottom = (1.0 - a) * at(y1, x0) + a * at(y1, x1);
            out.push(((1.0 - b) * top + b * bottom) as f32);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resize_matches_opencv_half_pixel_rule() {
        // 1×2 → 1×4: sample x = -0.25 (clamped 0), 0.25, 0.75, 1.25 (clamped 1).
        let up = resize_bilinear(&[0.0, 1.0], 1, 2, 1, 4).unwrap();
        assert_eq!(up, vec![0.0, 0.25, 0.75, 1.0]);
        // 1×4 → 1×2: x = 0.5 and 2.5, the mean of each pair.
        let down = resize_bilinear(&[0.0, 2.0, 4.0, 8.0], 1, 4, 1, 2).unwrap();
        assert_eq!(down, vec![1.0, 6.0]);
        // Identity and 2-D separability on a ramp.
        let ramp: Vec<f32> = (0..12).map(|v| v as f32).collect();
        assert_eq!(resize_bilinear(&ramp, 3, 4, 3, 4).unwrap(), ramp);
        let r = resize_bilinear(&ramp, 3, 4, 6, 4).unwrap();
        // Row 1 of the output samples y = 0.25: between input rows 0 and 1.
        assert!((r[4] - (0.75 * 0.0 + 0.25 * 4.0)).abs() < 1e-6);
    }

    #[test]
    fn resize_rejects_bad_sizes() {
        let e = resize_bilinear(&[1.0; 3], 2, 2, 4, 4)
            .unwrap_err()
            .to_string();
        assert!(e.contains("3 values"), "{e}");
        let e = resize_bilinear(&[1.0; 4], 2, 2, 0, 4)
            .unwrap_err()
            .to_string();
        assert!(e.contains("must be positive"), "{e}");
    }

    #[test]
    fn metrics_by_hand() {
        // Two valid pixels (g = 1, 2), one invalid (g = 0) and one beyond max (g = 90).
        let gt = [1.0, 2.0, 0.0, 90.0];
        let pred = [2.0, 2.0, 5.0, 5.0];
        let opts = DepthEvalOptions {
            garg_crop: false,
            median_scaling: false,
            ..Default::default()
        };
        let e = depth_errors(&gt, &pred, 2, 2, &opts).unwrap();
        assert_eq!(e.pixels, 2);
        assert!((e.abs_rel - 0.5).abs() < 1e-12);
        assert!((e.sq_rel - 0.5).abs() < 1e-12);
        assert!((e.rmse - 0.5f64.sqrt()).abs() < 1e-12);
        assert!((e.rmse_log - (0.5 * 2f64.ln().powi(2)).sqrt()).abs() < 1e-12);
        assert_eq!((e.a1, e.a2, e.a3), (0.5, 0.5, 0.5));
    }

    #[test]
    fn median_scaling_and_clip() {
        // pred = gt / 4 everywhere: median scaling makes it exact; the 100 m prediction clips to
        // 80.
        let gt = [2.0, 4.0, 6.0, 8.0];
        let pred = [0.5, 1.0, 1.5, 2.0];
        let opts = DepthEvalOptions {
            garg_crop: false,
            ..Default::default()
        };
        let e = depth_errors(&gt, &pred, 1, 4, &opts).unwrap();
        // Even count: median(gt) = 5, median(pred) = 1.25.
        assert!((e.scale - 4.0).abs() < 1e-12);
        assert!(e.abs_rel < 1e-12 && e.a1 == 1.0);
        let opts = DepthEvalOptions {
            garg_crop: false,
            median_scaling: false,
            ..Default::default()
        };
        let e = depth_errors(&[50.0], &[100.0], 1, 1, &opts).unwrap();
        assert!((e.abs_rel - 30.0 / 50.0).abs() < 1e-12);
        let no_clip = DepthEvalOptions {
            clip: false,
            ..opts
        };
        let e = depth_errors(&[50.0], &[100.0], 1, 1, &no_clip).unwrap();
        assert!((e.abs_rel - 1.0).abs() < 1e-12);
        let err = depth_errors(&[50.0], &[0.0], 1, 1, &no_clip)
            .unwrap_err()
            .to_string();
        assert!(err.contains("row 0, column 0"), "{err}");
    }

    #[test]
    fn garg_crop_keeps_only_its_window() {
        let (h, w) = (100, 200);
        assert_eq!(garg_crop_bounds(h, w), (40, 99, 7, 192));
        let gt = vec![10.0f32; h * w];
        let mut pred = vec![10.0f32; h * w];
        // A wrong pixel outside the crop is ignored; inside it counts.
        pred[0] = 1.0;
        let e = depth_errors(&gt, &pred, h, w, &DepthEvalOptions::default()).unwrap();
        assert_eq!(e.pixels, (99 - 40) * (192 - 7));
        assert_eq!(e.abs_rel, 0.0);
        pred[50 * w + 100] = 20.0;
        let e = depth_errors(&gt, &pred, h, w, &DepthEvalOptions::default()).unwrap();
        assert!(e.abs_rel > 0.0);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let o = DepthEvalOptions::default();
        let e = depth_errors(&[1.0; 4], &[1.0; 3], 2, 2, &o)
            .unwrap_err()
            .to_string();
        assert!(e.contains("prediction 3"), "{e}");
        let no_crop = DepthEvalOptions {
            garg_crop: false,
            ..o
        };
        let e = depth_errors(&[0.0; 4], &[1.0; 4], 2, 2, &no_crop)
            .unwrap_err()
            .to_string();
        assert!(e.contains("no valid ground-truth pixel"), "{e}");
        assert!(matches!(
            depth_errors(&[0.0; 4], &[1.0; 4], 2, 2, &no_crop),
            Err(MetricsError::NoValidDepth { .. })
        ));
        let e = depth_errors(&[1.0; 4], &[0.0; 4], 2, 2, &no_crop)
            .unwrap_err()
            .to_string();
        assert!(e.contains("median predicted depth is 0"), "{e}");
    }

    #[test]
    fn accumulator_means_over_images() {
        let mut acc = DepthAccumulator::new();
        assert!(acc.mean().is_none());
        let o = DepthEvalOptions {
            garg_crop: false,
            median_scaling: false,
            ..Default::default()
        };
        acc.add(&depth_errors(&[1.0, 1.0], &[2.0, 2.0], 1, 2, &o).unwrap());
        acc.add(&depth_errors(&[1.0], &[1.0], 1, 1, &o).unwrap());
        let m = acc.mean().unwrap();
        assert_eq!(acc.images(), 2);
        assert_eq!(m.pixels, 3);
        assert!((m.abs_rel - 0.5).abs() < 1e-12 && (m.a1 - 0.5).abs() < 1e-12);
    }
}
