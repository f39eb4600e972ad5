//! The masked photometric L1 and DSSIM terms of docs/protocols.md §5 as one fused kernel: the op is
//! `vo_kernels::photometric`; this module fits it into the loss's error type.
//!
//! `photometric_terms` computes exactly what `losses::photometric_l1` and `losses::masked_dssim`
//! compute (those stay as the readable oracle of the trainer's tests).

use crate::losses::LossError;

pub use vo_kernels::photometric::{
    photometric_terms, PhotometricError as FusedLossError, PhotometricTerms,
};

/// Result alias for the fused loss.
pub type Result<T> = std::result::Result<T, FusedLossError>;

impl From<FusedLossError> for LossError {
    fn from(e: FusedLossError) -> Self {
        match e {
            FusedLossError::Candle(c) => LossError::Candle(c),
            other => LossError::Shape(other.to_string()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::losses::{masked_dssim, photometric_l1};
    use candle_core::{DType, Device, Tensor, Var};
    use vo_geometry::rng::Pcg32;

    fn rand_t(rng: &mut Pcg32, dims: &[usize], lo: f64, hi: f64) -> Tensor {
        let n = dims.iter().product();
        let v: Vec<f64> = (0..n).map(|_| rng.range(lo, hi)).collect();
        Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
    }

    fn flat(t: &Tensor) -> Vec<f64> {
        t.to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    #[test]
    fn the_kernel_equals_the_losses_composite_with_its_gradients() {
        let mut rng = Pcg32::new(70, 0);
        let dims = [2, 3, 5, 7];
        let x = rand_t(&mut rng, &dims, -1.0, 1.0);
        let noise = rand_t(&mut rng, &dims, -0.4, 0.4);
        let y = Var::from_tensor(&(&x * 0.7).unwrap().add(&noise).unwrap()).unwrap();
        let v = rand_t(&mut rng, &[2, 1, 5, 7], 0.0, 1.0)
            .ge(0.2)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap();
        let e = Var::from_tensor(&rand_t(&mut rng, &[2, 1, 5, 7], 0.05, 0.95)).unwrap();
        let wt = (e.as_tensor() * &v).unwrap();
        let t = photometric_terms(&x, &y, &wt).unwrap();
        let fused = (t.l1.affine(0.15, 0.0).unwrap() + t.dssim.affine(0.85, 0.0).unwrap()).unwrap();
        let r1 = photometric_l1(&x, &y, &v, Some(&e)).unwrap();
        let r2 = masked_dssim(&x, &y, &v, Some(&e)).unwrap();
        let reference = (r1.affine(0.15, 0.0).unwrap() + r2.affine(0.85, 0.0).unwrap()).unwrap();
        let (lf, lr) = (flat(&fused)[0], flat(&reference)[0]);
        assert!((lf - lr).abs() < 1e-13 * (1.0 + lr.abs()), "{lf} vs {lr}");
        let (gf, gr) = (fused.backward().unwrap(), reference.backward().unwrap());
        for var in [&y, &e] {
            let (a, b) = (flat(gf.get(var).unwrap()), flat(gr.get(var).unwrap()));
            let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(scale > 0.0);
            for (p, q) in a.iter().zip(&b) {
                assert!((p - q).abs() <= 1e-12 * scale, "{p} vs {q}");
            }
        }
    }

    #[test]
    fn the_conversion_into_the_loss_error_keeps_the_message() {
        let dev = Device::Cpu;
        let img = Tensor::zeros((2, 3, 4, 5), DType::F64, &dev).unwrap();
        let other = Tensor::zeros((2, 3, 4, 6), DType::F64, &dev).unwrap();
        let wt = Tensor::ones((2, 1, 4, 5), DType::F64, &dev).unwrap();
        let le: LossError = photometric_terms(&img, &other, &wt).unwrap_err().into();
        assert!(
            le.to_string().contains("but warped is [2, 3, 4, 6]"),
            "{le}"
        );
        assert!(matches!(le, LossError::Shape(_)), "{le:?}");
    }
}
