//! The whole model (depth + pose networks, re-estimation steps) built from one config, with
//! stable weight names `depth.*` and `pose.*`.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::depth::{DepthNet, DepthNetConfig, DepthOutput};
use crate::error::{ModelError, Result};
use crate::init::seeded_var_builder;
use crate::posenet::{PoseNet, PoseNetConfig};
use vo_geometry::warp::Padding;

use crate::reestimation::{
    compositional_reestimation_with, reestimate_poses, ReestimationOptions, ReestimationOutput,
};

/// Configuration of the full model (serialised into checkpoints and run configs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VoModelConfig {
    /// Depth network.
    pub depth: DepthNetConfig,
    /// Pose network.
    pub pose: PoseNetConfig,
    /// Re-estimation steps r (the paper trains with 2).
    pub steps: usize,
    /// What the re-estimation's and the loss's bilinear sampler reads outside the source image
    /// (the spec: zeros).
    #[serde(default)]
    pub warp_padding: Padding,
}

impl Default for VoModelConfig {
    fn default() -> Self {
        VoModelConfig {
            depth: DepthNetConfig::default(),
            pose: PoseNetConfig::default(),
            steps: 2,
            warp_padding: Padding::Zeros,
        }
    }
}

/// Output of [`VoModel::forward`] on one batch of snippets.
#[derive(Debug, Clone)]
pub struct VoForward {
    /// Multi-scale target disparities.
    pub depth: DepthOutput,
    /// Poses, increments, masks and final warps of the re-estimation loop.
    pub reestimation: ReestimationOutput,
}

/// What [`VoModel::infer_depth`] returns: the full-resolution prediction only.
#[derive(Debug, Clone)]
pub struct DepthInference {
    /// Disparity `[B, 1, H, W]` (1/depth) at the input's resolution.
    pub disparity: Tensor,
}

impl DepthInference {
    /// Depth `1/disp`, `[B, 1, H, W]`.
    pub fn depth(&self) -> Result<Tensor> {
        Ok(self.disparity.recip()?)
    }
}

/// What [`VoModel::infer_poses`] returns: every step's accumulated transforms, nothing else.
#[derive(Debug, Clone)]
pub struct PoseInference {
    /// `Tⁱ_{t→s}` after each step, per source in temporal order: `[step][source]` → `[B, 4, 4]`.
    pub t_tgt_to_src: Vec<Vec<Tensor>>,
}

impl PoseInference {
    /// The final `Tʳ_{t→s}` per source.
    pub fn final_t_tgt_to_src(&self) -> &[Tensor] {
        self.t_tgt_to_src
            .last()
            .map(|v| v.as_slice())
            .unwrap_or(&[])
    }
}

/// Depth network (under `depth.`) and pose network (under `pose.`).
#[derive(Debug, Clone)]
pub struct VoModel {
    /// The depth network.
    pub depth: DepthNet,
    /// The pose network (shared by all re-estimation steps).
    pub pose: PoseNet,
    /// The configuration it was built from.
    pub config: VoModelConfig,
}

impl VoModel {
    /// Builds both networks under `vb.pp("depth")` and `vb.pp("pose")`.
    pub fn new(cfg: &VoModelConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.steps == 0 {
            return Err(ModelError::Config(
                "steps (re-estimation steps) must be at least 1".into(),
            ));
        }
        Ok(VoModel {
            depth: DepthNet::new(&cfg.depth, vb.pp("depth"))?,
            pose: PoseNet::new(&cfg.pose, vb.pp("pose"))?,
            config: *cfg,
        })
    }

    /// Builds a fresh model with weights drawn deterministically from `seed`; the returned
    /// `VarMap` holds every variable (save / load checkpoints through it).
    pub fn new_seeded(
        cfg: &VoModelConfig,
        seed: u64,
        dtype: DType,
        device: &Device,
    ) -> Result<(VarMap, Self)> {
        let varmap = VarMap::new();
        let model = VoModel::new(cfg, seeded_var_builder(&varmap, seed, dtype, device))?;
        Ok((varmap, model))
    }

