//! ResNet50 depth network (GeoNet variant), docs/protocols.md §4.
//!
//! GeoNet's quirks are kept: the stride-2 bottleneck is the LAST unit of each block and every
//! unit has a 1×1 projection shortcut. Convs feeding a BatchNorm have no bias. The decoder is
//! the shared [`crate::disp_decoder`] (nearest upsampling, conv + BatchNorm).

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::depth::DepthOutput;
use crate::disp_decoder::{DispDecoder, DispDecoderConfig, EncoderFeatures, Upsampling};
use crate::error::{ModelError, Result};
use crate::layers::{check_width_mult, scaled_channels, Activation, ConvBn, ConvBnConfig};
use vo_kernels::tensor_ops as ops;

/// (bottleneck width, units) of the four blocks; each unit outputs 4× its width.
const BLOCKS: [(usize, usize); 4] = [(64, 3), (128, 4), (256, 6), (512, 3)];
/// Decoder channels of levels 6, 5, …, 1.
const DECODER: [usize; 6] = [512, 256, 128, 64, 32, 16];
/// `disp = DISP_SCALE · sigmoid + 0.01`.
const DISP_SCALE: f64 = 5.0;
/// Disparity heads on levels 4 … 1 (scales 1/8 … 1).
const DISP_HEADS: usize = 4;

/// Size of a ResNet50 depth network.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResNetDepthConfig {
    /// Multiplies every channel count (1.0 = the published network).
    pub width_mult: f64,
    /// Input image channels (3 for RGB).
    pub in_channels: usize,
    /// Initial bias of the disparity heads (docs/protocols.md §4: 0). Negative values start the
    /// sigmoid low, i.e. far depths, instead of near the maximum disparity.
    #[serde(default)]
    pub disp_bias_init: f64,
    /// No layer gets fewer channels than this (the built-in floor is 4): at small width
    /// multipliers 4-channel decoder layers can all die (ReLU), leaving a constant disparity.
    #[serde(default = "crate::layers::default_min_channels")]
    pub min_channels: usize,
}

impl Default for ResNetDepthConfig {
    fn default() -> Self {
        ResNetDepthConfig {
            width_mult: 1.0,
            in_channels: 3,
            disp_bias_init: 0.0,
            min_channels: crate::layers::MIN_CHANNELS,
        }
    }
}

/// One bottleneck unit: 1×1 → 3×3 (stride) → 1×1 (×4, no ReLU) plus a projection shortcut.
#[derive(Debug, Clone)]
struct Bottleneck {
    conv1: ConvBn,
    conv2: ConvBn,
    conv3: ConvBn,
    shortcut: ConvBn,
}

