//! Tests of the fused op itself (called directly, so that its own argument errors show): against
//! candle's stock ops and finite differences, every path forced by a [`ConvPolicy`], recycled
//! buffers poisoned with NaN, and the gradient capture.

use super::dispatch::{adjoint_like, conv_like, filter_like};
use super::scratch::Scratch;
use super::*;
use crate::capture::backward_capturing;
use crate::testutil::Pcg32;
use candle_core::{DType, Device, Var};

/// The fused conv2d with the default policy.
fn conv2d(x: &Tensor, w: &Tensor, b: Option<&Tensor>, s: usize, p: usize) -> Result<Tensor> {
    fused::conv2d(&ConvPolicy::DEFAULT, x, w, b, s, p, false)
}

/// The fused conv2d with `policy`.
fn conv2d_p(
    policy: &ConvPolicy,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    s: usize,
    p: usize,
) -> Result<Tensor> {
    fused::conv2d(policy, x, w, b, s, p, false)
}

/// The fused conv2d + ReLU with the default policy.
fn conv2d_relu(x: &Tensor, w: &Tensor, b: Option<&Tensor>, s: usize, p: usize) -> Result<Tensor> {
    fused::conv2d(&ConvPolicy::DEFAULT, x, w, b, s, p, true)
}

/// The fused transposed conv with the default policy.
fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    s: usize,
    p: usize,
    op: usize,
) -> Result<Tensor> {
    fused::conv_transpose2d(&ConvPolicy::DEFAULT, x, w, b, s, p, op, false)
}

/// The fused transposed conv with `policy`.
#[allow(clippy::too_many_arguments)]
fn conv_transpose2d_p(
    policy: &ConvPolicy,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    s: usize,
    p: usize,
    op: usize,
) -> Result<Tensor> {
    fused::conv_transpose2d(policy, x, w, b, s, p, op, false)
}

/// The fused transposed conv + ReLU with the default policy.
fn conv_transpose2d_relu(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    s: usize,
    p: usize,
    op: usize,
) -> Result<Tensor> {
    fused::conv_transpose2d(&ConvPolicy::DEFAULT, x, w, b, s, p, op, true)
}

/// The default policy with the direct kernels forced on or off.
fn direct_policy(direct: bool) -> ConvPolicy {
    ConvPolicy {
        direct: if direct {
            DirectPolicy::Always
        } else {
            DirectPolicy::Never
        },
        ..ConvPolicy::DEFAULT
    }
}

