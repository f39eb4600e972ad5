//! Products with few columns (issue 24, "inference without training's bookkeeping" and "the deep
//! layers"): `out [m, n] = bias + w [m, k] · rowsᵀ`, where `rows [n, k]` are the im2row patches of
//! a few output pixels. At batch 1 the deep DispNet layers have 4–14 output pixels (c512–1024 at
//! 1×4 and 2×7) and weights of 9–19 MB: the product is bound by streaming the weights, and gemm,
//! which packs them into panels first, runs at 13–55 GFLOP/s there (docs/performance.md,
//! 2026-12-25). Here each weight row is read once, 16 floats at a time, against the patches of
//! every pixel (which stay in L1/L2): a tile of `R` weight rows × `J` pixels keeps R·J 16-lane
//! partial sums and reduces them across lanes once at the end. How few pixels make it worth it
//! is the dispatch's call ([`super::THIN_MAX_N`]); any `n` is computed correctly.

use super::lanes::{Avx2Pair, Avx512, Lanes16};
use super::Isa;
use rayon::prelude::*;

/// `out [m, n] = bias [m] + w [m, k] · rows [n, k]ᵀ` (all row-major; `bias` empty for none).
/// Needs `isa.supported()`.
pub(crate) fn thin_product(
    isa: Isa,
    (m, n, k): (usize, usize, usize),
    w: &[f32],
    rows: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    assert!(isa.supported(), "thin_product: tiles not supported here");
    assert!(
        w.len() >= m * k && rows.len() >= n * k && (bias.is_empty() || bias.len() >= m),
        "thin_product shapes"
    );
    assert!(out.len() >= m * n, "thin_product output");
    if m * n == 0 {
        return;
    }
    let r = tile_rows(isa);
    out[..m * n]
        .par_chunks_mut(r * n)
        .enumerate()
        .for_each(|(blk, out_blk)| {
            let task = Task {
                co0: blk * r,
                rows: out_blk.len() / n,
                n,
                k,
            };
            // SAFETY: the tiles were checked above; every index stays inside the slices
            // (co0 + rows ≤ m, n pixels of k each).
            unsafe {
                match isa {
                    Isa::Avx512 => block_512(task, w, rows, out_blk),
                    _ => block_pair(task, w, rows, out_blk),
                }
            }
            if !bias.is_empty() {
                for (o, &b) in out_blk.chunks_mut(n).zip(&bias[task.co0..]) {
                    o.iter_mut().for_each(|v| *v += b);
                }
            }
        });
}

/// One parallel task: weight rows `co0..co0 + rows` against `n` patches of `k` values.
#[derive(Clone, Copy)]
struct Task {
    co0: usize,
    rows: usize,
    n: usize,
    k: usize,
}

/// Weight rows per parallel task (a multiple of every tile's rows).
fn tile_rows(isa: Isa) -> usize {
    match isa {
        Isa::Avx512 => 12,
        _ => 2,
    }
}

/// A task on AVX-512, in tiles of about 24 accumulators shaped by the pixel count: 6 rows × 4
/// pixels up to 4 pixels, 3 rows × 7 up to 7 (and 14 in two groups), else 4 × 6.
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn block_512(t: Task, w: &[f32], rows: &[f32], out: &mut [f32]) {
    match t.n {
        0..=4 => block::<Avx512, 6, 4>(t, w, rows, out),
        5..=7 | 13..=14 => block::<Avx512, 3, 7>(t, w, rows, out),
        _ => block::<Avx512, 4, 6>(t, w, rows, out),
    }
}

/// A task on AVX2 register pairs: tiles of 2 rows × 3 pixels (12 registers).
#[target_feature(enable = "avx2,fma")]
unsafe fn block_pair(t: Task, w: &[f32], rows: &[f32], out: &mut [f32]) {
    block::<Avx2Pair, 2, 3>(t, w, rows, out)
}

