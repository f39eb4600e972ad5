//! `all_finite`: whether a tensor holds no NaN and no ±Inf, as one parallel read (the trainer's
//! NaN/Inf guard, docs/protocols.md §5, runs it on every gradient of every step).

use crate::common::{contiguous_slice, Real};
use candle_core::{bail, CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Elements per parallel task.
const CHUNK: usize = 1 << 15;

/// True when every element of `t` is finite. CPU f32/f64 and CUDA f32 (feature `cuda`) run the
/// fused op; every other device or dtype runs [`all_finite_reference`].
pub fn all_finite(t: &Tensor) -> Result<bool> {
    if t.device().is_cpu() && matches!(t.dtype(), DType::F32 | DType::F64) {
        // One parallel read, no temporaries: the composite allocated a copy of every
        // gradient (35 M values for `paper`) and summed it on one thread, ~0.1 s a step.
        let flag = t.contiguous()?.apply_op1_no_bwd(&AllFinite)?;
        return Ok(flag.to_dtype(DType::F64)?.to_scalar::<f64>()? == 1.0);
    }
    #[cfg(feature = "cuda")]
    if crate::cuda::runs_fused(t) {
        return Ok(all_finite_flag(t)?.to_scalar::<f32>()? == 1.0);
    }
    all_finite_reference(t)
}

/// [`all_finite`] as a scalar tensor on `t`'s device, 1 or 0, so that a trainer can combine the
/// flags of many tensors and read them once (CPU f32/f64 and CUDA f32 run the fused op, whose
/// CUDA flag never leaves the device; anything else reads the reference's answer back).
pub fn all_finite_flag(t: &Tensor) -> Result<Tensor> {
    let fused_cpu = t.device().is_cpu() && matches!(t.dtype(), DType::F32 | DType::F64);
    if fused_cpu || crate::cuda::runs_fused(t) {
        return t.contiguous()?.apply_op1_no_bwd(&AllFinite);
    }
    let ok = all_finite_reference(t)?;
    Tensor::new(if ok { 1f32 } else { 0f32 }, t.device())?.to_dtype(t.dtype())
}

/// Plain-candle `all_finite`: NaN or ±Inf anywhere make the sum of squares non-finite.
pub fn all_finite_reference(t: &Tensor) -> Result<bool> {
    let s = t
        .sqr()?
        .sum_all()?
        .to_dtype(DType::F64)?
        .to_scalar::<f64>()?;
    Ok(s.is_finite())
}

/// 1 if every element is finite, else 0 (a scalar of the input's dtype; CPU f32/f64).
struct AllFinite;

impl AllFinite {
    /// `is_finite` is each type's own test (no conversion in the loop).
    fn run<T: Real>(data: &[T], is_finite: impl Fn(T) -> bool + Sync) -> CpuStorage {
        let ok = data
            .par_chunks(CHUNK)
            // A fold over the whole chunk (no early exit inside it) vectorises.
            .all(|c| c.iter().fold(true, |ok, &x| ok & is_finite(x)));
        T::into_storage(vec![<T as Real>::from_f64(if ok { 1.0 } else { 0.0 })])
    }
}

impl CustomOp1 for AllFinite {
    fn name(&self) -> &'static str {
        "all-finite"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let what = ("all-finite", "the input");
        let out = match storage {
            CpuStorage::F32(_) => Self::run(
                contiguous_slice::<f32>(storage, layout, what.0, what.1)?,
                f32::is_finite,
            ),
            CpuStorage::F64(_) => Self::run(
                contiguous_slice::<f64>(storage, layout, what.0, what.1)?,
                f64::is_finite,
            ),
            _ => bail!("all-finite: only f32 and f64 are supported"),
        };
        Ok((out, Shape::from(())))
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s: &candle_core::CudaStorage,
        l: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        crate::cuda::finite::all_finite(s, l)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn all_finite_finds_a_single_nan_or_inf_anywhere() {
        let n = 3 * (1 << 15) + 5;
        for dtype in [DType::F32, DType::F64] {
            let ok: Vec<f64> = (0..n).map(|i| i as f64 * 1e-3 - 7.0).collect();
            let t = Tensor::new(ok.as_slice(), &Device::Cpu)
                .unwrap()
                .to_dtype(dtype)
                .unwrap();
            assert!(all_finite(&t).unwrap(), "{dtype:?}");
            assert!(all_finite_reference(&t).unwrap(), "{dtype:?} reference");
            for (at, bad) in [
                (n - 1, f64::NAN),
                (0, f64::INFINITY),
                (n / 2, f64::NEG_INFINITY),
            ] {
                let mut v = ok.clone();
                v[at] = bad;
                let t = Tensor::new(v.as_slice(), &Device::Cpu)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                assert!(!all_finite(&t).unwrap(), "{dtype:?} {bad} at {at}");
                assert!(
                    !all_finite_reference(&t).unwrap(),
                    "{dtype:?} {bad} at {at} reference"
                );
                // A strided view is checked too.
                let m = t
                    .narrow(0, 0, n - 5)
                    .unwrap()
                    .reshape((3, 1 << 15))
                    .unwrap()
                    .t()
                    .unwrap();
                assert_eq!(
                    all_finite(&m).unwrap(),
                    at >= n - 5,
                    "{dtype:?} {bad} at {at} (view)"
                );
            }
        }
    }

    #[test]
    fn other_dtypes_take_the_reference() {
        let t = Tensor::new(&[1f32, 2., 3.], &Device::Cpu).unwrap();
        assert!(all_finite(&t.to_dtype(DType::F16).unwrap()).unwrap());
        let bad = Tensor::new(&[1f32, f32::NAN], &Device::Cpu).unwrap();
        assert!(!all_finite(&bad.to_dtype(DType::BF16).unwrap()).unwrap());
    }
}
