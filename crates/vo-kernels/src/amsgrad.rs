//! The AMSGrad update of docs/protocols.md §5 as two in-place CPU kernels over a variable, its
//! gradient and its packed moments `state = [m | v | v̂_max]` (3·n elements). The optimiser
//! itself (configuration, step counter, savable state) lives in vo-train and calls
//! [`amsgrad_update`].
//! Implements eq. (12) of docs/protocols.md.
//!
//! The update is PyTorch's `Adam(amsgrad=True)` with bias correction:
//! `m ← β1·m + (1−β1)·g`, `v ← β2·v + (1−β2)·g²`, `v̂ ← max(v̂, v)`,
//! `p ← p − lr/(1−β1^t) · m / (sqrt(v̂)/sqrt(1−β2^t) + eps)`.

use crate::common::{contiguous_slice, Real};
use candle_core::{bail, CpuStorage, InplaceOp2, Layout, Result, Tensor};
use rayon::prelude::*;

/// Elements per parallel task of the in-place kernels.
pub const CHUNK: usize = 1 << 15;

/// The scalars of one AMSGrad update, bias corrections folded in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AmsGradCoeffs {
    /// First-moment decay β1.
    pub beta1: f64,
    /// Second-moment decay β2.
    pub beta2: f64,
    /// `lr / (1 − β1^t)`.
    pub step_size: f64,
    /// `1 / sqrt(1 − β2^t)`.
    pub inv_sqrt_bias2: f64,
    /// Denominator stabiliser.
    pub eps: f64,
}

impl AmsGradCoeffs {
    /// The coefficients of update number `step` (t ≥ 1).
    pub fn at_step(lr: f64, beta1: f64, beta2: f64, eps: f64, step: u64) -> Self {
        let t = step as i32;
        AmsGradCoeffs {
            beta1,
            beta2,
            step_size: lr / (1.0 - beta1.powi(t)),
            inv_sqrt_bias2: 1.0 / (1.0 - beta2.powi(t)).sqrt(),
            eps,
        }
    }
}

/// One AMSGrad update in place (CPU f32/f64, CUDA f32 with `cuda`): `state` (contiguous from offset 0, 3·n
/// elements) takes the new moments, then `param` (n elements) moves. `grad` has the
/// variable's shape. Two parallel passes and no temporaries (12 allocating tensor ops before).
pub fn amsgrad_update(
    param: &Tensor,
    state: &Tensor,
    grad: &Tensor,
    coeffs: AmsGradCoeffs,
) -> Result<()> {
    state.inplace_op2(grad, &MomentsUpdate(coeffs))?;
    param.inplace_op2(state, &ParamUpdate(coeffs))
}

/// Plain-candle AMSGrad update (any device): the new `(param, state)`, inputs unchanged.
pub fn amsgrad_update_reference(
    param: &Tensor,
    state: &Tensor,
    grad: &Tensor,
    coeffs: AmsGradCoeffs,
) -> Result<(Tensor, Tensor)> {
    let n = param.elem_count();
    let moment = |k: usize| state.narrow(0, k * n, n)?.reshape(param.shape());
    let g = grad.reshape(param.shape())?;
    let m = (moment(0)?.affine(coeffs.beta1, 0.0)? + g.affine(1.0 - coeffs.beta1, 0.0)?)?;
    let v = (moment(1)?.affine(coeffs.beta2, 0.0)? + g.sqr()?.affine(1.0 - coeffs.beta2, 0.0)?)?;
    let v_max = moment(2)?.maximum(&v)?;
    let denom = v_max.sqrt()?.affine(coeffs.inv_sqrt_bias2, coeffs.eps)?;
    let update = (&m / denom)?.affine(coeffs.step_size, 0.0)?;
    let new_param = (param.detach() - update)?;
    let new_state = Tensor::cat(
        &[m.flatten_all()?, v.flatten_all()?, v_max.flatten_all()?],
        0,
    )?;
    Ok((new_param, new_state))
}

/// In place on `state = [m | v | v̂_max]`, with the gradient as the argument.
struct MomentsUpdate(AmsGradCoeffs);

impl MomentsUpdate {
    fn run<T: Real>(&self, state: &mut [T], g: &[T]) -> Result<()> {
        let n = g.len();
        if state.len() != 3 * n {
            bail!("amsgrad: state of {} for a gradient of {n}", state.len());
        }
        let (b1, b2): (T, T) = (Real::from_f64(self.0.beta1), Real::from_f64(self.0.beta2));
        let (c1, c2) = (T::one() - b1, T::one() - b2);
        let (m, rest) = state.split_at_mut(n);
        let (v, v_max) = rest.split_at_mut(n);
        m.par_chunks_mut(CHUNK)
            .zip(v.par_chunks_mut(CHUNK))
            .zip(v_max.par_chunks_mut(CHUNK))
            .zip(g.par_chunks(CHUNK))
            .for_each(|(((m, v), v_max), g)| {
                // Whole-slice zips and a select instead of a conditional store: the loop
                // vectorises, and the max no longer mispredicts.
                for (((m, v), v_max), &gi) in m.iter_mut().zip(v.iter_mut()).zip(v_max).zip(g) {
                    *m = b1 * *m + c1 * gi;
                    let vi = b2 * *v + c2 * gi * gi;
                    *v = vi;
                    *v_max = if vi > *v_max { vi } else { *v_max };
                }
            });
        Ok(())
    }
}