fn rand_tensor(rng: &mut Pcg32, dims: &[usize], dtype: DType) -> Tensor {
    let n: usize = dims.iter().product();
    let data: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
    Tensor::from_vec(data, dims, &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

fn max_abs(t: &Tensor) -> f64 {
    t.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

/// Max |a − b| relative to max |b| (floored at 1e-12 so zero references still compare).
fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims());
    max_abs(&(a - b).unwrap()) / max_abs(b).max(1e-12)
}

#[test]
fn conv2d_forward_matches_stock() {
    let mut rng = Pcg32::new(1, 1);
    let mut cases = 0;
    for &(h, w) in &[(9, 12), (8, 11), (7, 7)] {
        for k in [1, 3, 5, 7] {
            for stride in [1, 2] {
                for padding in 0..=3 {
                    if h + 2 * padding < k || w + 2 * padding < k {
                        continue;
                    }
                    let x = rand_tensor(&mut rng, &[2, 3, h, w], DType::F32);
                    let wt = rand_tensor(&mut rng, &[4, 3, k, k], DType::F32);
                    let b = rand_tensor(&mut rng, &[4], DType::F32);
                    let fast = conv2d(&x, &wt, Some(&b), stride, padding).unwrap();
                    let stock = x
                        .conv2d(&wt, padding, stride, 1, 1)
                        .unwrap()
                        .broadcast_add(&b.reshape((1, 4, 1, 1)).unwrap())
                        .unwrap();
                    let e = rel_err(&fast, &stock);
                    assert!(
                        e <= 1e-5,
                        "h{h} w{w} k{k} s{stride} p{padding}: rel err {e}"
                    );
                    cases += 1;
                }
            }
        }
    }
    assert!(cases > 80, "only {cases} cases ran");
}

#[test]
fn conv2d_forward_f64_and_non_contiguous_input() {
    let mut rng = Pcg32::new(2, 1);
    // A transposed view exercises the contiguous() copy before im2col.
    let x = rand_tensor(&mut rng, &[2, 3, 6, 5], DType::F64)
        .transpose(2, 3)
        .unwrap();
    let wt = rand_tensor(&mut rng, &[2, 3, 3, 3], DType::F64);
    let fast = conv2d(&x, &wt, None, 2, 1).unwrap();
    let stock = x.contiguous().unwrap().conv2d(&wt, 1, 2, 1, 1).unwrap();
    assert_eq!(fast.dtype(), DType::F64);
    assert!(rel_err(&fast, &stock) < 1e-12);
}

struct Grads {
    x: Tensor,
    w: Tensor,
    b: Tensor,
}

/// Gradients of `sum(out · r)` for a conv computed by `f`.
fn grads_of(
    f: impl Fn(&Tensor, &Tensor, &Tensor) -> Tensor,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    r: &Tensor,
) -> Grads {
    let (xv, wv, bv) = (
        Var::from_tensor(x).unwrap(),
        Var::from_tensor(w).unwrap(),
        Var::from_tensor(b).unwrap(),
    );
    let out = f(xv.as_tensor(), wv.as_tensor(), bv.as_tensor());
    let loss = (out * r).unwrap().sum_all().unwrap();
    let g = loss.backward().unwrap();
    Grads {
        x: g.get(xv.as_tensor()).unwrap().clone(),
        w: g.get(wv.as_tensor()).unwrap().clone(),
        b: g.get(bv.as_tensor()).unwrap().clone(),
    }
}

fn assert_grads_close(a: &Grads, b: &Grads, tol: f64, what: &str) {
    for (n, ga, gb) in [("x", &a.x, &b.x), ("w", &a.w, &b.w), ("b", &a.b, &b.b)] {
        let e = rel_err(ga, gb);
        assert!(e <= tol, "{what}: grad {n} rel err {e}");
    }
}

#[test]
fn conv2d_gradients_match_stock_autograd() {
    let mut rng = Pcg32::new(3, 1);
    let mut cases = 0;
    // Stride 1 at any parity, stride 2 only where H and W share parity (stock is right there).
    for &(h, w, stride) in &[(7, 10, 1), (8, 8, 1), (8, 12, 2), (9, 7, 2)] {
        for k in [1, 3, 5] {
            for padding in [0, 1, 2] {
                let x = rand_tensor(&mut rng, &[2, 3, h, w], DType::F64);
                let wt = rand_tensor(&mut rng, &[4, 3, k, k], DType::F64);
                let b = rand_tensor(&mut rng, &[4], DType::F64);
                let r = rand_tensor(
                    &mut rng,
                    conv2d(&x, &wt, None, stride, padding).unwrap().dims(),
                    DType::F64,
                );
                let fast = grads_of(
                    |x, w, b| conv2d(x, w, Some(b), stride, padding).unwrap(),
                    &x,
                    &wt,
                    &b,
                    &r,
                );
                let stock = grads_of(
                    |x, w, b| {
                        x.conv2d(w, padding, stride, 1, 1)
                            .unwrap()
                            .broadcast_add(&b.reshape((1, 4, 1, 1)).unwrap())
                            .unwrap()
                    },
                    &x,
                    &wt,
                    &b,
                    &r,
                );
                assert_grads_close(
                    &fast,
                    &stock,
                    1e-10,
                    &format!("h{h} w{w} k{k} s{stride} p{padding}"),
                );
                cases += 1;
            }
        }
    }
    assert_eq!(cases, 36);
}

/// Central-difference gradient of `sum(f(..) · r)` with respect to input number `which`.
fn finite_diff(
    f: &dyn Fn(&Tensor, &Tensor, &Tensor) -> Tensor,
    inputs: [&Tensor; 3],
    which: usize,
    r: &Tensor,
) -> Tensor {
    let eps = 1e-6;
    let base: Vec<f64> = inputs[which].flatten_all().unwrap().to_vec1().unwrap();
    let shape = inputs[which].dims().to_vec();
    let loss = |v: &[f64]| -> f64 {
        let t = Tensor::from_vec(v.to_vec(), shape.as_slice(), &Device::Cpu).unwrap();
        let mut args = [inputs[0].clone(), inputs[1].clone(), inputs[2].clone()];
        args[which] = t;
        (f(&args[0], &args[1], &args[2]) * r)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let mut grad = vec![0.0; base.len()];
    let mut v = base.clone();
    for (i, g) in grad.iter_mut().enumerate() {
        v[i] = base[i] + eps;
        let up = loss(&v);
        v[i] = base[i] - eps;
        let down = loss(&v);
        v[i] = base[i];
        *g = (up - down) / (2.0 * eps);
    }
    Tensor::from_vec(grad, shape.as_slice(), &Device::Cpu).unwrap()
}

fn check_finite_diff(
    f: &dyn Fn(&Tensor, &Tensor, &Tensor) -> Tensor,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    what: &str,
) {
    let mut rng = Pcg32::new(5, 5);
    let out_dims = f(x, w, b).dims().to_vec();
    let r = rand_tensor(&mut rng, &out_dims, DType::F64);
    let analytic = grads_of(f, x, w, b, &r);
    let numeric = Grads {
        x: finite_diff(f, [x, w, b], 0, &r),
        w: finite_diff(f, [x, w, b], 1, &r),
        b: finite_diff(f, [x, w, b], 2, &r),
    };
    assert_grads_close(&analytic, &numeric, 1e-7, what);
}

#[test]
fn conv2d_stride2_mixed_parity_gradients_match_finite_differences() {
    let mut rng = Pcg32::new(4, 1);
    // DispNet's 4x13 -> 2x7 kind of shape, where stock backward fails.
    for &(h, w, k, padding) in &[(4, 13, 3, 1), (5, 8, 3, 1), (7, 6, 5, 2), (6, 9, 1, 0)] {
        let x = rand_tensor(&mut rng, &[2, 2, h, w], DType::F64);
        let wt = rand_tensor(&mut rng, &[3, 2, k, k], DType::F64);
        let b = rand_tensor(&mut rng, &[3], DType::F64);
        check_finite_diff(
            &|x, w, b| conv2d(x, w, Some(b), 2, padding).unwrap(),
            &x,
            &wt,
            &b,
            &format!("h{h} w{w} k{k} p{padding}"),
        );
    }
}

#[test]
fn conv_transpose2d_forward_matches_stock() {
    let mut rng = Pcg32::new(6, 1);
    let mut cases = 0;
    for &(h, w) in &[(4, 13), (5, 6), (3, 3)] {
        for &(k, stride, padding, op) in &[
            (3, 2, 1, 1),
            (4, 2, 1, 0),
            (3, 1, 1, 0),
            (1, 1, 0, 0),
            (5, 2, 2, 1),
            (3, 2, 0, 0),
            (7, 2, 3, 1),
        ] {
            let x = rand_tensor(&mut rng, &[2, 3, h, w], DType::F32);
            let wt = rand_tensor(&mut rng, &[3, 4, k, k], DType::F32);
            let b = rand_tensor(&mut rng, &[4], DType::F32);
            let fast = conv_transpose2d(&x, &wt, Some(&b), stride, padding, op).unwrap();
            let stock = x
                .conv_transpose2d(&wt, padding, op, stride, 1)
                .unwrap()
                .broadcast_add(&b.reshape((1, 4, 1, 1)).unwrap())
                .unwrap();
            let e = rel_err(&fast, &stock);
            assert!(
                e <= 1e-5,
                "h{h} w{w} k{k} s{stride} p{padding} op{op}: rel err {e}"
            );
            cases += 1;
        }
    }
    assert_eq!(cases, 21);
}

#[test]
fn conv_transpose2d_gradients_match_stock_and_finite_differences() {
    let mut rng = Pcg32::new(7, 1);
    // The decoder shapes: k3 s2 p1 op1 (DispNet) and k4 s2 p1 (mask decoder).
    for &(h, w, k, padding, op) in &[(4, 13, 3, 1, 1), (3, 5, 4, 1, 0), (2, 3, 3, 1, 1)] {
        let x = rand_tensor(&mut rng, &[2, 3, h, w], DType::F64);
        let wt = rand_tensor(&mut rng, &[3, 2, k, k], DType::F64);
        let b = rand_tensor(&mut rng, &[2], DType::F64);
        let f = |x: &Tensor, w: &Tensor, b: &Tensor| {
            conv_transpose2d(x, w, Some(b), 2, padding, op).unwrap()
        };
        let what = format!("h{h} w{w} k{k} p{padding} op{op}");
        let r = rand_tensor(&mut rng, f(&x, &wt, &b).dims(), DType::F64);
        let fast = grads_of(f, &x, &wt, &b, &r);
        let stock = grads_of(
            |x, w, b| {
                x.conv_transpose2d(w, padding, op, 2, 1)
                    .unwrap()
                    .broadcast_add(&b.reshape((1, 2, 1, 1)).unwrap())
                    .unwrap()
            },
            &x,
            &wt,
            &b,
            &r,
        );
        assert_grads_close(&fast, &stock, 1e-10, &what);
        if h * w <= 15 {
            check_finite_diff(&f, &x, &wt, &b, &what);
        }
    }
}

#[test]
fn chained_layers_and_constant_input_match_stock_gradients() {
    let mut rng = Pcg32::new(11, 1);
    // The image is a constant (no input gradient is computed) and the bias is absent;
    // the gradient must still reach the first layer's weight through the second layer.
    let x = rand_tensor(&mut rng, &[2, 3, 9, 13], DType::F64);
    let w1 = Var::from_tensor(&rand_tensor(&mut rng, &[4, 3, 3, 3], DType::F64)).unwrap();
    let w2 = Var::from_tensor(&rand_tensor(&mut rng, &[3, 4, 3, 3], DType::F64)).unwrap();
    let w3 = Var::from_tensor(&rand_tensor(&mut rng, &[3, 2, 3, 3], DType::F64)).unwrap();
    let run = |fast: bool| -> Vec<Tensor> {
        let h3 = if fast {
            let h1 = conv2d(&x, w1.as_tensor(), None, 2, 1)
                .unwrap()
                .relu()
                .unwrap();
            let h2 = conv2d(&h1, w2.as_tensor(), None, 1, 1).unwrap();
            conv_transpose2d(&h2, w3.as_tensor(), None, 2, 1, 1).unwrap()
        } else {
            let h1 = x
                .conv2d(w1.as_tensor(), 1, 2, 1, 1)
                .unwrap()
                .relu()
                .unwrap();
            let h2 = h1.conv2d(w2.as_tensor(), 1, 1, 1, 1).unwrap();
            h2.conv_transpose2d(w3.as_tensor(), 1, 1, 2, 1).unwrap()
        };
        let loss = h3.sqr().unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        // Stock conv computes it anyway; the fast path skips the wasted work.
        if fast {
            assert!(g.get(&x).is_none(), "a constant input got a gradient");
        }
        [&w1, &w2, &w3]
            .iter()
            .map(|w| g.get(w.as_tensor()).unwrap().clone())
            .collect()
    };
    let (fast, stock) = (run(true), run(false));
    for (i, (a, b)) in fast.iter().zip(&stock).enumerate() {
        let e = rel_err(a, b);
        assert!(e < 1e-10, "layer {i}: weight grad rel err {e}");
    }
}

#[test]
fn one_row_column_chunks_match_stock() {
    // Production chunks only split large layers; one output row per chunk here runs the
    // chunked im2col / col2im / gemm offsets on small tensors, with both conv product
    // layouts (im2row into a channels-last tile, and im2col into the output).
    let one_row = ConvPolicy {
        cols_chunk: 1,
        ..ConvPolicy::DEFAULT
    };
    for small_m in [usize::MAX, 0] {
        chunked_convs_match_stock(&ConvPolicy { small_m, ..one_row });
    }
    // And the direct shifted multiply-add kernels for every stride-1 product.
    chunked_convs_match_stock(&ConvPolicy {
        tiny_m: usize::MAX,
        ..one_row
    });
}

#[test]
fn fused_relu_matches_conv_then_relu_with_gradients() {
    let mut rng = Pcg32::new(21, 3);
    let x = rand_tensor(&mut rng, &[2, 3, 7, 9], DType::F64);
    let r = rand_tensor(&mut rng, &[2, 4, 4, 5], DType::F64);
    let wt = rand_tensor(&mut rng, &[4, 3, 3, 3], DType::F64);
    let b = rand_tensor(&mut rng, &[4], DType::F64);
    let fused = |x: &Tensor, w: &Tensor, b: &Tensor| conv2d_relu(x, w, Some(b), 2, 1).unwrap();
    let plain =
        |x: &Tensor, w: &Tensor, b: &Tensor| conv2d(x, w, Some(b), 2, 1).unwrap().relu().unwrap();
    let out = fused(&x, &wt, &b);
    assert!(rel_err(&out, &plain(&x, &wt, &b)) < 1e-14);
    // Both signs occur, so the mask matters.
    let v: Vec<f64> = out.flatten_all().unwrap().to_vec1().unwrap();
    assert!(v.contains(&0.0) && v.iter().any(|&e| e > 0.0));
    assert_grads_close(
        &grads_of(fused, &x, &wt, &b, &r),
        &grads_of(plain, &x, &wt, &b, &r),
        1e-12,
        "conv2d_relu",
    );
    check_finite_diff(&fused, &x, &wt, &b, "conv2d_relu");
    let xd = rand_tensor(&mut rng, &[2, 3, 4, 5], DType::F64);
    let wd = rand_tensor(&mut rng, &[3, 2, 3, 3], DType::F64);
    let bd = rand_tensor(&mut rng, &[2], DType::F64);
    let rd = rand_tensor(&mut rng, &[2, 2, 8, 10], DType::F64);
    let fused =
        |x: &Tensor, w: &Tensor, b: &Tensor| conv_transpose2d_relu(x, w, Some(b), 2, 1, 1).unwrap();
    let plain = |x: &Tensor, w: &Tensor, b: &Tensor| {
        conv_transpose2d(x, w, Some(b), 2, 1, 1)
            .unwrap()
            .relu()
            .unwrap()
    };
    assert!(rel_err(&fused(&xd, &wd, &bd), &plain(&xd, &wd, &bd)) < 1e-14);
    assert_grads_close(
        &grads_of(fused, &xd, &wd, &bd, &rd),
        &grads_of(plain, &xd, &wd, &bd, &rd),
        1e-12,
        "conv_transpose2d_relu",
    );
}

/// The captured parameter gradients equal candle's own, for convolutions and transposed
/// convolutions with and without bias, a weight used twice, and a weight that also feeds
/// a stock op; a failed capture leaves none behind.
#[test]
fn captured_parameter_gradients_match_candle_backward() {
    let mut rng = Pcg32::new(8, 8);
    let x = rand_tensor(&mut rng, &[2, 3, 9, 11], DType::F64);
    let w1 = Var::from_tensor(&rand_tensor(&mut rng, &[4, 3, 3, 3], DType::F64)).unwrap();
    let b1 = Var::from_tensor(&rand_tensor(&mut rng, &[4], DType::F64)).unwrap();
    let w2 = Var::from_tensor(&rand_tensor(&mut rng, &[4, 4, 3, 3], DType::F64)).unwrap();
    let wt = Var::from_tensor(&rand_tensor(&mut rng, &[4, 2, 4, 4], DType::F64)).unwrap();
    let bt = Var::from_tensor(&rand_tensor(&mut rng, &[2], DType::F64)).unwrap();
    let loss = || {
        let h = conv2d_relu(&x, w1.as_tensor(), Some(b1.as_tensor()), 1, 1).unwrap();
        // w2 twice (as the pose net's weights in the re-estimation steps), no bias.
        let h = conv2d(&h, w2.as_tensor(), None, 1, 1).unwrap();
        let h = conv2d_relu(&h, w2.as_tensor(), None, 1, 1).unwrap();
        let y = conv_transpose2d_relu(&h, wt.as_tensor(), Some(bt.as_tensor()), 2, 1, 0).unwrap();
        // w1 also feeds a stock op.
        (y.sqr().unwrap().sum_all().unwrap() + w1.as_tensor().sum_all().unwrap()).unwrap()
    };
    let plain = loss().backward().unwrap();
    let captured = backward_capturing(&loss()).unwrap();
    for (name, v) in [
        ("w1", &w1),
        ("b1", &b1),
        ("w2", &w2),
        ("wt", &wt),
        ("bt", &bt),
    ] {
        let a = plain.get(v.as_tensor()).expect("plain gradient");
        let b = captured.get(v.as_tensor()).expect("captured gradient");
        assert_eq!(a.dims(), b.dims(), "{name}");
        assert!(rel_err(a, b) < 1e-12, "{name}: {}", rel_err(a, b));
    }
    // A second capture on the same thread works (the first one was cleaned up).
    let again = backward_capturing(&loss()).unwrap();
    assert!(
        rel_err(
            again.get(w2.as_tensor()).unwrap(),
            plain.get(w2.as_tensor()).unwrap()
        ) < 1e-12
    );
    assert!(!crate::capture::is_capturing(), "capture left open");
}

/// An identity op whose backward runs a whole second capture (another graph's backward pass)
/// on the same thread, as a rayon worker waiting inside one training step may run another
/// thread's step: the inner capture must neither fail nor take the outer one's gradients.
struct NestedCapture {
    inner: std::sync::Arc<dyn Fn() -> Tensor + Send + Sync>,
    got: std::sync::Arc<std::sync::Mutex<Option<candle_core::backprop::GradStore>>>,
}

impl candle_core::CustomOp1 for NestedCapture {
    fn name(&self) -> &'static str {
        "nested-capture"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        assert_eq!(l.contiguous_offsets(), Some((0, l.shape().elem_count())));
        Ok((s.clone(), l.shape().clone()))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let inner = backward_capturing(&(self.inner)())?;
        *self.got.lock().unwrap() = Some(inner);
        Ok(Some(grad.clone()))
    }
}

/// Regression (issue 24, training on rayon's pool): a capture opened inside another's
/// backward pass on the same thread returns its own gradients, and the outer one still gets
/// exactly its own.
#[test]
fn a_capture_nested_in_a_backward_pass_keeps_each_its_own_gradients() {
    let mut rng = Pcg32::new(9, 3);
    let x = rand_tensor(&mut rng, &[1, 2, 6, 7], DType::F64);
    let wa = Var::from_tensor(&rand_tensor(&mut rng, &[3, 2, 3, 3], DType::F64)).unwrap();
    let wb = Var::from_tensor(&rand_tensor(&mut rng, &[3, 2, 3, 3], DType::F64)).unwrap();
    let (xa, wa2, xb, wb2) = (x.clone(), wa.clone(), x.clone(), wb.clone());
    let outer_loss = move |wrap: Option<NestedCapture>| {
        let h = conv2d_relu(&xa, wa2.as_tensor(), None, 1, 1).unwrap();
        let h = match wrap {
            Some(op) => h.apply_op1(op).unwrap(),
            None => h,
        };
        h.sqr().unwrap().sum_all().unwrap()
    };
    let inner_loss = move || {
        conv2d(&xb, wb2.as_tensor(), None, 1, 1)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
    };
    let want_outer = outer_loss(None).backward().unwrap();
    let want_inner = inner_loss().backward().unwrap();
    let got = std::sync::Arc::new(std::sync::Mutex::new(None));
    let op = NestedCapture {
        inner: std::sync::Arc::new(inner_loss),
        got: got.clone(),
    };
    let outer = backward_capturing(&outer_loss(Some(op))).unwrap();
    let inner = got.lock().unwrap().take().expect("the inner capture ran");
    let ga = outer.get(wa.as_tensor()).expect("outer gradient");
    assert!(rel_err(ga, want_outer.get(wa.as_tensor()).unwrap()) < 1e-12);
    assert!(
        outer.get(wb.as_tensor()).is_none(),
        "the inner weight leaked out"
    );
    let gb = inner.get(wb.as_tensor()).expect("inner gradient");
    assert!(rel_err(gb, want_inner.get(wb.as_tensor()).unwrap()) < 1e-12);
    assert!(
        inner.get(wa.as_tensor()).is_none(),
        "the outer weight leaked in"
    );
    assert!(!crate::capture::is_capturing(), "capture left open");
}

/// Regression for the recycled work buffers: stale contents (here NaN) of a reused column
/// or product buffer must never reach a result, on the batch-wide and per-image paths.
#[test]
fn recycled_work_buffers_do_not_leak_stale_values() {
    let mut rng = Pcg32::new(21, 4);
    // (batch, c, h, w, m): 4×13 images run batch-wide, 24×40 per image.
    for (batch, c, h, w, m) in [(3, 5, 4, 13, 7), (2, 3, 24, 40, 70), (2, 3, 24, 40, 5)] {
        let g = Geom {
            batch,
            c,
            h,
            w,
            kh: 3,
            kw: 3,
            stride: 1,
            padding: 1,
            ho: h,
            wo: w,
            policy: ConvPolicy::DEFAULT,
        };
        let img: Vec<f32> = (0..batch * c * h * w)
            .map(|_| rng.range(-1.0, 1.0) as f32)
            .collect();
        let wt: Vec<f32> = (0..m * g.k())
            .map(|_| rng.range(-1.0, 1.0) as f32)
            .collect();
        let src: Vec<f32> = (0..batch * m * h * w)
            .map(|_| rng.range(-1.0, 1.0) as f32)
            .collect();
        let g = Geom {
            policy: direct_policy(false),
            ..g
        };
        let run = || {
            (
                conv_like(&g, m, &img, &wt, &vec![0.5; m]),
                adjoint_like(&g, m, &src, &wt, &vec![0.5; c]),
                filter_like(&g, m, &src, &img),
            )
        };
        let clean = run();
        for n in [1usize << 10, 1 << 14, 1 << 18, 1 << 20] {
            let mut poison = Scratch::<f32>::new(n);
            poison.fill(f32::NAN);
        }
        let again = run();
        for (a, b) in [
            (&clean.0, &again.0),
            (&clean.1, &again.1),
            (&clean.2, &again.2),
        ] {
            assert!(
                b.iter().all(|v| v.is_finite()),
                "stale NaN in a result ({batch},{c},{h},{w},{m})"
            );
            assert_eq!(a, b, "({batch},{c},{h},{w},{m})");
        }
    }
}

#[test]
fn direct_kernels_match_gemm_on_head_shapes() {
    // A 1-channel disparity head and a 2-channel mask head (3x3, stride 1, padding 1), and
    // a 5x5 padding-2 case, through the direct kernels versus the gemm path.
    let mut rng = Pcg32::new(8, 4);
    for &(cin, cout, k, pad) in &[(16, 1, 3, 1), (16, 2, 3, 1), (3, 2, 5, 2), (2, 3, 3, 0)] {
        let x = rand_tensor(&mut rng, &[2, cin, 9, 14], DType::F64);
        let wt = rand_tensor(&mut rng, &[cout, cin, k, k], DType::F64);
        let b = rand_tensor(&mut rng, &[cout], DType::F64);
        let f = |x: &Tensor, w: &Tensor, b: &Tensor| conv2d(x, w, Some(b), 1, pad).unwrap();
        let r = rand_tensor(&mut rng, f(&x, &wt, &b).dims(), DType::F64);
        let direct = (f(&x, &wt, &b), grads_of(f, &x, &wt, &b, &r));
        let no_tiny = ConvPolicy {
            tiny_m: 0,
            ..ConvPolicy::DEFAULT
        };
        let f =
            |x: &Tensor, w: &Tensor, b: &Tensor| conv2d_p(&no_tiny, x, w, Some(b), 1, pad).unwrap();
        let via_gemm = (f(&x, &wt, &b), grads_of(f, &x, &wt, &b, &r));
        let what = format!("cin {cin} cout {cout} k {k} pad {pad}");
        assert!(rel_err(&direct.0, &via_gemm.0) < 1e-12, "{what}");
        assert_grads_close(&direct.1, &via_gemm.1, 1e-12, &what);
    }
}

#[test]
fn register_blocked_kernels_match_the_gemm_path() {
    if !direct::available() {
        eprintln!("no AVX2/FMA: the direct kernels are not exercised");
        return;
    }
    // f32 forward and all three gradients of conv2d and conv_transpose2d, with every
    // eligible product forced through directconv, against im2col + gemm (itself checked
    // against stock above). Widths straddle the 8- and 16-pixel tiles; 7 and 13 output
    // channels leave partial 6-channel blocks, and 16 or 32 channels on both sides take the
    // channel-vector kernels (their store-once outputs included).
    let mut rng = Pcg32::new(31, 7);
    let mut cases = 0;
    let run = |direct: bool,
               f: &dyn Fn(&ConvPolicy, &Tensor, &Tensor, &Tensor) -> Tensor,
               x: &Tensor,
               w: &Tensor,
               b: &Tensor,
               r: &Tensor| {
        let p = direct_policy(direct);
        let f = |x: &Tensor, w: &Tensor, b: &Tensor| f(&p, x, w, b);
        (f(x, w, b), grads_of(f, x, w, b, r))
    };
    for (&(h, w), cin) in [(6, 21), (9, 40), (5, 8)]
        .iter()
        .flat_map(|hw| [(hw, 5), (hw, 16)])
    {
        for k in [1, 3, 4, 5, 7] {
            for stride in [1, 2] {
                for padding in [0, 1, 3] {
                    if h + 2 * padding < k || w + 2 * padding < k {
                        continue;
                    }
                    let cout = match (cin, k % 2) {
                        (5, 0) => 13,
                        (5, _) => 7,
                        (_, 0) => 32,
                        _ => 16,
                    };
                    let x = rand_tensor(&mut rng, &[2, cin, h, w], DType::F32);
                    let wt = rand_tensor(&mut rng, &[cout, cin, k, k], DType::F32);
                    let b = rand_tensor(&mut rng, &[cout], DType::F32);
                    let f = |p: &ConvPolicy, x: &Tensor, w: &Tensor, b: &Tensor| {
                        conv2d_p(p, x, w, Some(b), stride, padding).unwrap()
                    };
                    let dims = f(&ConvPolicy::DEFAULT, &x, &wt, &b).dims().to_vec();
                    let r = rand_tensor(&mut rng, &dims, DType::F32);
                    let what = format!("conv h{h} w{w} k{k} s{stride} p{padding}");
                    let (d, g) = (
                        run(true, &f, &x, &wt, &b, &r),
                        run(false, &f, &x, &wt, &b, &r),
                    );
                    assert!(rel_err(&d.0, &g.0) < 1e-5, "{what}");
                    assert_grads_close(&d.1, &g.1, 1e-5, &what);
                    cases += 1;
                    if padding >= k || stride > k {
                        continue;
                    }
                    // The transposed conv with the same geometry (output padding s − 1).
                    let op = stride - 1;
                    let xt = rand_tensor(&mut rng, &[2, cout, h, w], DType::F32);
                    let wtt = rand_tensor(&mut rng, &[cout, cin, k, k], DType::F32);
                    let bt = rand_tensor(&mut rng, &[cin], DType::F32);
                    let ft = |p: &ConvPolicy, x: &Tensor, w: &Tensor, b: &Tensor| {
                        conv_transpose2d_p(p, x, w, Some(b), stride, padding, op).unwrap()
                    };
                    let dims = ft(&ConvPolicy::DEFAULT, &xt, &wtt, &bt).dims().to_vec();
                    let rt = rand_tensor(&mut rng, &dims, DType::F32);
                    let what = format!("deconv h{h} w{w} k{k} s{stride} p{padding} op{op}");
                    let (d, g) = (
                        run(true, &ft, &xt, &wtt, &bt, &rt),
                        run(false, &ft, &xt, &wtt, &bt, &rt),
                    );
                    assert!(rel_err(&d.0, &g.0) < 1e-5, "{what}");
                    assert_grads_close(&d.1, &g.1, 1e-5, &what);
                    cases += 1;
                }
            }
        }
    }
    assert!(cases > 200, "only {cases} cases ran");
}

#[test]
fn both_conv_product_layouts_agree_on_a_wide_layer() {
    // 80 output channels take the im2col path by default; force the im2row path too.
    let mut rng = Pcg32::new(5, 2);
    let x = rand_tensor(&mut rng, &[2, 8, 20, 30], DType::F32);
    let wt = rand_tensor(&mut rng, &[80, 8, 3, 3], DType::F32);
    let b = rand_tensor(&mut rng, &[80], DType::F32);
    let r = rand_tensor(&mut rng, &[2, 80, 10, 15], DType::F32);
    let f = |x: &Tensor, w: &Tensor, b: &Tensor| conv2d(x, w, Some(b), 2, 1).unwrap();
    let wide = grads_of(f, &x, &wt, &b, &r);
    let out_wide = f(&x, &wt, &b);
    let im2row = ConvPolicy {
        small_m: usize::MAX,
        ..ConvPolicy::DEFAULT
    };
    let f_narrow =
        |x: &Tensor, w: &Tensor, b: &Tensor| conv2d_p(&im2row, x, w, Some(b), 2, 1).unwrap();
    let narrow = grads_of(f_narrow, &x, &wt, &b, &r);
    let out_narrow = f_narrow(&x, &wt, &b);
    assert!(rel_err(&out_wide, &out_narrow) < 1e-5);
    assert_grads_close(&wide, &narrow, 1e-5, "80-channel conv");
    let stock = x
        .conv2d(&wt, 1, 2, 1, 1)
        .unwrap()
        .broadcast_add(&b.reshape((1, 80, 1, 1)).unwrap())
        .unwrap();
    assert!(rel_err(&out_wide, &stock) < 1e-5);
    // Stride 1 (whose stock backward is right): the batch-wide products against stock
    // autograd, in f64.
    let x = rand_tensor(&mut rng, &[3, 8, 6, 7], DType::F64);
    let wt = rand_tensor(&mut rng, &[80, 8, 3, 3], DType::F64);
    let b = rand_tensor(&mut rng, &[80], DType::F64);
    let r = rand_tensor(&mut rng, &[3, 80, 6, 7], DType::F64);
    let f = |x: &Tensor, w: &Tensor, b: &Tensor| conv2d(x, w, Some(b), 1, 1).unwrap();
    let stock = |x: &Tensor, w: &Tensor, b: &Tensor| {
        x.conv2d(w, 1, 1, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, 80, 1, 1)).unwrap())
            .unwrap()
    };
    assert!(rel_err(&f(&x, &wt, &b), &stock(&x, &wt, &b)) < 1e-12);
    assert_grads_close(
        &grads_of(f, &x, &wt, &b, &r),
        &grads_of(stock, &x, &wt, &b, &r),
        1e-10,
        "80-channel stride-1 conv, batch-wide",
    );
}

