//! vo-models: the networks of docs/protocols.md §4 (DispNet-VGG, ResNet50 depth, the pose network
//! with its mask decoder) and the compositional re-estimation of §2 (the contribution of
//! "Unsupervised Learning of Camera Pose with Compositional Re-estimation", WACV), and a seedable
//! variable store for deterministic initialisation. Every network convolves, pools and upsamples
//! through vo-kernels (`vo_kernels::conv`, `vo_kernels::tensor_ops`: the candle workaround ops of
//! docs/candle.md and the fast convolution kernels of issue 8). `torch` reads and writes
//! SfmLearner-Pytorch checkpoints of the same networks (issue 20).

pub mod depth;
pub mod disp_decoder;
pub mod dispnet;
pub mod error;
pub mod init;
pub mod layers;
pub mod memory;
pub mod model;
pub mod posenet;
pub mod reestimation;
pub mod resnet;
pub mod torch;

pub use depth::{DepthArch, DepthNet, DepthNetConfig, DepthOutput};
pub use dispnet::{DispNet, DispNetConfig};
pub use error::{ModelError, Result};
pub use init::{seeded_var_builder, trainable_param_count, trainable_vars};
pub use memory::{memory_limit_bytes, MemoryEstimate, MAX_INPUT_SIDE};
pub use model::{VoForward, VoModel, VoModelConfig};
pub use posenet::{PoseNet, PoseNetConfig, PoseOutput};
pub use reestimation::{
    compositional_reestimation, compositional_reestimation_with, ReestimationOptions,
    ReestimationOutput,
};
pub use resnet::{ResNet50Depth, ResNetDepthConfig};
