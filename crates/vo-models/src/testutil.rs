//! Test helpers: seeded random tensors and closeness checks (the gradient checks and the
//! kernels' timing helpers live with the kernels, in vo-kernels).

use candle_core::{DType, Device, Tensor};
use vo_geometry::rng::Pcg32;

/// f64 tensor, uniform in [−1, 1), reproducible per seed.
pub fn rand_tensor(shape: &[usize], seed: u64, dev: &Device) -> Tensor {
    let n: usize = shape.iter().product();
    let mut rng = Pcg32::new(seed, 1234);
    let v: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
    Tensor::from_vec(v, shape, dev).unwrap()
}

/// All values of a tensor as f64.
pub fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()
}

/// Largest absolute elementwise difference.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    values(a)
        .iter()
        .zip(values(b))
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Asserts equal shapes and elementwise `|a − b| <= tol`.
pub fn assert_close(a: &Tensor, b: &Tensor, tol: f64) {
    let d = max_abs_diff(a, b);
    assert!(d <= tol, "max abs difference {d} > {tol}");
}
