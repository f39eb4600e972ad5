//! Pose network with the explainability-mask decoder, docs/protocols.md §4.
//! Implements eq. (2), the ×0.01 scale of the increment of docs/protocols.md.

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::layers::{
    check_width_mult, scaled_channels, Activation, ActivityLog, Conv2d, Conv2dConfig,
    ConvTranspose2d, ConvTranspose2dConfig, LayerActivity,
};
use vo_kernels::tensor_ops as ops;

/// Encoder convs: (kernel, channels), all stride 2.
const ENCODER: [(usize, usize); 7] = [
    (7, 16),
    (5, 32),
    (3, 64),
    (3, 128),
    (3, 256),
    (3, 256),
    (3, 256),
];
/// Mask decoder deconv channels, `deconv5` (from the 5th conv) down to `deconv1`.
const MASK_DECODER: [usize; 5] = [256, 128, 64, 32, 16];
/// Mask heads on the decoder's levels 4 … 1 (scales 1/8 … 1).
const MASK_HEADS: usize = 4;
/// The pose head output is scaled by this (SfMLearner), so initial motions are small.
const POSE_SCALE: f64 = 0.01;

/// Size of a pose network.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseNetConfig {
    /// Frames per snippet N (target + N−1 sources), 3 or 5 in the paper.
    pub num_frames: usize,
    /// Multiplies every channel count (1.0 = the published network).
    pub width_mult: f64,
    /// Whether the explainability-mask decoder exists.
    pub mask: bool,
    /// Nonlinearity after every hidden conv and deconv (docs/protocols.md §4: ReLU).
    #[serde(default)]
    pub activation: Activation,
}

impl Default for PoseNetConfig {
    fn default() -> Self {
        PoseNetConfig {
            num_frames: 3,
            width_mult: 1.0,
            mask: true,
            activation: Activation::Relu,
        }
    }
}

/// Output of one pose-network pass.
#[derive(Debug, Clone)]
pub struct PoseOutput {
    /// 6-vectors `(tx, ty, tz, rx, ry, rz)` of `T_{t→s}` per source, `[B, N−1, 6]`.
    pub pose_tgt_to_src: Tensor,
    /// Explainability masks in (0, 1), finest first (scales 1, 1/2, 1/4, 1/8), each
    /// `[B, N−1, h_s, w_s]`; `None` unless requested.
    pub masks: Option<Vec<Tensor>>,
}

/// The mask decoder: deconvs `deconv{5..1}` and sigmoid heads `pred{4..1}`.
#[derive(Debug, Clone)]
struct MaskDecoder {
    /// Coarsest level first; heads on the finest [`MASK_HEADS`].
    levels: Vec<MaskLevel>,
}

/// One mask decoder level: `deconv{number}` and, on the finest levels, `pred{number}`.
#[derive(Debug, Clone)]
struct MaskLevel {
    number: usize,
    deconv: ConvTranspose2d,
    head: Option<Conv2d>,
}

impl MaskDecoder {
    /// Builds the decoder under `vb` (the `mask` prefix), reading encoder conv 5 (`enc_ch[4]`).
    fn new(vb: VarBuilder, enc_ch: &[usize], n_src: usize, cfg: &PoseNetConfig) -> Result<Self> {
        let ch = |c| scaled_channels(c, cfg.width_mult);
        let mut levels = Vec::with_capacity(MASK_DECODER.len());
        let mut c_in = enc_ch[MASK_DECODER.len() - 1];
        for (i, &c) in MASK_DECODER.iter().enumerate() {
            let level = MASK_DECODER.len() - i;
            let c = ch(c);
            let deconv_cfg = ConvTranspose2dConfig::new(c_in, c, 4)
                .stride(2)
                .padding(1)
                .activation(cfg.activation);
            let deconv = ConvTranspose2d::new(&deconv_cfg, vb.pp(format!("deconv{level}")))?;
            let head = (level <= MASK_HEADS)
                .then(|| {
                    let head_cfg = Conv2dConfig::new(c, n_src, 3);
                    Conv2d::new(&head_cfg, vb.pp(format!("pred{level}")))
                })
                .transpose()?;
            levels.push(MaskLevel {
                number: level,
                deconv,
                head,
            });
            c_in = c;
        }
        Ok(MaskDecoder { levels })
    }

