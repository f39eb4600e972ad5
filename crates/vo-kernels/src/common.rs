//! Helpers shared by every op of this crate: the float element trait the kernels are generic
//! over, contiguous CPU slices of a storage, and rank-4 `[B, C, H, W]` shape checks. Each exists
//! once here; an op module never re-implements them.

use candle_core::{bail, CpuStorage, Layout, Result, Tensor, WithDType};

/// A float element type the kernels run in (`f32` or `f64`).
pub trait Real: WithDType + Copy + Send + Sync + 'static {
    /// The value as `f64` (exact for both types).
    fn to_f64(self) -> f64;
    /// The nearest value of this type to `v`.
    fn from_f64(v: f64) -> Self;
    /// Square root in this type's precision.
    fn sqrt(self) -> Self;
    /// Wraps a vector as candle CPU storage.
    fn into_storage(v: Vec<Self>) -> CpuStorage;
}

impl Real for f32 {
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    fn into_storage(v: Vec<Self>) -> CpuStorage {
        CpuStorage::F32(v)
    }
}

impl Real for f64 {
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
    #[inline(always)]
    fn from_f64(v: f64) -> Self {
        v
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    fn into_storage(v: Vec<Self>) -> CpuStorage {
        CpuStorage::F64(v)
    }
}

/// The elements of `storage` that `layout` covers, which must be one contiguous run; `op` and
/// `what` name the op and the argument in the error.
pub fn contiguous_slice<'a, T: WithDType>(
    storage: &'a CpuStorage,
    layout: &Layout,
    op: &str,
    what: &str,
) -> Result<&'a [T]> {
    contiguous_part(storage.as_slice::<T>()?, layout, op, what)
}

/// As [`contiguous_slice`], on a slice already taken from its storage.
pub fn contiguous_part<'a, T>(
    data: &'a [T],
    layout: &Layout,
    op: &str,
    what: &str,
) -> Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => bail!("{op}: {what} must be contiguous"),
    }
}

/// The `[B, C, H, W]` sizes of a rank-4 layout.
pub fn dims4_of_layout(layout: &Layout, op: &str, what: &str) -> Result<[usize; 4]> {
    match <[usize; 4]>::try_from(layout.shape().dims()) {
        Ok(d) => Ok(d),
        Err(_) => bail!(
            "{op}: {what} must have rank 4 ([B, C, H, W]), got shape {:?}",
            layout.shape()
        ),
    }
}

/// The `[B, C, H, W]` sizes of a rank-4 tensor.
pub fn dims4(t: &Tensor, op: &str, what: &str) -> Result<[usize; 4]> {
    dims4_of_layout(t.layout(), op, what)
}

/// Fails unless `t` is f32 or f64; `name` names the argument.
pub fn check_float(name: &str, t: &Tensor) -> Result<()> {
    match t.dtype() {
        candle_core::DType::F32 | candle_core::DType::F64 => Ok(()),
        other => bail!("{name}: expected dtype f32 or f64, got {other:?}"),
    }
}

/// Fails unless `a` and `b` have the same dtype.
pub fn check_same_dtype(name_a: &str, a: &Tensor, name_b: &str, b: &Tensor) -> Result<()> {
    if a.dtype() != b.dtype() {
        bail!(
            "{name_a} has dtype {:?} but {name_b} has dtype {:?}",
            a.dtype(),
            b.dtype()
        );
    }
    Ok(())
}

/// The sizes of a rank-`N` tensor; `layout` (e.g. `"[B, 3, 3]"`) is the expected shape the
/// error quotes.
pub fn dims_n<const N: usize>(name: &str, t: &Tensor, layout: &str) -> Result<[usize; N]> {
    match <[usize; N]>::try_from(t.dims()) {
        Ok(d) => Ok(d),
        Err(_) => bail!("{name}: expected shape {layout}, got {:?}", t.dims()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Shape};

    #[test]
    fn contiguous_slice_takes_the_layout_offsets_and_refuses_strided_views() {
        let s = CpuStorage::F32((0..12).map(|v| v as f32).collect());
        let l = Layout::contiguous_with_offset(Shape::from((2, 3)), 4);
        assert_eq!(
            contiguous_slice::<f32>(&s, &l, "op", "x").unwrap(),
            &[4., 5., 6., 7., 8., 9.]
        );
        let t = Layout::contiguous(Shape::from((3, 4)))
            .transpose(0, 1)
            .unwrap();
        let e = contiguous_slice::<f32>(&s, &t, "op", "x")
            .unwrap_err()
            .to_string();
        assert!(e.contains("op: x must be contiguous"), "{e}");
    }

    #[test]
    fn dims4_names_the_op_and_the_argument() {
        let t = Tensor::zeros((2, 3, 4, 5), candle_core::DType::F32, &Device::Cpu).unwrap();
        assert_eq!(dims4(&t, "op", "x").unwrap(), [2, 3, 4, 5]);
        let e = dims4(&t.flatten_all().unwrap(), "conv", "weight")
            .unwrap_err()
            .to_string();
        assert!(e.contains("conv: weight must have rank 4"), "{e}");
    }

    #[test]
    fn real_round_trips_through_f64() {
        assert_eq!(<f32 as Real>::from_f64(Real::to_f64(0.5f32)), 0.5);
        assert_eq!(Real::sqrt(9.0f64), 3.0);
        assert!(matches!(
            <f64 as Real>::into_storage(vec![1.0]),
            CpuStorage::F64(_)
        ));
    }
}
