//! SfmLearner-Pytorch's `DispNetS` and `PoseExpNet` as vo's DispNet-VGG and pose network
//! (docs/protocols.md §4, "SfmLearner-Pytorch checkpoints"): the name of every tensor on both
//! sides, the architecture read off a checkpoint's shapes, and the full check of names and
//! shapes against the network vo builds.
//!
//! The two are the same networks layer for layer: `DispNetS`'s `convN.0` / `convN.2` are vo's
//! `encNa` / `encNb`, `upconvN.0`, `iconvN.0` and `predict_dispN.0` are `upconvN`, `iconvN`,
//! `dispN`; `PoseExpNet`'s `convN.0`, `pose_pred`, `upconvN.0` and `predict_maskN` are vo's
//! `convN`, `pred`, `mask.deconvN` and `mask.predN`.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

use super::{PthCheckpoint, Result, TorchError, TorchTensor};
use crate::depth::{DepthArch, DepthNetConfig};
use crate::layers::Activation;
use crate::model::VoModelConfig;
use crate::posenet::PoseNetConfig;
use crate::{seeded_var_builder, VoModel};

/// Parameters of the published `DispNetS`.
pub const DISPNETS_PARAMS: usize = 31_596_900;
/// Parameters of the published `PoseExpNet(nb_ref_imgs=2, output_exp=True)`.
pub const POSEEXPNET_PARAMS: usize = 3_340_388;

/// A PyTorch state dict: name → tensor, in module order.
pub type StateDict = Vec<(String, TorchTensor)>;

/// `(torch name, vo name)` of every `DispNetS` tensor, in its `state_dict` order.
pub fn dispnet_names() -> Vec<(String, String)> {
    let mut out = Vec::new();
    let mut both = |torch: String, vo: String| {
        for p in ["weight", "bias"] {
            out.push((format!("{torch}.{p}"), format!("depth.{vo}.{p}")));
        }
    };
    for i in 1..=7 {
        both(format!("conv{i}.0"), format!("enc{i}a"));
        both(format!("conv{i}.2"), format!("enc{i}b"));
    }
    for n in (1..=7).rev() {
        both(format!("upconv{n}.0"), format!("upconv{n}"));
    }
    for n in (1..=7).rev() {
        both(format!("iconv{n}.0"), format!("iconv{n}"));
    }
    for n in (1..=4).rev() {
        both(format!("predict_disp{n}.0"), format!("disp{n}"));
    }
    out
}

/// `(torch name, vo name)` of every `PoseExpNet` tensor (`output_exp` = `mask`).
pub fn posenet_names(mask: bool) -> Vec<(String, String)> {
    let mut out = Vec::new();
    let mut both = |torch: String, vo: String| {
        for p in ["weight", "bias"] {
            out.push((format!("{torch}.{p}"), format!("pose.{vo}.{p}")));
        }
    };
    for i in 1..=7 {
        both(format!("conv{i}.0"), format!("conv{i}"));
    }
    both("pose_pred".into(), "pred".into());
    if mask {
        for n in (1..=5).rev() {
            both(format!("upconv{n}.0"), format!("mask.deconv{n}"));
        }
        for n in (1..=4).rev() {
            both(format!("predict_mask{n}"), format!("mask.pred{n}"));
        }
    }
    out
}

fn shape_of<'a>(ck: &'a PthCheckpoint, name: &str) -> Option<&'a [usize]> {
    ck.tensors
        .iter()
        .find(|(n, _)| n == name)
        .map(|(_, t)| t.shape.as_slice())
}

/// The width multiplier whose widest layer (`published` channels) has `c` channels.
fn width_from(c: Option<usize>, published: usize) -> f64 {
    c.map_or(1.0, |c| c as f64 / published as f64)
}

/// vo's model configuration for a `DispNetS` + `PoseExpNet` pair, read off their shapes: the
/// width multipliers from the deepest conv (512 and 256 channels published), the snippet length
/// from the pose net's input channels, the mask decoder from its presence; ReLU, re-estimation
/// `steps`. Shapes that do not fit are reported by [`to_vo_tensors`].
pub fn infer_config(disp: &PthCheckpoint, pose: &PthCheckpoint, steps: usize) -> VoModelConfig {
    let depth_width = width_from(shape_of(disp, "conv7.0.weight").map(|s| s[0]), 512);
    let pose_width = width_from(shape_of(pose, "conv7.0.weight").map(|s| s[0]), 256);
    let in_ch = shape_of(pose, "conv1.0.weight").and_then(|s| s.get(1).copied());
    let num_frames = in_ch.map_or(3, |c| (c / 3).max(2));
    let mask = pose
        .tensors
        .iter()
        .any(|(n, _)| n.starts_with("upconv") || n.starts_with("predict_mask"));
    VoModelConfig {
        depth: DepthNetConfig {
            arch: DepthArch::DispNet,
            width_mult: depth_width,
            activation: Activation::Relu,
            ..DepthNetConfig::default()
        },
        pose: PoseNetConfig {
            num_frames,
            width_mult: pose_width,
            mask,
            activation: Activation::Relu,
        },
        steps,
        ..VoModelConfig::default()
    }
}

