//! Conv building blocks over [`vo_kernels::conv`]: every convolution of every network goes through
//! `ops::conv2d` / `ops::conv_transpose2d`. Each layer is built from a config struct
//! (`Conv2dConfig::new(c_in, c_out, 3).stride(2)`) and owns its activation, so the networks
//! of docs/protocols.md §4 read as lists of layer shapes.

use candle_core::Tensor;
use candle_nn::{BatchNorm, Init, ModuleT, VarBuilder};
use serde::Serialize;

use crate::error::{ModelError, Result};
use crate::init::xavier_uniform;
use vo_kernels::conv as ops;

/// Channel count scaled by `width_mult`: `max(4, round(c · m))` (exact at m = 1).
pub fn scaled_channels(c: usize, width_mult: f64) -> usize {
    ((c as f64 * width_mult).round() as usize).max(MIN_CHANNELS)
}

/// The fewest channels `scaled_channels` gives a layer.
pub const MIN_CHANNELS: usize = 4;

/// `min_channels` of a depth config written before the field existed: the built-in floor.
pub fn default_min_channels() -> usize {
    MIN_CHANNELS
}

/// Checks a width multiplier (finite and positive).
pub fn check_width_mult(width_mult: f64) -> Result<()> {
    if !(width_mult.is_finite() && width_mult > 0.0) {
        return Err(ModelError::Config(format!(
            "width_mult must be a positive finite number, got {width_mult}"
        )));
    }
    Ok(())
}

/// The nonlinearity after a network's hidden convolutions.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// `max(0, x)`: docs/protocols.md §4 (fused into the CPU convolution kernels).
    #[default]
    Relu,
    /// `x` for x > 0, `exp(x) − 1` otherwise: never zero-gradient, so a narrow layer cannot die.
    Elu,
}

impl Activation {
    /// Parses `relu` or `elu` (the CLI's spelling).
    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        match text {
            "relu" => Ok(Activation::Relu),
            "elu" => Ok(Activation::Elu),
            other => Err(format!("activation '{other}': expected relu or elu")),
        }
    }
}

impl Activation {
    /// `act(x)` as a separate op (the convolutions fuse ReLU instead).
    fn apply(self, x: Tensor) -> Result<Tensor> {
        Ok(match self {
            Activation::Relu => x.relu()?,
            Activation::Elu => x.elu(1.0)?,
        })
    }
}

/// Checks the kernel and stride of a layer config (both at least 1).
fn check_kernel_stride(layer: &str, kernel: usize, stride: usize) -> Result<()> {
    if kernel == 0 || stride == 0 {
        return Err(ModelError::Config(format!(
            "{layer}: kernel {kernel} and stride {stride} must both be at least 1"
        )));
    }
    Ok(())
}

/// Shape and init of a [`Conv2d`]: `Conv2dConfig::new(c_in, c_out, 3).stride(2)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conv2dConfig {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Side of the square kernel.
    pub kernel: usize,
    /// Stride in both directions.
    pub stride: usize,
    /// Zero padding on every side.
    pub padding: usize,
    /// Initial value of the bias `[Cout]`; `None`: the layer has no bias.
    pub bias_init: Option<f64>,
    /// Nonlinearity `forward` applies after the convolution; `None`: linear.
    pub activation: Option<Activation>,
}

impl Conv2dConfig {
    /// Stride 1, "same"-style padding `(k − 1)/2`, a zero-initialised bias, no activation.
    pub fn new(c_in: usize, c_out: usize, kernel: usize) -> Self {
        Conv2dConfig {
            c_in,
            c_out,
            kernel,
            stride: 1,
            padding: kernel.saturating_sub(1) / 2,
            bias_init: Some(0.0),
            activation: None,
        }
    }

    /// With this stride.
    pub fn stride(self, stride: usize) -> Self {
        Conv2dConfig { stride, ..self }
    }

    /// With this padding.
    pub fn padding(self, padding: usize) -> Self {
        Conv2dConfig { padding, ..self }
    }

