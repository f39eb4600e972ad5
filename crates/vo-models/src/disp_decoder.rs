//! The multi-scale disparity decoder shared by both depth encoders (docs/protocols.md §4).
//!
//! Level `L` (n … 1, coarsest first) doubles the resolution of the coarser features, crops them
//! to encoder feature `L − 2` (the input image for level 1), concatenates that skip and, below
//! the coarsest head, the upsampled coarser disparity, and fuses them with a 3×3 conv; the
//! finest `heads` levels end in a `scale · sigmoid + 0.01` disparity head. Weights are
//! `upconv{L}`, `iconv{L}` and `disp{L}` directly under the decoder's `VarBuilder`.

use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::depth::DepthOutput;
use crate::error::{ModelError, Result};
use crate::layers::{
    Activation, ActivityLog, Conv2d, Conv2dConfig, ConvBn, ConvBnConfig, ConvTranspose2d,
    ConvTranspose2dConfig,
};
use vo_kernels::tensor_ops as ops;

/// How a level doubles the resolution of its input (and of the coarser disparity).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Upsampling {
    /// DispNet-VGG: a 3×3 stride-2 transposed conv (padding 1, output padding 1) with bias,
    /// biased `iconv`s, and the coarser disparity upsampled bilinearly.
    Deconv,
    /// GeoNet's ResNet50: nearest-neighbour 2× then a 3×3 conv + BatchNorm, `iconv`s with
    /// BatchNorm, and the coarser disparity upsampled nearest-neighbour.
    NearestConvBn,
}

/// Shape of a [`DispDecoder`].
#[derive(Debug, Clone, PartialEq)]
pub struct DispDecoderConfig {
    /// Channels of the encoder features the decoder reads, finest first; the last one is the
    /// decoder's input and level `L ≥ 2` takes feature `L − 2` as its skip.
    pub encoder_channels: Vec<usize>,
    /// Output channels of levels n … 1 (coarsest first); as many levels as encoder features.
    pub channels: Vec<usize>,
    /// The upsampling and normalisation of every level.
    pub upsampling: Upsampling,
    /// Nonlinearity after every hidden conv and deconv.
    pub activation: Activation,
    /// How many of the finest levels end in a disparity head (4: scales 1 … 1/8).
    pub heads: usize,
    /// `disp = disp_scale · sigmoid + 0.01`.
    pub disp_scale: f64,
    /// Initial bias of the disparity heads.
    pub disp_bias_init: f64,
}

/// What an encoder hands the decoder.
#[derive(Debug, Clone)]
pub struct EncoderFeatures {
    /// Feature maps, finest first; the last is the deepest.
    pub features: Vec<Tensor>,
    /// Height and width of the input image (the size of the finest level's output).
    pub image_hw: (usize, usize),
}

/// The layer of a level that doubles the resolution.
#[derive(Debug, Clone)]
enum Upconv {
    Deconv(ConvTranspose2d),
    NearestConvBn(ConvBn),
}

/// The conv of a level that fuses the upsampled features, the skip and the disparity.
#[derive(Debug, Clone)]
enum Iconv {
    Conv(Conv2d),
    ConvBn(ConvBn),
}

/// One decoder level.
#[derive(Debug, Clone)]
struct Level {
    /// The level number `L` of its weight names.
    number: usize,
    upconv: Upconv,
    iconv: Iconv,
    head: Option<Conv2d>,
}

/// The disparity decoder: levels n … 1, disparity heads on the finest `heads`.
#[derive(Debug, Clone)]
pub struct DispDecoder {
    levels: Vec<Level>,
    upsampling: Upsampling,
    disp_scale: f64,
}

