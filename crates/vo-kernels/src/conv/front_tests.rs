//! Tests of the public convolutions: the fused path against candle's stock ops and finite
//! differences, and their argument errors.

use super::*;
use crate::testutil::{assert_close, grad_check, rand_tensor};
use candle_core::Device;

const DEV: Device = Device::Cpu;

#[test]
fn conv2d_matches_stock_forward_all_parities() {
    for &(h, w) in &[(4usize, 13usize), (5, 8), (7, 7), (6, 6), (2, 7)] {
        let x = rand_tensor(&[2, 3, h, w], 1, &DEV);
        let k = rand_tensor(&[4, 3, 3, 3], 2, &DEV);
        let b = rand_tensor(&[4], 3, &DEV);
        for stride in [1, 2] {
            let ours = conv2d(&x, &k, Some(&b), stride, 1).unwrap();
            let stock = x
                .conv2d(&k, 1, stride, 1, 1)
                .unwrap()
                .broadcast_add(&b.reshape((1, 4, 1, 1)).unwrap())
                .unwrap();
            assert_close(&ours, &stock, 1e-12);
        }
    }
}

#[test]
fn conv2d_stride2_odd_parity_gradient() {
    // 4x13 and 2x7 are the DispNet shapes where the stock backward fails.
    for &(h, w, k, p) in &[
        (4usize, 13usize, 3usize, 1usize),
        (2, 7, 3, 1),
        (5, 6, 5, 2),
    ] {
        let x = rand_tensor(&[2, 2, h, w], 4, &DEV);
        let wt = rand_tensor(&[3, 2, k, k], 5, &DEV);
        let b = rand_tensor(&[3], 6, &DEV);
        grad_check(
            &[x, wt, b],
            |v| conv2d(&v[0], &v[1], Some(&v[2]), 2, p),
            1e-6,
        );
    }
}

#[test]
fn conv2d_stride1_gradient() {
    let x = rand_tensor(&[1, 2, 5, 6], 7, &DEV);
    let wt = rand_tensor(&[2, 2, 3, 3], 8, &DEV);
    grad_check(&[x, wt], |v| conv2d(&v[0], &v[1], None, 1, 1), 1e-6);
}

#[test]
fn conv2d_bad_input_errors() {
    let x = rand_tensor(&[1, 2, 5, 6], 7, &DEV);
    let wt = rand_tensor(&[2, 3, 3, 3], 8, &DEV);
    let e = conv2d(&x, &wt, None, 1, 1).unwrap_err().to_string();
    assert!(
        e.contains("conv2d") && e.contains("3 input channels"),
        "{e}"
    );
    let wt = rand_tensor(&[2, 2, 3, 3], 8, &DEV);
    let e = conv2d(&x, &wt, None, 0, 1).unwrap_err().to_string();
    assert!(e.contains("stride"), "{e}");
    let big = rand_tensor(&[2, 2, 9, 9], 8, &DEV);
    let e = conv2d(&x, &big, None, 1, 0).unwrap_err().to_string();
    assert!(e.contains("does not fit"), "{e}");
    let e = conv2d(&x.flatten_all().unwrap(), &wt, None, 1, 1)
        .unwrap_err()
        .to_string();
    assert!(e.contains("[B, C, H, W]"), "{e}");
    let bias = rand_tensor(&[3], 1, &DEV);
    let e = conv2d(&x, &wt, Some(&bias), 1, 1).unwrap_err().to_string();
    assert!(e.contains("bias"), "{e}");
}

