//! A memory estimate of the networks' activations at an input size, checked before anything is
//! allocated (issue 21: `vo infer --height 40000 --width 40000` is an error naming the estimate
//! and the limit, not an abort); docs/protocols.md §4 gives the layers it counts.

use crate::dispnet::{DECODER, ENCODER};
use crate::error::{ModelError, Result};

/// The longest input side vo accepts, whatever the memory: 16× KITTI's 1242 pixels is far past
/// any camera this method is meant for, and keeps `h·w·channels` far from overflow.
pub const MAX_INPUT_SIDE: usize = 16_384;

/// Bytes per stored activation (float32).
const BYTES_PER_FLOAT: f64 = 4.0;

/// Each convolution keeps its output and its activation's output.
const TENSORS_PER_CONV: f64 = 2.0;

/// Training keeps every activation for the backward pass plus its gradient and the warps of the
/// loss: about three times the forward's memory (a coarse factor, on the safe side).
const TRAINING_FACTOR: f64 = 3.0;

/// Float32 activations per input pixel of the depth network (DispNet layout, `width_mult` 1):
/// encoder stage i holds two convolutions at 1/2^i resolution, decoder level l an up-convolution,
/// its concatenation with the skip (about two layers' worth) and an i-convolution at 1/2^(l−1).
fn depth_floats_per_pixel(width_mult: f64) -> f64 {
    let enc: f64 = ENCODER
        .iter()
        .enumerate()
        .map(|(i, &(_, c))| 2.0 * c as f64 / 4f64.powi(i as i32 + 1))
        .sum();
    let dec: f64 = DECODER
        .iter()
        .enumerate()
        .map(|(k, &c)| 4.0 * c as f64 / 4f64.powi(6 - k as i32))
        .sum();
    TENSORS_PER_CONV * (enc + dec) * width_mult.max(0.0)
}

/// The estimate of one forward (or training step) at an input size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MemoryEstimate {
    /// Estimated bytes of activations.
    pub bytes: f64,
}

impl MemoryEstimate {
    /// Inference of `images` frames at `height`×`width` through the depth network and the pose
    /// network (counted as a second depth network: its encoder is of the same size, its
    /// decoders smaller).
    pub fn inference(height: usize, width: usize, images: usize, width_mult: f64) -> Self {
        let pixels = height as f64 * width as f64 * images.max(1) as f64;
        MemoryEstimate {
            bytes: 2.0 * depth_floats_per_pixel(width_mult) * pixels * BYTES_PER_FLOAT,
        }
    }

    /// A training step on `snippets` snippets of `frames` frames.
    pub fn training(
        height: usize,
        width: usize,
        snippets: usize,
        frames: usize,
        width_mult: f64,
    ) -> Self {
        let fwd = Self::inference(height, width, snippets.max(1) * frames.max(1), width_mult);
        MemoryEstimate {
            bytes: fwd.bytes * TRAINING_FACTOR,
        }
    }

    /// Fails when a side exceeds [`MAX_INPUT_SIDE`] or the estimate exceeds `limit_bytes`,
    /// naming both numbers and how to change the limit.
    pub fn check(&self, height: usize, width: usize, limit_bytes: u64) -> Result<()> {
        if height > MAX_INPUT_SIDE || width > MAX_INPUT_SIDE {
            return Err(ModelError::InputTooLarge(format!(
                "a {height}×{width} input is larger than vo takes ({MAX_INPUT_SIDE} pixels a \
                 side at most; the networks' activations would need about {})",
                gib(self.bytes)
            )));
        }
        if self.bytes > limit_bytes as f64 {
            return Err(ModelError::InputTooLarge(format!(
                "a {height}×{width} input needs about {} of network activations, more than the \
                 limit of {} (this machine's memory; {MEMORY_LIMIT_ENV}=MiB sets another)",
                gib(self.bytes),
                gib(limit_bytes as f64)
            )));
        }
        Ok(())
    }
}

/// The environment variable that overrides [`memory_limit_bytes`], in MiB.
pub const MEMORY_LIMIT_ENV: &str = "VO_MEMORY_LIMIT_MB";

/// The memory an input may need: `VO_MEMORY_LIMIT_MB` when set, else the machine's physical
/// memory (`MemTotal` of /proc/meminfo), else 16 GiB.
pub fn memory_limit_bytes() -> u64 {
    if let Some(mb) = std::env::var(MEMORY_LIMIT_ENV)
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok())
    {
        return mb.saturating_mul(1 << 20);
    }
    std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| {
            let line = t.lines().find(|l| l.starts_with("MemTotal:"))?;
            let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
            Some(kib.saturating_mul(1024))
        })
        .unwrap_or(16 << 30)
}

fn gib(bytes: f64) -> String {
    format!("{:.1} GiB", bytes / f64::from(1u32 << 30))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_estimate_grows_with_the_pixels_and_is_plausible_at_kitti_size() {
        let kitti = MemoryEstimate::inference(128, 416, 1, 1.0).bytes;
        // ~316 floats a pixel: tens of MB for one 416×128 frame.
        assert!((20e6..200e6).contains(&kitti), "{kitti}");
        let double = MemoryEstimate::inference(256, 832, 1, 1.0).bytes;
        assert!((double / kitti - 4.0).abs() < 1e-9);
        assert!(MemoryEstimate::training(128, 416, 4, 3, 1.0).bytes > 12.0 * kitti);
    }

    #[test]
    fn a_huge_input_names_the_estimate_and_the_limit() {
        let e = MemoryEstimate::inference(4000, 4000, 1, 1.0);
        let msg = e.check(4000, 4000, 1 << 30).unwrap_err().to_string();
        assert!(
            msg.starts_with("input too large: a 4000×4000 input needs about "),
            "{msg}"
        );
        assert!(
            msg.contains("GiB of network activations, more than the limit of 1.0 GiB"),
            "{msg}"
        );
        assert!(msg.contains("VO_MEMORY_LIMIT_MB"), "{msg}");
        let huge = MemoryEstimate::inference(40000, 40000, 1, 1.0);
        let msg = huge.check(40000, 40000, u64::MAX).unwrap_err().to_string();
        assert!(msg.contains("16384 pixels a side at most"), "{msg}");
        assert!(MemoryEstimate::inference(128, 416, 1, 1.0)
            .check(128, 416, 1 << 30)
            .is_ok());
    }
}
