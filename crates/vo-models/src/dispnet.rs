//! DispNet (VGG encoder–decoder) depth network, docs/protocols.md §4: a VGG-style encoder in front
//! of the shared [`crate::disp_decoder`] (transposed-conv upsampling).

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::depth::DepthOutput;
use crate::disp_decoder::{DispDecoder, DispDecoderConfig, EncoderFeatures, Upsampling};
use crate::error::{ModelError, Result};
pub use crate::layers::LayerActivity;
use crate::layers::{
    check_width_mult, scaled_channels, Activation, ActivityLog, Conv2d, Conv2dConfig,
};

/// Encoder stages: (kernel, channels); each stage is a stride-2 conv then a stride-1 conv.
pub(crate) const ENCODER: [(usize, usize); 7] = [
    (7, 32),
    (5, 64),
    (3, 128),
    (3, 256),
    (3, 512),
    (3, 512),
    (3, 512),
];
/// Decoder channels of levels 7, 6, …, 1.
pub(crate) const DECODER: [usize; 7] = [512, 512, 256, 128, 64, 32, 16];
/// `disp = DISP_SCALE · sigmoid + 0.01`.
const DISP_SCALE: f64 = 10.0;
/// Disparity heads on levels 4 … 1 (scales 1/8 … 1).
const DISP_HEADS: usize = 4;

/// Size of a DispNet.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DispNetConfig {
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
    /// Nonlinearity after every hidden conv and deconv (docs/protocols.md §4: ReLU).
    #[serde(default)]
    pub activation: Activation,
}

impl Default for DispNetConfig {
    fn default() -> Self {
        DispNetConfig {
            width_mult: 1.0,
            in_channels: 3,
            disp_bias_init: 0.0,
            min_channels: crate::layers::MIN_CHANNELS,
            activation: Activation::Relu,
        }
    }
}

/// One encoder stage: `enc{i}a` (stride 2) then `enc{i}b` (stride 1).
#[derive(Debug, Clone)]
struct EncoderStage {
    a: Conv2d,
    b: Conv2d,
}

/// DispNet-VGG: weights `enc{1..7}{a,b}`, `upconv{7..1}`, `iconv{7..1}`, `disp{4..1}`.
#[derive(Debug, Clone)]
pub struct DispNet {
    encoder: Vec<EncoderStage>,
    decoder: DispDecoder,
    in_channels: usize,
    activation: Activation,
}

impl DispNet {
    /// Builds the network under `vb` (Xavier-uniform weights, zero biases for new variables).
    pub fn new(cfg: &DispNetConfig, vb: VarBuilder) -> Result<Self> {
        check_width_mult(cfg.width_mult)?;
        if cfg.in_channels == 0 {
            return Err(ModelError::Config(
                "DispNet in_channels must be at least 1".into(),
            ));
        }
        let ch = |c| scaled_channels(c, cfg.width_mult).max(cfg.min_channels);
        let act = cfg.activation;
        let mut encoder = Vec::with_capacity(ENCODER.len());
        let mut enc_ch = Vec::with_capacity(ENCODER.len());
        let mut c_in = cfg.in_channels;
        for (i, &(k, c)) in ENCODER.iter().enumerate() {
            let c = ch(c);
            let a = Conv2dConfig::new(c_in, c, k).stride(2).activation(act);
            let b = Conv2dConfig::new(c, c, k).activation(act);
            encoder.push(EncoderStage {
                a: Conv2d::new(&a, vb.pp(format!("enc{}a", i + 1)))?,
                b: Conv2d::new(&b, vb.pp(format!("enc{}b", i + 1)))?,
            });
            enc_ch.push(c);
            c_in = c;
        }
        let decoder_cfg = DispDecoderConfig {
            encoder_channels: enc_ch,
            channels: DECODER.iter().map(|&c| ch(c)).collect(),
            upsampling: Upsampling::Deconv,
            activation: act,
            heads: DISP_HEADS,
            disp_scale: DISP_SCALE,
            disp_bias_init: cfg.disp_bias_init,
        };
        Ok(DispNet {
            encoder,
            decoder: DispDecoder::new(&decoder_cfg, vb)?,
            in_channels: cfg.in_channels,
            activation: act,
        })
    }

    /// Disparities at scales 1, 1/2, 1/4, 1/8 (finest first), each `[B,1,⌈H/2^s⌉,⌈W/2^s⌉]`.
    pub fn forward(&self, x: &Tensor) -> Result<DepthOutput> {
        self.check_input(x)?;
        self.run(x, &mut ActivityLog::off())
    }

