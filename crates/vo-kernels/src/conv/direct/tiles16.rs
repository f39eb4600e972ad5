//! The channel-vector tiles written once over [`Lanes16`] (issue 24, first bullet): the
//! forward / adjoint tile (16 channels × `PX` pixels) and the weight-gradient tile (`T` taps ×
//! 16 channels), with their `#[target_feature]` entry points per register type, and [`wide`] /
//! [`filter`], which run a tile with the variant an [`Isa`] names ([`Isa::Avx2`] keeps the
//! hand-unrolled tiles in `avx2`). Each tile adds its products onto its accumulators in the same
//! order as the AVX2 tiles, so their sums are the same floats.
//!
//! The AVX-512 entry points (`*_512`) are only run on CPUs with AVX-512F; the development
//! machine has none, so there they are compiled but not executed, and their algorithm runs
//! through [`Isa::Avx2PairAs512`] (the same tile sizes on AVX2 register pairs) in the tests.

use super::lanes::{Avx2Pair, Avx512, Lanes16};
use super::{avx2, Isa, CW, PX, PX_512, TAPS_512};

/// `acc [PX][16] += Σ_taps w[tap] · src[off + S·j]` for `PX` pixels `j`: per tap one load of
/// 16 weights and `PX` broadcasts of input pixels.
#[inline(always)]
unsafe fn wide_tile<L: Lanes16, const S: usize, const PX_N: usize>(
    src: *const f32,
    offs: &[usize],
    w: &[f32],
    acc: *mut f32,
) {
    debug_assert_eq!(w.len(), offs.len() * CW);
    let mut a = [L::zero(); PX_N];
    for (j, r) in a.iter_mut().enumerate() {
        *r = L::load(acc.add(j * CW));
    }
    let mut wp = w.as_ptr();
    for &off in offs {
        let p = src.add(off);
        let wv = L::load(wp);
        for (j, r) in a.iter_mut().enumerate() {
            *r = L::fmadd(L::broadcast(p.add(j * S)), wv, *r);
        }
        wp = wp.add(CW);
    }
    for (j, r) in a.iter().enumerate() {
        r.store(acc.add(j * CW));
    }
}

/// [`wide_tile`] for two 16-channel blocks at once (`acc0` with weights `w0`, `acc1` with `w1`):
/// each input pixel is broadcast once for 32 channels, so a tap costs 2 + `PX` loads for
/// 2·`PX` FMAs instead of 1 + `PX` for `PX`. Every accumulator sums the same products in the
/// same order as [`wide_tile`], so the outputs are the same floats.
#[inline(always)]
unsafe fn wide2_tile<L: Lanes16, const S: usize, const PX_N: usize>(
    src: *const f32,
    offs: &[usize],
    (w0, w1): (&[f32], &[f32]),
    (acc0, acc1): (*mut f32, *mut f32),
) {
    debug_assert!(w0.len() == offs.len() * CW && w1.len() == w0.len());
    let mut a = [L::zero(); PX_N];
    let mut b = [L::zero(); PX_N];
    for j in 0..PX_N {
        a[j] = L::load(acc0.add(j * CW));
        b[j] = L::load(acc1.add(j * CW));
    }
    let (mut p0, mut p1) = (w0.as_ptr(), w1.as_ptr());
    for &off in offs {
        let p = src.add(off);
        let (v0, v1) = (L::load(p0), L::load(p1));
        for j in 0..PX_N {
            let x = L::broadcast(p.add(j * S));
            a[j] = L::fmadd(x, v0, a[j]);
            b[j] = L::fmadd(x, v1, b[j]);
        }
        p0 = p0.add(CW);
        p1 = p1.add(CW);
    }
    for j in 0..PX_N {
        a[j].store(acc0.add(j * CW));
        b[j].store(acc1.add(j * CW));
    }
}

/// `acc [T taps][16] += Σ_x src[offs[t] + S·x] · grad[x][16]` over the `grad.len() / 16`
/// pixels of a pass: per pixel one load of 16 gradient channels and `T` broadcasts.
#[inline(always)]
unsafe fn filter_tile<L: Lanes16, const S: usize, const T: usize>(
    src: *const f32,
    offs: &[usize],
    grad: &[f32],
    acc: &mut [f32],
) {
    assert!(offs.len() == T && acc.len() == T * CW, "filter tile");
    let ap = acc.as_mut_ptr();
    let mut a = [L::zero(); T];
    let mut p = [src; T];
    for t in 0..T {
        a[t] = L::load(ap.add(t * CW));
        p[t] = src.add(offs[t]);
    }
    for (x, gv) in grad.chunks_exact(CW).enumerate() {
        let g = L::load(gv.as_ptr());
        for t in 0..T {
            a[t] = L::fmadd(L::broadcast(p[t].add(S * x)), g, a[t]);
        }
    }
    for (t, r) in a.iter().enumerate() {
        r.store(ap.add(t * CW));
    }
}