impl DispDecoder {
    /// Builds `upconv{L}`, `iconv{L}` and `disp{L}` under `vb`.
    pub fn new(cfg: &DispDecoderConfig, vb: VarBuilder) -> Result<Self> {
        let n = cfg.channels.len();
        if n == 0 || cfg.encoder_channels.len() != n || cfg.heads > n {
            return Err(ModelError::Config(format!(
                "disparity decoder: {n} levels, {} encoder features and {} heads do not fit \
                 (one feature per level, at most one head per level)",
                cfg.encoder_channels.len(),
                cfg.heads
            )));
        }
        let mut levels = Vec::with_capacity(n);
        let mut c_in = cfg.encoder_channels[n - 1];
        for (i, &c) in cfg.channels.iter().enumerate() {
            let number = n - i;
            levels.push(Level::new(cfg, number, c_in, c, &vb)?);
            c_in = c;
        }
        Ok(DispDecoder {
            levels,
            upsampling: cfg.upsampling,
            disp_scale: cfg.disp_scale,
        })
    }

    /// Disparities at scales 1, 1/2, … (finest first), one per head, each
    /// `[B,1,⌈H/2^s⌉,⌈W/2^s⌉]`; `train` matters only for BatchNorm.
    pub fn forward(&self, enc: &EncoderFeatures, train: bool) -> Result<DepthOutput> {
        self.forward_logged(enc, train, &mut ActivityLog::off())
    }

    /// As [`DispDecoder::forward`], counting each hidden layer's dead channels into `log`.
    pub(crate) fn forward_logged(
        &self,
        enc: &EncoderFeatures,
        train: bool,
        log: &mut ActivityLog,
    ) -> Result<DepthOutput> {
        let skips = &enc.features;
        if skips.len() != self.levels.len() {
            return Err(ModelError::Input(format!(
                "disparity decoder of {} levels got {} encoder features",
                self.levels.len(),
                skips.len()
            )));
        }
        let mut feat = skips
            .last()
            .ok_or_else(|| ModelError::Input("disparity decoder: no encoder features".into()))?
            .clone();
        let mut disparities = Vec::new();
        let mut coarser: Option<Tensor> = None;
        for level in &self.levels {
            let skip = (level.number > 1).then(|| &skips[level.number - 2]);
            let (th, tw) = match skip {
                Some(s) => (s.dim(2)?, s.dim(3)?),
                None => enc.image_hw,
            };
            let up = ops::crop_to(&level.upconv.forward(&feat, train)?, th, tw)?;
            log.record(|| format!("upconv{}", level.number), &up)?;
            let mut parts = vec![up];
            if let Some(s) = skip {
                parts.push(s.clone());
            }
            if let Some(d) = &coarser {
                parts.push(ops::crop_to(&self.upsample_disp(d)?, th, tw)?);
            }
            feat = level.iconv.forward(&Tensor::cat(&parts, 1)?, train)?;
            log.record(|| format!("iconv{}", level.number), &feat)?;
            if let Some(head) = &level.head {
                let d = disp_activation(&head.forward(&feat)?, self.disp_scale)?;
                disparities.push(d.clone());
                coarser = Some(d);
            }
        }
        disparities.reverse();
        Ok(DepthOutput { disparities })
    }