    /// Masks in (0, 1), finest first, from the encoder outputs `enc` of a `[B,3,H,W]` snippet.
    fn forward(&self, enc: &[Tensor], image_hw: (usize, usize)) -> Result<Vec<Tensor>> {
        let mut masks = Vec::with_capacity(MASK_HEADS);
        let mut x = enc[self.levels.len() - 1].clone();
        for level in &self.levels {
            let n = level.number;
            // deconvN lands at encoder level N−1 (the input itself for N = 1).
            let (th, tw) = if n > 1 {
                (enc[n - 2].dim(2)?, enc[n - 2].dim(3)?)
            } else {
                image_hw
            };
            x = ops::crop_to(&level.deconv.forward(&x)?, th, tw)?;
            if let Some(head) = &level.head {
                masks.push(candle_nn::ops::sigmoid(&head.forward(&x)?)?);
            }
        }
        masks.reverse();
        Ok(masks)
    }
}

/// PoseNet: weights `conv{1..7}`, `pred` (1×1 head) and `mask.deconv{5..1}`, `mask.pred{4..1}`.
#[derive(Debug, Clone)]
pub struct PoseNet {
    convs: Vec<Conv2d>,
    pred: Conv2d,
    mask: Option<MaskDecoder>,
    num_frames: usize,
}

impl PoseNet {
    /// Builds the network under `vb` (Xavier-uniform weights, zero biases for new variables).
    pub fn new(cfg: &PoseNetConfig, vb: VarBuilder) -> Result<Self> {
        check_width_mult(cfg.width_mult)?;
        if cfg.num_frames < 2 {
            return Err(ModelError::Config(format!(
                "PoseNet num_frames must be at least 2, got {}",
                cfg.num_frames
            )));
        }
        let n_src = cfg.num_frames - 1;
        let ch = |c| scaled_channels(c, cfg.width_mult);
        let mut convs = Vec::with_capacity(ENCODER.len());
        let mut enc_ch = Vec::with_capacity(ENCODER.len());
        let mut c_in = 3 * cfg.num_frames;
        for (i, &(k, c)) in ENCODER.iter().enumerate() {
            let c = ch(c);
            let conv_cfg = Conv2dConfig::new(c_in, c, k)
                .stride(2)
                .activation(cfg.activation);
            convs.push(Conv2d::new(&conv_cfg, vb.pp(format!("conv{}", i + 1)))?);
            enc_ch.push(c);
            c_in = c;
        }
        let pred = Conv2d::new(&Conv2dConfig::new(c_in, 6 * n_src, 1), vb.pp("pred"))?;
        let mask = cfg
            .mask
            .then(|| MaskDecoder::new(vb.pp("mask"), &enc_ch, n_src, cfg))
            .transpose()?;
        Ok(PoseNet {
            convs,
            pred,
            mask,
            num_frames: cfg.num_frames,
        })
    }

    /// Frames per snippet this network was built for.
    pub fn num_frames(&self) -> usize {
        self.num_frames
    }

    /// Whether the mask decoder exists.
    pub fn has_mask(&self) -> bool {
        self.mask.is_some()
    }

    /// `T_{t→s}` 6-vectors for every source (and the masks when `with_mask`).
    ///
    /// `target [B,3,H,W]`, `sources`: N−1 tensors of the same shape, in temporal order.
    pub fn forward(
        &self,
        target: &Tensor,
        sources: &[Tensor],
        with_mask: bool,
    ) -> Result<PoseOutput> {
        let (b, h, w) = self.check_inputs(target, sources)?;
        let mask = match (&self.mask, with_mask) {
            (Some(dec), true) => Some(dec),
            (None, true) => {
                return Err(ModelError::Input(
                    "masks requested from a PoseNet built without the mask decoder".into(),
                ))
            }
            (_, false) => None,
        };
        let enc = self.encode(target, sources, &mut ActivityLog::off())?;
        let deepest = enc
            .last()
            .ok_or_else(|| ModelError::Config("PoseNet has no encoder convs".into()))?;
        let pose_tgt_to_src = self
            .pred
            .forward(deepest)?
            .mean((2, 3))?
            .affine(POSE_SCALE, 0.0)?
            .reshape((b, self.num_frames - 1, 6))?;
        let masks = mask.map(|dec| dec.forward(&enc, (h, w))).transpose()?;
        Ok(PoseOutput {
            pose_tgt_to_src,
            masks,
        })
    }

