//! The depth network chosen by configuration (DispNet-VGG or ResNet50) and its output.

use candle_core::Tensor;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::dispnet::{DispNet, DispNetConfig};
use crate::error::{ModelError, Result};
use crate::resnet::{ResNet50Depth, ResNetDepthConfig};

/// Multi-scale disparity prediction of a depth network.
#[derive(Debug, Clone)]
pub struct DepthOutput {
    /// Disparities (1/depth), finest first: scales 1, 1/2, 1/4, 1/8, each `[B,1,h_s,w_s]` with
    /// `h_s = ⌈H/2^s⌉`.
    pub disparities: Vec<Tensor>,
}

impl DepthOutput {
    /// Depth `1/disp` at scale `s` (0 = full resolution).
    pub fn depth(&self, s: usize) -> Result<Tensor> {
        let d = self.disparities.get(s).ok_or_else(|| {
            crate::error::ModelError::Input(format!(
                "depth scale {s} requested but only {} scales exist",
                self.disparities.len()
            ))
        })?;
        Ok(d.recip()?)
    }
}

/// Which depth architecture.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthArch {
    /// DispNet-VGG (SfMLearner), `10·sigmoid + 0.01` heads.
    DispNet,
    /// ResNet50 with BatchNorm (GeoNet), `5·sigmoid + 0.01` heads.
    ResNet50,
}

/// Depth network choice and size (3-channel input).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthNetConfig {
    /// Architecture.
    pub arch: DepthArch,
    /// Multiplies every channel count (1.0 = the published network).
    pub width_mult: f64,
    /// Initial bias of the disparity heads: 0 is the published init (docs/protocols.md §4); the
    /// `tiny` preset starts lower because at 0 a small network's disparities sit near the
    /// maximum and depth collapses onto its 0.1 floor.
    #[serde(default)]
    pub disp_bias_init: f64,
    /// No layer gets fewer channels than this (default 4, the built-in floor).
    #[serde(default = "crate::layers::default_min_channels")]
    pub min_channels: usize,
    /// DispNet's hidden nonlinearity (docs/protocols.md §4: ReLU); the `tiny` preset uses ELU
    /// because its 4–16-channel decoder layers die under ReLU and the depth goes flat.
    #[serde(default)]
    pub activation: crate::layers::Activation,
}

impl Default for DepthNetConfig {
    fn default() -> Self {
        DepthNetConfig {
            arch: DepthArch::DispNet,
            width_mult: 1.0,
            disp_bias_init: 0.0,
            min_channels: crate::layers::MIN_CHANNELS,
            activation: crate::layers::Activation::Relu,
        }
    }
}

/// A depth network of either architecture.
#[derive(Debug, Clone)]
pub enum DepthNet {
    /// DispNet-VGG.
    DispNet(DispNet),
    /// ResNet50 (GeoNet variant).
    ResNet50(ResNet50Depth),
}

impl DepthNet {
    /// Builds the configured network under `vb`.
    pub fn new(cfg: &DepthNetConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.arch == DepthArch::ResNet50 && cfg.activation != crate::layers::Activation::Relu {
            return Err(ModelError::Config(
                "the ResNet50 depth network has only the ReLU activation (activation: relu)".into(),
            ));
        }
        Ok(match cfg.arch {
            DepthArch::DispNet => DepthNet::DispNet(DispNet::new(
                &DispNetConfig {
                    width_mult: cfg.width_mult,
                    in_channels: 3,
                    disp_bias_init: cfg.disp_bias_init,
                    min_channels: cfg.min_channels,
                    activation: cfg.activation,
                },
                vb,
            )?),
            DepthArch::ResNet50 => DepthNet::ResNet50(ResNet50Depth::new(
                &ResNetDepthConfig {
                    width_mult: cfg.width_mult,
                    in_channels: 3,
                    disp_bias_init: cfg.disp_bias_init,
                    min_channels: cfg.min_channels,
                },
                vb,
            )?),
        })
    }

    /// Multi-scale disparities of `x [B,3,H,W]`; `train` matters only for BatchNorm (ResNet50).
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<DepthOutput> {
        match self {
            DepthNet::DispNet(n) => n.forward(x),
            DepthNet::ResNet50(n) => n.forward(x, train),
        }
    }

    /// Forward-only inference (issue 24): the full-resolution disparity `[B,1,H,W]` of
    /// `x [B,3,H,W]` in eval mode, nothing kept for a backward (see
    /// [`DispNet::infer_disparity`], [`ResNet50Depth::infer_disparity`]).
    pub fn infer_disparity(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            DepthNet::DispNet(n) => n.infer_disparity(x),
            DepthNet::ResNet50(n) => n.infer_disparity(x),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::seeded_var_builder;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;
    use vo_kernels::testutil::{assert_close, rand_tensor};

    #[test]
    fn config_roundtrip_and_both_archs() {
        let cfg: DepthNetConfig =
            serde_json::from_str(r#"{"arch":"resnet50","width_mult":0.0625}"#).unwrap();
        assert_eq!(cfg.arch, DepthArch::ResNet50);
        let s = serde_json::to_string(&DepthNetConfig::default()).unwrap();
        assert_eq!(
            s,
            r#"{"arch":"dispnet","width_mult":1.0,"disp_bias_init":0.0,"min_channels":4,"activation":"relu"}"#
        );
        // Configs written before the fields existed still load, with the published init, the
        // built-in channel floor and ReLU (what those runs were trained with).
        assert_eq!((cfg.disp_bias_init, cfg.min_channels), (0.0, 4));
        assert_eq!(cfg.activation, crate::layers::Activation::Relu);
        let elu: DepthNetConfig =
            serde_json::from_str(r#"{"arch":"dispnet","width_mult":1,"activation":"elu"}"#)
                .unwrap();
        assert_eq!(elu.activation, crate::layers::Activation::Elu);
        assert!(DepthNet::new(
            &DepthNetConfig {
                arch: DepthArch::ResNet50,
                ..elu
            },
            VarBuilder::zeros(candle_core::DType::F32, &Device::Cpu)
        )
        .is_err());
        let e = serde_json::from_str::<DepthNetConfig>(r#"{"arch":"vgg","width_mult":1}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown variant"), "{e}");
        let x = rand_tensor(&[2, 3, 16, 24], 1, &Device::Cpu)
            .to_dtype(DType::F32)
            .unwrap();
        for arch in [DepthArch::DispNet, DepthArch::ResNet50] {
            let vm = VarMap::new();
            let vb = seeded_var_builder(&vm, 1, DType::F32, &Device::Cpu);
            let net = DepthNet::new(
                &DepthNetConfig {
                    arch,
                    width_mult: 0.0625,
                    disp_bias_init: 0.0,
                    min_channels: 4,
                    activation: crate::layers::Activation::Relu,
                },
                vb,
            )
            .unwrap();
            let out = net.forward(&x, false).unwrap();
            assert_eq!(out.disparities[3].dims(), &[2, 1, 2, 3]);
            let depth = out.depth(0).unwrap();
            let prod = (depth * &out.disparities[0]).unwrap();
            assert_close(&prod, &prod.ones_like().unwrap(), 1e-6);
            let e = out.depth(4).unwrap_err().to_string();
            assert!(e.contains("only 4 scales"), "{e}");
        }
    }
}