    /// Without a bias (the conv feeds a BatchNorm).
    pub fn no_bias(self) -> Self {
        Conv2dConfig {
            bias_init: None,
            ..self
        }
    }

    /// With the bias initialised to `bias` instead of 0.
    pub fn bias_init(self, bias: f64) -> Self {
        Conv2dConfig {
            bias_init: Some(bias),
            ..self
        }
    }

    /// With `activation` applied by `forward`.
    pub fn activation(self, activation: Activation) -> Self {
        Conv2dConfig {
            activation: Some(activation),
            ..self
        }
    }
}

/// A square 2-D convolution with Xavier-uniform weights (`weight [Cout,Cin,k,k]`), an optional
/// constant-initialised bias (`bias [Cout]`) and an optional activation.
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    cfg: Conv2dConfig,
}

impl Conv2d {
    /// Creates `vb.weight` (and `vb.bias` when the config has one).
    pub fn new(cfg: &Conv2dConfig, vb: VarBuilder) -> Result<Self> {
        check_kernel_stride("Conv2d", cfg.kernel, cfg.stride)?;
        let (c_in, c_out, k) = (cfg.c_in, cfg.c_out, cfg.kernel);
        let weight = vb.get_with_hints(
            (c_out, c_in, k, k),
            "weight",
            xavier_uniform(c_in, c_out, k, k),
        )?;
        let bias = match cfg.bias_init {
            Some(b) => Some(vb.get_with_hints(c_out, "bias", Init::Const(b))?),
            None => None,
        };
        Ok(Conv2d {
            weight,
            bias,
            cfg: *cfg,
        })
    }

    /// Applies the convolution then the configured activation (ReLU fused into the kernel).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, &self.weight, self.bias.as_ref(), self.cfg.activation)
    }

    /// [`Conv2d::forward`] on detached weights (issue 24, forward-only inference): no op
    /// records a backward even when the weights are a trainer's variables, so each activation
    /// is freed as soon as the next layer has read it.
    pub fn infer(&self, x: &Tensor) -> Result<Tensor> {
        let bias = self.bias.as_ref().map(Tensor::detach);
        self.apply(x, &self.weight.detach(), bias.as_ref(), self.cfg.activation)
    }

    /// The convolution with this layer's geometry on the given weights, then `activation`.
    fn apply(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: Option<&Tensor>,
        activation: Option<Activation>,
    ) -> Result<Tensor> {
        let (stride, padding) = (self.cfg.stride, self.cfg.padding);
        match activation {
            None => Ok(ops::conv2d(x, weight, bias, stride, padding)?),
            Some(Activation::Relu) => Ok(ops::conv2d_relu(x, weight, bias, stride, padding)?),
            Some(act) => act.apply(ops::conv2d(x, weight, bias, stride, padding)?),
        }
    }

    /// The weight tensor `[Cout, Cin, k, k]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The configuration the layer was built from.
    pub fn config(&self) -> &Conv2dConfig {
        &self.cfg
    }
}

/// Shape of a [`ConvTranspose2d`]:
/// `ConvTranspose2dConfig::new(c_in, c_out, 3).stride(2).padding(1).output_padding(1)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConvTranspose2dConfig {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Side of the square kernel.
    pub kernel: usize,
    /// Stride (the upsampling factor).
    pub stride: usize,
    /// Rows and columns removed from each border of the full output.
    pub padding: usize,
    /// Rows and columns added at the bottom and right of the output.
    pub output_padding: usize,
    /// Nonlinearity `forward` applies after the convolution; `None`: linear.
    pub activation: Option<Activation>,
}

impl ConvTranspose2dConfig {
    /// Stride 1, no padding, no output padding, no activation (the bias always exists).
    pub fn new(c_in: usize, c_out: usize, kernel: usize) -> Self {
        ConvTranspose2dConfig {
            c_in,
            c_out,
            kernel,
            stride: 1,
            padding: 0,
            output_padding: 0,
            activation: None,
        }
    }

    /// With this stride.
    pub fn stride(self, stride: usize) -> Self {
        ConvTranspose2dConfig { stride, ..self }
    }

