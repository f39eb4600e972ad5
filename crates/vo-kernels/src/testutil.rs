//! Test helpers: a seeded generator, random tensors, closeness checks and finite-difference
//! gradient checks in f64.

use candle_core::{DType, Device, Result, Tensor, Var};

pub use crate::rng::Pcg32;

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

/// Compares the autograd gradient of `sum(f(inputs) · r)` (r a fixed random weighting) with
/// central finite differences, for every element of every input (at most 150 per input).
pub fn grad_check(inputs: &[Tensor], f: impl Fn(&[Tensor]) -> Result<Tensor>, tol: f64) {
    let dev = inputs[0].device().clone();
    let inputs: Vec<Tensor> = inputs
        .iter()
        .map(|t| t.to_dtype(DType::F64).unwrap())
        .collect();
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| Var::from_tensor(&t.copy().unwrap()).unwrap())
        .collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let out = f(&ts).unwrap();
    let r = rand_tensor(out.dims(), 999, &dev);
    let loss_of = |xs: &[Tensor]| -> f64 {
        let o = f(xs).unwrap();
        (o * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let loss = (out * &r).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    let eps = 1e-6;
    for (i, v) in vars.iter().enumerate() {
        let g = values(grads.get(v).expect("input has no gradient"));
        let base = values(&inputs[i]);
        let step = base.len().div_ceil(150).max(1);
        let mut any_nonzero = false;
        for j in (0..base.len()).step_by(step) {
            let eval = |delta: f64| {
                let mut b = base.clone();
                b[j] += delta;
                let mut xs = inputs.clone();
                xs[i] = Tensor::from_vec(b, inputs[i].dims(), &dev).unwrap();
                loss_of(&xs)
            };
            let fd = (eval(eps) - eval(-eps)) / (2.0 * eps);
            any_nonzero |= fd.abs() > 1e-9;
            assert!(
                (fd - g[j]).abs() <= tol * fd.abs().max(1.0),
                "input {i} element {j}: autograd {} vs finite difference {fd}",
                g[j]
            );
        }
        assert!(any_nonzero, "input {i}: all finite differences are zero");
    }
}

/// A CPU tensor of `dtype` with elements uniform in [lo, hi).
pub fn random_tensor(rng: &mut Pcg32, shape: &[usize], lo: f64, hi: f64, dtype: DType) -> Tensor {
    let n: usize = shape.iter().product();
    let data: Vec<f64> = (0..n).map(|_| rng.range(lo, hi)).collect();
    Tensor::from_vec(data, shape, &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

/// The elements in f64, flattened.
pub fn flat_f64(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// An f64 scalar's value.
pub fn scalar(t: &Tensor) -> f64 {
    t.to_scalar::<f64>().unwrap()
}

/// Central differences of `loss` w.r.t. every element of `x`, compared with `analytic`.
pub fn check_fd(name: &str, x: &Tensor, analytic: &Tensor, loss: impl Fn(&Tensor) -> f64) {
    let h = 1e-6;
    let base = flat_f64(x);
    let an = flat_f64(analytic);
    let mut worst = 0.0f64;
    let scale = an.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(scale > 1e-3, "{name}: gradient is (nearly) zero");
    for i in 0..base.len() {
        let mut p = base.clone();
        p[i] += h;
        let lp = loss(&Tensor::from_vec(p.clone(), x.dims(), &Device::Cpu).unwrap());
        p[i] -= 2.0 * h;
        let lm = loss(&Tensor::from_vec(p, x.dims(), &Device::Cpu).unwrap());
        let fd = (lp - lm) / (2.0 * h);
        worst = worst.max((fd - an[i]).abs() / scale);
    }
    assert!(worst <= 1e-6, "{name}: relative FD error {worst:e}");
}

/// Random sample points `[B, Ho, Wo, 2]` (f64) over an `Hi × Wi` image and a margin.
pub fn random_coords(
    rng: &mut Pcg32,
    b: usize,
    ho: usize,
    wo: usize,
    hi: usize,
    wi: usize,
) -> Tensor {
    // Includes points outside the image on every side.
    let mut data = Vec::with_capacity(b * ho * wo * 2);
    for _ in 0..b * ho * wo {
        data.push(rng.range(-2.0, wi as f64 + 1.0));
        data.push(rng.range(-2.0, hi as f64 + 1.0));
    }
    Tensor::from_vec(data, (b, ho, wo, 2), &Device::Cpu).unwrap()
}