    /// Forward-only inference (issue 24): the `T_{t→s}` 6-vectors `[B, N−1, 6]` alone. The mask
    /// decoder does not run, the weights are detached (nothing is kept for a backward) and each
    /// encoder activation is freed as soon as the next conv has read it; equal to
    /// `forward(target, sources, false).pose_tgt_to_src`.
    pub fn infer_poses(&self, target: &Tensor, sources: &[Tensor]) -> Result<Tensor> {
        let (b, _, _) = self.check_inputs(target, sources)?;
        let mut frames = Vec::with_capacity(sources.len() + 1);
        frames.push(target.clone());
        frames.extend(sources.iter().cloned());
        let mut feat = Tensor::cat(&frames, 1)?;
        drop(frames);
        for conv in &self.convs {
            feat = conv.infer(&feat)?;
        }
        Ok(self
            .pred
            .infer(&feat)?
            .mean((2, 3))?
            .affine(POSE_SCALE, 0.0)?
            .reshape((b, self.num_frames - 1, 6))?)
    }

    /// Checks the snippet's frame count and shapes; returns the target's `(B, H, W)`.
    fn check_inputs(&self, target: &Tensor, sources: &[Tensor]) -> Result<(usize, usize, usize)> {
        let n_src = self.num_frames - 1;
        if sources.len() != n_src {
            return Err(ModelError::Input(format!(
                "PoseNet built for {} frames expects {n_src} sources, got {}",
                self.num_frames,
                sources.len()
            )));
        }
        let (b, c, h, w) = target.dims4().map_err(|_| {
            ModelError::Input(format!(
                "PoseNet expects [B, 3, H, W] frames, got target {:?}",
                target.dims()
            ))
        })?;
        if c != 3 {
            return Err(ModelError::Input(format!(
                "PoseNet expects 3-channel frames, got {c}"
            )));
        }
        for (i, s) in sources.iter().enumerate() {
            if s.dims() != target.dims() {
                return Err(ModelError::Input(format!(
                    "PoseNet source {i} has shape {:?}, the target {:?}",
                    s.dims(),
                    target.dims()
                )));
            }
        }
        Ok((b, h, w))
    }

    /// Every encoder conv's output on the stacked snippet (target first), finest first.
    fn encode(
        &self,
        target: &Tensor,
        sources: &[Tensor],
        log: &mut ActivityLog,
    ) -> Result<Vec<Tensor>> {
        let mut frames = Vec::with_capacity(sources.len() + 1);
        frames.push(target.clone());
        frames.extend(sources.iter().cloned());
        let mut feat = Tensor::cat(&frames, 1)?;
        let mut enc = Vec::with_capacity(self.convs.len());
        for (i, conv) in self.convs.iter().enumerate() {
            feat = conv.forward(&feat)?;
            log.record(|| format!("conv{}", i + 1), &feat)?;
            enc.push(feat.clone());
        }
        Ok(enc)
    }
}

impl PoseNet {
    /// Runs the encoder on `target` and `sources` and counts, per conv, the channels that were
    /// never positive (dead under ReLU), as [`crate::dispnet::DispNet::relu_activity`] does.
    pub fn relu_activity(&self, target: &Tensor, sources: &[Tensor]) -> Result<Vec<LayerActivity>> {
        let mut out = Vec::with_capacity(self.convs.len());
        self.encode(target, sources, &mut ActivityLog::counting(&mut out))?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::{seeded_var_builder, trainable_param_count};
    use candle_core::{DType, Device};
    use candle_nn::VarMap;
    use vo_kernels::testutil::{rand_tensor, values};

    fn count(mask: bool) -> usize {
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu);
        let cfg = PoseNetConfig {
            num_frames: 3,
            width_mult: 1.0,
            mask,
            ..Default::default()
        };
        PoseNet::new(&cfg, vb.pp("pose")).unwrap();
        let n = trainable_param_count(&vm);
        let d = vm.data().lock().unwrap();
        assert!(d.contains_key("pose.conv1.weight"));
        assert!(d.contains_key("pose.pred.bias"));
        assert_eq!(d.contains_key("pose.mask.deconv5.weight"), mask);
        assert_eq!(d.contains_key("pose.mask.pred1.weight"), mask);
        n
    }

    #[test]
    fn full_width_parameter_counts() {
        assert_eq!(count(false), 1_590_668);
        assert_eq!(count(true), 3_340_388);
    }