/// The shape of every variable of the vo model `cfg` builds, by vo name.
pub fn vo_shapes(cfg: &VoModelConfig) -> crate::Result<HashMap<String, Vec<usize>>> {
    let vm = VarMap::new();
    VoModel::new(cfg, seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu))?;
    let data = vm
        .data()
        .lock()
        .map_err(|_| crate::ModelError::Config("variable store poisoned".into()))?;
    Ok(data
        .iter()
        .map(|(n, v)| (n.clone(), v.dims().to_vec()))
        .collect())
}

/// Checks one checkpoint against `names` (torch → vo) and `shapes` (vo's), naming every missing,
/// unexpected and misshapen tensor; returns vo name → tensor.
fn map_one(
    path: &Path,
    ck: &PthCheckpoint,
    names: &[(String, String)],
    shapes: &HashMap<String, Vec<usize>>,
    out: &mut HashMap<String, Tensor>,
) -> Result<()> {
    let by_torch: HashMap<&str, &TorchTensor> =
        ck.tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
    let known: HashSet<&str> = names.iter().map(|(t, _)| t.as_str()).collect();
    let mut missing = Vec::new();
    let mut misshapen = Vec::new();
    for (torch, vo) in names {
        let want = shapes.get(vo).map(Vec::as_slice).unwrap_or(&[]);
        match by_torch.get(torch.as_str()) {
            None => missing.push(format!("{torch} {want:?}")),
            Some(t) if t.shape != want => {
                misshapen.push(format!("{torch} is {:?}, expected {want:?}", t.shape))
            }
            Some(t) => {
                let tensor = Tensor::from_vec(t.data.clone(), t.shape.as_slice(), &Device::Cpu)
                    .map_err(|e| TorchError::Format {
                        path: path.to_path_buf(),
                        msg: format!("{torch}: {e}"),
                    })?;
                out.insert(vo.clone(), tensor);
            }
        }
    }
    let unexpected: Vec<&str> = ck
        .tensors
        .iter()
        .map(|(n, _)| n.as_str())
        .filter(|n| !known.contains(n))
        .collect();
    let mut parts = Vec::new();
    if !missing.is_empty() {
        parts.push(format!("missing {}: {}", missing.len(), missing.join(", ")));
    }
    if !unexpected.is_empty() {
        parts.push(format!(
            "unexpected {}: {}",
            unexpected.len(),
            unexpected.join(", ")
        ));
    }
    if !misshapen.is_empty() {
        parts.push(format!(
            "wrong shape {}: {}",
            misshapen.len(),
            misshapen.join(", ")
        ));
    }
    if parts.is_empty() {
        return Ok(());
    }
    Err(TorchError::Mapping {
        path: path.to_path_buf(),
        msg: format!(
            "is not the {} that its shapes describe ({} tensors): {}",
            if names[0].1.starts_with("depth.") {
                "DispNetS"
            } else {
                "PoseExpNet"
            },
            names.len(),
            parts.join("; ")
        ),
    })
}

/// vo's variables (`depth.*`, `pose.*`) from a `DispNetS` and a `PoseExpNet` checkpoint, after
/// checking every name and shape against the network `cfg` builds.
pub fn to_vo_tensors(
    cfg: &VoModelConfig,
    disp: (&Path, &PthCheckpoint),
    pose: (&Path, &PthCheckpoint),
) -> Result<HashMap<String, Tensor>> {
    let shapes = vo_shapes(cfg).map_err(|e| TorchError::Mapping {
        path: disp.0.to_path_buf(),
        msg: format!("the architecture read off the checkpoints cannot be built: {e}"),
    })?;
    let mut out = HashMap::new();
    map_one(disp.0, disp.1, &dispnet_names(), &shapes, &mut out)?;
    map_one(
        pose.0,
        pose.1,
        &posenet_names(cfg.pose.mask),
        &shapes,
        &mut out,
    )?;
    Ok(out)
}

