//! Which instruction set each kernel runs with on this CPU, and the CPU's name, for `vo bench`'s
//! JSON (issue 24: a timing means little without the vector width behind it).

/// The instruction set each kernel family uses here, as run-time detection chose it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KernelIsa {
    /// The direct convolution tiles (`conv::direct`) under the default policy: `avx512` (the
    /// channel-vector tiles and the pixel-vector rows' 32-pixel tiles on AVX-512F, the
    /// pixel-vector stride-2 adjoint AVX2), `avx2` (AVX2 + FMA)
    /// or `none` (every convolution then goes through im2col + gemm).
    pub conv_direct: &'static str,
    /// The gemm crate's matrix products (im2col convolutions, deep layers, candle's matmul):
    /// `avx512` (its x86-v4 kernels), `avx2`, or `scalar`.
    pub gemm: &'static str,
    /// The deep layers with few pixels (batch-1 inference, and a batch's convs of at most 64
    /// pixels an image): `avx512` when the weight-streaming products (`conv::direct` `thin`
    /// and `stream`) take them, else `gemm`.
    pub conv_deep_batch1: &'static str,
    /// The 3×3 stride-1 convs of the 8×26 and 16×52 layers (forward and input gradient):
    /// `avx512` when Winograd's F(2×2, 3×3) takes them (`conv::direct::winograd`, on the
    /// weight-streaming tiles), else `none` (the direct kernels and gemm).
    pub conv_winograd: &'static str,
    /// The bodies compiled per vector width (the 1–4-channel heads, the bilinear sampler, the
    /// photometric loss): `avx512`, `avx2` or `baseline` (SSE2).
    pub by_width: &'static str,
}

/// The kernels' instruction sets on this CPU.
pub fn kernel_isa() -> KernelIsa {
    KernelIsa {
        conv_direct: conv_direct_isa(),
        gemm: gemm_isa(),
        conv_deep_batch1: if crate::conv::deep_streams() {
            "avx512"
        } else {
            "gemm"
        },
        // The same tiles, and the same policy default, as the weight-streaming products.
        conv_winograd: if crate::conv::deep_streams() && crate::conv::ConvPolicy::DEFAULT.winograd {
            "avx512"
        } else {
            "none"
        },
        by_width: match crate::width::Width::detect() {
            crate::width::Width::Avx512 => "avx512",
            crate::width::Width::Avx2 => "avx2",
            crate::width::Width::Base => "baseline",
        },
    }
}

/// What [`crate::conv::DirectIsa::Auto`] runs on this CPU.
fn conv_direct_isa() -> &'static str {
    if !crate::conv::direct_available() {
        return "none";
    }
    // Auto always resolves (to AVX2 at worst).
    crate::conv::DirectIsa::Auto
        .effective()
        .map_or("avx2", crate::conv::DirectIsa::name)
}

/// What the gemm crate dispatches to (it is built with its `x86-v4` feature).
fn gemm_isa() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") {
            return "avx512";
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return "avx2";
        }
    }
    "scalar"
}

/// The CPU's model name (`/proc/cpuinfo`'s first `model name`), when the system says.
pub fn cpu_model() -> Option<String> {
    let text = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    model_name(&text)
}

/// The first `model name : …` value of a cpuinfo text.
fn model_name(cpuinfo: &str) -> Option<String> {
    cpuinfo.lines().find_map(|l| {
        let (key, value) = l.split_once(':')?;
        (key.trim() == "model name").then(|| value.trim().to_string())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reported_isa_is_what_the_cpu_detects() {
        let isa = kernel_isa();
        #[cfg(target_arch = "x86_64")]
        {
            let avx2 = is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
            let avx512 = avx2 && is_x86_feature_detected!("avx512f");
            assert_eq!(isa.conv_direct == "avx512", avx512);
            assert_eq!(isa.conv_direct == "avx2", avx2 && !avx512);
            assert_eq!(isa.conv_direct == "none", !avx2);
            assert_eq!(isa.gemm == "avx512", is_x86_feature_detected!("avx512f"));
            assert_eq!(isa.conv_deep_batch1 == "avx512", avx512);
            assert_eq!(isa.conv_winograd == "avx512", avx512);
            assert_eq!(
                isa.by_width == "avx512",
                is_x86_feature_detected!("avx512f")
            );
        }
        assert!(["avx512", "gemm"].contains(&isa.conv_deep_batch1));
        assert!(["avx512", "none"].contains(&isa.conv_winograd));
        assert!(["avx512", "avx2", "baseline"].contains(&isa.by_width));
        assert!(["avx512", "avx2", "scalar"].contains(&isa.gemm));
    }

    #[test]
    fn the_model_name_is_read_from_cpuinfo() {
        let text = "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\n\
                    processor\t: 1\nmodel name\t: AMD EPYC 7B13\n";
        assert_eq!(model_name(text).as_deref(), Some("AMD EPYC 7B13"));
        assert_eq!(model_name("processor : 0\n"), None);
    }
}
