//! Conv building blocks over [`crate::ops`]: every convolution of every network goes through
//! `ops::conv2d` / `ops::conv_transpose2d`.

use candle_core::Tensor;
use candle_nn::{BatchNorm, Init, ModuleT, VarBuilder};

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
    /// `max(0, x)`: PROTOCOLS.md §4 (fused into the CPU convolution kernels).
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

/// A square 2-D convolution with "same"-style padding `(k − 1)/2`, Xavier-uniform weights
/// (`weight [Cout,Cin,k,k]`) and an optional zero-initialised bias (`bias [Cout]`).
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: usize,
    padding: usize,
}

impl Conv2d {
    /// Creates `vb.weight` (and `vb.bias` when `bias`).
    pub fn new(
        vb: VarBuilder,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        bias: bool,
    ) -> Result<Self> {
        Self::with_bias_init(vb, c_in, c_out, kernel, stride, bias.then_some(0.0))
    }

    /// As [`Conv2d::new`], with the bias (when `Some`) initialised to the given constant.
    pub fn with_bias_init(
        vb: VarBuilder,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        bias_init: Option<f64>,
    ) -> Result<Self> {
        let weight = vb.get_with_hints(
            (c_out, c_in, kernel, kernel),
            "weight",
            xavier_uniform(c_in, c_out, kernel, kernel),
        )?;
        let bias = match bias_init {
            Some(b) => Some(vb.get_with_hints(c_out, "bias", Init::Const(b))?),
            None => None,
        };
        Ok(Conv2d {
            weight,
            bias,
            stride,
            padding: (kernel - 1) / 2,
        })
    }

    /// Applies the convolution (no activation).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(ops::conv2d(
            x,
            &self.weight,
            self.bias.as_ref(),
            self.stride,
            self.padding,
        )?)
    }

    /// Applies the convolution then ReLU, fused.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        Ok(ops::conv2d_relu(
            x,
            &self.weight,
            self.bias.as_ref(),
            self.stride,
            self.padding,
        )?)
    }

    /// Applies the convolution then `act` (ReLU fused, ELU as a separate op).
    pub fn forward_act(&self, x: &Tensor, act: Activation) -> Result<Tensor> {
        match act {
            Activation::Relu => self.forward_relu(x),
            Activation::Elu => Ok(self.forward(x)?.elu(1.0)?),
        }
    }

    /// The weight tensor `[Cout, Cin, k, k]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
}

/// A square transposed convolution (`weight [Cin,Cout,k,k]`, `bias [Cout]`), Xavier-uniform.
#[derive(Debug, Clone)]
pub struct ConvTranspose2d {
    weight: Tensor,
    bias: Tensor,
    stride: usize,
    padding: usize,
    output_padding: usize,
}

impl ConvTranspose2d {
    /// Creates `vb.weight` and `vb.bias`.
    pub fn new(
        vb: VarBuilder,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        output_padding: usize,
    ) -> Result<Self> {
        let weight = vb.get_with_hints(
            (c_in, c_out, kernel, kernel),
            "weight",
            xavier_uniform(c_in, c_out, kernel, kernel),
        )?;
        let bias = vb.get_with_hints(c_out, "bias", Init::Const(0.0))?;
        Ok(ConvTranspose2d {
            weight,
            bias,
            stride,
            padding,
            output_padding,
        })
    }

    /// Applies the transposed convolution then ReLU, fused.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        Ok(ops::conv_transpose2d_relu(
            x,
            &self.weight,
            Some(&self.bias),
            self.stride,
            self.padding,
            self.output_padding,
        )?)
    }

    /// Applies the transposed convolution then `act` (ReLU fused, ELU as a separate op).
    pub fn forward_act(&self, x: &Tensor, act: Activation) -> Result<Tensor> {
        match act {
            Activation::Relu => self.forward_relu(x),
            Activation::Elu => Ok(self.forward(x)?.elu(1.0)?),
        }
    }

    /// Applies the transposed convolution (no activation).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(ops::conv_transpose2d(
            x,
            &self.weight,
            Some(&self.bias),
            self.stride,
            self.padding,
            self.output_padding,
        )?)
    }
}

/// Conv (no bias) + BatchNorm, optionally followed by ReLU; BN state lives under `vb.bn`.
#[derive(Debug, Clone)]
pub struct ConvBn {
    conv: Conv2d,
    bn: BatchNorm,
    relu: bool,
}

impl ConvBn {
    /// Creates `vb.conv.weight` and `vb.bn.{weight,bias,running_mean,running_var}`.
    pub fn new(
        vb: VarBuilder,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        relu: bool,
    ) -> Result<Self> {
        let conv = Conv2d::new(vb.pp("conv"), c_in, c_out, kernel, stride, false)?;
        let bn = candle_nn::batch_norm(c_out, 1e-5, vb.pp("bn"))?;
        Ok(ConvBn { conv, bn, relu })
    }

    /// Conv → BN (batch statistics and running-stat update when `train`) → optional ReLU.
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.bn.forward_t(&self.conv.forward(x)?, train)?;
        Ok(if self.relu { y.relu()? } else { y })
    }
}

/// `scale · sigmoid(x) + 0.01`: the disparity heads of DispNet (10) and ResNet50 (5).
pub fn disp_activation(x: &Tensor, scale: f64) -> Result<Tensor> {
    Ok(candle_nn::ops::sigmoid(x)?.affine(scale, 0.01)?)
}
