//! Test helpers: a seeded generator, random tensors, closeness checks and finite-difference
//! gradient checks in f64.

use candle_core::{DType, Device, Result, Tensor, Var};

/// The PCG-XSH-RR 64/32 generator of `vo_geometry::rng` (same streams, so the tests draw the
/// same values they drew in `vo-models`); this crate sits below vo-geometry and cannot use it.
#[derive(Debug, Clone, Copy)]
pub struct Pcg32 {
    state: u64,
    inc: u64,
}

impl Pcg32 {
    /// Seeds a generator on `stream`.
    pub fn new(seed: u64, stream: u64) -> Self {
        let mut rng = Pcg32 {
            state: 0,
            inc: (stream << 1) | 1,
        };
        rng.next_u32();
        rng.state = rng.state.wrapping_add(seed);
        rng.next_u32();
        rng
    }

    /// Next 32 random bits.
    pub fn next_u32(&mut self) -> u32 {
        let old = self.state;
        self.state = old.wrapping_mul(6364136223846793005).wrapping_add(self.inc);
        let xorshifted = (((old >> 18) ^ old) >> 27) as u32;
        xorshifted.rotate_right((old >> 59) as u32)
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        let bits = ((self.next_u32() as u64) << 32) | self.next_u32() as u64;
        let unit = (bits >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
        lo + (hi - lo) * unit
    }
}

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
