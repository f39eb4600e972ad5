//! The adjoint of a direct conv (its input gradient; a transposed conv's forward) as
//! correlations: stride 1 with the flipped taps, stride 2 split into its four output phases.

#[cfg(target_arch = "x86_64")]
use super::{avx2, tiles16};
use super::{give_buffer, pad_plain, start_sums, OutPtr, Plan, Shape, CO, CW, WIDE_PASS_BYTES};
use rayon::prelude::*;

/// The plan of a stride-1 conv's adjoint: output pixel y reads taps ky from gradient row
/// y + p − ky, a correlation with the flipped taps and padding k − 1 − p (negative when p ≥ k,
/// which the plan allows).
pub(super) fn adjoint1_plan(g: &Shape) -> Plan {
    Plan {
        batch: g.batch,
        c: g.m,
        h: g.ho,
        w: g.wo,
        kh: g.kh,
        kw: g.kw,
        stride: 1,
        pad_top: g.kh as isize - 1 - g.padding as isize,
        pad_left: g.kw as isize - 1 - g.padding as isize,
        m: g.c,
        ho: g.h,
        wo: g.w,
        allow_wide: g.wide,
        isa: g.isa,
    }
}

/// Output phase `a` (of `s`) along an axis with `k` taps, padding `p` and `n` output pixels:
/// `(r, T, count, pad)`. Output pixel `s·u + a` reads kernel taps `s·t + r` (`t < T`) from
/// gradient pixel `u + d − t`; reversing `t` makes it a correlation with padding `T − 1 − d`.
/// `None` when the phase has no taps or no pixels.
fn phase_of(
    s: usize,
    p: usize,
    a: usize,
    k: usize,
    n: usize,
) -> Option<(usize, usize, usize, isize)> {
    let r = (a + p) % s;
    let taps = k.saturating_sub(r).div_ceil(s);
    let count = n.saturating_sub(a).div_ceil(s);
    let d = ((a + p - r) / s) as isize;
    (taps > 0 && count > 0).then_some((r, taps, count, taps as isize - 1 - d))
}

/// The taps of output phase `(ry, ty) × (rx, tx)` of conv `g`'s adjoint, as `[c, m, ty, tx]`:
/// tap `(i, j)` is kernel tap `(s·(ty−1−i) + ry, s·(tx−1−j) + rx)` with the channels swapped.
pub(super) fn phase_taps(
    g: &Shape,
    w: &[f32],
    (ry, ty): (usize, usize),
    (rx, tx): (usize, usize),
) -> Vec<f32> {
    let (s, kk) = (g.stride, g.kh * g.kw);
    let mut taps = vec![0.0f32; g.c * g.m * ty * tx];
    for co in 0..g.m {
        for ci in 0..g.c {
            for i in 0..ty {
                for j in 0..tx {
                    let (ky, kx) = (s * (ty - 1 - i) + ry, s * (tx - 1 - j) + rx);
                    taps[((ci * g.m + co) * ty + i) * tx + j] =
                        w[(co * g.c + ci) * kk + ky * g.kw + kx];
                }
            }
        }
    }
    taps
}

/// `w [m, taps]` as `[m/lanes blocks, taps, lanes]` (zero channels past m): [`CO`] for the
/// pixel-vector tiles, [`CW`] for the channel-vector ones.
pub(super) fn pack_blocks(w: &[f32], m: usize, taps: usize, lanes: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; m.div_ceil(lanes) * taps * lanes];
    for co in 0..m {
        let (blk, lane) = (co / lanes, co % lanes);
        for t in 0..taps {
            out[(blk * taps + t) * lanes + lane] = w[co * taps + t];
        }
    }
    out
}

/// One output phase `(a, b)` of a stride-2 adjoint: its packed taps and their offsets in the
/// shared padded gradient.
pub(super) struct Phase2 {
    /// `[c/CO blocks, m, ty, tx, CO]`.
    pub(super) packed: Vec<f32>,
    /// Offset of tap `(co, t'y, t'x)` from a tile's first grid pixel.
    pub(super) offs: Vec<usize>,
    /// Taps per gradient channel (`ty · tx`).
    pub(super) per: usize,
}

/// A stride-2 adjoint's output phases along rows and columns (see [`phase_of`]).
type Phases = [Option<(usize, usize, usize, isize)>; 2];