#[test]
fn conv_transpose2d_matches_stock_and_gradient() {
    for &(k, p, op) in &[(3usize, 1usize, 1usize), (4, 1, 0)] {
        let x = rand_tensor(&[2, 3, 3, 4], 9, &DEV);
        let wt = rand_tensor(&[3, 2, k, k], 10, &DEV);
        let b = rand_tensor(&[2], 11, &DEV);
        let ours = conv_transpose2d(&x, &wt, Some(&b), 2, p, op).unwrap();
        assert_eq!(ours.dims(), &[2, 2, 6, 8]);
        let stock = x
            .conv_transpose2d(&wt, p, op, 2, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, 2, 1, 1)).unwrap())
            .unwrap();
        assert_close(&ours, &stock, 1e-12);
        grad_check(
            &[x, wt, b],
            |v| conv_transpose2d(&v[0], &v[1], Some(&v[2]), 2, p, op),
            1e-6,
        );
    }
    let x = rand_tensor(&[1, 3, 3, 4], 9, &DEV);
    let wt = rand_tensor(&[3, 2, 3, 3], 10, &DEV);
    let e = conv_transpose2d(&x, &wt, None, 2, 1, 2)
        .unwrap_err()
        .to_string();
    assert!(e.contains("output_padding"), "{e}");
    let wt = rand_tensor(&[2, 2, 3, 3], 10, &DEV);
    let e = conv_transpose2d(&x, &wt, None, 2, 1, 1)
        .unwrap_err()
        .to_string();
    assert!(e.contains("input channels"), "{e}");
}

/// Gradients of `sum(f(x, w, b) · r)` with respect to the three inputs.
fn grads3(
    f: impl Fn(&Tensor, &Tensor, &Tensor) -> Result<Tensor>,
    xs: &[Tensor; 3],
) -> Vec<Tensor> {
    let vars: Vec<candle_core::Var> = xs
        .iter()
        .map(|t| candle_core::Var::from_tensor(t).unwrap())
        .collect();
    let out = f(
        vars[0].as_tensor(),
        vars[1].as_tensor(),
        vars[2].as_tensor(),
    )
    .unwrap();
    let r = rand_tensor(out.dims(), 77, &DEV);
    let g = (out * r).unwrap().sum_all().unwrap().backward().unwrap();
    vars.iter()
        .map(|v| g.get(v.as_tensor()).unwrap().clone())
        .collect()
}

#[test]
fn fused_path_matches_the_reference_with_gradients() {
    // The reference is what non-CPU devices and other dtypes get: the same values and
    // gradients as the fused op, mixed stride-2 parities included.
    for &(h, w, k, p) in &[
        (4usize, 13usize, 3usize, 1usize),
        (5, 8, 5, 2),
        (6, 6, 1, 0),
    ] {
        let xs = [
            rand_tensor(&[2, 3, h, w], 31, &DEV),
            rand_tensor(&[4, 3, k, k], 32, &DEV),
            rand_tensor(&[4], 33, &DEV),
        ];
        for stride in [1, 2] {
            let fast = |x: &Tensor, w: &Tensor, b: &Tensor| conv2d(x, w, Some(b), stride, p);
            let plain =
                |x: &Tensor, w: &Tensor, b: &Tensor| reference::conv2d(x, w, Some(b), stride, p);
            let (a, b) = (fast(&xs[0], &xs[1], &xs[2]), plain(&xs[0], &xs[1], &xs[2]));
            assert_close(&a.unwrap(), &b.unwrap(), 1e-12);
            for (ga, gb) in grads3(fast, &xs).iter().zip(grads3(plain, &xs)) {
                assert_close(ga, &gb, 1e-10);
            }
        }
    }
    let xs = [
        rand_tensor(&[2, 3, 4, 13], 34, &DEV),
        rand_tensor(&[3, 2, 3, 3], 35, &DEV),
        rand_tensor(&[2], 36, &DEV),
    ];
    let fast = |x: &Tensor, w: &Tensor, b: &Tensor| conv_transpose2d(x, w, Some(b), 2, 1, 1);
    let plain =
        |x: &Tensor, w: &Tensor, b: &Tensor| reference::conv_transpose2d(x, w, Some(b), 2, 1, 1);
    assert_close(
        &fast(&xs[0], &xs[1], &xs[2]).unwrap(),
        &plain(&xs[0], &xs[1], &xs[2]).unwrap(),
        1e-12,
    );
    for (ga, gb) in grads3(fast, &xs).iter().zip(grads3(plain, &xs)) {
        assert_close(ga, &gb, 1e-10);
    }
}
