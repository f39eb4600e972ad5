//! Which device a command runs its networks on (`--device cpu|cuda|cuda:N`, issue 23 "One GPU"):
//! the [`DeviceSpec`] every command parses, records in `config.json` and its reports, and opens.
//!
//! The default is the CPU, and nothing here ever picks a GPU on its own: a run on a GPU is one
//! that asked for it. A build without the `cuda` feature parses and records every spec but
//! opens only the CPU, and says how to rebuild. The GPU paths of [`DeviceSpec::open`] and
//! [`describe`] are compiled only with `--features cuda` and cannot be run on this project's
//! machine (no GPU); the CPU build tests everything else.

use std::fmt;
use std::str::FromStr;

use candle_core::{Device, DeviceLocation};

/// A device as the user names it: `cpu`, `cuda` (= `cuda:0`) or `cuda:N`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum DeviceSpec {
    /// The host CPU (vo's own kernels).
    #[default]
    Cpu,
    /// The NVIDIA GPU of this ordinal (CUDA's numbering, as `nvidia-smi` lists them).
    Cuda(usize),
}

/// Why a device name does not parse or a device cannot be opened.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeviceError {
    /// Not `cpu`, `cuda` or `cuda:N`.
    #[error("unknown device '{0}' (expected cpu, cuda or cuda:N, N the GPU's number 0, 1, …)")]
    Unknown(String),
    /// `cuda:` followed by something other than a GPU number.
    #[error("device '{text}': '{ordinal}' is not a GPU number (expected cuda:N, N = 0, 1, …)")]
    BadOrdinal {
        /// The whole name as given.
        text: String,
        /// What followed `cuda:`.
        ordinal: String,
    },
    /// A GPU was asked for, and this binary has no CUDA support compiled in.
    #[error(
        "{spec}: this vo was built without CUDA: rebuild with `cargo build --release --features \
         cuda` (see scripts/cuda-env.sh)"
    )]
    NotBuiltWithCuda {
        /// The device that was asked for.
        spec: DeviceSpec,
    },
    /// The ordinal is past the GPUs the driver sees.
    #[error("{spec}: no such GPU (this machine has {count})")]
    NoSuchGpu {
        /// The device that was asked for.
        spec: DeviceSpec,
        /// How many GPUs the driver reports.
        count: usize,
    },
    /// The driver or the runtime refused (no driver, out of memory, …).
    #[error("{spec}: cannot open the GPU: {msg}")]
    Open {
        /// The device that was asked for.
        spec: DeviceSpec,
        /// The driver's or candle's message.
        msg: String,
    },
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceSpec::Cpu => f.write_str("cpu"),
            DeviceSpec::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl FromStr for DeviceSpec {
    type Err = DeviceError;

    fn from_str(text: &str) -> Result<Self, DeviceError> {
        match text {
            "cpu" => return Ok(DeviceSpec::Cpu),
            "cuda" => return Ok(DeviceSpec::Cuda(0)),
            _ => {}
        }
        let Some(ordinal) = text.strip_prefix("cuda:") else {
            return Err(DeviceError::Unknown(text.to_string()));
        };
        // Digits only: `usize::from_str` would also take a leading `+`.
        let parsed = ordinal
            .bytes()
            .all(|b| b.is_ascii_digit())
            .then(|| ordinal.parse::<usize>().ok())
            .flatten();
        parsed.map(DeviceSpec::Cuda).ok_or(DeviceError::BadOrdinal {
            text: text.to_string(),
            ordinal: ordinal.to_string(),
        })
    }
}

impl serde::Serialize for DeviceSpec {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for DeviceSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let text = String::deserialize(d)?;
        text.parse().map_err(serde::de::Error::custom)
    }
}

impl DeviceSpec {
    /// The spec a device was opened from (its kind and ordinal).
    pub fn of(device: &Device) -> DeviceSpec {
        match device.location() {
            DeviceLocation::Cuda { gpu_id } => DeviceSpec::Cuda(gpu_id),
            // vo opens no Metal device; a caller's own counts as "not a GPU of ours".
            DeviceLocation::Cpu | DeviceLocation::Metal { .. } => DeviceSpec::Cpu,
        }
    }

    /// True for the CPU.
    pub fn is_cpu(self) -> bool {
        self == DeviceSpec::Cpu
    }

    /// Opens the device. Open it once per process and pass the [`Device`] down: candle treats
    /// two opens of one GPU as two devices whose tensors do not mix.
    pub fn open(self) -> Result<Device, DeviceError> {
        match self {
            DeviceSpec::Cpu => Ok(Device::Cpu),
            DeviceSpec::Cuda(ordinal) => open_cuda(self, ordinal),
        }
    }
}

/// Without the `cuda` feature there is no GPU to open.
#[cfg(not(feature = "cuda"))]
fn open_cuda(spec: DeviceSpec, _ordinal: usize) -> Result<Device, DeviceError> {
    Err(DeviceError::NotBuiltWithCuda { spec })
}

/// Counts the GPUs first, so a wrong ordinal names how many there are instead of the driver's
/// `CUDA_ERROR_INVALID_DEVICE`. Compiled only with `--features cuda`; not run here (no GPU).
#[cfg(feature = "cuda")]
fn open_cuda(spec: DeviceSpec, ordinal: usize) -> Result<Device, DeviceError> {
    use candle_core::cuda_backend::cudarc::driver::sys::CUresult;
    use candle_core::cuda_backend::cudarc::driver::CudaContext;
    let open_err = |msg: String| DeviceError::Open { spec, msg };
    // The driver's code by name, with what to check for the common ones: its own text (through
    // cuGetErrorString) is not always there, and the error's Display is a Debug dump.
    let driver_err = |e: candle_core::cuda_backend::cudarc::driver::DriverError| {
        open_err(match e.0 {
            CUresult::CUDA_ERROR_NO_DEVICE => {
                "the driver sees no CUDA device (CUDA_ERROR_NO_DEVICE; check nvidia-smi)".into()
            }
            code => format!("{code:?}"),
        })
    };
    let count = CudaContext::device_count().map_err(driver_err)?;
    let count = usize::try_from(count).unwrap_or(0);
    if ordinal >= count {
        return Err(DeviceError::NoSuchGpu { spec, count });
    }
    Device::new_cuda(ordinal).map_err(|e| open_err(e.to_string()))
}

