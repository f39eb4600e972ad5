//! Perceptual colour maps for scalar images (disparity, photometric error): a piecewise-linear
//! table through nine samples of matplotlib's magma (dark purple → yellow-white), and grey.

use vo_data::RgbImage;

/// magma at t = 0, 1/8, …, 1 (8-bit sRGB), the published table's values at those points.
const MAGMA: [[u8; 3]; 9] = [
    [0, 0, 4],
    [28, 16, 68],
    [79, 18, 123],
    [129, 37, 129],
    [181, 54, 122],
    [229, 80, 100],
    [251, 135, 97],
    [254, 194, 135],
    [252, 253, 191],
];

/// How a scalar maps to a colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColourMap {
    /// Dark (low) to bright (high), perceptually ordered.
    Magma,
    /// Black (low) to white (high).
    Grey,
}

impl ColourMap {
    /// The colour of `t` in [0, 1] as RGB in [0, 1]; `t` outside is clamped, NaN is the low end.
    pub fn at(self, t: f32) -> [f32; 3] {
        let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
        match self {
            ColourMap::Grey => [t; 3],
            ColourMap::Magma => {
                let x = t * (MAGMA.len() - 1) as f32;
                let i = (x.floor() as usize).min(MAGMA.len() - 2);
                let a = x - i as f32;
                let (lo, hi) = (MAGMA[i], MAGMA[i + 1]);
                [0, 1, 2].map(|c| (lo[c] as f32 + (hi[c] as f32 - lo[c] as f32) * a) / 255.0)
            }
        }
    }
}

/// Colours the row-major `width`×`height` scalars `data`, `lo` ↦ 0 and `hi` ↦ 1.
pub fn colourise(
    data: &[f32],
    width: usize,
    height: usize,
    (lo, hi): (f32, f32),
    map: ColourMap,
) -> RgbImage {
    let n = width * height;
    let span = if hi > lo { hi - lo } else { 1.0 };
    let mut out = vec![0.0f32; 3 * n];
    for (i, &v) in data.iter().take(n).enumerate() {
        let c = map.at((v - lo) / span);
        for ch in 0..3 {
            out[ch * n + i] = c[ch];
        }
    }
    RgbImage {
        width,
        height,
        data: out,
    }
}

/// The `q`-quantile (0..=1) of the finite values of `data` (0 when there are none).
pub fn quantile(data: &[f32], q: f64) -> f32 {
    let mut v: Vec<f32> = data.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f32::total_cmp);
    v[((v.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn magma_is_monotone_in_brightness_and_hits_its_ends() {
        let lum = |c: [f32; 3]| 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2];
        let mut prev = -1.0;
        for i in 0..=100 {
            let l = lum(ColourMap::Magma.at(i as f32 / 100.0));
            assert!(l > prev, "luminance falls at t = {}", i as f32 / 100.0);
            prev = l;
        }
        assert_eq!(ColourMap::Magma.at(0.0), [0.0, 0.0, 4.0 / 255.0]);
        assert_eq!(
            ColourMap::Magma.at(1.0),
            [252.0 / 255.0, 253.0 / 255.0, 191.0 / 255.0]
        );
        assert_eq!(ColourMap::Magma.at(f32::NAN), ColourMap::Magma.at(-3.0));
        assert_eq!(ColourMap::Grey.at(0.25), [0.25; 3]);
    }

    #[test]
    fn colourise_maps_the_range_to_the_ends() {
        let img = colourise(&[1.0, 2.0, 3.0], 3, 1, (1.0, 3.0), ColourMap::Grey);
        assert_eq!(img.data, vec![0.0, 0.5, 1.0, 0.0, 0.5, 1.0, 0.0, 0.5, 1.0]);
        // A flat range does not divide by zero.
        let flat = colourise(&[2.0, 2.0], 2, 1, (2.0, 2.0), ColourMap::Grey);
        assert!(flat.data.iter().all(|v| *v == 0.0));
        assert_eq!(quantile(&[3.0, f32::NAN, 1.0, 2.0], 1.0), 3.0);
        assert_eq!(quantile(&[], 0.5), 0.0);
    }
}