/// The shared stride-1 plan of a stride-2 adjoint's four phases over one padded copy of the
/// gradient, its row and column phases and the copy's top and left padding; `None` when
/// nothing is written.
pub(super) fn phase_plan(g: &Shape) -> Option<(Plan, Phases, Phases, isize, isize)> {
    let rows = [0, 1].map(|a| phase_of(2, g.padding, a, g.kh, g.h));
    let cols = [0, 1].map(|b| phase_of(2, g.padding, b, g.kw, g.w));
    if g.batch == 0
        || g.c == 0
        || rows.iter().all(Option::is_none)
        || cols.iter().all(Option::is_none)
    {
        return None;
    }
    let top = rows.iter().flatten().map(|x| x.3).max().unwrap_or(0).max(0);
    let left = cols.iter().flatten().map(|x| x.3).max().unwrap_or(0).max(0);
    let ext = |v: &Phases, pad: isize| {
        v.iter()
            .flatten()
            .map(|x| (pad - x.3) as usize + x.1)
            .max()
            .unwrap_or(1)
    };
    let plan = Plan {
        batch: g.batch,
        c: g.m,
        h: g.ho,
        w: g.wo,
        kh: ext(&rows, top),
        kw: ext(&cols, left),
        stride: 1,
        pad_top: top,
        pad_left: left,
        m: g.c,
        ho: g.h.div_ceil(2),
        wo: g.w.div_ceil(2),
        allow_wide: g.wide,
        isa: g.isa,
    };
    Some((plan, rows, cols, top, left))
}

/// The stride-2 adjoint in one pass: the gradient is padded once, and for each image row the
/// even- and odd-column phases of a tile are summed in turn and stored interleaved (no
/// per-phase copies, no interleaving pass; 2–3× four separate phase convolutions).
pub(super) fn adjoint2(g: &Shape, src: &[f32], w: &[f32], img: &mut [f32]) {
    let Some((plan, rows, cols, top, left)) = phase_plan(g) else {
        return;
    };
    let padded = plan.pad(src);
    let phases: Vec<Option<Phase2>> = (0..4)
        .map(|ab| {
            let (ry, ty, _, py) = rows[ab / 2]?;
            let (rx, tx, _, px) = cols[ab % 2]?;
            let taps = phase_taps(g, w, (ry, ty), (rx, tx));
            let (dy, dx) = ((top - py) as usize, (left - px) as usize);
            let offs = (0..g.m)
                .flat_map(|co| {
                    let base = co * padded.plane;
                    (0..ty).flat_map(move |i| (0..tx).map(move |j| (i, j, base)))
                })
                .map(|(i, j, base)| base + (dy + i) * padded.row_step + dx + j)
                .collect();
            Some(Phase2 {
                packed: pack_blocks(&taps, g.c, g.m * ty * tx, CO),
                offs,
                per: ty * tx,
            })
        })
        .collect();
    let ptr = OutPtr(img.as_mut_ptr());
    (0..g.batch * plan.ho).into_par_iter().for_each(|task| {
        let (b, u) = (task / plan.ho, task % plan.ho);
        for a in 0..2 {
            if 2 * u + a >= g.h {
                continue;
            }
            let pair = [phases[2 * a].as_ref(), phases[2 * a + 1].as_ref()];
            // SAFETY: AVX2/FMA checked by the caller's `available`; task (b, u) writes only
            // image rows 2u and 2u + 1 of image b, and every load stays in the padded rows.
            #[cfg(target_arch = "x86_64")]
            unsafe {
                avx2::adjoint2_row(
                    &plan,
                    &padded,
                    pair,
                    b,
                    (u, 2 * u + a),
                    (g.h, g.w),
                    ptr.get(),
                )
            }
            #[cfg(not(target_arch = "x86_64"))]
            let _ = (b, ptr.get(), &pair);
        }
    });
    give_buffer(padded.data);
}

/// One output phase of [`adjoint2_wide`].
struct WidePhase {
    /// `[c/16 blocks, m, ty, tx, 16]`.
    packed: Vec<f32>,
    /// Offset of tap `(ci, t'y, t'x)` from a tile's first grid pixel in the padded gradient.
    offs: Vec<usize>,
    /// Taps per gradient channel (`ty · tx`).
    per: usize,
}