/// The `DispNetS` and `PoseExpNet` state dicts (in their modules' order) of vo's variables;
/// `None` names the first variable that is missing.
pub fn from_vo_tensors(
    tensors: &HashMap<String, Tensor>,
    mask: bool,
) -> std::result::Result<(StateDict, StateDict), String> {
    let convert = |names: Vec<(String, String)>| {
        names
            .into_iter()
            .map(|(torch, vo)| {
                let t = tensors
                    .get(&vo)
                    .ok_or_else(|| format!("the weights have no `{vo}`"))?;
                let data = t
                    .to_dtype(DType::F32)
                    .and_then(|t| t.flatten_all())
                    .and_then(|t| t.to_vec1::<f32>())
                    .map_err(|e| format!("{vo}: {e}"))?;
                Ok((
                    torch,
                    TorchTensor {
                        shape: t.dims().to_vec(),
                        data,
                    },
                ))
            })
            .collect::<std::result::Result<Vec<_>, String>>()
    };
    Ok((convert(dispnet_names())?, convert(posenet_names(mask))?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::torch::PthFormat;

    fn fake(names: &[(String, String)], shapes: &HashMap<String, Vec<usize>>) -> PthCheckpoint {
        PthCheckpoint {
            tensors: names
                .iter()
                .map(|(t, v)| {
                    let shape = shapes[v].clone();
                    let n = shape.iter().product();
                    (
                        t.clone(),
                        TorchTensor {
                            shape,
                            data: vec![0.5; n],
                        },
                    )
                })
                .collect(),
            epoch: None,
            format: PthFormat::Zip,
        }
    }

    #[test]
    fn the_published_shapes_map_onto_every_vo_variable() {
        let cfg = VoModelConfig {
            steps: 1,
            ..VoModelConfig::default()
        };
        let shapes = vo_shapes(&cfg).unwrap();
        let count = |names: &[(String, String)]| -> usize {
            names
                .iter()
                .map(|(_, v)| shapes[v].iter().product::<usize>())
                .sum()
        };
        assert_eq!(count(&dispnet_names()), DISPNETS_PARAMS);
        assert_eq!(count(&posenet_names(true)), POSEEXPNET_PARAMS);
        assert_eq!(
            dispnet_names().len() + posenet_names(true).len(),
            shapes.len(),
            "every vo variable has a torch name"
        );
        let disp = fake(&dispnet_names(), &shapes);
        let pose = fake(&posenet_names(true), &shapes);
        assert_eq!(infer_config(&disp, &pose, 1), cfg);
        let p = Path::new("x.pth.tar");
        let out = to_vo_tensors(&cfg, (p, &disp), (p, &pose)).unwrap();
        assert_eq!(out.len(), shapes.len());
        let (d, q) = from_vo_tensors(&out, true).unwrap();
        assert_eq!((d, q), (disp.tensors, pose.tensors));
    }

    #[test]
    fn every_missing_extra_and_misshapen_tensor_is_named() {
        // Width 1/16 (the parity fixture's): the full-width shapes are checked above.
        let mut cfg = VoModelConfig {
            steps: 1,
            ..VoModelConfig::default()
        };
        cfg.depth.width_mult = 0.0625;
        cfg.pose.width_mult = 0.0625;
        let shapes = vo_shapes(&cfg).unwrap();
        let mut disp = fake(&dispnet_names(), &shapes);
        disp.tensors
            .retain(|(n, _)| n != "iconv3.0.bias" && n != "conv2.2.weight");
        disp.tensors[0].1.shape = vec![1, 2, 3];
        disp.tensors.push((
            "bn.running_mean".into(),
            TorchTensor {
                shape: vec![1],
                data: vec![0.0],
            },
        ));
        let pose = fake(&posenet_names(true), &shapes);
        let p = Path::new("dispnet_model_best.pth.tar");
        let e = to_vo_tensors(&cfg, (p, &disp), (p, &pose)).unwrap_err();
        assert!(matches!(e, TorchError::Mapping { .. }));
        let e = e.to_string();
        for part in [
            "dispnet_model_best.pth.tar",
            "missing 2: conv2.2.weight [4, 4, 5, 5], iconv3.0.bias [4]",
            "unexpected 1: bn.running_mean",
            "wrong shape 1: conv1.0.weight is [1, 2, 3], expected [4, 3, 7, 7]",
        ] {
            assert!(e.contains(part), "{part} not in {e}");
        }
    }
}