/// The name reports record for `device`: `cpu`, `cuda:0`, and with the `cuda` feature the GPU's
/// own name after it (`cuda:0 (NVIDIA H100 80GB HBM3)`) when the driver tells it.
pub fn describe(device: &Device) -> String {
    let spec = DeviceSpec::of(device).to_string();
    match gpu_name(device) {
        Some(name) => format!("{spec} ({name})"),
        None => spec,
    }
}

/// The driver's name of a CUDA device (`cuda` feature only; not run here: no GPU).
#[cfg(feature = "cuda")]
fn gpu_name(device: &Device) -> Option<String> {
    match device {
        Device::Cuda(d) => d.cuda_stream().context().name().ok(),
        _ => None,
    }
}

/// Without the `cuda` feature no device has a GPU name.
#[cfg(not(feature = "cuda"))]
fn gpu_name(_device: &Device) -> Option<String> {
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_display_and_round_trip_through_serde() {
        for (text, spec, shown) in [
            ("cpu", DeviceSpec::Cpu, "cpu"),
            ("cuda", DeviceSpec::Cuda(0), "cuda:0"),
            ("cuda:0", DeviceSpec::Cuda(0), "cuda:0"),
            ("cuda:3", DeviceSpec::Cuda(3), "cuda:3"),
            ("cuda:12", DeviceSpec::Cuda(12), "cuda:12"),
        ] {
            assert_eq!(text.parse::<DeviceSpec>(), Ok(spec), "{text}");
            assert_eq!(spec.to_string(), shown);
            assert_eq!(shown.parse::<DeviceSpec>(), Ok(spec));
            let json = serde_json::to_string(&spec).unwrap();
            assert_eq!(json, format!("\"{shown}\""));
            assert_eq!(serde_json::from_str::<DeviceSpec>(&json).unwrap(), spec);
        }
        assert_eq!(DeviceSpec::default(), DeviceSpec::Cpu);
        assert!(DeviceSpec::Cpu.is_cpu() && !DeviceSpec::Cuda(0).is_cpu());
    }

    #[test]
    fn bad_names_say_what_is_expected() {
        let msg = |t: &str| t.parse::<DeviceSpec>().unwrap_err().to_string();
        assert_eq!(
            msg("gpu"),
            "unknown device 'gpu' (expected cpu, cuda or cuda:N, N the GPU's number 0, 1, …)"
        );
        for t in ["", "CPU", "cuda0", "metal", " cpu"] {
            assert!(msg(t).starts_with(&format!("unknown device '{t}'")), "{t}");
        }
        assert_eq!(
            msg("cuda:x"),
            "device 'cuda:x': 'x' is not a GPU number (expected cuda:N, N = 0, 1, …)"
        );
        assert_eq!(
            msg("cuda:-1"),
            "device 'cuda:-1': '-1' is not a GPU number (expected cuda:N, N = 0, 1, …)"
        );
        for (t, ord) in [
            ("cuda:", ""),
            ("cuda:+1", "+1"),
            ("cuda:1.5", "1.5"),
            ("cuda:0 ", "0 "),
        ] {
            assert_eq!(
                t.parse::<DeviceSpec>(),
                Err(DeviceError::BadOrdinal {
                    text: t.into(),
                    ordinal: ord.into()
                })
            );
        }
        let huge = "cuda:99999999999999999999999";
        assert!(msg(huge).contains("is not a GPU number"), "{}", msg(huge));
        // In a file, the message names the field's value.
        let e = serde_json::from_str::<DeviceSpec>("\"gpu\"").unwrap_err();
        assert!(e.to_string().contains("unknown device 'gpu'"), "{e}");
        assert!(serde_json::from_str::<DeviceSpec>("0").is_err());
    }

    #[test]
    fn the_cpu_opens_and_is_described_as_cpu() {
        let dev = DeviceSpec::Cpu.open().unwrap();
        assert!(dev.is_cpu());
        assert_eq!(DeviceSpec::of(&dev), DeviceSpec::Cpu);
        assert_eq!(describe(&dev), "cpu");
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn without_the_cuda_feature_a_gpu_is_refused_with_the_rebuild_command() {
        for spec in [DeviceSpec::Cuda(0), DeviceSpec::Cuda(3)] {
            let e = spec.open().unwrap_err();
            assert_eq!(e, DeviceError::NotBuiltWithCuda { spec });
            assert_eq!(
                e.to_string(),
                format!(
                    "{spec}: this vo was built without CUDA: rebuild with `cargo build \
                     --release --features cuda` (see scripts/cuda-env.sh)"
                )
            );
        }
    }

    #[test]
    fn open_errors_name_the_device() {
        let spec = DeviceSpec::Cuda(3);
        assert_eq!(
            DeviceError::NoSuchGpu { spec, count: 1 }.to_string(),
            "cuda:3: no such GPU (this machine has 1)"
        );
        let e = DeviceError::Open {
            spec,
            msg: "CUDA_ERROR_NO_DEVICE".into(),
        };
        assert_eq!(
            e.to_string(),
            "cuda:3: cannot open the GPU: CUDA_ERROR_NO_DEVICE"
        );
    }
}