    /// With this padding.
    pub fn padding(self, padding: usize) -> Self {
        ConvTranspose2dConfig { padding, ..self }
    }

    /// With this output padding.
    pub fn output_padding(self, output_padding: usize) -> Self {
        ConvTranspose2dConfig {
            output_padding,
            ..self
        }
    }

    /// With `activation` applied by `forward`.
    pub fn activation(self, activation: Activation) -> Self {
        ConvTranspose2dConfig {
            activation: Some(activation),
            ..self
        }
    }
}

/// A square transposed convolution (`weight [Cin,Cout,k,k]`, `bias [Cout]`), Xavier-uniform.
#[derive(Debug, Clone)]
pub struct ConvTranspose2d {
    weight: Tensor,
    bias: Tensor,
    cfg: ConvTranspose2dConfig,
}

impl ConvTranspose2d {
    /// Creates `vb.weight` and `vb.bias` (zero).
    pub fn new(cfg: &ConvTranspose2dConfig, vb: VarBuilder) -> Result<Self> {
        check_kernel_stride("ConvTranspose2d", cfg.kernel, cfg.stride)?;
        let (c_in, c_out, k) = (cfg.c_in, cfg.c_out, cfg.kernel);
        let weight = vb.get_with_hints(
            (c_in, c_out, k, k),
            "weight",
            xavier_uniform(c_in, c_out, k, k),
        )?;
        let bias = vb.get_with_hints(c_out, "bias", Init::Const(0.0))?;
        Ok(ConvTranspose2d {
            weight,
            bias,
            cfg: *cfg,
        })
    }

    /// Applies the transposed convolution then the configured activation (ReLU fused).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, &self.weight, &self.bias)
    }

    /// [`ConvTranspose2d::forward`] on detached weights: nothing is kept for a backward.
    pub fn infer(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, &self.weight.detach(), &self.bias.detach())
    }

    /// The transposed convolution on the given weights, then the configured activation.
    fn apply(&self, x: &Tensor, w: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let c = &self.cfg;
        let b = Some(bias);
        let (s, p, op) = (c.stride, c.padding, c.output_padding);
        match c.activation {
            None => Ok(ops::conv_transpose2d(x, w, b, s, p, op)?),
            Some(Activation::Relu) => Ok(ops::conv_transpose2d_relu(x, w, b, s, p, op)?),
            Some(act) => act.apply(ops::conv_transpose2d(x, w, b, s, p, op)?),
        }
    }

    /// The configuration the layer was built from.
    pub fn config(&self) -> &ConvTranspose2dConfig {
        &self.cfg
    }
}

/// Shape of a [`ConvBn`]: `ConvBnConfig::new(c_in, c_out, 3).stride(2).activation(Relu)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConvBnConfig {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Side of the square kernel ("same"-style padding `(k − 1)/2`).
    pub kernel: usize,
    /// Stride in both directions.
    pub stride: usize,
    /// BatchNorm's variance epsilon.
    pub eps: f64,
    /// Nonlinearity after the BatchNorm; `None`: linear.
    pub activation: Option<Activation>,
}

impl ConvBnConfig {
    /// Stride 1, eps 1e-5 (PyTorch's default), no activation.
    pub fn new(c_in: usize, c_out: usize, kernel: usize) -> Self {
        ConvBnConfig {
            c_in,
            c_out,
            kernel,
            stride: 1,
            eps: 1e-5,
            activation: None,
        }
    }

    /// With this stride.
    pub fn stride(self, stride: usize) -> Self {
        ConvBnConfig { stride, ..self }
    }

    /// With `activation` after the BatchNorm.
    pub fn activation(self, activation: Activation) -> Self {
        ConvBnConfig {
            activation: Some(activation),
            ..self
        }
    }
}

/// Conv (no bias) + BatchNorm, optionally followed by an activation; BN state lives under `vb.bn`.
#[derive(Debug, Clone)]
pub struct ConvBn {
    conv: Conv2d,
    bn: BatchNorm,
    activation: Option<Activation>,
}