fn chunked_convs_match_stock(policy: &ConvPolicy) {
    let mut rng = Pcg32::new(12, 1);
    for &(h, w, k, stride, padding) in &[(9, 13, 3, 1, 1), (8, 10, 5, 2, 2), (7, 9, 1, 2, 0)] {
        let x = rand_tensor(&mut rng, &[2, 3, h, w], DType::F64);
        let wt = rand_tensor(&mut rng, &[4, 3, k, k], DType::F64);
        let b = rand_tensor(&mut rng, &[4], DType::F64);
        let f = |x: &Tensor, w: &Tensor, b: &Tensor| {
            conv2d_p(policy, x, w, Some(b), stride, padding).unwrap()
        };
        let r = rand_tensor(&mut rng, f(&x, &wt, &b).dims(), DType::F64);
        let stock = |x: &Tensor, w: &Tensor, b: &Tensor| {
            x.conv2d(w, padding, stride, 1, 1)
                .unwrap()
                .broadcast_add(&b.reshape((1, 4, 1, 1)).unwrap())
                .unwrap()
        };
        let what = format!("conv h{h} w{w} k{k} s{stride} p{padding}");
        assert!(
            rel_err(&f(&x, &wt, &b), &stock(&x, &wt, &b)) < 1e-12,
            "{what}"
        );
        let (gf, gs) = (
            grads_of(f, &x, &wt, &b, &r),
            grads_of(stock, &x, &wt, &b, &r),
        );
        assert_grads_close(&gf, &gs, 1e-10, &what);
    }
    for &(h, w, k, padding, op) in &[(4, 7, 3, 1, 1), (5, 6, 4, 1, 0)] {
        let x = rand_tensor(&mut rng, &[2, 3, h, w], DType::F64);
        let wt = rand_tensor(&mut rng, &[3, 2, k, k], DType::F64);
        let b = rand_tensor(&mut rng, &[2], DType::F64);
        let f = |x: &Tensor, w: &Tensor, b: &Tensor| {
            conv_transpose2d_p(policy, x, w, Some(b), 2, padding, op).unwrap()
        };
        let stock = |x: &Tensor, w: &Tensor, b: &Tensor| {
            x.conv_transpose2d(w, padding, op, 2, 1)
                .unwrap()
                .broadcast_add(&b.reshape((1, 2, 1, 1)).unwrap())
                .unwrap()
        };
        let r = rand_tensor(&mut rng, f(&x, &wt, &b).dims(), DType::F64);
        let what = format!("deconv h{h} w{w} k{k} p{padding} op{op}");
        assert!(
            rel_err(&f(&x, &wt, &b), &stock(&x, &wt, &b)) < 1e-12,
            "{what}"
        );
        let (gf, gs) = (
            grads_of(f, &x, &wt, &b, &r),
            grads_of(stock, &x, &wt, &b, &r),
        );
        assert_grads_close(&gf, &gs, 1e-10, &what);
    }
}