    /// Forward-only inference (issue 24): the full-resolution disparity `[B,1,H,W]` alone, on
    /// detached weights, each encoder activation freed once nothing reads it; equal to
    /// `forward(x).disparities[0]`.
    pub fn infer_disparity(&self, x: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = self.check_input(x)?;
        let mut features = Vec::with_capacity(self.encoder.len());
        let mut feat = x.clone();
        for stage in &self.encoder {
            feat = stage.b.infer(&stage.a.infer(&feat)?)?;
            features.push(feat.clone());
        }
        drop(feat);
        self.decoder.infer_finest(EncoderFeatures {
            features,
            image_hw: (h, w),
        })
    }

    /// Checks that `x` is a `[B, in_channels, H ≥ 2, W ≥ 2]` image; returns its dims.
    fn check_input(&self, x: &Tensor) -> Result<(usize, usize, usize, usize)> {
        let (b, c, h, w) = x.dims4().map_err(|_| {
            ModelError::Input(format!(
                "DispNet expects a [B, C, H, W] image, got {:?}",
                x.dims()
            ))
        })?;
        if c != self.in_channels {
            return Err(ModelError::Input(format!(
                "DispNet expects {} input channels, got {c}",
                self.in_channels
            )));
        }
        if h < 2 || w < 2 {
            return Err(ModelError::Input(format!(
                "DispNet input {h}x{w} is too small (at least 2x2)"
            )));
        }
        Ok((b, c, h, w))
    }

    /// The forward pass, counting each hidden layer's never-positive channels into `log`.
    fn run(&self, x: &Tensor, log: &mut ActivityLog) -> Result<DepthOutput> {
        let enc = self.encode(x, log)?;
        self.decoder.forward_logged(&enc, false, log)
    }

    /// Every encoder stage's output, finest first.
    fn encode(&self, x: &Tensor, log: &mut ActivityLog) -> Result<EncoderFeatures> {
        let (_, _, h, w) = x.dims4()?;
        let mut features = Vec::with_capacity(self.encoder.len());
        let mut feat = x.clone();
        for (i, stage) in self.encoder.iter().enumerate() {
            feat = stage.a.forward(&feat)?;
            log.record(|| format!("enc{}a", i + 1), &feat)?;
            feat = stage.b.forward(&feat)?;
            log.record(|| format!("enc{}b", i + 1), &feat)?;
            features.push(feat.clone());
        }
        Ok(EncoderFeatures {
            features,
            image_hw: (h, w),
        })
    }
}

impl DispNet {
    /// The hidden nonlinearity.
    pub fn activation(&self) -> Activation {
        self.activation
    }

    /// Runs the network on `x` and counts, per hidden layer, the channels that never fire.
    ///
    /// Under ReLU a layer whose channels are all dead passes nothing on and gets no gradient
    /// back: what it fed (a disparity head, the next level) stays as it is for the rest of
    /// the run.
    pub fn relu_activity(&self, x: &Tensor) -> Result<Vec<LayerActivity>> {
        let mut out = Vec::new();
        self.run(x, &mut ActivityLog::counting(&mut out))?;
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

    #[test]
    fn full_width_parameter_count() {
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu);
        DispNet::new(&DispNetConfig::default(), vb.pp("depth")).unwrap();
        assert_eq!(trainable_param_count(&vm), 31_596_900);
        let d = vm.data().lock().unwrap();
        assert!(d.contains_key("depth.enc1a.weight"));
        assert!(d.contains_key("depth.upconv7.bias"));
        assert!(d.contains_key("depth.iconv1.weight"));
        assert!(d.contains_key("depth.disp4.weight"));
    }