/// [`filter_tile`] for two 16-channel blocks at once (gradients `grad.0` onto `acc.0`,
/// `grad.1` onto `acc.1`): each input pixel is broadcast once for both, as in
/// [`wide2_tile`]; every accumulator sums in [`filter_tile`]'s order.
#[inline(always)]
unsafe fn filter2_tile<L: Lanes16, const S: usize, const T: usize>(
    src: *const f32,
    offs: &[usize],
    (g0, g1): (&[f32], &[f32]),
    (acc0, acc1): (&mut [f32], &mut [f32]),
) {
    assert!(
        offs.len() == T && acc0.len() == T * CW && acc1.len() == T * CW && g0.len() == g1.len(),
        "filter tile pair"
    );
    let (ap, bp) = (acc0.as_mut_ptr(), acc1.as_mut_ptr());
    let mut a = [L::zero(); T];
    let mut b = [L::zero(); T];
    let mut p = [src; T];
    for t in 0..T {
        a[t] = L::load(ap.add(t * CW));
        b[t] = L::load(bp.add(t * CW));
        p[t] = src.add(offs[t]);
    }
    for (x, (gv0, gv1)) in g0.chunks_exact(CW).zip(g1.chunks_exact(CW)).enumerate() {
        let (u, v) = (L::load(gv0.as_ptr()), L::load(gv1.as_ptr()));
        for t in 0..T {
            let s = L::broadcast(p[t].add(S * x));
            a[t] = L::fmadd(s, u, a[t]);
            b[t] = L::fmadd(s, v, b[t]);
        }
    }
    for t in 0..T {
        a[t].store(ap.add(t * CW));
        b[t].store(bp.add(t * CW));
    }
}

/// [`wide_tile`] on AVX2 register pairs.
#[target_feature(enable = "avx2,fma")]
unsafe fn wide_pair<const S: usize, const PX_N: usize>(
    src: *const f32,
    offs: &[usize],
    w: &[f32],
    acc: *mut f32,
) {
    wide_tile::<Avx2Pair, S, PX_N>(src, offs, w, acc)
}

/// [`wide_tile`] on AVX-512 registers.
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn wide_512<const S: usize>(src: *const f32, offs: &[usize], w: &[f32], acc: *mut f32) {
    wide_tile::<Avx512, S, PX_512>(src, offs, w, acc)
}

/// [`wide2_tile`] on AVX-512 registers (24 accumulators of the 32).
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn wide2_512<const S: usize>(
    src: *const f32,
    offs: &[usize],
    w: (&[f32], &[f32]),
    acc: (*mut f32, *mut f32),
) {
    wide2_tile::<Avx512, S, PX_512>(src, offs, w, acc)
}

/// [`wide2_tile`] with the AVX-512 sizes on AVX2 register pairs (tests only: it spills, but
/// runs the algorithm on AVX2 CPUs).
#[cfg(test)]
#[target_feature(enable = "avx2,fma")]
unsafe fn wide2_pair<const S: usize>(
    src: *const f32,
    offs: &[usize],
    w: (&[f32], &[f32]),
    acc: (*mut f32, *mut f32),
) {
    wide2_tile::<Avx2Pair, S, PX_512>(src, offs, w, acc)
}

/// Whether [`wide2`] runs with `isa`: the variants with 32 registers' tile sizes.
pub(super) fn has_wide2(isa: Isa) -> bool {
    match isa {
        Isa::Avx512 => true,
        #[cfg(test)]
        Isa::Avx2PairAs512 => true,
        _ => false,
    }
}

/// Two channel-vector tiles (blocks with weights `w.0`, `w.1` onto `acc.0`, `acc.1`) of
/// `isa.px()` pixels at stride `s` at once, for an `isa` that [`has_wide2`]; bounds as
/// [`wide`].
#[inline]
pub(super) unsafe fn wide2(
    isa: Isa,
    s: usize,
    src: *const f32,
    offs: &[usize],
    w: (&[f32], &[f32]),
    acc: (*mut f32, *mut f32),
) {
    match (isa, s == 1) {
        (Isa::Avx512, true) => wide2_512::<1>(src, offs, w, acc),
        (Isa::Avx512, false) => wide2_512::<2>(src, offs, w, acc),
        #[cfg(test)]
        (Isa::Avx2PairAs512, true) => wide2_pair::<1>(src, offs, w, acc),
        #[cfg(test)]
        (Isa::Avx2PairAs512, false) => wide2_pair::<2>(src, offs, w, acc),
        _ => unreachable!("wide2 with {isa:?}"),
    }
}

/// [`filter2_tile`] on AVX-512 registers (24 accumulators of the 32).
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn filter2_512<const S: usize>(
    src: *const f32,
    offs: &[usize],
    grad: (&[f32], &[f32]),
    acc: (&mut [f32], &mut [f32]),
) {
    filter2_tile::<Avx512, S, TAPS_512>(src, offs, grad, acc)
}