    /// Forward-only inference (issue 24): the finest disparity `[B,1,H,W]` alone, on detached
    /// weights and with BatchNorm folded in eval mode. Each encoder skip is dropped once its level
    /// has read it and each coarser disparity once the next level has, so only the live
    /// activations are held; the values equal [`DispDecoder::forward`]'s finest scale in eval
    /// mode (bit for bit without BatchNorm, up to float reordering with it).
    pub fn infer_finest(&self, enc: EncoderFeatures) -> Result<Tensor> {
        let EncoderFeatures { features, image_hw } = enc;
        if features.len() != self.levels.len() {
            return Err(ModelError::Input(format!(
                "disparity decoder of {} levels got {} encoder features",
                self.levels.len(),
                features.len()
            )));
        }
        let mut skips: Vec<Option<Tensor>> = features.into_iter().map(Some).collect();
        let mut feat = skips
            .last_mut()
            .and_then(Option::take)
            .ok_or_else(|| ModelError::Input("disparity decoder: no encoder features".into()))?;
        let mut coarser: Option<Tensor> = None;
        let mut finest = None;
        for level in &self.levels {
            let skip = if level.number > 1 {
                skips[level.number - 2].take()
            } else {
                None
            };
            let (th, tw) = match &skip {
                Some(s) => (s.dim(2)?, s.dim(3)?),
                None => image_hw,
            };
            let up = ops::crop_to(&level.upconv.infer(&feat)?, th, tw)?;
            let mut parts = vec![up];
            parts.extend(skip);
            if let Some(d) = coarser.take() {
                parts.push(ops::crop_to(&self.upsample_disp(&d)?, th, tw)?);
            }
            let cat = Tensor::cat(&parts, 1)?;
            drop(parts);
            feat = level.iconv.infer(&cat)?;
            drop(cat);
            if let Some(head) = &level.head {
                let d = disp_activation(&head.infer(&feat)?, self.disp_scale)?;
                finest = Some(d.clone());
                coarser = Some(d);
            }
        }
        finest.ok_or_else(|| ModelError::Config("disparity decoder has no disparity head".into()))
    }

    /// The coarser disparity at twice its resolution, upsampled as the features are.
    fn upsample_disp(&self, d: &Tensor) -> Result<Tensor> {
        Ok(match self.upsampling {
            Upsampling::Deconv => ops::upsample_bilinear2x(d)?,
            Upsampling::NearestConvBn => ops::upsample_nearest2x(d)?,
        })
    }
}

impl Level {
    /// Level `number` from `c_in` to `c` channels.
    fn new(
        cfg: &DispDecoderConfig,
        number: usize,
        c_in: usize,
        c: usize,
        vb: &VarBuilder,
    ) -> Result<Self> {
        let act = cfg.activation;
        let skip = if number > 1 {
            cfg.encoder_channels[number - 2]
        } else {
            0
        };
        // Every head but the coarsest passes its disparity on to the next finer level.
        let up_disp = usize::from(number < cfg.heads);
        let c_cat = c + skip + up_disp;
        let (up_vb, icv_vb) = (
            vb.pp(format!("upconv{number}")),
            vb.pp(format!("iconv{number}")),
        );
        let (upconv, iconv) = match cfg.upsampling {
            Upsampling::Deconv => {
                let up = ConvTranspose2dConfig::new(c_in, c, 3)
                    .stride(2)
                    .padding(1)
                    .output_padding(1)
                    .activation(act);
                let icv = Conv2dConfig::new(c_cat, c, 3).activation(act);
                (
                    Upconv::Deconv(ConvTranspose2d::new(&up, up_vb)?),
                    Iconv::Conv(Conv2d::new(&icv, icv_vb)?),
                )
            }
            Upsampling::NearestConvBn => {
                let up = ConvBnConfig::new(c_in, c, 3).activation(act);
                let icv = ConvBnConfig::new(c_cat, c, 3).activation(act);
                (
                    Upconv::NearestConvBn(ConvBn::new(&up, up_vb)?),
                    Iconv::ConvBn(ConvBn::new(&icv, icv_vb)?),
                )
            }
        };
        let head = (number <= cfg.heads)
            .then(|| {
                let cfg_head = Conv2dConfig::new(c, 1, 3).bias_init(cfg.disp_bias_init);
                Conv2d::new(&cfg_head, vb.pp(format!("disp{number}")))
            })
            .transpose()?;
        Ok(Level {
            number,
            upconv,
            iconv,
            head,
        })
    }
}

impl Upconv {
    /// The input at twice its resolution with this level's channels (before cropping).
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        match self {
            Upconv::Deconv(deconv) => deconv.forward(x),
            Upconv::NearestConvBn(conv) => conv.forward(&ops::upsample_nearest2x(x)?, train),
        }
    }

    /// [`Upconv::forward`] in eval mode, forward-only.
    fn infer(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Upconv::Deconv(deconv) => deconv.infer(x),
            Upconv::NearestConvBn(conv) => conv.infer(&ops::upsample_nearest2x(x)?),
        }
    }
}