/// [`adjoint2`] with 16 output channels as the vector lanes: each phase is a stride-1
/// channel-vector correlation over the half-resolution grid into a `[pixel][16]` row buffer, and
/// a row's even- and odd-column phases are added back transposed and interleaved.
pub(super) fn adjoint2_wide(g: &Shape, src: &[f32], w: &[f32], ptr: OutPtr, bias: Option<&[f32]>) {
    let Some((plan, rows, cols, top, left)) = phase_plan(g) else {
        return;
    };
    assert!(
        g.isa.supported(),
        "directconv tiles {:?} on this CPU",
        g.isa
    );
    let px = g.isa.px();
    let wo_pad = plan.wo.div_ceil(px) * px;
    let padded = pad_plain(&plan, src, wo_pad);
    let (hp, wp) = (padded.hp, padded.wp);
    let blocks = g.c / CW;
    let phases: Vec<Option<WidePhase>> = (0..4)
        .map(|ab| {
            let (ry, ty, _, py) = rows[ab / 2]?;
            let (rx, tx, _, px) = cols[ab % 2]?;
            let taps = phase_taps(g, w, (ry, ty), (rx, tx));
            let (dy, dx) = ((top - py) as usize, (left - px) as usize);
            let n = g.m * ty * tx;
            let packed = pack_blocks(&taps, g.c, n, CW);
            let offs = (0..g.m)
                .flat_map(|ci| (0..ty).flat_map(move |i| (0..tx).map(move |j| (ci, i, j))))
                .map(|(ci, i, j)| (ci * hp + dy + i) * wp + dx + j)
                .collect();
            Some(WidePhase {
                packed,
                offs,
                per: ty * tx,
            })
        })
        .collect();
    let most = phases.iter().flatten().map(|p| p.per).max().unwrap_or(1);
    let passes =
        g.m.div_ceil((WIDE_PASS_BYTES / (most * CW * 4)).clamp(1, g.m));
    let chunk = g.m.div_ceil(passes);
    let plane = g.h * g.w;
    // Two blocks per tile where the registers allow (as `run_wide`; same sums, same order).
    #[cfg(target_arch = "x86_64")]
    let pairs = tiles16::has_wide2(g.isa);
    #[cfg(not(target_arch = "x86_64"))]
    let pairs = false;
    let acc_len = wo_pad * CW;
    (0..g.batch * plan.ho).into_par_iter().for_each_init(
        // [column phase][block of the pair]
        || {
            [
                [vec![0.0f32; acc_len], vec![0.0f32; acc_len]],
                [vec![0.0f32; acc_len], vec![0.0f32; acc_len]],
            ]
        },
        |acc, task| {
            let (b, u) = (task / plan.ho, task % plan.ho);
            let base = padded.data[(b * g.m * hp + u) * wp..].as_ptr();
            for a in 0..2 {
                let iy = 2 * u + a;
                if iy >= g.h {
                    continue;
                }
                let mut blk = 0;
                while blk < blocks {
                    let two = pairs && blk + 1 < blocks;
                    for (bb, [sum0, sum1]) in acc.iter_mut().enumerate() {
                        start_sums(sum0, bias, blk);
                        if two {
                            start_sums(sum1, bias, blk + 1);
                        }
                        let Some(WidePhase { packed, offs, per }) = &phases[2 * a + bb] else {
                            continue;
                        };
                        let n = g.m * per;
                        for c0 in (0..g.m).step_by(chunk) {
                            let (t0, t1) = (c0 * per, (c0 + chunk).min(g.m) * per);
                            let wts =
                                |blk: usize| &packed[(blk * n + t0) * CW..(blk * n + t1) * CW];
                            for x0 in (0..wo_pad).step_by(px) {
                                // SAFETY: the ISA's features were asserted above; the tile's
                                // loads stay inside the padded rows (wp covers wo_pad columns
                                // plus the phase's taps) and it writes only its own px·CW
                                // entries of this task's buffers.
                                #[cfg(target_arch = "x86_64")]
                                unsafe {
                                    let (src, o) = (base.add(x0), &offs[t0..t1]);
                                    let a0 = sum0.as_mut_ptr().add(x0 * CW);
                                    if two {
                                        let a1 = sum1.as_mut_ptr().add(x0 * CW);
                                        let w = (wts(blk), wts(blk + 1));
                                        tiles16::wide2(g.isa, 1, src, o, w, (a0, a1))
                                    } else {
                                        tiles16::wide(g.isa, 1, src, o, wts(blk), a0)
                                    }
                                }
                            }
                        }
                    }
                    let [evens, odds] = &*acc;
                    for (i, (even, odd)) in
                        evens.iter().zip(odds).take(1 + two as usize).enumerate()
                    {
                        let at = (b * g.c + (blk + i) * CW) * plane + iy * g.w;
                        // SAFETY: AVX2 checked by `adjoint`; task (b, u) alone writes image
                        // rows 2u and 2u + 1 of image b, and each buffer holds wo_pad ≥ ⌈w/2⌉
                        // pixels.
                        #[cfg(target_arch = "x86_64")]
                        unsafe {
                            let o = ptr.get().add(at);
                            if bias.is_some() {
                                avx2::add_interleaved::<true>(even, odd, g.w, o, plane)
                            } else {
                                avx2::add_interleaved::<false>(even, odd, g.w, o, plane)
                            }
                        }
                    }
                    blk += 1 + two as usize;
                }
            }
        },
    );
    give_buffer(padded.data);
}