impl Bottleneck {
    fn new(vb: VarBuilder, c_in: usize, width: usize, stride: usize) -> Result<Self> {
        let relu = Activation::Relu;
        let conv1 = ConvBnConfig::new(c_in, width, 1).activation(relu);
        let conv2 = ConvBnConfig::new(width, width, 3)
            .stride(stride)
            .activation(relu);
        let conv3 = ConvBnConfig::new(width, 4 * width, 1);
        let shortcut = ConvBnConfig::new(c_in, 4 * width, 1).stride(stride);
        Ok(Bottleneck {
            conv1: ConvBn::new(&conv1, vb.pp("conv1"))?,
            conv2: ConvBn::new(&conv2, vb.pp("conv2"))?,
            conv3: ConvBn::new(&conv3, vb.pp("conv3"))?,
            shortcut: ConvBn::new(&shortcut, vb.pp("shortcut"))?,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.conv1.forward(x, train)?;
        let y = self.conv2.forward(&y, train)?;
        let y = self.conv3.forward(&y, train)?;
        Ok((y + self.shortcut.forward(x, train)?)?.relu()?)
    }

    /// [`Bottleneck::forward`] in eval mode, forward-only (BatchNorm folded into each conv).
    fn infer(&self, x: &Tensor) -> Result<Tensor> {
        let y = self
            .conv3
            .infer(&self.conv2.infer(&self.conv1.infer(x)?)?)?;
        Ok((y + self.shortcut.infer(x)?)?.relu()?)
    }
}

/// ResNet50 encoder + upsample/conv decoder; weights `conv1`, `block{1..4}.unit{1..}`,
/// `upconv{6..1}`, `iconv{6..1}`, `disp{4..1}`, BatchNorm state under each `…bn`.
#[derive(Debug, Clone)]
pub struct ResNet50Depth {
    conv1: ConvBn,
    blocks: Vec<Vec<Bottleneck>>,
    decoder: DispDecoder,
    in_channels: usize,
}

impl ResNet50Depth {
    /// Builds the network under `vb` (Xavier-uniform convs; BN weight 1, bias 0, stats 0/1).
    pub fn new(cfg: &ResNetDepthConfig, vb: VarBuilder) -> Result<Self> {
        check_width_mult(cfg.width_mult)?;
        if cfg.in_channels == 0 {
            return Err(ModelError::Config(
                "ResNet50 in_channels must be at least 1".into(),
            ));
        }
        let ch = |c| scaled_channels(c, cfg.width_mult).max(cfg.min_channels);
        let c1 = ch(64);
        let conv1_cfg = ConvBnConfig::new(cfg.in_channels, c1, 7)
            .stride(2)
            .activation(Activation::Relu);
        let conv1 = ConvBn::new(&conv1_cfg, vb.pp("conv1"))?;
        // Skip channels: conv1, pool1, then each block's output.
        let mut skip_ch = vec![c1, c1];
        let mut blocks = Vec::with_capacity(4);
        let mut c_in = c1;
        for (bi, &(width, units)) in BLOCKS.iter().enumerate() {
            let width = ch(width);
            let mut block = Vec::with_capacity(units);
            for u in 0..units {
                let stride = if u + 1 == units { 2 } else { 1 };
                let vbu = vb
                    .pp(format!("block{}", bi + 1))
                    .pp(format!("unit{}", u + 1));
                block.push(Bottleneck::new(vbu, c_in, width, stride)?);
                c_in = 4 * width;
            }
            blocks.push(block);
            skip_ch.push(c_in);
        }
        // skip_ch = [conv1, pool1, conv2, conv3, conv4, conv5]; level L's skip is skip_ch[L−2].
        let decoder_cfg = DispDecoderConfig {
            encoder_channels: skip_ch,
            channels: DECODER.iter().map(|&c| ch(c)).collect(),
            upsampling: Upsampling::NearestConvBn,
            activation: Activation::Relu,
            heads: DISP_HEADS,
            disp_scale: DISP_SCALE,
            disp_bias_init: cfg.disp_bias_init,
        };
        Ok(ResNet50Depth {
            conv1,
            blocks,
            decoder: DispDecoder::new(&decoder_cfg, vb)?,
            in_channels: cfg.in_channels,
        })
    }

    /// Disparities at scales 1, 1/2, 1/4, 1/8 (finest first), each `[B,1,⌈H/2^s⌉,⌈W/2^s⌉]`.
    /// `train` selects batch statistics (and updates the running ones) in every BatchNorm.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<DepthOutput> {
        let (h, w) = self.check_input(x)?;
        let enc = self.encode(x, (h, w), train)?;
        self.decoder.forward(&enc, train)
    }

    /// Forward-only inference (issue 24): the full-resolution disparity `[B,1,H,W]` alone, with
    /// every BatchNorm in eval mode folded into its conv; equal to
    /// `forward(x, false).disparities[0]` up to float reordering.
    pub fn infer_disparity(&self, x: &Tensor) -> Result<Tensor> {
        let image_hw = self.check_input(x)?;
        let conv1 = self.conv1.infer(x)?;
        let pool1 = ops::max_pool2d(&conv1, 3, 2, 1)?;
        let mut features = vec![conv1, pool1.clone()];
        let mut feat = pool1;
        for block in &self.blocks {
            for unit in block {
                feat = unit.infer(&feat)?;
            }
            features.push(feat.clone());
        }
        drop(feat);
        self.decoder
            .infer_finest(EncoderFeatures { features, image_hw })
    }

    /// Checks that `x` is a `[B, in_channels, H, W]` image; returns `(H, W)`.
    fn check_input(&self, x: &Tensor) -> Result<(usize, usize)> {
        let (_, c, h, w) = x.dims4().map_err(|_| {
            ModelError::Input(format!(
                "ResNet50 depth expects a [B, C, H, W] image, got {:?}",
                x.dims()
            ))
        })?;
        if c != self.in_channels {
            return Err(ModelError::Input(format!(
                "ResNet50 depth expects {} input channels, got {c}",
                self.in_channels
            )));
        }
        Ok((h, w))
    }

    /// conv1, pool1 and each block's output, finest first.
    fn encode(&self, x: &Tensor, image_hw: (usize, usize), train: bool) -> Result<EncoderFeatures> {
        let conv1 = self.conv1.forward(x, train)?;
        let pool1 = ops::max_pool2d(&conv1, 3, 2, 1)?;
        let mut features = vec![conv1, pool1.clone()];
        let mut feat = pool1;
        for block in &self.blocks {
            for unit in block {
                feat = unit.forward(&feat, train)?;
            }
            features.push(feat.clone());
        }
        Ok(EncoderFeatures { features, image_hw })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::{named_vars, seeded_var_builder, trainable_param_count};
    use candle_core::{DType, Device};
    use candle_nn::VarMap;
    use vo_kernels::testutil::{rand_tensor, values};

    /// Parameter count from the architecture description (independent of the builder code).
    fn expected_params() -> usize {
        let conv = |ci: usize, co: usize, k: usize| ci * co * k * k;
        let bn = |c: usize| 2 * c;
        let mut n = conv(3, 64, 7) + bn(64);
        let mut c_in = 64;
        for &(w, units) in &BLOCKS {
            for _ in 0..units {
                n += conv(c_in, w, 1) + bn(w) + conv(w, w, 3) + bn(w);
                n += conv(w, 4 * w, 1) + bn(4 * w) + conv(c_in, 4 * w, 1) + bn(4 * w);
                c_in = 4 * w;
            }
        }
        let skips = [0, 64, 64, 256, 512, 1024];
        for (i, &c) in DECODER.iter().enumerate() {
            let level = 6 - i;
            n += conv(c_in, c, 3) + bn(c);
            n += conv(c + skips[level - 1] + usize::from(level <= 3), c, 3) + bn(c);
            if level <= 4 {
                n += conv(c, 1, 3) + 1;
            }
            c_in = c;
        }
        n
    }

    #[test]
    fn full_width_parameter_count() {
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu);
        ResNet50Depth::new(&ResNetDepthConfig::default(), vb.pp("depth")).unwrap();
        assert_eq!(trainable_param_count(&vm), expected_params());
        let d = vm.data().lock().unwrap();
        assert!(d.contains_key("depth.block4.unit3.shortcut.bn.running_var"));
        assert!(d.contains_key("depth.conv1.conv.weight"));
    }

    fn small_net(vm: &VarMap) -> ResNet50Depth {
        let vb = seeded_var_builder(vm, 5, DType::F32, &Device::Cpu);
        let cfg = ResNetDepthConfig {
            width_mult: 0.0625,
            in_channels: 3,
            ..Default::default()
        };
        ResNet50Depth::new(&cfg, vb).unwrap()
    }

    #[test]
    fn forward_shapes_train_and_eval() {
        let vm = VarMap::new();
        let net = small_net(&vm);
        for &(h, w) in &[(64usize, 96usize), (37, 51)] {
            let x = rand_tensor(&[2, 3, h, w], 1, &Device::Cpu)
                .to_dtype(DType::F32)
                .unwrap();
            for train in [true, false] {
                let out = net.forward(&x, train).unwrap();
                let (mut eh, mut ew) = (h, w);
                for d in &out.disparities {
                    assert_eq!(d.dims(), &[2, 1, eh, ew]);
                    assert!(values(d).iter().all(|&v| (0.01..=5.01).contains(&v)));
                    eh = eh.div_ceil(2);
                    ew = ew.div_ceil(2);
                }
            }
        }
    }

    #[test]
    fn batchnorm_running_stats_update_in_train_only() {
        let vm = VarMap::new();
        let net = small_net(&vm);
        let stat = |vm: &VarMap| {
            named_vars(vm)
                .into_iter()
                .find(|(n, _)| n == "conv1.bn.running_mean")
                .map(|(_, v)| values(v.as_tensor()))
                .unwrap()
        };
        let before = stat(&vm);
        let x = rand_tensor(&[2, 3, 32, 48], 2, &Device::Cpu)
            .to_dtype(DType::F32)
            .unwrap();
        let e1 = net.forward(&x, false).unwrap();
        assert_eq!(stat(&vm), before);
        net.forward(&x, true).unwrap();
        let after = stat(&vm);
        assert_ne!(after, before);
        // Eval is deterministic and now uses the updated statistics.
        let e2 = net.forward(&x, false).unwrap();
        let e3 = net.forward(&x, false).unwrap();
        assert_eq!(values(&e2.disparities[0]), values(&e3.disparities[0]));
        assert_ne!(values(&e1.disparities[0]), values(&e2.disparities[0]));
    }

    #[test]
    fn gradients_reach_encoder_and_bn() {
        let vm = VarMap::new();
        let net = small_net(&vm);
        let x = rand_tensor(&[2, 3, 32, 48], 3, &Device::Cpu)
            .to_dtype(DType::F32)
            .unwrap();
        let out = net.forward(&x, true).unwrap();
        let loss = out.disparities[0].mean_all().unwrap();
        let grads = loss.backward().unwrap();
        for (name, v) in named_vars(&vm) {
            if name == "conv1.conv.weight" || name == "block1.unit1.conv1.bn.weight" {
                let g = grads.get(v.as_tensor()).unwrap();
                assert!(values(g).iter().any(|v| *v != 0.0), "{name}");
            }
        }
    }

    #[test]
    fn wrong_channels_error() {
        let vm = VarMap::new();
        let net = small_net(&vm);
        let x = Tensor::zeros((1, 1, 16, 16), DType::F32, &Device::Cpu).unwrap();
        let e = net.forward(&x, false).unwrap_err().to_string();
        assert!(
            e.contains("ResNet50 depth expects 3 input channels, got 1"),
            "{e}"
        );
    }
}
