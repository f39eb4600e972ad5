//! The weight gradients of the direct convs: 6 channels × 2 taps of vector sums over rows of
//! pixels, or 6 taps × 16 channels for whole 16-channel blocks.

#[cfg(target_arch = "x86_64")]
use super::{avx2, tiles16};
use super::{give_buffer, pad_plain, take_buffer, Plan, Shape, CO, CW};
use rayon::prelude::*;

/// The weight gradient of conv `g`: `dw [m, c, kh, kw] = Σ_b Σ_p src[b, :, p] · img[b, :, p + tap]`
/// (`src` is the gradient of the conv's output). Tiles of 6 output channels × 2 taps keep 12
/// vector accumulators over a block of output rows, then fold them into a per-thread sum.
pub(crate) fn filter(g: &Shape, src: &[f32], img: &[f32]) -> Vec<f32> {
    assert!(g.isa.supported(), "directconv::filter without {:?}", g.isa);
    assert_eq!(
        src.len(),
        g.batch * g.m * g.ho * g.wo,
        "directconv filter gradient"
    );
    assert_eq!(
        img.len(),
        g.batch * g.c * g.h * g.w,
        "directconv filter input"
    );
    let taps = g.c * g.kh * g.kw;
    if g.ho == 0 || g.wo == 0 || g.batch == 0 || g.m == 0 || taps == 0 {
        return vec![0.0; g.m * taps];
    }
    let plan = g.plan();
    if plan.wide() {
        return filter_wide(&plan, src, img);
    }
    let padded = plan.pad(img);
    // The gradient with rows padded to whole registers (zeros past wo add nothing).
    let wr = plan.wo_round();
    let blocks = g.m.div_ceil(CO);
    let mut grad = take_buffer(g.batch * blocks * CO * g.ho * wr);
    grad.par_chunks_mut(wr).enumerate().for_each(|(row, dst)| {
        let (plane, y) = (row / g.ho, row % g.ho);
        let (b, co) = (plane / (blocks * CO), plane % (blocks * CO));
        if co < g.m {
            let at = ((b * g.m + co) * g.ho + y) * g.wo;
            dst[..g.wo].copy_from_slice(&src[at..at + g.wo]);
            dst[g.wo..].fill(0.0);
        } else {
            dst.fill(0.0);
        }
    });
    // Output rows per block: about 512 pixels, so the 6 gradient rows of a tile stay in L1.
    let rows = (512 / wr).clamp(1, g.ho);
    let per_image = g.ho.div_ceil(rows);
    let mut sum = ordered_sum(g.batch * per_image, blocks * CO * taps, |acc, blk| {
        let (b, y0) = (blk / per_image, blk % per_image * rows);
        let ys = y0..(y0 + rows).min(g.ho);
        // SAFETY: AVX2/FMA checked above; every load stays inside the padded input and
        // gradient rows (see `Plan::pad` and the row padding above).
        #[cfg(target_arch = "x86_64")]
        unsafe {
            avx2::filter_block(&plan, &padded, &grad, b, ys, acc)
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (b, ys, &padded, &grad, acc);
    });
    give_buffer(grad);
    give_buffer(padded.data);
    sum.truncate(g.m * taps);
    sum
}

/// Parts of a weight gradient's sum over tasks: fixed, so that the order of the additions
/// depends on the shape alone. A rayon `fold` + `reduce` splits where workers happen to steal,
/// and the same step then summed in a different order from run to run (a resumed run drifted
/// from the uninterrupted one in the last bits once the step ran on the pool).
const SUM_PARTS: usize = 8;

/// `Σ_task body(task)` into a zeroed buffer of `len`: tasks in [`SUM_PARTS`] contiguous runs,
/// each summed in task order into its own buffer, the buffers then added in part order.
/// Bit-identical for any thread count and any schedule.
fn ordered_sum(tasks: usize, len: usize, body: impl Fn(&mut [f32], usize) + Sync) -> Vec<f32> {
    let parts = tasks.clamp(1, SUM_PARTS);
    let partials: Vec<Vec<f32>> = (0..parts)
        .into_par_iter()
        .map(|p| {
            let mut acc = vec![0.0f32; len];
            for task in p * tasks / parts..(p + 1) * tasks / parts {
                body(&mut acc, task);
            }
            acc
        })
        .collect();
    let mut partials = partials.into_iter();
    let mut sum = partials.next().unwrap_or_else(|| vec![0.0; len]);
    let rest: Vec<Vec<f32>> = partials.collect();
    sum.par_chunks_mut(1 << 12)
        .enumerate()
        .for_each(|(i, chunk)| {
            let at = i << 12;
            for p in &rest {
                for (x, y) in chunk.iter_mut().zip(&p[at..]) {
                    *x += y;
                }
            }
        });
    sum
}

/// Taps per tile of the AVX2 channel-vector weight gradient.
pub(super) const TAPS_W: usize = 6;
/// Output pixels per pass of the channel-vector weight gradient: the pass's gradient
/// (`16 × 128` floats, 8 KiB) stays in L1 while every tap group sweeps it.
const FILTER_PASS_PX: usize = 128;

/// [`filter`] with 16 output channels as the vector lanes: a tile keeps 6 taps × 16 channels
/// in 12 registers over a row's pixels, loading two registers of gradient (from a
/// `[pixel][16]` copy) and broadcasting six input pixels per output pixel.
fn filter_wide(g: &Plan, src: &[f32], img: &[f32]) -> Vec<f32> {
    let padded = pad_plain(g, img, g.wo);
    let (hp, wp) = (padded.hp, padded.wp);
    let kk = g.kh * g.kw;
    let taps = g.c * kk;
    let blocks = g.m / CW;
    let plane = g.ho * g.wo;
    // The gradient as [B, blocks, ho, wo, 16].
    let mut grad = take_buffer(g.batch * g.m * plane);
    grad.par_chunks_mut(g.wo * CW)
        .enumerate()
        .for_each(|(row, dst)| {
            let (bb, y) = (row / g.ho, row % g.ho);
            let (b, blk) = (bb / blocks, bb % blocks);
            for lane in 0..CW {
                let at = ((b * g.m + blk * CW + lane) * g.ho + y) * g.wo;
                for (x, v) in src[at..at + g.wo].iter().enumerate() {
                    dst[x * CW + lane] = *v;
                }
            }
        });
    let tw = g.isa.filter_taps();
    let groups = taps.div_ceil(tw);
    // A short last group repeats its last tap; the copy's sums are dropped.
    let offs: Vec<usize> = (0..groups * tw)
        .map(|t| {
            let t = t.min(taps - 1);
            let (ci, k) = (t / kk, t % kk);
            (ci * hp + k / g.kw) * wp + k % g.kw
        })
        .collect();
    let per_block = groups * tw * CW;
    // Two blocks per tile where the registers allow (as the forward; same sums, same order).
    #[cfg(target_arch = "x86_64")]
    let pairs = tiles16::has_wide2(g.isa);
    #[cfg(not(target_arch = "x86_64"))]
    let pairs = false;
    let sum = ordered_sum(g.batch * g.ho, blocks * per_block, |acc, task| {
        let (b, y) = (task / g.ho, task % g.ho);
        let base = padded.data[(b * g.c * hp + y * g.stride) * wp..].as_ptr();
        for x0 in (0..g.wo).step_by(FILTER_PASS_PX) {
            let n = FILTER_PASS_PX.min(g.wo - x0);
            let mut blk = 0;
            while blk < blocks {
                let two = pairs && blk + 1 < blocks;
                let gr = |blk: usize| {
                    let at = (((b * blocks + blk) * g.ho + y) * g.wo + x0) * CW;
                    &grad[at..at + n * CW]
                };
                let (acc0, acc1) = acc.split_at_mut((blk + 1) * per_block);
                for (grp, o) in offs.chunks_exact(tw).enumerate() {
                    let at = grp * tw * CW;
                    let a = &mut acc0[blk * per_block + at..][..tw * CW];
                    // SAFETY: the ISA's features were checked by `filter`; the tile reads n
                    // pixels at stride s from each tap's padded row (wp covers wo columns).
                    #[cfg(target_arch = "x86_64")]
                    unsafe {
                        let src = base.add(x0 * g.stride);
                        if two {
                            let a1 = &mut acc1[at..][..tw * CW];
                            let grads = (gr(blk), gr(blk + 1));
                            tiles16::filter2(g.isa, g.stride, src, o, grads, (a, a1))
                        } else {
                            tiles16::filter(g.isa, g.stride, src, o, gr(blk), a)
                        }
                    }
                }
                blk += 1 + two as usize;
            }
        }
    });
    give_buffer(grad);
    give_buffer(padded.data);
    let mut dw = vec![0.0f32; g.m * taps];
    for co in 0..g.m {
        let (blk, lane) = (co / CW, co % CW);
        for t in 0..taps {
            dw[co * taps + t] = sum[blk * per_block + t * CW + lane];
        }
    }
    dw
}