impl ConvBn {
    /// Creates `vb.conv.weight` and `vb.bn.{weight,bias,running_mean,running_var}`.
    pub fn new(cfg: &ConvBnConfig, vb: VarBuilder) -> Result<Self> {
        let conv_cfg = Conv2dConfig::new(cfg.c_in, cfg.c_out, cfg.kernel)
            .stride(cfg.stride)
            .no_bias();
        let conv = Conv2d::new(&conv_cfg, vb.pp("conv"))?;
        let bn = candle_nn::batch_norm(cfg.c_out, cfg.eps, vb.pp("bn"))?;
        Ok(ConvBn {
            conv,
            bn,
            activation: cfg.activation,
        })
    }

    /// Conv → BN (batch statistics and running-stat update when `train`) → optional activation.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.bn.forward_t(&self.conv.forward(x)?, train)?;
        match self.activation {
            Some(act) => act.apply(y),
            None => Ok(y),
        }
    }

    /// Forward-only inference (issue 24): the eval-mode BatchNorm folded into the convolution,
    /// `W' = W·γ/√(σ²+ε)`, `b' = β − μ·γ/√(σ²+ε)`, so the layer is one fused conv (+ ReLU)
    /// instead of a conv and four element-wise passes. Equal to `forward(x, false)` up to float
    /// reordering; the weights are detached, so nothing is kept for a backward.
    pub fn infer(&self, x: &Tensor) -> Result<Tensor> {
        let (weight, bias) = self.folded()?;
        self.conv.apply(x, &weight, Some(&bias), self.activation)
    }

    /// The conv weight and bias with the eval-mode BatchNorm folded in (see [`ConvBn::infer`]).
    fn folded(&self) -> Result<(Tensor, Tensor)> {
        let mean = self.bn.running_mean().detach();
        let var = self.bn.running_var().detach();
        let inv_std = (var + self.bn.eps())?.sqrt()?.recip()?;
        let gain = match self.bn.weight_and_bias() {
            Some((gamma, _)) => (gamma.detach() * &inv_std)?,
            None => inv_std,
        };
        let shift = (mean * &gain)?.neg()?;
        let bias = match self.bn.weight_and_bias() {
            Some((_, beta)) => (beta.detach() + shift)?,
            None => shift,
        };
        let c = gain.dim(0)?;
        let weight = self
            .conv
            .weight
            .detach()
            .broadcast_mul(&gain.reshape((c, 1, 1, 1))?)?;
        Ok((weight, bias))
    }
}

/// How many output channels of one ReLU layer were zero everywhere on a batch.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LayerActivity {
    /// Weight name of the layer (`enc1a`, `upconv3`, …).
    pub layer: String,
    /// Output channels of the layer.
    pub channels: usize,
    /// Channels that were never positive at any pixel of any image (under ReLU: dead).
    pub dead: usize,
}

impl LayerActivity {
    /// Counts the channels of `t [B, C, H, W]` that are ≤ 0 at every pixel of every image.
    pub fn of(layer: String, t: &Tensor) -> Result<Self> {
        // max over batch, height and width: a channel is dead when even its maximum is 0.
        let per_channel = t.transpose(0, 1)?.flatten_from(1)?.max(1)?;
        let v: Vec<f32> = per_channel.to_dtype(candle_core::DType::F32)?.to_vec1()?;
        Ok(LayerActivity {
            layer,
            channels: v.len(),
            dead: v.iter().filter(|&&m| m <= 0.0).count(),
        })
    }
}

/// Where a forward pass counts its hidden layers' dead channels: nowhere for a plain forward.
pub(crate) struct ActivityLog<'a>(Option<&'a mut Vec<LayerActivity>>);

impl<'a> ActivityLog<'a> {
    /// A log that records nothing (and builds no layer names).
    pub(crate) fn off() -> Self {
        ActivityLog(None)
    }

    /// A log that appends to `out`.
    pub(crate) fn counting(out: &'a mut Vec<LayerActivity>) -> Self {
        ActivityLog(Some(out))
    }