impl Iconv {
    /// The fused features of the level.
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        match self {
            Iconv::Conv(conv) => conv.forward(x),
            Iconv::ConvBn(conv) => conv.forward(x, train),
        }
    }

    /// [`Iconv::forward`] in eval mode, forward-only.
    fn infer(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Iconv::Conv(conv) => conv.infer(x),
            Iconv::ConvBn(conv) => conv.infer(x),
        }
    }
}

/// `scale · sigmoid(x) + 0.01`: the disparity heads of DispNet (10) and ResNet50 (5).
pub fn disp_activation(x: &Tensor, scale: f64) -> Result<Tensor> {
    Ok(candle_nn::ops::sigmoid(x)?.affine(scale, 0.01)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::seeded_var_builder;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;
    use vo_kernels::testutil::rand_tensor;

    fn config(upsampling: Upsampling) -> DispDecoderConfig {
        DispDecoderConfig {
            encoder_channels: vec![4, 6, 8],
            channels: vec![8, 6, 4],
            upsampling,
            activation: Activation::Relu,
            heads: 2,
            disp_scale: 5.0,
            disp_bias_init: -1.0,
        }
    }

    /// Encoder-like features of a 13×19 image: 7×10, 4×5, 2×3.
    fn features(dev: &Device) -> EncoderFeatures {
        let f = |c, h, w, s| {
            rand_tensor(&[2, c, h, w], s, dev)
                .to_dtype(DType::F32)
                .unwrap()
        };
        EncoderFeatures {
            features: vec![f(4, 7, 10, 1), f(6, 4, 5, 2), f(8, 2, 3, 3)],
            image_hw: (13, 19),
        }
    }

    #[test]
    fn both_upsamplings_give_one_disparity_per_head_at_the_skip_sizes() {
        let dev = Device::Cpu;
        for up in [Upsampling::Deconv, Upsampling::NearestConvBn] {
            let vm = VarMap::new();
            let vb = seeded_var_builder(&vm, 0, DType::F32, &dev);
            let dec = DispDecoder::new(&config(up), vb).unwrap();
            let out = dec.forward(&features(&dev), true).unwrap();
            let dims: Vec<_> = out.disparities.iter().map(|d| d.dims().to_vec()).collect();
            assert_eq!(dims, [vec![2, 1, 13, 19], vec![2, 1, 7, 10]], "{up:?}");
            let d = vm.data().lock().unwrap();
            // Level 1: its deconv (4) and the level-2 disparity; level 2: its deconv (6) and
            // skip 0 (4); level 3 (no head below it to feed): deconv (8) and skip 1 (6).
            let iconv_in = |l: usize| {
                let name = match up {
                    Upsampling::Deconv => format!("iconv{l}.weight"),
                    Upsampling::NearestConvBn => format!("iconv{l}.conv.weight"),
                };
                d[&name].as_tensor().dim(1).unwrap()
            };
            assert_eq!([iconv_in(1), iconv_in(2), iconv_in(3)], [5, 10, 14]);
            assert!(d.contains_key("disp2.bias") && !d.contains_key("disp3.bias"));
        }
    }

    #[test]
    fn mismatched_levels_and_features_are_errors() {
        let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
        let mut bad = config(Upsampling::Deconv);
        bad.encoder_channels.pop();
        let e = DispDecoder::new(&bad, vb.clone()).unwrap_err();
        assert!(matches!(e, ModelError::Config(_)), "{e}");
        let dec = DispDecoder::new(&config(Upsampling::Deconv), vb).unwrap();
        let mut enc = features(&Device::Cpu);
        enc.features.remove(0);
        let e = dec.forward(&enc, false).unwrap_err();
        assert!(matches!(e, ModelError::Input(_)), "{e}");
    }
}