    /// Depth once on the target, then `config.steps` re-estimation steps with the
    /// full-resolution depth; `train` matters only for BatchNorm.
    pub fn forward(
        &self,
        target: &Tensor,
        sources: &[Tensor],
        intrinsics: &Tensor,
        train: bool,
    ) -> Result<VoForward> {
        let depth = self.depth.forward(target, train)?;
        let target_depth = depth.depth(0)?;
        // Training needs the masks for the loss; neither needs the final full-resolution warp
        // (the loss warps every scale itself).
        let opts = ReestimationOptions {
            padding: self.config.warp_padding,
            ..if train {
                ReestimationOptions::TRAINING
            } else {
                ReestimationOptions::POSES_ONLY
            }
        };
        let reestimation = compositional_reestimation_with(
            &self.pose,
            target,
            sources,
            &target_depth,
            intrinsics,
            self.config.steps,
            opts,
        )?;
        Ok(VoForward {
            depth,
            reestimation,
        })
    }

    /// Forward-only depth (issue 24, the path `vo infer` and the evaluations run): the
    /// full-resolution disparity of `images [B,3,H,W]` in eval mode, without the coarser
    /// scales' outputs, with nothing recorded for a backward and every activation freed once
    /// read. Equal to `forward(…, false).depth.disparities[0]`.
    /// Runs on rayon's pool ([`vo_kernels::pool::on_pool`]): its ~30 kernels are joined there.
    pub fn infer_depth(&self, images: &Tensor) -> Result<DepthInference> {
        vo_kernels::pool::on_pool(|| {
            Ok(DepthInference {
                disparity: self.depth.infer_disparity(images)?,
            })
        })
    }