fn err_of(r: Result<Tensor>) -> String {
    match r {
        Ok(t) => panic!("expected an error, got a tensor of shape {:?}", t.dims()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn bad_inputs_are_typed_errors() {
    let dev = Device::Cpu;
    let x = Tensor::zeros((1, 3, 5, 5), DType::F32, &dev).unwrap();
    let w = Tensor::zeros((2, 3, 3, 3), DType::F32, &dev).unwrap();
    let cases: Vec<(Result<Tensor>, &str)> = vec![
        (
            conv2d(&x.to_dtype(DType::BF16).unwrap(), &w, None, 1, 1),
            "supports f32 and f64 only",
        ),
        (
            conv2d(&x, &w.to_dtype(DType::F64).unwrap(), None, 1, 1),
            "weight has dtype F64",
        ),
        (
            conv2d(&x.flatten_all().unwrap(), &w, None, 1, 1),
            "input must have rank 4",
        ),
        (conv2d(&x, &w, None, 0, 1), "stride must be at least 1"),
        (
            conv2d(&x.narrow(1, 0, 2).unwrap(), &w, None, 1, 1),
            "weight expects 3 input channels but the input has 2",
        ),
        (
            conv2d(&x.narrow(2, 0, 1).unwrap(), &w, None, 1, 0),
            "kernel 3x3 does not fit the input 1x5",
        ),
        (
            conv2d(
                &x,
                &w,
                Some(&Tensor::zeros(3, DType::F32, &dev).unwrap()),
                1,
                1,
            ),
            "bias must have shape [2]",
        ),
        (
            conv_transpose2d(&x, &w.transpose(0, 1).unwrap(), None, 2, 1, 2),
            "output_padding 2 must be smaller than stride 2",
        ),
        (
            conv_transpose2d(&x, &w, None, 2, 1, 1),
            "weight expects 2 input channels but the input has 3",
        ),
        (
            conv_transpose2d(
                &x.narrow(2, 0, 1).unwrap(),
                &w.transpose(0, 1).unwrap(),
                None,
                1,
                2,
                0,
            ),
            "padding 2 leaves no output",
        ),
        (
            conv_transpose2d(&x, &w.transpose(0, 1).unwrap(), None, 0, 0, 0),
            "stride must be at least 1",
        ),
    ];
    for (r, want) in cases {
        let msg = err_of(r);
        assert!(
            msg.contains(want),
            "error {msg:?} does not mention {want:?}"
        );
    }
}

/// The geometry (default policy) of timing case `(b, c, h, w, k, stride, padding, m)` and random
/// operands: the image, the weights and an output-shaped source.
fn timing_operands(
    rng: &mut Pcg32,
    (b, c, h, w, k, stride, padding, m): crate::profile::ConvCase,
) -> (Geom, Vec<f32>, Vec<f32>, Vec<f32>) {
    let g = Geom {
        batch: b,
        c,
        h,
        w,
        kh: k,
        kw: k,
        stride,
        padding,
        ho: (h + 2 * padding - k) / stride + 1,
        wo: (w + 2 * padding - k) / stride + 1,
        policy: ConvPolicy::DEFAULT,
    };
    let mut rand = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect() };
    let img = rand(b * c * h * w);
    let wt = rand(m * g.k());
    let src = rand(b * m * g.l());
    (g, img, wt, src)
}

/// Times the direct kernels against im2col + gemm on the paper preset's shapes (run with
/// `cargo test --release -p vo-kernels direct_vs_gemm -- --ignored --nocapture`).
#[test]
#[ignore]
fn direct_vs_gemm_timing() {
    let mut rng = Pcg32::new(5, 5);
    // (b, c, h, w, k, stride, padding, m)
    let shapes = [
        (4, 32, 64, 208, 7, 1, 3, 32),
        (4, 65, 64, 208, 3, 1, 1, 32),
        (4, 17, 128, 416, 3, 1, 1, 16),
        (4, 16, 128, 416, 3, 1, 1, 2),
        (4, 9, 128, 416, 7, 2, 3, 16),
        (4, 3, 128, 416, 7, 2, 3, 32),
        (4, 64, 32, 104, 5, 1, 2, 64),
        (4, 129, 32, 104, 3, 1, 1, 64),
        (4, 16, 128, 416, 3, 2, 1, 32),
        (1, 32, 64, 208, 7, 1, 3, 32),
    ];
    // VO_SHAPES="b,c,h,w,k,s,p,m;…" replaces the list.
    let shapes = crate::profile::shapes_from_env(&shapes);
    for (b, c, h, w, k, stride, padding, m) in shapes {
        let (g, img, wt, src) = timing_operands(&mut rng, (b, c, h, w, k, stride, padding, m));
        let bias = vec![0.0f32; m.max(c)];
        let flop = 2.0 * (b * c * k * k * m * g.l()) as f64;
        let mut line = format!("{b} {c}x{h}x{w} k{k} s{stride} -> {m}:");
        for adjoint in [false, true] {
            for direct in [false, true] {
                let g = Geom {
                    policy: direct_policy(direct),
                    ..g
                };
                let mut times = vec![];
                for _ in 0..7 {
                    let t = std::time::Instant::now();
                    let out = if adjoint {
                        adjoint_like(&g, m, &src, &wt, &bias[..c])
                    } else {
                        conv_like(&g, m, &img, &wt, &bias[..m])
                    };
                    std::hint::black_box(out);
                    times.push(t.elapsed().as_secs_f64());
                }
                times.sort_by(f64::total_cmp);
                // The minimum: this machine's steal time makes medians wander 2×.
                let t = times[0];
                line += &format!(
                    " {}{} {:.1} ms {:.0} GF/s",
                    if adjoint { "adj" } else { "fwd" },
                    if direct { "-direct" } else { "-gemm" },
                    t * 1e3,
                    flop / t * 1e-9
                );
            }
        }
        for direct in [false, true] {
            let g = Geom {
                policy: direct_policy(direct),
                ..g
            };
            let mut times = vec![];
            for _ in 0..7 {
                let t = std::time::Instant::now();
                std::hint::black_box(filter_like(&g, m, &src, &img));
                times.push(t.elapsed().as_secs_f64());
            }
            times.sort_by(f64::total_cmp);
            line += &format!(
                " filt{} {:.1} ms {:.0} GF/s",
                if direct { "-direct" } else { "-gemm" },
                times[0] * 1e3,
                flop / times[0] * 1e-9
            );
        }
        println!("{line}");
    }
}

/// Deep layers with few output pixels (batch 1 at 1×4 and 2×3, a stride-2 conv onto 1×4, with
/// and without bias, a fused ReLU; 2×7 takes the stream product): the thin-product
/// path of AVX-512 CPUs against the gemm path, values and gradients. Elsewhere both sides run
/// gemm, and the test says so.
#[test]
fn thin_products_match_the_gemm_path() {
    if !direct::Isa::Avx512.supported() {
        eprintln!("thin products: skipped (no AVX-512F; this CPU's conv takes gemm)");
    }
    let mut rng = Pcg32::new(77, 1);
    // (b, c, h, w, stride, m, bias, relu)
    for (b, c, h, w, s, m, bias, relu) in [
        (1, 64, 1, 4, 1, 32, true, false),
        (1, 64, 1, 4, 1, 48, false, true),
        (1, 64, 2, 7, 2, 32, true, true),
        (1, 57, 2, 3, 1, 5, true, false),
        (1, 64, 2, 7, 1, 32, true, false),
    ] {
        let x = Var::from_tensor(&rand_tensor(&mut rng, &[b, c, h, w], DType::F32)).unwrap();
        let wt = Var::from_tensor(&rand_tensor(&mut rng, &[m, c, 3, 3], DType::F32)).unwrap();
        let bs = Var::from_tensor(&rand_tensor(&mut rng, &[m], DType::F32)).unwrap();
        let run = |policy: &ConvPolicy| {
            let y = fused::conv2d(
                policy,
                x.as_tensor(),
                wt.as_tensor(),
                bias.then_some(bs.as_tensor()),
                s,
                1,
                relu,
            )
            .unwrap();
            let grads = (&y * &y).unwrap().sum_all().unwrap().backward().unwrap();
            let g = |v: &Var| grads.get(v.as_tensor()).cloned();
            (y, g(&x).unwrap(), g(&wt).unwrap())
        };
        let (y0, gx0, gw0) = run(&ConvPolicy::DEFAULT);
        let (y1, gx1, gw1) = run(&direct_policy(false));
        let what = format!("b {b} c {c} {h}x{w} s {s} -> {m}");
        assert!(
            rel_err(&y0, &y1) < 1e-5,
            "{what}: forward {}",
            rel_err(&y0, &y1)
        );
        assert!(rel_err(&gx0, &gx1) < 1e-4, "{what}: input gradient");
        assert!(rel_err(&gw0, &gw1) < 1e-4, "{what}: weight gradient");
    }
}

/// A 3×3 conv (or transposed conv with output padding `out_pad`) of `x` with padding 1 under
/// `policy`, and its gradients through candle's backward of `Σ y²`: `(y, dx, dw, (forward,
/// backward))`, the last two how much `counter` rose in each pass.
#[allow(clippy::too_many_arguments)]
fn run_counted(
    counter: &'static std::thread::LocalKey<std::cell::Cell<usize>>,
    policy: &ConvPolicy,
    (x, wt, b): (&Var, &Var, Option<&Tensor>),
    (stride, out_pad): (usize, usize),
    transposed: bool,
    relu: bool,
) -> (Tensor, Tensor, Tensor, (usize, usize)) {
    let before = counter.with(|n| n.get());
    let y = if transposed {
        fused::conv_transpose2d(
            policy,
            x.as_tensor(),
            wt.as_tensor(),
            b,
            stride,
            1,
            out_pad,
            relu,
        )
    } else {
        fused::conv2d(policy, x.as_tensor(), wt.as_tensor(), b, stride, 1, relu)
    }
    .unwrap();
    let forward = counter.with(|n| n.get()) - before;
    let grads = (&y * &y).unwrap().sum_all().unwrap().backward().unwrap();
    let backward = counter.with(|n| n.get()) - before - forward;
    let g = |v: &Var| grads.get(v.as_tensor()).cloned().unwrap();
    (y, g(x), g(wt), (forward, backward))
}

/// Deep layers through the stream products of AVX-512 CPUs against the gemm path, values and
/// gradients: batch-1 convs with 9–256 output pixels (2×7, 4×13, a stride-2 conv onto 4×13,
/// 9×20, with and without bias and fused ReLU) and batch-1 transposed convs from 2×7 and 1×4
/// with 256 source channels; batches of 2–11 images at 1×4, 2×7 and 4×13 (11 at 4×13 runs two
/// products of 9 and 2 images), convs and transposed convs onto ≥ 64 channels, whose forward, input gradient and
/// weight gradient all stream. The counter says the stream path ran in the forward and, for
/// batches, in the backward. Elsewhere both sides run gemm, and the test says so.
#[test]
fn stream_products_match_the_gemm_path() {
    use super::dispatch::STREAM_RUNS;
    let avx512 = direct::Isa::Avx512.supported();
    if !avx512 {
        eprintln!("stream products: skipped (no AVX-512F; this CPU's conv takes gemm)");
    }
    let mut rng = Pcg32::new(78, 2);
    // (batch, c, h, w, stride, m, bias, relu, transposed), whether the forward and the
    // backward stream
    for ((batch, c, h, w, s, m, bias, relu, transposed), streams) in [
        ((1, 64, 2, 7, 1, 32, true, false, false), (true, false)),
        ((1, 64, 4, 13, 1, 40, false, true, false), (true, false)),
        ((1, 64, 8, 26, 2, 24, true, true, false), (true, false)),
        ((1, 64, 9, 20, 1, 16, true, false, false), (true, false)),
        ((1, 256, 2, 7, 2, 16, true, false, true), (true, false)),
        ((1, 256, 2, 7, 2, 32, false, true, true), (true, false)),
        ((1, 256, 1, 4, 2, 16, true, true, true), (true, false)),
        ((2, 64, 1, 4, 1, 32, true, false, false), (true, true)),
        ((4, 64, 2, 7, 1, 40, false, true, false), (true, false)),
        ((3, 64, 8, 26, 2, 24, true, true, false), (true, false)),
        ((11, 64, 4, 13, 1, 16, true, false, false), (true, false)),
        ((4, 64, 2, 7, 2, 64, true, false, true), (false, true)),
        ((2, 64, 1, 4, 2, 80, false, true, true), (true, true)),
    ] {
        let x = Var::from_tensor(&rand_tensor(&mut rng, &[batch, c, h, w], DType::F32)).unwrap();
        let wdims = if transposed {
            [c, m, 3, 3]
        } else {
            [m, c, 3, 3]
        };
        let wt = Var::from_tensor(&rand_tensor(&mut rng, &wdims, DType::F32)).unwrap();
        let bs = Var::from_tensor(&rand_tensor(&mut rng, &[m], DType::F32)).unwrap();
        let run = |policy: &ConvPolicy| {
            let operands = (&x, &wt, bias.then_some(bs.as_tensor()));
            run_counted(&STREAM_RUNS, policy, operands, (s, 1), transposed, relu)
        };
        let (y0, gx0, gw0, (forward, backward)) = run(&ConvPolicy::DEFAULT);
        let (y1, gx1, gw1, gemm_runs) = run(&direct_policy(false));
        let what = format!("batch {batch} c {c} {h}x{w} s {s} -> {m}, transposed {transposed}");
        let want = (streams.0 && avx512, streams.1 && avx512);
        assert_eq!(
            (forward > 0, backward > 0),
            want,
            "{what}: where the stream path ran"
        );
        assert_eq!(
            gemm_runs,
            (0, 0),
            "{what}: the gemm policy took the stream path"
        );
        assert!(
            rel_err(&y0, &y1) < 1e-5,
            "{what}: forward {}",
            rel_err(&y0, &y1)
        );
        assert!(rel_err(&gx0, &gx1) < 1e-4, "{what}: input gradient");
        assert!(rel_err(&gw0, &gw1) < 1e-4, "{what}: weight gradient");
    }
}

/// Regression (training keeps one kernel path per layer: the data-parallel test saw 9e-6
/// relative weight drift when shards of 2 took the thin path and the whole batch of 4 took
/// gemm): a deep layer's images get the same floats whatever the batch of two or more they
/// come in, forward and input gradient (a batch of 4 against its halves, at 1×4, 2×7 and 4×13,
/// and a transposed conv from 2×7, and the Winograd layers at 8×26 and 16×52); from 9 pixels
/// (where batch 1 streams too) also the same as alone, except at 8×26, which Winograd takes in
/// batches only.
#[test]
fn deep_layers_give_each_image_the_same_floats_in_any_batch() {
    let mut rng = Pcg32::new(6, 17);
    // (h, w, transposed, input channels, output channels)
    for (h, w, transposed, c, m) in [
        (1, 4, false, 64, 32),
        (2, 7, false, 64, 32),
        (4, 13, false, 64, 32),
        (2, 7, true, 64, 64),
        (8, 26, false, 128, 128),
        (16, 52, false, 128, 128),
    ] {
        let x = rand_tensor(&mut rng, &[4, c, h, w], DType::F32);
        let wdims = if transposed {
            [c, m, 3, 3]
        } else {
            [m, c, 3, 3]
        };
        let wt = rand_tensor(&mut rng, &wdims, DType::F32);
        let b = rand_tensor(&mut rng, &[m], DType::F32);
        let run = |x: &Tensor| {
            let x = Var::from_tensor(x).unwrap();
            let p = &ConvPolicy::DEFAULT;
            let y = if transposed {
                fused::conv_transpose2d(p, x.as_tensor(), &wt, Some(&b), 2, 1, 1, false)
            } else {
                fused::conv2d(p, x.as_tensor(), &wt, Some(&b), 1, 1, false)
            }
            .unwrap();
            let grads = (&y * &y).unwrap().sum_all().unwrap().backward().unwrap();
            let gx = grads.get(x.as_tensor()).unwrap().clone();
            (y, gx)
        };
        let (y4, gx4) = run(&x);
        let what = format!("{h}x{w} transposed {transposed}");
        for half in [0, 2] {
            let (y2, gx2) = run(&x.narrow(0, half, 2).unwrap());
            let same = |a: &Tensor, b: &Tensor| max_abs(&(a - b).unwrap()) == 0.0;
            assert!(
                same(&y4.narrow(0, half, 2).unwrap(), &y2),
                "{what}: forward"
            );
            assert!(
                same(&gx4.narrow(0, half, 2).unwrap(), &gx2),
                "{what}: input gradient"
            );
        }
        if h * w >= 9 && (h, w) != (8, 26) && direct::Isa::Avx512.supported() {
            let (y1, _) = run(&x.narrow(0, 3, 1).unwrap());
            let d = max_abs(&(&y4.narrow(0, 3, 1).unwrap() - &y1).unwrap());
            assert_eq!(d, 0.0, "{what}: batch 1");
        }
    }
}

/// The ReLU applied inside the channel-vector kernel's store (f32, 16-channel blocks, rows from
/// 48 pixels) gives the same bits as the conv followed by the ReLU pass, NaN included, with
/// and without the direct kernels; and the same gradients.
#[test]
fn relu_in_the_direct_store_matches_conv_then_relu() {
    let mut rng = Pcg32::new(17, 6);
    let x = rand_tensor(&mut rng, &[2, 5, 9, 64], DType::F32);
    let w = rand_tensor(&mut rng, &[32, 5, 3, 3], DType::F32);
    let b = rand_tensor(&mut rng, &[32], DType::F32);
    // A NaN in the input reaches a neighbourhood of outputs, which must stay NaN.
    let mut xv = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    xv[3 * 64 + 10] = f32::NAN;
    let x = Tensor::from_vec(xv, x.shape(), x.device()).unwrap();
    for direct in [true, false] {
        let policy = direct_policy(direct);
        let fused = fused::conv2d(&policy, &x, &w, Some(&b), 1, 1, true).unwrap();
        let plain = fused::conv2d(&policy, &x, &w, Some(&b), 1, 1, false)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let fused = fused.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(
            plain.iter().any(|v| v.is_nan()),
            "the NaN reached no output"
        );
        for (f, p) in fused.iter().zip(&plain) {
            let want = if p.is_nan() {
                f32::NAN
            } else if *p <= 0.0 {
                0.0
            } else {
                *p
            };
            assert!(
                f.to_bits() == want.to_bits() || (f.is_nan() && want.is_nan()),
                "direct {direct}: {f} against {want}"
            );
        }
    }
    // Gradients through the fused op, against conv then candle's ReLU, on finite inputs.
    let x = rand_tensor(&mut rng, &[2, 5, 9, 64], DType::F32);
    let r = rand_tensor(&mut rng, &[2, 32, 9, 64], DType::F32);
    let policy = direct_policy(true);
    let fused = |x: &Tensor, w: &Tensor, b: &Tensor| {
        fused::conv2d(&policy, x, w, Some(b), 1, 1, true).unwrap()
    };
    let plain = |x: &Tensor, w: &Tensor, b: &Tensor| {
        fused::conv2d(&policy, x, w, Some(b), 1, 1, false)
            .unwrap()
            .relu()
            .unwrap()
    };
    assert_grads_close(
        &grads_of(fused, &x, &w, &b, &r),
        &grads_of(plain, &x, &w, &b, &r),
        1e-6,
        "direct conv2d_relu",
    );
}

/// The Winograd path (3×3 s1 p1 convs of ≥ 128 channels, at the measured image sizes) against
/// gemm: forward (bias, fused ReLU), input gradient and weight gradient through candle's
/// backward, for convs and stride-1 transposed convs, even and odd sizes; the counter says
/// where it ran (forward and input gradients from 8×26 to 16×52 pixels, a batch of one image
/// only at 16×52, never with fewer channels). Without AVX-512 both sides run the
/// other kernels, and the test says so.
#[test]
fn winograd_convs_match_the_gemm_path() {
    use super::dispatch::WINOGRAD_RUNS;
    let avx512 = direct::Isa::Avx512.supported();
    if !avx512 {
        eprintln!("winograd convs: skipped (no AVX-512F; this CPU's conv takes other kernels)");
    }
    let mut rng = Pcg32::new(79, 3);
    // (batch, c, h, w, m, bias, relu, transposed), whether the forward and the backward run
    // by Winograd
    for ((batch, c, h, w, m, bias, relu, transposed), runs) in [
        ((2, 128, 8, 26, 128, true, false, false), (true, true)),
        ((1, 128, 8, 26, 128, true, false, false), (false, false)),
        ((1, 136, 16, 52, 144, true, true, false), (true, true)),
        ((3, 129, 9, 27, 128, false, true, false), (true, true)),
        ((2, 128, 32, 104, 128, true, false, false), (false, false)),
        ((2, 64, 16, 52, 128, true, false, false), (false, false)),
        ((2, 144, 8, 26, 128, true, false, true), (true, true)),
    ] {
        let x = Var::from_tensor(&rand_tensor(&mut rng, &[batch, c, h, w], DType::F32)).unwrap();
        let wdims = if transposed {
            [c, m, 3, 3]
        } else {
            [m, c, 3, 3]
        };
        let wt = Var::from_tensor(&rand_tensor(&mut rng, &wdims, DType::F32)).unwrap();
        let bs = Var::from_tensor(&rand_tensor(&mut rng, &[m], DType::F32)).unwrap();
        let run = |policy: &ConvPolicy| {
            let operands = (&x, &wt, bias.then_some(bs.as_tensor()));
            run_counted(&WINOGRAD_RUNS, policy, operands, (1, 0), transposed, relu)
        };
        let (y0, gx0, gw0, (forward, backward)) = run(&ConvPolicy::DEFAULT);
        let (y1, gx1, gw1, gemm_runs) = run(&direct_policy(false));
        let what = format!("batch {batch} c {c} {h}x{w} -> {m}, transposed {transposed}");
        assert_eq!(
            (forward > 0, backward > 0),
            (runs.0 && avx512, runs.1 && avx512),
            "{what}: where Winograd ran"
        );
        assert_eq!(gemm_runs, (0, 0), "{what}: the gemm policy took Winograd");
        assert!(
            rel_err(&y0, &y1) < 1e-5,
            "{what}: forward {}",
            rel_err(&y0, &y1)
        );
        assert!(rel_err(&gx0, &gx1) < 1e-4, "{what}: input gradient");
        assert!(rel_err(&gw0, &gw1) < 1e-4, "{what}: weight gradient");
    }
}

/// Times each product of the paper's 3×3 stride-1 convs by Winograd against the path the
/// dispatch takes without it, calls alternating between the two (run with `cargo test
/// --release -p vo-kernels winograd_timing -- --ignored --nocapture`; `VO_SHAPES` as
/// `b,c,h,w,3,1,1,m;…` replaces the list, `VO_ROUNDS` the calls of each).
#[test]
#[ignore]
fn winograd_timing() {
    let mut rng = Pcg32::new(9, 9);
    let mut shapes = vec![];
    for b in [4, 1, 8] {
        for (c, h, w, m) in [
            (17, 128, 416, 16),
            (65, 64, 208, 32),
            (129, 32, 104, 64),
            (256, 16, 52, 128),
            (128, 16, 52, 128),
            (512, 8, 26, 256),
            (256, 8, 26, 256),
            (1024, 4, 13, 512),
            (512, 4, 13, 512),
            (1024, 2, 7, 512),
            (512, 2, 7, 512),
            (512, 1, 4, 512),
        ] {
            shapes.push((b, c, h, w, 3, 1, 1, m));
        }
    }
    let shapes = crate::profile::shapes_from_env(&shapes);
    let rounds = crate::profile::rounds_from_env(9);
    for (b, c, h, w, k, stride, padding, m) in shapes {
        let (g, img, wt, src) = timing_operands(&mut rng, (b, c, h, w, k, stride, padding, m));
        let bias = vec![0.0f32; m.max(c)];
        let mut line = format!("b{b} c{c} {h}x{w} -> {m}:");
        for product in 0..2 {
            let mut times = [vec![], vec![]];
            for _ in 0..rounds {
                for (on, t) in times.iter_mut().enumerate() {
                    let g = Geom {
                        policy: ConvPolicy {
                            winograd: on == 1,
                            ..ConvPolicy::DEFAULT
                        },
                        ..g
                    };
                    let start = std::time::Instant::now();
                    if product == 0 {
                        std::hint::black_box(conv_like(&g, m, &img, &wt, &bias[..m]));
                    } else {
                        std::hint::black_box(adjoint_like(&g, m, &src, &wt, &bias[..c]));
                    }
                    t.push(start.elapsed().as_secs_f64() * 1e3);
                }
            }
            for t in times.iter_mut() {
                t.sort_by(f64::total_cmp);
            }
            let (off, on) = (times[0][rounds / 2], times[1][rounds / 2]);
            line += &format!(
                " {} {:.2}/{:.2} ms ({:.2}, min {:.2})",
                ["fwd", "adj"][product],
                off,
                on,
                on / off,
                times[1][0] / times[0][0]
            );
        }
        println!("{line}");
    }
}