impl InplaceOp2 for MomentsUpdate {
    fn name(&self) -> &'static str {
        "amsgrad-moments"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        if l1.contiguous_offsets() != Some((0, l1.shape().elem_count())) {
            bail!("amsgrad: the state must be contiguous from offset 0");
        }
        match s1 {
            CpuStorage::F32(st) => {
                self.run(st, contiguous_slice::<f32>(s2, l2, "amsgrad", "grad")?)
            }
            CpuStorage::F64(st) => {
                self.run(st, contiguous_slice::<f64>(s2, l2, "amsgrad", "grad")?)
            }
            _ => bail!("amsgrad: state must be f32 or f64"),
        }
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &mut candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> Result<()> {
        crate::cuda::amsgrad::moments(&self.0, s1, l1, s2, l2)
    }
}

/// In place on the variable: `p -= step_size · m / (sqrt(v̂_max)/sqrt(1−β2^t) + eps)`.
struct ParamUpdate(AmsGradCoeffs);

impl ParamUpdate {
    fn run<T: Real>(&self, p: &mut [T], state: &[T]) -> Result<()> {
        let n = p.len();
        if state.len() != 3 * n {
            bail!("amsgrad: state of {} for a variable of {n}", state.len());
        }
        let step: T = Real::from_f64(self.0.step_size);
        let (ib2, eps): (T, T) = (
            Real::from_f64(self.0.inv_sqrt_bias2),
            Real::from_f64(self.0.eps),
        );
        let (m, v_max) = (&state[..n], &state[2 * n..]);
        p.par_chunks_mut(CHUNK)
            .zip(m.par_chunks(CHUNK))
            .zip(v_max.par_chunks(CHUNK))
            .for_each(|((p, m), v_max)| {
                for ((p, &m), &v_max) in p.iter_mut().zip(m).zip(v_max) {
                    *p -= step * m / (Real::sqrt(v_max) * ib2 + eps);
                }
            });
        Ok(())
    }
}

impl InplaceOp2 for ParamUpdate {
    fn name(&self) -> &'static str {
        "amsgrad-param"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let Some((a, b)) = l1.contiguous_offsets() else {
            bail!("amsgrad: the variable is not contiguous");
        };
        match s1 {
            CpuStorage::F32(p) => self.run(
                &mut p[a..b],
                contiguous_slice::<f32>(s2, l2, "amsgrad", "state")?,
            ),
            CpuStorage::F64(p) => self.run(
                &mut p[a..b],
                contiguous_slice::<f64>(s2, l2, "amsgrad", "state")?,
            ),
            _ => bail!("amsgrad: variables must be f32 or f64"),
        }
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &mut candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> Result<()> {
        crate::cuda::amsgrad::param(&self.0, s1, l1, s2, l2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    fn max_diff(x: &Tensor, y: &Tensor) -> f64 {
        (x - y)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    #[test]
    fn in_place_kernels_match_the_reference() {
        for dtype in [DType::F32, DType::F64] {
            let dev = Device::Cpu;
            let n = 3 * CHUNK + 17;
            let vec_of = |f: &dyn Fn(usize) -> f64| {
                let v: Vec<f64> = (0..n).map(f).collect();
                Tensor::new(v.as_slice(), &dev)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap()
            };
            let init = vec_of(&|i| ((i * 7919) % 1000) as f64 / 250.0 - 2.0);
            let (param, state) = (
                init.copy().unwrap(),
                Tensor::zeros(3 * n, dtype, &dev).unwrap(),
            );
            let (mut ref_param, mut ref_state) = (init.copy().unwrap(), state.copy().unwrap());
            for step in 1..=4u64 {
                let coeffs = AmsGradCoeffs::at_step(0.1, 0.9, 0.999, 1e-8, step);
                // A gradient that changes sign and size from step to step.
                let grad = vec_of(&|i| {
                    (((i * 104729 + step as usize * 31) % 97) as f64 / 30.0 - 1.0) * step as f64
                });
                amsgrad_update(&param, &state, &grad, coeffs).unwrap();
                (ref_param, ref_state) =
                    amsgrad_update_reference(&ref_param, &ref_state, &grad, coeffs).unwrap();
            }
            let tol = if dtype == DType::F32 { 1e-5 } else { 1e-12 };
            assert!(max_diff(&param, &ref_param) < tol, "{dtype:?} params");
            assert!(max_diff(&state, &ref_state) < tol, "{dtype:?} moments");
            assert!(max_diff(&param, &init) > 1e-3, "{dtype:?}: nothing moved");
        }
    }

    #[test]
    fn coefficients_fold_in_the_bias_corrections() {
        let c = AmsGradCoeffs::at_step(0.1, 0.9, 0.999, 1e-8, 2);
        assert!((c.step_size - 0.1 / (1.0 - 0.81)).abs() < 1e-15);
        assert!((c.inv_sqrt_bias2 - 1.0 / (1.0 - 0.999f64 * 0.999).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn mismatched_state_is_an_error() {
        let dev = Device::Cpu;
        let p = Tensor::zeros(4, DType::F32, &dev).unwrap();
        let s = Tensor::zeros(9, DType::F32, &dev).unwrap();
        let g = Tensor::zeros(4, DType::F32, &dev).unwrap();
        let c = AmsGradCoeffs::at_step(0.1, 0.9, 0.999, 1e-8, 1);
        let e = amsgrad_update(&p, &s, &g, c).unwrap_err().to_string();
        assert!(e.contains("amsgrad: state of 9 for a gradient of 4"), "{e}");
    }
}