    fn small(num_frames: usize, mask: bool, seed: u64) -> (VarMap, PoseNet) {
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, seed, DType::F32, &Device::Cpu);
        let cfg = PoseNetConfig {
            num_frames,
            width_mult: 0.125,
            mask,
            ..Default::default()
        };
        let net = PoseNet::new(&cfg, vb).unwrap();
        (vm, net)
    }

    fn frames(n: usize, h: usize, w: usize) -> Vec<Tensor> {
        (0..n)
            .map(|i| {
                rand_tensor(&[2, 3, h, w], 10 + i as u64, &Device::Cpu)
                    .to_dtype(DType::F32)
                    .unwrap()
            })
            .collect()
    }

    #[test]
    fn forward_shapes_with_masks() {
        for &(n, h, w) in &[(3usize, 32usize, 104usize), (5, 37, 51)] {
            let (_, net) = small(n, true, 1);
            let f = frames(n, h, w);
            let out = net.forward(&f[0], &f[1..], true).unwrap();
            assert_eq!(out.pose_tgt_to_src.dims(), &[2, n - 1, 6]);
            let masks = out.masks.unwrap();
            assert_eq!(masks.len(), 4);
            let (mut eh, mut ew) = (h, w);
            for m in &masks {
                assert_eq!(m.dims(), &[2, n - 1, eh, ew]);
                assert!(values(m).iter().all(|&v| v > 0.0 && v < 1.0));
                eh = eh.div_ceil(2);
                ew = ew.div_ceil(2);
            }
            let out = net.forward(&f[0], &f[1..], false).unwrap();
            assert!(out.masks.is_none());
        }
    }

    #[test]
    fn same_seed_same_output_and_small_poses() {
        let f = frames(3, 16, 32);
        let (_, a) = small(3, false, 9);
        let (_, b) = small(3, false, 9);
        let (_, c) = small(3, false, 10);
        let pa = values(&a.forward(&f[0], &f[1..], false).unwrap().pose_tgt_to_src);
        let pb = values(&b.forward(&f[0], &f[1..], false).unwrap().pose_tgt_to_src);
        let pc = values(&c.forward(&f[0], &f[1..], false).unwrap().pose_tgt_to_src);
        assert_eq!(pa, pb);
        assert_ne!(pa, pc);
        // ×0.01 scaling: untrained motions are small but not zero.
        assert!(pa.iter().all(|v| v.abs() < 0.05) && pa.iter().any(|v| *v != 0.0));
    }

    #[test]
    fn bad_inputs_error() {
        let (_, net) = small(3, false, 1);
        let f = frames(3, 16, 32);
        let e = net.forward(&f[0], &f[1..2], false).unwrap_err().to_string();
        assert!(e.contains("expects 2 sources, got 1"), "{e}");
        let e = net.forward(&f[0], &f[1..], true).unwrap_err().to_string();
        assert!(e.contains("without the mask decoder"), "{e}");
        let other = frames(1, 16, 30).remove(0);
        let e = net
            .forward(&f[0], &[f[1].clone(), other], false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("source 1 has shape"), "{e}");
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu);
        let cfg = PoseNetConfig {
            num_frames: 1,
            width_mult: 1.0,
            mask: false,
            activation: Activation::Relu,
        };
        let e = PoseNet::new(&cfg, vb).unwrap_err().to_string();
        assert!(e.contains("num_frames must be at least 2"), "{e}");
    }

    #[test]
    fn elu_keeps_the_weight_names_and_old_configs_load_as_relu() {
        let build = |activation| {
            let vm = VarMap::new();
            let vb = seeded_var_builder(&vm, 4, DType::F32, &Device::Cpu);
            let cfg = PoseNetConfig {
                width_mult: 0.125,
                activation,
                ..Default::default()
            };
            let net = PoseNet::new(&cfg, vb).unwrap();
            let mut names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
            names.sort();
            (net, names)
        };
        let ((relu, a), (elu, b)) = (build(Activation::Relu), build(Activation::Elu));
        assert_eq!(a, b);
        let x = |s| {
            rand_tensor(&[1, 3, 32, 64], s, &Device::Cpu)
                .to_dtype(DType::F32)
                .unwrap()
        };
        let (t, s) = (x(1), [x(2), x(3)]);
        let p = values(&relu.forward(&t, &s, true).unwrap().pose_tgt_to_src);
        let q = values(&elu.forward(&t, &s, true).unwrap().pose_tgt_to_src);
        assert!(p.iter().zip(&q).any(|(u, v)| (u - v).abs() > 1e-9), "{p:?}");
        let old: PoseNetConfig =
            serde_json::from_str(r#"{"num_frames":3,"width_mult":0.5,"mask":true}"#).unwrap();
        assert_eq!(old.activation, Activation::Relu);
        // Under ELU no channel is exactly dead; activity still reports every conv.
        assert_eq!(elu.relu_activity(&t, &s).unwrap().len(), 7);
    }
}