/// [`filter2_tile`] with the AVX-512 sizes on AVX2 register pairs (tests only, as
/// `wide2_pair`).
#[cfg(test)]
#[target_feature(enable = "avx2,fma")]
unsafe fn filter2_pair<const S: usize>(
    src: *const f32,
    offs: &[usize],
    grad: (&[f32], &[f32]),
    acc: (&mut [f32], &mut [f32]),
) {
    filter2_tile::<Avx2Pair, S, TAPS_512>(src, offs, grad, acc)
}

/// Two weight-gradient tiles (blocks with gradients `grad.0`, `grad.1` onto `acc.0`, `acc.1`)
/// of `isa.filter_taps()` taps at stride `s` at once, for an `isa` that [`has_wide2`]; bounds
/// as [`filter`].
#[inline]
pub(super) unsafe fn filter2(
    isa: Isa,
    s: usize,
    src: *const f32,
    offs: &[usize],
    grad: (&[f32], &[f32]),
    acc: (&mut [f32], &mut [f32]),
) {
    match (isa, s == 1) {
        (Isa::Avx512, true) => filter2_512::<1>(src, offs, grad, acc),
        (Isa::Avx512, false) => filter2_512::<2>(src, offs, grad, acc),
        #[cfg(test)]
        (Isa::Avx2PairAs512, true) => filter2_pair::<1>(src, offs, grad, acc),
        #[cfg(test)]
        (Isa::Avx2PairAs512, false) => filter2_pair::<2>(src, offs, grad, acc),
        _ => unreachable!("filter2 with {isa:?}"),
    }
}

/// [`filter_tile`] on AVX2 register pairs.
#[target_feature(enable = "avx2,fma")]
unsafe fn filter_pair<const S: usize, const T: usize>(
    src: *const f32,
    offs: &[usize],
    grad: &[f32],
    acc: &mut [f32],
) {
    filter_tile::<Avx2Pair, S, T>(src, offs, grad, acc)
}

/// [`filter_tile`] on AVX-512 registers.
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn filter_512<const S: usize>(
    src: *const f32,
    offs: &[usize],
    grad: &[f32],
    acc: &mut [f32],
) {
    filter_tile::<Avx512, S, TAPS_512>(src, offs, grad, acc)
}

/// One channel-vector tile of `isa.px()` pixels at stride `s` (1, else 2): `acc [px][16] +=
/// Σ_taps w[tap] · src[off + s·j]`. The caller has checked `isa.supported()` and that every
/// load stays inside the padded rows.
#[inline]
pub(super) unsafe fn wide(
    isa: Isa,
    s: usize,
    src: *const f32,
    offs: &[usize],
    w: &[f32],
    acc: *mut f32,
) {
    match (isa, s == 1) {
        (Isa::Avx2, true) => avx2::wide_tile::<1>(src, offs, w, acc),
        (Isa::Avx2, false) => avx2::wide_tile::<2>(src, offs, w, acc),
        (Isa::Avx2Pair16, true) => wide_pair::<1, PX>(src, offs, w, acc),
        (Isa::Avx2Pair16, false) => wide_pair::<2, PX>(src, offs, w, acc),
        (Isa::Avx512, true) => wide_512::<1>(src, offs, w, acc),
        (Isa::Avx512, false) => wide_512::<2>(src, offs, w, acc),
        #[cfg(test)]
        (Isa::Avx2PairAs512, true) => wide_pair::<1, PX_512>(src, offs, w, acc),
        #[cfg(test)]
        (Isa::Avx2PairAs512, false) => wide_pair::<2, PX_512>(src, offs, w, acc),
    }
}

/// One weight-gradient tile of `isa.filter_taps()` taps at stride `s` (1, else 2), as
/// [`wide`]: the caller has checked the ISA and the bounds.
#[inline]
pub(super) unsafe fn filter(
    isa: Isa,
    s: usize,
    src: *const f32,
    offs: &[usize],
    grad: &[f32],
    acc: &mut [f32],
) {
    const TW: usize = super::filter::TAPS_W;
    match (isa, s == 1) {
        (Isa::Avx2, true) => avx2::filter_wide_tile::<1>(src, offs, grad, acc),
        (Isa::Avx2, false) => avx2::filter_wide_tile::<2>(src, offs, grad, acc),
        (Isa::Avx2Pair16, true) => filter_pair::<1, TW>(src, offs, grad, acc),
        (Isa::Avx2Pair16, false) => filter_pair::<2, TW>(src, offs, grad, acc),
        (Isa::Avx512, true) => filter_512::<1>(src, offs, grad, acc),
        (Isa::Avx512, false) => filter_512::<2>(src, offs, grad, acc),
        #[cfg(test)]
        (Isa::Avx2PairAs512, true) => filter_pair::<1, TAPS_512>(src, offs, grad, acc),
        #[cfg(test)]
        (Isa::Avx2PairAs512, false) => filter_pair::<2, TAPS_512>(src, offs, grad, acc),
    }
}