    /// Forward-only poses (issue 24): `steps` re-estimation steps on `B` snippets (`target`,
    /// `sources` as [`VoModel::forward`]; `intrinsics [B,3,3]`) with the model's warp padding.
    /// The target's depth is `target_depth [B,1,H,W]` when the caller already has it (`vo
    /// infer` predicts every frame's depth anyway), else predicted here by
    /// [`VoModel::infer_depth`]. No mask decoder, no final warp, nothing kept for a backward.
    /// Equal to `forward(…, false).reestimation.t_tgt_to_src` when `steps = config.steps`.
    /// Runs on rayon's pool, as [`VoModel::infer_depth`].
    pub fn infer_poses(
        &self,
        target: &Tensor,
        sources: &[Tensor],
        intrinsics: &Tensor,
        steps: usize,
        target_depth: Option<&Tensor>,
    ) -> Result<PoseInference> {
        let predicted;
        let depth = match target_depth {
            Some(d) => d,
            None => {
                predicted = self.infer_depth(target)?.depth()?;
                &predicted
            }
        };
        let t_tgt_to_src = vo_kernels::pool::on_pool(|| {
            reestimate_poses(
                &self.pose,
                target,
                sources,
                depth,
                intrinsics,
                steps,
                self.config.warp_padding,
            )
        })?;
        Ok(PoseInference { t_tgt_to_src })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::depth::DepthArch;
    use crate::init::named_vars;
    use vo_kernels::testutil::{rand_tensor, values};

    fn small_cfg() -> VoModelConfig {
        VoModelConfig {
            depth: DepthNetConfig {
                arch: DepthArch::DispNet,
                width_mult: 0.0625,
                disp_bias_init: 0.0,
                min_channels: 4,
                activation: crate::layers::Activation::Relu,
            },
            pose: PoseNetConfig {
                num_frames: 3,
                width_mult: 0.0625,
                mask: true,
                activation: crate::layers::Activation::Relu,
            },
            steps: 2,
            warp_padding: Padding::Zeros,
        }
    }

    #[test]
    fn config_json_roundtrip() {
        let cfg = small_cfg();
        let s = serde_json::to_string(&cfg).unwrap();
        let back: VoModelConfig = serde_json::from_str(&s).unwrap();
        assert_eq!(back, cfg);
        let e = serde_json::from_str::<VoModelConfig>(
            r#"{"depth":{"arch":"dispnet","width_mult":1.0}}"#,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("missing field"), "{e}");
        // A config written before `warp_padding` existed loads with the spec's zeros.
        let mut v: serde_json::Value = serde_json::from_str(&s).unwrap();
        assert_eq!(v["warp_padding"], "zeros");
        v.as_object_mut().unwrap().remove("warp_padding");
        assert_eq!(serde_json::from_value::<VoModelConfig>(v).unwrap(), cfg);
    }

    #[test]
    fn border_padding_changes_only_the_warps() {
        let dev = Device::Cpu;
        let zeros = small_cfg();
        let border = VoModelConfig {
            warp_padding: Padding::Border,
            ..zeros
        };
        let (_, mz) = VoModel::new_seeded(&zeros, 7, DType::F32, &dev).unwrap();
        let (_, mb) = VoModel::new_seeded(&border, 7, DType::F32, &dev).unwrap();
        let img = |seed: f64| {
            let v: Vec<f32> = (0..3 * 32 * 64)
                .map(|i| ((i as f64 * 0.37 + seed).sin() * 0.8) as f32)
                .collect();
            Tensor::from_vec(v, (1, 3, 32, 64), &dev).unwrap()
        };
        let k = Tensor::new(&[[[40f32, 0., 32.], [0., 40., 16.], [0., 0., 1.]]], &dev).unwrap();
        let (t, s) = (img(0.0), [img(1.0), img(2.0)]);
        let (a, b) = (
            mz.forward(&t, &s, &k, false).unwrap(),
            mb.forward(&t, &s, &k, false).unwrap(),
        );
        let flat = |x: &Tensor| x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        // Same weights, same depth; the first pose step sees unwarped sources either way.
        assert_eq!(flat(&a.depth.disparities[0]), flat(&b.depth.disparities[0]));
        assert_eq!(
            flat(&a.reestimation.t_tgt_to_src[0][0]),
            flat(&b.reestimation.t_tgt_to_src[0][0])
        );
        // The second step sees sources re-warped with different out-of-image reads.
        assert_ne!(
            flat(&a.reestimation.t_tgt_to_src[1][0]),
            flat(&b.reestimation.t_tgt_to_src[1][0])
        );
    }

    #[test]
    fn seeded_models_match_and_forward_runs() {
        let dev = Device::Cpu;
        let cfg = small_cfg();
        let (vm_a, model) = VoModel::new_seeded(&cfg, 42, DType::F32, &dev).unwrap();
        let (vm_b, _) = VoModel::new_seeded(&cfg, 42, DType::F32, &dev).unwrap();
        let (vm_c, _) = VoModel::new_seeded(&cfg, 43, DType::F32, &dev).unwrap();
        let (a, b, c) = (named_vars(&vm_a), named_vars(&vm_b), named_vars(&vm_c));
        assert_eq!(a.len(), b.len());
        assert!(a
            .iter()
            .all(|(n, _)| n.starts_with("depth.") || n.starts_with("pose.")));
        assert!(a.iter().any(|(n, _)| n == "depth.enc1a.weight"));
        assert!(a.iter().any(|(n, _)| n == "pose.mask.deconv5.weight"));
        for ((na, va), (nb, vb)) in a.iter().zip(&b) {
            assert_eq!(na, nb);
            assert_eq!(values(va.as_tensor()), values(vb.as_tensor()), "{na}");
        }
        let (_, wa) = a.iter().find(|(n, _)| n == "pose.conv1.weight").unwrap();
        let (_, wc) = c.iter().find(|(n, _)| n == "pose.conv1.weight").unwrap();
        assert_ne!(values(wa.as_tensor()), values(wc.as_tensor()));

        let img = |seed| {
            rand_tensor(&[1, 3, 16, 32], seed, &dev)
                .to_dtype(DType::F32)
                .unwrap()
        };
        let k = Tensor::from_vec(
            vec![20f32, 0., 16., 0., 20., 8., 0., 0., 1.],
            (1, 3, 3),
            &dev,
        )
        .unwrap();
        let out = model.forward(&img(1), &[img(2), img(3)], &k, true).unwrap();
        assert_eq!(out.depth.disparities.len(), 4);
        assert_eq!(out.reestimation.t_tgt_to_src.len(), 2);
        // Training: masks for the loss, no final warp (the loss warps each scale itself).
        assert!(out.reestimation.warped.is_empty());
        assert_eq!(out.reestimation.masks.as_ref().unwrap().len(), 4);
        assert_eq!(out.reestimation.final_t_tgt_to_src().len(), 2);
        // Inference: the same poses without the mask decoder.
        let eval = model
            .forward(&img(1), &[img(2), img(3)], &k, false)
            .unwrap();
        assert!(eval.reestimation.masks.is_none());
        assert_eq!(
            values(&eval.reestimation.final_t_tgt_to_src()[1]),
            values(&out.reestimation.final_t_tgt_to_src()[1])
        );
    }

    #[test]
    fn checkpoint_roundtrip_keeps_weights_and_bn_stats() {
        let dev = Device::Cpu;
        let mut cfg = small_cfg();
        cfg.depth.arch = DepthArch::ResNet50;
        let (vm_a, model_a) = VoModel::new_seeded(&cfg, 5, DType::F32, &dev).unwrap();
        let x = rand_tensor(&[2, 3, 16, 24], 4, &dev)
            .to_dtype(DType::F32)
            .unwrap();
        // A training-mode pass moves the running statistics away from their init.
        model_a.depth.forward(&x, true).unwrap();
        let path =
            std::env::temp_dir().join(format!("vo-models-ckpt-{}.safetensors", std::process::id()));
        vm_a.save(&path).unwrap();
        let (mut vm_b, model_b) = VoModel::new_seeded(&cfg, 6, DType::F32, &dev).unwrap();
        vm_b.load(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        for ((na, va), (nb, vb)) in named_vars(&vm_a).iter().zip(&named_vars(&vm_b)) {
            assert_eq!(na, nb);
            assert_eq!(values(va.as_tensor()), values(vb.as_tensor()), "{na}");
        }
        let da = model_a.depth.forward(&x, false).unwrap();
        let db = model_b.depth.forward(&x, false).unwrap();
        assert_eq!(values(&da.disparities[0]), values(&db.disparities[0]));
    }

    /// A smooth 2-snippet batch at 32×64 and its intrinsics.
    fn batch2(dev: &Device) -> (Tensor, Vec<Tensor>, Tensor) {
        let img = |seed: f64| {
            let v: Vec<f32> = (0..2 * 3 * 32 * 64)
                .map(|i| ((i as f64 * 0.37 + seed).sin() * 0.8) as f32)
                .collect();
            Tensor::from_vec(v, (2, 3, 32, 64), dev).unwrap()
        };
        let k1 = [40f32, 0., 32., 0., 40., 16., 0., 0., 1.];
        let k = Tensor::from_vec([k1, k1].concat(), (2, 3, 3), dev).unwrap();
        (img(0.0), vec![img(1.0), img(2.0)], k)
    }

    #[test]
    fn inference_equals_the_eval_forward_bit_for_bit_and_records_no_graph() {
        let dev = Device::Cpu;
        for padding in [Padding::Zeros, Padding::Border] {
            let cfg = VoModelConfig {
                warp_padding: padding,
                ..small_cfg()
            };
            // Seeded weights are variables: the training forward records a graph.
            let (_, model) = VoModel::new_seeded(&cfg, 11, DType::F32, &dev).unwrap();
            let (t, s, k) = batch2(&dev);
            let eval = model.forward(&t, &s, &k, false).unwrap();
            let depth = model.infer_depth(&t).unwrap();
            assert!(eval.depth.disparities[0].track_op() && !depth.disparity.track_op());
            // DispNet has no BatchNorm: the same kernels on the same values, bit for bit.
            assert_eq!(values(&depth.disparity), values(&eval.depth.disparities[0]));
            let poses = model.infer_poses(&t, &s, &k, 2, None).unwrap();
            let given = model
                .infer_poses(&t, &s, &k, 2, Some(&depth.depth().unwrap()))
                .unwrap();
            assert_eq!(poses.t_tgt_to_src.len(), 2);
            for (step, per_src) in eval.reestimation.t_tgt_to_src.iter().enumerate() {
                for (src, want) in per_src.iter().enumerate() {
                    let got = &poses.t_tgt_to_src[step][src];
                    assert!(!got.track_op(), "step {step} source {src} kept a graph");
                    assert_eq!(
                        values(got),
                        values(want),
                        "{padding:?} step {step} src {src}"
                    );
                    assert_eq!(values(&given.t_tgt_to_src[step][src]), values(want));
                }
            }
            assert_eq!(poses.final_t_tgt_to_src().len(), 2);
            // One step is the first step of two.
            let one = model.infer_poses(&t, &s, &k, 1, None).unwrap();
            assert_eq!(
                values(&one.final_t_tgt_to_src()[1]),
                values(&poses.t_tgt_to_src[0][1])
            );
        }
    }

    #[test]
    fn resnet_inference_folds_batchnorm_within_float_reordering() {
        let dev = Device::Cpu;
        let mut cfg = small_cfg();
        cfg.depth.arch = DepthArch::ResNet50;
        let (_, model) = VoModel::new_seeded(&cfg, 5, DType::F32, &dev).unwrap();
        let (t, s, k) = batch2(&dev);
        // Training-mode passes move the running statistics off their 0 / 1 init, so the fold
        // has real statistics to fold.
        for _ in 0..3 {
            model.depth.forward(&t, true).unwrap();
        }
        let eval = model.forward(&t, &s, &k, false).unwrap();
        let got = model.infer_depth(&t).unwrap().disparity;
        let want = &eval.depth.disparities[0];
        assert_eq!(got.dims(), want.dims());
        // Disparities lie in [0.01, 5.01]: 1e-4 relative is float reordering, not a change.
        let (g, w) = (values(&got), values(want));
        let worst = g
            .iter()
            .zip(&w)
            .map(|(a, b)| (a - b).abs() / b.abs().max(1e-2))
            .fold(0.0, f64::max);
        assert!(
            worst < 1e-4,
            "folded BatchNorm differs by {worst:e} relative"
        );
        let poses = model.infer_poses(&t, &s, &k, 2, None).unwrap();
        for (a, b) in poses
            .final_t_tgt_to_src()
            .iter()
            .zip(eval.reestimation.final_t_tgt_to_src())
        {
            let d = values(a)
                .iter()
                .zip(values(b))
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max);
            assert!(d < 1e-5, "poses differ by {d:e}");
        }
    }

    #[test]
    fn inference_input_errors_are_typed() {
        let dev = Device::Cpu;
        let (_, model) = VoModel::new_seeded(&small_cfg(), 1, DType::F32, &dev).unwrap();
        let (t, s, k) = batch2(&dev);
        let e = model.infer_poses(&t, &s, &k, 0, None).unwrap_err();
        assert!(
            matches!(e, ModelError::Config(_)) && e.to_string().contains("1 step"),
            "{e}"
        );
        let e = model.infer_poses(&t, &s[..1], &k, 1, None).unwrap_err();
        assert!(
            matches!(e, ModelError::Input(_)) && e.to_string().contains("sources"),
            "{e}"
        );
        let bad_depth = Tensor::ones((2, 1, 16, 64), DType::F32, &dev).unwrap();
        let e = model
            .infer_poses(&t, &s, &k, 1, Some(&bad_depth))
            .unwrap_err();
        assert!(
            e.to_string()
                .contains("target_depth must be [2, 1, 32, 64]"),
            "{e}"
        );
        let gray = Tensor::ones((1, 1, 32, 64), DType::F32, &dev).unwrap();
        let e = model.infer_depth(&gray).unwrap_err();
        assert!(e.to_string().contains("input channels"), "{e}");
    }

    #[test]
    fn zero_steps_is_a_config_error() {
        let mut cfg = small_cfg();
        cfg.steps = 0;
        let e = match VoModel::new_seeded(&cfg, 1, DType::F32, &Device::Cpu) {
            Ok(_) => panic!("zero steps accepted"),
            Err(e) => e.to_string(),
        };
        assert!(e.contains("steps"), "{e}");
    }
}
