//! Portable kernel bodies compiled for more than one vector width: [`by_width!`] wraps an
//! `#[inline(always)]` body in copies built for AVX-512F and AVX2 beside the baseline (SSE2 on
//! x86-64), and [`Width::detect`] picks the widest this CPU runs. The copies run the same scalar
//! operations in the same order (Rust never contracts `a * b + c` into a fused multiply-add), so
//! every width gives the same bits; only the vectors, and inlined instructions such as `floor`
//! (a library call in the baseline build), differ.

/// The vector width a row body is compiled for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Width {
    /// The build's baseline (SSE2 on x86-64).
    Base,
    /// AVX2 (256-bit).
    Avx2,
    /// AVX-512F (512-bit).
    Avx512,
}

impl Width {
    /// The widest this CPU runs.
    pub(crate) fn detect() -> Width {
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx512f") {
                return Width::Avx512;
            }
            if is_x86_feature_detected!("avx2") {
                return Width::Avx2;
            }
        }
        Width::Base
    }
}

/// Every width this CPU runs, the baseline first (tests compare each against it).
#[cfg(test)]
pub(crate) fn available() -> Vec<Width> {
    let best = Width::detect();
    let mut v = vec![Width::Base];
    if best != Width::Base {
        v.push(Width::Avx2);
    }
    if best == Width::Avx512 {
        v.push(Width::Avx512);
    }
    if v.len() < 3 {
        eprintln!("widths {v:?} only: the others are not on this CPU");
    }
    v
}

/// Defines `$name(width, args…)`, which runs `$body(args…)` compiled for `width` (the body
/// is `#[inline(always)]`, so each wrapper gets its own copy under its target features).
macro_rules! by_width {
    ($name:ident, $body:ident, <T: $bound:path>, ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
        // The body's arguments plus the width: as many as the body takes.
        #[allow(clippy::too_many_arguments)]
        fn $name<T: $bound>(width: $crate::width::Width, $($arg: $ty),*) -> $ret {
            use $crate::width::Width;
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn wide512<T: $bound>($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2")]
                fn wide256<T: $bound>($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                match width {
                    // SAFETY: `Width::detect` found the feature on this CPU.
                    Width::Avx512 => return unsafe { wide512($($arg),*) },
                    // SAFETY: as above.
                    Width::Avx2 => return unsafe { wide256($($arg),*) },
                    Width::Base => {}
                }
            }
            let _ = width;
            $body($($arg),*)
        }
    };
    // A body without a type parameter (the Winograd transforms, f32 only).
    ($name:ident, $body:ident, ($($arg:ident: $ty:ty),*) -> $ret:ty) => {
        #[allow(clippy::too_many_arguments)]
        fn $name(width: $crate::width::Width, $($arg: $ty),*) -> $ret {
            use $crate::width::Width;
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn wide512($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2")]
                fn wide256($($arg: $ty),*) -> $ret {
                    $body($($arg),*)
                }
                match width {
                    // SAFETY: the caller's width is one this CPU runs.
                    Width::Avx512 => return unsafe { wide512($($arg),*) },
                    // SAFETY: as above.
                    Width::Avx2 => return unsafe { wide256($($arg),*) },
                    Width::Base => {}
                }
            }
            let _ = width;
            $body($($arg),*)
        }
    };
}

pub(crate) use by_width;