/// `out [t.rows, n] = w [co0.., k] · rowsᵀ` by tiles of up to `R` weight rows × `J` pixels.
#[inline(always)]
unsafe fn block<L: Lanes16, const R: usize, const J: usize>(
    t: Task,
    w: &[f32],
    rows: &[f32],
    out: &mut [f32],
) {
    let Task {
        co0,
        rows: rows_here,
        n,
        k,
    } = t;
    let kv = k / 16 * 16;
    for p0 in (0..n).step_by(J) {
        let pj = J.min(n - p0);
        for r0 in (0..rows_here).step_by(R) {
            let rr = R.min(rows_here - r0);
            let mut acc = [[L::zero(); J]; R];
            let wp: [*const f32; R] =
                std::array::from_fn(|i| w.as_ptr().add((co0 + r0 + i.min(rr - 1)) * k));
            let xp: [*const f32; J] =
                std::array::from_fn(|j| rows.as_ptr().add((p0 + j.min(pj - 1)) * k));
            let mut q = 0;
            while q < kv {
                let wv: [L; R] = std::array::from_fn(|i| L::load(wp[i].add(q)));
                for j in 0..J {
                    let x = L::load(xp[j].add(q));
                    for i in 0..R {
                        acc[i][j] = L::fmadd(wv[i], x, acc[i][j]);
                    }
                }
                q += 16;
            }
            for i in 0..rr {
                for j in 0..pj {
                    let mut lanes = [0f32; 16];
                    acc[i][j].store(lanes.as_mut_ptr());
                    let mut s: f32 = lanes.iter().sum();
                    for t in kv..k {
                        s += *wp[i].add(t) * *xp[j].add(t);
                    }
                    out[(r0 + i) * n + p0 + j] = s;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::product_isas;
    use super::*;
    use crate::rng::Pcg32;

    fn rand(rng: &mut Pcg32, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect()
    }

    /// Every tile edge (rows and pixels not multiples of the tile, k not a multiple of 16,
    /// one pixel, one row) against the f64 definition.
    #[test]
    fn thin_product_matches_the_definition() {
        let mut rng = Pcg32::new(31, 2);
        for isa in product_isas() {
            for (m, n, k) in [
                (1, 1, 1),
                (7, 5, 37),
                (16, 16, 160),
                (33, 14, 4608),
                (9, 4, 15),
                (64, 13, 1153),
            ] {
                let w = rand(&mut rng, m * k);
                let rows = rand(&mut rng, n * k);
                let bias = rand(&mut rng, m);
                let mut out = vec![f32::NAN; m * n];
                thin_product(isa, (m, n, k), &w, &rows, &bias, &mut out);
                for co in 0..m {
                    for p in 0..n {
                        let want = bias[co] as f64
                            + (0..k)
                                .map(|q| w[co * k + q] as f64 * rows[p * k + q] as f64)
                                .sum::<f64>();
                        let got = out[co * n + p] as f64;
                        assert!(
                            (got - want).abs() <= 1e-5 * (k as f64).sqrt() * (1.0 + want.abs()),
                            "{isa:?} m {m} n {n} k {k} at ({co}, {p}): {got} vs {want}"
                        );
                    }
                }
            }
        }
    }

    /// Times the thin product against im2col-layout gemm on the batch-1 deep layers (run with
    /// `cargo test --release -p vo-kernels thin_vs_gemm -- --ignored --nocapture`).
    #[test]
    #[ignore]
    fn thin_vs_gemm_timing() {
        use crate::conv::gemm_probe;
        let mut rng = Pcg32::new(4, 4);
        for (label, m, k, n) in [
            ("c1024 2x7 -> 512", 512, 9216, 14),
            ("c512 2x7 -> 512", 512, 4608, 14),
            ("c512 2x7 s2 -> 512 (1x4)", 512, 4608, 4),
            ("c512 1x4 -> 512", 512, 4608, 4),
            ("c512 1x4 -> 512, batch 4", 512, 4608, 16),
            ("c512 2x7 s2 -> 512, batch 4", 512, 4608, 16),
            ("c1024 4x13 -> 512 (gemm's)", 512, 9216, 52),
        ] {
            // Eight copies of the weights in turn, so they come from memory as in a pass.
            let ws: Vec<Vec<f32>> = (0..8).map(|_| rand(&mut rng, m * k)).collect();
            let rows = rand(&mut rng, n * k);
            let bias = vec![0f32; m];
            let mut out = vec![0f32; m * n];
            let (mut tg, mut tt) = (vec![], vec![]);
            for round in 0..24 {
                let w = &ws[round % 8];
                let t = std::time::Instant::now();
                gemm_probe(m, n, k, w, &rows, &mut out);
                tg.push(t.elapsed().as_secs_f64());
                let w = &ws[(round + 4) % 8];
                for isa in product_isas().into_iter().rev().take(1) {
                    let t = std::time::Instant::now();
                    thin_product(isa, (m, n, k), w, &rows, &bias, &mut out);
                    tt.push(t.elapsed().as_secs_f64());
                }
            }
            tg.sort_by(f64::total_cmp);
            tt.sort_by(f64::total_cmp);
            println!(
                "{label:34}: gemm {:.2} ms, thin {:.2} ms ({:.2}x)",
                tg[12] * 1e3,
                tt[12] * 1e3,
                tt[12] / tg[12],
            );
        }
    }
}
