//! Sixteen f32 lanes, the channel block of the channel-vector tiles (issue 24): one AVX-512
//! register ([`Avx512`]) or a pair of AVX2 registers ([`Avx2Pair`]). The tiles in `tiles16` are
//! written once over [`Lanes16`], so the AVX-512 algorithm runs, and is tested, on AVX2 CPUs
//! through [`Avx2Pair`]; only the one-intrinsic methods of [`Avx512`] need an AVX-512 CPU.
//!
//! Every method is `#[inline(always)]` and carries no target feature of its own: it is only
//! called from the `#[target_feature]` entry points in `tiles16`, into which it inlines (a
//! method with its own feature attribute could not be forced inline).

use std::arch::x86_64::*;

/// Sixteen f32 lanes in registers. Every method is `unsafe`: it needs its CPU features (AVX2 +
/// FMA, or AVX-512F) and reads or writes 16 floats through a raw pointer.
pub(super) trait Lanes16: Copy {
    /// All lanes zero.
    unsafe fn zero() -> Self;
    /// `*p` in every lane.
    unsafe fn broadcast(p: *const f32) -> Self;
    /// `p[0..16]`, unaligned.
    unsafe fn load(p: *const f32) -> Self;
    /// Stores the lanes to `p[0..16]`, unaligned.
    unsafe fn store(self, p: *mut f32);
    /// `a · b + c` lane by lane, rounded once.
    unsafe fn fmadd(a: Self, b: Self, c: Self) -> Self;
}

/// Sixteen lanes as two AVX2 registers, lanes 0–7 then 8–15 (AVX2 + FMA).
#[derive(Clone, Copy)]
pub(super) struct Avx2Pair(__m256, __m256);

impl Lanes16 for Avx2Pair {
    #[inline(always)]
    unsafe fn zero() -> Self {
        Self(_mm256_setzero_ps(), _mm256_setzero_ps())
    }
    #[inline(always)]
    unsafe fn broadcast(p: *const f32) -> Self {
        let v = _mm256_broadcast_ss(&*p);
        Self(v, v)
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        Self(_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8)))
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        _mm256_storeu_ps(p, self.0);
        _mm256_storeu_ps(p.add(8), self.1);
    }
    #[inline(always)]
    unsafe fn fmadd(a: Self, b: Self, c: Self) -> Self {
        Self(
            _mm256_fmadd_ps(a.0, b.0, c.0),
            _mm256_fmadd_ps(a.1, b.1, c.1),
        )
    }
}

/// Sixteen lanes as one AVX-512 register (AVX-512F). Not run on the development machine
/// (AMD Zen 3, no AVX-512): its tests run where `is_x86_feature_detected!("avx512f")` holds.
#[derive(Clone, Copy)]
pub(super) struct Avx512(__m512);

impl Lanes16 for Avx512 {
    #[inline(always)]
    unsafe fn zero() -> Self {
        Self(_mm512_setzero_ps())
    }
    #[inline(always)]
    unsafe fn broadcast(p: *const f32) -> Self {
        Self(_mm512_set1_ps(*p))
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        Self(_mm512_loadu_ps(p))
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        _mm512_storeu_ps(p, self.0)
    }
    #[inline(always)]
    unsafe fn fmadd(a: Self, b: Self, c: Self) -> Self {
        Self(_mm512_fmadd_ps(a.0, b.0, c.0))
    }
}