    /// Counts `t`'s dead channels under the name `layer()`; the name is built only when counting.
    pub(crate) fn record(&mut self, layer: impl FnOnce() -> String, t: &Tensor) -> Result<()> {
        if let Some(out) = self.0.as_deref_mut() {
            out.push(LayerActivity::of(layer(), t)?);
        }
        Ok(())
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
    fn config_constructors_read_as_the_layer() {
        let c = Conv2dConfig::new(3, 8, 7).stride(2);
        assert_eq!(
            (c.stride, c.padding, c.bias_init, c.activation),
            (2, 3, Some(0.0), None)
        );
        let c = Conv2dConfig::new(8, 1, 3)
            .bias_init(-4.0)
            .activation(Activation::Elu);
        assert_eq!((c.padding, c.bias_init), (1, Some(-4.0)));
        assert_eq!(c.activation, Some(Activation::Elu));
        assert_eq!(Conv2dConfig::new(4, 4, 1).no_bias().padding(2).padding, 2);
        let t = ConvTranspose2dConfig::new(8, 4, 3)
            .stride(2)
            .padding(1)
            .output_padding(1);
        assert_eq!((t.stride, t.padding, t.output_padding), (2, 1, 1));
        let b = ConvBnConfig::new(4, 16, 1)
            .stride(2)
            .activation(Activation::Relu);
        assert_eq!(
            (b.stride, b.eps, b.activation),
            (2, 1e-5, Some(Activation::Relu))
        );
    }

    #[test]
    fn layers_create_their_variables_and_apply_their_activation() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 1, DType::F32, &dev);
        let x = rand_tensor(&[1, 4, 9, 11], 2, &dev)
            .to_dtype(DType::F32)
            .unwrap();
        let lin = Conv2dConfig::new(4, 6, 3).stride(2);
        let a = Conv2d::new(&lin, vb.pp("a")).unwrap();
        let relu = Conv2d::new(&lin.activation(Activation::Relu), vb.pp("a")).unwrap();
        let elu = Conv2d::new(&lin.activation(Activation::Elu), vb.pp("a")).unwrap();
        let y = a.forward(&x).unwrap();
        assert_eq!(y.dims(), &[1, 6, 5, 6]);
        assert_close(&relu.forward(&x).unwrap(), &y.relu().unwrap(), 1e-6);
        assert_close(&elu.forward(&x).unwrap(), &y.elu(1.0).unwrap(), 1e-6);
        let up = ConvTranspose2dConfig::new(4, 2, 4).stride(2).padding(1);
        let up = ConvTranspose2d::new(&up, vb.pp("up")).unwrap();
        assert_eq!(up.forward(&x).unwrap().dims(), &[1, 2, 18, 22]);
        let bn = ConvBnConfig::new(4, 3, 3).activation(Activation::Relu);
        let bn = ConvBn::new(&bn, vb.pp("cb")).unwrap();
        let z = bn.forward(&x, true).unwrap();
        assert_eq!(z.dims(), &[1, 3, 9, 11]);
        assert!(
            z.flatten_all()
                .unwrap()
                .min(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                >= 0.0
        );
        let mut names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        names.sort();
        assert_eq!(
            names,
            [
                "a.bias",
                "a.weight",
                "cb.bn.bias",
                "cb.bn.running_mean",
                "cb.bn.running_var",
                "cb.bn.weight",
                "cb.conv.weight",
                "up.bias",
                "up.weight"
            ]
        );
    }

    #[test]
    fn a_zero_kernel_or_stride_is_a_config_error() {
        let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
        let e = Conv2d::new(&Conv2dConfig::new(3, 4, 0), vb.clone()).unwrap_err();
        assert!(matches!(e, ModelError::Config(_)), "{e}");
        let e = ConvTranspose2d::new(&ConvTranspose2dConfig::new(3, 4, 3).stride(0), vb);
        assert!(matches!(e, Err(ModelError::Config(_))));
    }
}