    fn check_shapes(width_mult: f64, h: usize, w: usize) {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 3, DType::F32, &dev);
        let cfg = DispNetConfig {
            width_mult,
            in_channels: 3,
            ..Default::default()
        };
        let net = DispNet::new(&cfg, vb).unwrap();
        let x = rand_tensor(&[1, 3, h, w], 1, &dev)
            .to_dtype(DType::F32)
            .unwrap();
        let out = net.forward(&x).unwrap();
        assert_eq!(out.disparities.len(), 4);
        let (mut eh, mut ew) = (h, w);
        for d in &out.disparities {
            assert_eq!(d.dims(), &[1, 1, eh, ew]);
            let v = values(d);
            assert!(v.iter().all(|&x| (0.01..=10.01).contains(&x)), "{v:?}");
            eh = eh.div_ceil(2);
            ew = ew.div_ceil(2);
        }
    }

    /// A DispNet whose `iconv2` is pushed far negative (bias −5 on every channel), the dead
    /// state the failing tiny runs reached: the gradient reaching its weights and the count of
    /// its never-positive channels.
    fn pushed_negative_iconv2(activation: Activation) -> (f32, LayerActivity) {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 5, DType::F32, &dev);
        let cfg = DispNetConfig {
            width_mult: 0.125,
            activation,
            ..Default::default()
        };
        let net = DispNet::new(&cfg, vb).unwrap();
        let (weight, bias) = {
            let d = vm.data().lock().unwrap();
            (d["iconv2.weight"].clone(), d["iconv2.bias"].clone())
        };
        bias.set(&(bias.as_tensor().ones_like().unwrap() * -5.0).unwrap())
            .unwrap();
        let x = rand_tensor(&[2, 3, 32, 64], 2, &dev)
            .to_dtype(DType::F32)
            .unwrap();
        // The scale-1/2 head reads iconv2 directly.
        let loss = net.forward(&x).unwrap().disparities[1].sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let g = grads
            .get(weight.as_tensor())
            .map(|g| {
                g.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            })
            .unwrap_or(0.0);
        let activity = net.relu_activity(&x).unwrap();
        let iconv2 = activity.into_iter().find(|l| l.layer == "iconv2").unwrap();
        (g, iconv2)
    }

    #[test]
    fn a_dead_relu_layer_gets_no_gradient_but_an_elu_one_does() {
        let (g_relu, a_relu) = pushed_negative_iconv2(Activation::Relu);
        assert_eq!(g_relu, 0.0, "a dead ReLU layer passes no gradient");
        assert_eq!((a_relu.dead, a_relu.channels), (4, 4));
        let (g_elu, a_elu) = pushed_negative_iconv2(Activation::Elu);
        assert!(g_elu > 1e-6, "ELU keeps a gradient: {g_elu}");
        assert_eq!(a_elu.channels, 4);
    }

    #[test]
    fn relu_and_elu_networks_have_the_same_weight_names() {
        // Same weight names either way (checkpoints stay compatible); different outputs.
        let dev = Device::Cpu;
        let build = |activation| {
            let vm = VarMap::new();
            let vb = seeded_var_builder(&vm, 9, DType::F32, &dev);
            let cfg = DispNetConfig {
                width_mult: 0.125,
                activation,
                ..Default::default()
            };
            let net = DispNet::new(&cfg, vb).unwrap();
            let mut names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
            names.sort();
            (net, names)
        };
        let (relu, n_relu) = build(Activation::Relu);
        let (elu, n_elu) = build(Activation::Elu);
        assert_eq!(n_relu, n_elu);
        let x = rand_tensor(&[1, 3, 32, 64], 3, &dev)
            .to_dtype(DType::F32)
            .unwrap();
        let a = values(&relu.forward(&x).unwrap().disparities[0]);
        let b = values(&elu.forward(&x).unwrap().disparities[0]);
        assert!(a.iter().zip(&b).any(|(p, q)| (p - q).abs() > 1e-6));
        assert_eq!(elu.activation(), Activation::Elu);
    }

    #[test]
    fn forward_shapes_128x416() {
        check_shapes(0.0625, 128, 416);
    }

    #[test]
    fn forward_shapes_odd_small() {
        check_shapes(0.125, 40, 136);
        check_shapes(0.125, 37, 51);
    }

    #[test]
    fn disp_bias_init_sets_the_heads_and_starts_disparities_low() {
        let dev = Device::Cpu;
        let x = rand_tensor(&[1, 3, 32, 104], 4, &dev)
            .to_dtype(DType::F32)
            .unwrap();
        let mean_disp = |bias: f64| {
            let vm = VarMap::new();
            let vb = seeded_var_builder(&vm, 0, DType::F32, &dev);
            let cfg = DispNetConfig {
                width_mult: 0.125,
                disp_bias_init: bias,
                ..Default::default()
            };
            let net = DispNet::new(&cfg, vb).unwrap();
            let d = vm.data().lock().unwrap();
            for level in 1..=4 {
                let b = values(d[&format!("disp{level}.bias")].as_tensor());
                assert_eq!(b, vec![bias], "disp{level}.bias");
            }
            assert_eq!(values(d["iconv1.bias"].as_tensor()), vec![0.0; 4]);
            let out = net.forward(&x).unwrap();
            values(&out.disparities[0]).iter().sum::<f64>() / (32.0 * 104.0)
        };
        let (zero, low) = (mean_disp(0.0), mean_disp(-4.0));
        // sigmoid(-4)·10 + 0.01 ≈ 0.19, far below the zero-bias start (≥ 5).
        assert!(zero > 4.0, "zero-bias start {zero}");
        assert!(low < 0.6, "bias −4 start {low}");
    }

    #[test]
    fn min_channels_widens_only_the_thin_layers() {
        let dev = Device::Cpu;
        let shapes = |min_channels: usize| {
            let vm = VarMap::new();
            let vb = seeded_var_builder(&vm, 0, DType::F32, &dev);
            let cfg = DispNetConfig {
                width_mult: 0.125,
                min_channels,
                ..Default::default()
            };
            let net = DispNet::new(&cfg, vb).unwrap();
            let x = rand_tensor(&[1, 3, 32, 64], 1, &dev)
                .to_dtype(DType::F32)
                .unwrap();
            assert_eq!(net.forward(&x).unwrap().disparities.len(), 4);
            let d = vm.data().lock().unwrap();
            [
                "enc1a.weight",
                "iconv1.weight",
                "iconv2.weight",
                "enc7b.weight",
            ]
            .map(|n| d[n].as_tensor().dims().to_vec())
        };
        // 1/8 of 32 and 16 channels is 4 and 2, floored at 4; enc7b's 64 is untouched.
        assert_eq!(
            shapes(4),
            [
                vec![4, 3, 7, 7],
                vec![4, 5, 3, 3],
                vec![4, 9, 3, 3],
                vec![64, 64, 3, 3]
            ]
        );
        // iconv1 takes its deconv (8) and the upsampled disparity (1); iconv2 also enc1 (8).
        assert_eq!(
            shapes(8),
            [
                vec![8, 3, 7, 7],
                vec![8, 9, 3, 3],
                vec![8, 17, 3, 3],
                vec![64, 64, 3, 3]
            ]
        );
        let old: DispNetConfig =
            serde_json::from_str(r#"{"width_mult": 0.125, "in_channels": 3}"#).unwrap();
        assert_eq!(old.min_channels, 4);
    }

    #[test]
    fn gradients_reach_the_first_layer() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 3, DType::F32, &dev);
        let cfg = DispNetConfig {
            width_mult: 0.125,
            in_channels: 3,
            ..Default::default()
        };
        let net = DispNet::new(&cfg, vb).unwrap();
        let x = rand_tensor(&[2, 3, 20, 36], 2, &dev)
            .to_dtype(DType::F32)
            .unwrap();
        let out = net.forward(&x).unwrap();
        let mut loss = out.disparities[0].mean_all().unwrap();
        for d in &out.disparities[1..] {
            loss = (loss + d.mean_all().unwrap()).unwrap();
        }
        let grads = loss.backward().unwrap();
        let d = vm.data().lock().unwrap();
        for name in [
            "enc1a.weight",
            "enc7b.weight",
            "iconv1.weight",
            "disp4.bias",
        ] {
            let g = grads.get(d.get(name).unwrap().as_tensor()).unwrap();
            assert!(
                values(g).iter().any(|v| *v != 0.0),
                "{name} has zero gradient"
            );
        }
    }

    #[test]
    fn bad_config_and_input_errors() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 3, DType::F32, &dev);
        let e = DispNet::new(
            &DispNetConfig {
                width_mult: 0.0,
                in_channels: 3,
                ..Default::default()
            },
            vb.clone(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("width_mult"), "{e}");
        let cfg = DispNetConfig {
            width_mult: 0.0625,
            in_channels: 3,
            ..Default::default()
        };
        let net = DispNet::new(&cfg, vb).unwrap();
        let x = Tensor::zeros((1, 4, 8, 8), DType::F32, &dev).unwrap();
        let e = net.forward(&x).unwrap_err().to_string();
        assert!(e.contains("3 input channels, got 4"), "{e}");
        let x = Tensor::zeros((3, 8, 8), DType::F32, &dev).unwrap();
        let e = net.forward(&x).unwrap_err().to_string();
        assert!(e.contains("[B, C, H, W]"), "{e}");
    }
}
