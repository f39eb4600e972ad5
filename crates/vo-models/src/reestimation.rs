//! Compositional re-estimation, the contribution of "Unsupervised Learning of Camera Pose with
//! Compositional Re-estimation" (WACV), docs/protocols.md §2.
//! Implements eqs. (2)–(4) of docs/protocols.md.
//!
//! `T⁰ = I`, `I⁰_s = I_s`; step i: `ΔTⁱ = PoseNet(I_t, I^{i−1}_s)`, `Tⁱ = ΔTⁱ·T^{i−1}` (ΔT on
//! the left), `Iⁱ_s = inverse_warp(I_s, D_t, Tⁱ, K)` from the ORIGINAL source. Nothing is
//! detached, so the loss on the final warp trains every step; the mask comes from the last step.

use candle_core::Tensor;
use vo_geometry::warp::{compose_mats, inverse_warp_padded, pose_vec_to_mat, Padding};

use crate::error::{ModelError, Result};
use crate::posenet::{PoseNet, PoseOutput};

/// Everything the re-estimation loop produced.
#[derive(Debug, Clone)]
pub struct ReestimationOutput {
    /// Accumulated `Tⁱ_{t→s}` per step, then per source: `[step][source]` → `[B, 4, 4]`.
    pub t_tgt_to_src: Vec<Vec<Tensor>>,
    /// The pose network's increments `ΔTⁱ` as 6-vectors, per step: `[B, N−1, 6]`.
    pub delta_pose_tgt_to_src: Vec<Tensor>,
    /// Explainability masks of the last step (finest first, `[B, N−1, h_s, w_s]`), if the pose
    /// network has the decoder.
    pub masks: Option<Vec<Tensor>>,
    /// Sources warped into the target view with the final `Tʳ`, per source: `[B, C, H, W]`
    /// (empty unless [`ReestimationOptions::final_warp`]).
    pub warped: Vec<Tensor>,
    /// Validity of each final warp (1 where the target pixel projects inside the source).
    pub valid: Vec<Tensor>,
}

impl ReestimationOutput {
    /// The final `Tʳ_{t→s}` per source.
    pub fn final_t_tgt_to_src(&self) -> &[Tensor] {
        self.t_tgt_to_src
            .last()
            .map(|v| v.as_slice())
            .unwrap_or(&[])
    }
}

fn geometry(what: &str, e: candle_core::Error) -> ModelError {
    ModelError::Geometry(format!("{what}: {e}"))
}

/// Runs `steps` re-estimation steps of `pose_net` on one snippet.
///
/// `target [B,3,H,W]`, `sources` N−1 frames like it (temporal order), `target_depth [B,1,H,W]`
/// (depth, not disparity), `intrinsics [B,3,3]` at the images' resolution. Produces everything:
/// the masks (if the network has the decoder) and the final warps.
pub fn compositional_reestimation(
    pose_net: &PoseNet,
    target: &Tensor,
    sources: &[Tensor],
    target_depth: &Tensor,
    intrinsics: &Tensor,
    steps: usize,
) -> Result<ReestimationOutput> {
    compositional_reestimation_with(
        pose_net,
        target,
        sources,
        target_depth,
        intrinsics,
        steps,
        ReestimationOptions::default(),
    )
}

/// What a re-estimation run computes beyond the poses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReestimationOptions {
    /// Run the mask decoder at the last step (when the network has one).
    pub masks: bool,
    /// Warp the sources with the final `Tʳ` (`warped`, `valid`); the loss re-warps at every
    /// scale itself, and pose inference needs no warp after the last step.
    pub final_warp: bool,
    /// The sampler's out-of-image rule for the warps between steps.
    pub padding: Padding,
}

impl Default for ReestimationOptions {
    fn default() -> Self {
        ReestimationOptions {
            masks: true,
            final_warp: true,
            padding: Padding::Zeros,
        }
    }
}

impl ReestimationOptions {
    /// Training: the masks (for the loss), no final warp.
    pub const TRAINING: ReestimationOptions = ReestimationOptions {
        masks: true,
        final_warp: false,
        padding: Padding::Zeros,
    };
    /// Pose inference: poses only (no mask decoder, no final warp).
    pub const POSES_ONLY: ReestimationOptions = ReestimationOptions {
        masks: false,
        final_warp: false,
        padding: Padding::Zeros,
    };
}

/// As [`compositional_reestimation`], computing only what `opts` asks for beyond the poses
/// (`masks` is `None` and `warped` / `valid` are empty when not asked for).
pub fn compositional_reestimation_with(
    pose_net: &PoseNet,
    target: &Tensor,
    sources: &[Tensor],
    target_depth: &Tensor,
    intrinsics: &Tensor,
    steps: usize,
    opts: ReestimationOptions,
) -> Result<ReestimationOutput> {
    let with_mask = pose_net.has_mask() && opts.masks;
    reestimate_with(
        |current, last| pose_net.forward(target, current, last && with_mask),
        target,
        sources,
        target_depth,
        intrinsics,
        steps,
        opts,
    )
}

/// Forward-only re-estimation (issue 24): `Tⁱ_{t→s}` per step and source (`[step][source]` →
/// `[B, 4, 4]`) and nothing else: no mask decoder, no warp after the last step, the pose
/// network on detached weights ([`PoseNet::infer_poses`]); each step's warps are freed once the
/// next step has read them. Equal to [`compositional_reestimation_with`]'s `t_tgt_to_src` under
/// [`ReestimationOptions::POSES_ONLY`] with the same `padding`.
pub fn reestimate_poses(
    pose_net: &PoseNet,
    target: &Tensor,
    sources: &[Tensor],
    target_depth: &Tensor,
    intrinsics: &Tensor,
    steps: usize,
    padding: Padding,
) -> Result<Vec<Vec<Tensor>>> {
    let out = reestimate_with(
        |current, _| {
            Ok(PoseOutput {
                pose_tgt_to_src: pose_net.infer_poses(target, current)?,
                masks: None,
            })
        },
        target,
        sources,
        target_depth,
        intrinsics,
        steps,
        ReestimationOptions {
            padding,
            ..ReestimationOptions::POSES_ONLY
        },
    )?;
    Ok(out.t_tgt_to_src)
}

/// The loop itself over any pose predictor `(current sources, is_last_step) → PoseOutput`.
pub(crate) fn reestimate_with<F>(
    mut predict: F,
    target: &Tensor,
    sources: &[Tensor],
    target_depth: &Tensor,
    intrinsics: &Tensor,
    steps: usize,
    opts: ReestimationOptions,
) -> Result<ReestimationOutput>
where
    F: FnMut(&[Tensor], bool) -> Result<PoseOutput>,
{
    if steps == 0 {
        return Err(ModelError::Config(
            "re-estimation needs at least 1 step, got 0".into(),
        ));
    }
    if sources.is_empty() {
        return Err(ModelError::Input(
            "re-estimation needs at least one source".into(),
        ));
    }
    let (b, _, h, w) = target.dims4().map_err(|_| {
        ModelError::Input(format!(
            "re-estimation target must be [B, 3, H, W], got {:?}",
            target.dims()
        ))
    })?;
    if target_depth.dims() != [b, 1, h, w] {
        return Err(ModelError::Input(format!(
            "target_depth must be [{b}, 1, {h}, {w}] (full-resolution depth), got {:?}",
            target_depth.dims()
        )));
    }
    let eye = Tensor::eye(4, target.dtype(), target.device())?
        .unsqueeze(0)?
        .broadcast_as((b, 4, 4))?
        .contiguous()?;
    let mut t_prev: Vec<Tensor> = vec![eye; sources.len()];
    let mut current: Vec<Tensor> = sources.to_vec();
    let mut t_all = Vec::with_capacity(steps);
    let mut deltas = Vec::with_capacity(steps);
    let mut masks = None;
    let mut valid = Vec::new();
    for step in 1..=steps {
        let last = step == steps;
        let out = predict(&current, last)?;
        let n = out.pose_tgt_to_src.dims();
        if n != [b, sources.len(), 6] {
            return Err(ModelError::Input(format!(
                "pose prediction has shape {n:?}, expected [{b}, {}, 6]",
                sources.len()
            )));
        }
        let mut t_step = Vec::with_capacity(sources.len());
        let mut warped = Vec::with_capacity(sources.len());
        valid.clear();
        for (s, src) in sources.iter().enumerate() {
            let dv = out.pose_tgt_to_src.narrow(1, s, 1)?.squeeze(1)?;
            let delta = pose_vec_to_mat(&dv).map_err(|e| geometry("pose_vec_to_mat", e))?;
            let t = compose_mats(&delta, &t_prev[s]).map_err(|e| geometry("compose_mats", e))?;
            if !last || opts.final_warp {
                let wo = inverse_warp_padded(src, target_depth, &t, intrinsics, opts.padding)
                    .map_err(|e| geometry("inverse_warp", e))?;
                warped.push(wo.warped);
                valid.push(wo.valid);
            }
            t_step.push(t);
        }
        if last {
            masks = out.masks;
        }
        deltas.push(out.pose_tgt_to_src);
        t_prev.clone_from(&t_step);
        t_all.push(t_step);
        current = warped;
    }
    Ok(ReestimationOutput {
        t_tgt_to_src: t_all,
        delta_pose_tgt_to_src: deltas,
        masks,
        warped: current,
        valid,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::seeded_var_builder;
    use crate::posenet::PoseNetConfig;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;
    use vo_geometry::warp::inverse_warp;
    use vo_kernels::testutil::{max_abs_diff, rand_tensor, values};

    const H: usize = 24;
    const W: usize = 40;

    struct Snippet {
        target: Tensor,
        sources: Vec<Tensor>,
        depth: Tensor,
        k: Tensor,
    }

    fn snippet(dtype: DType) -> Snippet {
        let dev = Device::Cpu;
        // Smooth images so small motions change the warp smoothly.
        let img = |phase: f64| {
            let mut v = Vec::with_capacity(2 * 3 * H * W);
            for b in 0..2 {
                for c in 0..3 {
                    for y in 0..H {
                        for x in 0..W {
                            let t = phase + 0.3 * b as f64 + 0.7 * c as f64;
                            v.push((0.31 * x as f64 + t).sin() * (0.23 * y as f64 - t).cos());
                        }
                    }
                }
            }
            Tensor::from_vec(v, (2, 3, H, W), &dev)
                .unwrap()
                .to_dtype(dtype)
                .unwrap()
        };
        let noise = rand_tensor(&[2, 1, H, W], 3, &dev);
        let depth = ((noise * 0.5).unwrap() + 3.0)
            .unwrap()
            .to_dtype(dtype)
            .unwrap();
        let k1 = [
            30.0,
            0.0,
            W as f64 / 2.0,
            0.0,
            30.0,
            H as f64 / 2.0,
            0.0,
            0.0,
            1.0,
        ];
        let k: Vec<f64> = k1.iter().chain(k1.iter()).copied().collect();
        let k = Tensor::from_vec(k, (2, 3, 3), &dev)
            .unwrap()
            .to_dtype(dtype)
            .unwrap();
        Snippet {
            target: img(0.0),
            sources: vec![img(0.4), img(-0.5)],
            depth,
            k,
        }
    }

    fn pose_net(mask: bool, dtype: DType) -> (VarMap, PoseNet) {
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 11, dtype, &Device::Cpu);
        let cfg = PoseNetConfig {
            num_frames: 3,
            width_mult: 0.125,
            mask,
            ..Default::default()
        };
        (vm.clone(), PoseNet::new(&cfg, vb).unwrap())
    }

    /// A predictor returning fixed 6-vectors per step.
    fn fixed(steps: Vec<Vec<f64>>) -> impl FnMut(&[Tensor], bool) -> Result<PoseOutput> {
        let mut i = 0;
        move |_cur: &[Tensor], _last: bool| {
            let v = Tensor::from_vec(steps[i].clone(), (1, 2, 6), &Device::Cpu)?
                .broadcast_as((2, 2, 6))?
                .contiguous()?;
            i += 1;
            Ok(PoseOutput {
                pose_tgt_to_src: v,
                masks: None,
            })
        }
    }

    #[test]
    fn identity_increment_reproduces_previous_warp() {
        let s = snippet(DType::F64);
        let step1 = vec![
            0.05, -0.02, 0.1, 0.01, -0.02, 0.015, -0.04, 0.01, -0.1, -0.01, 0.02, 0.0,
        ];
        let one = reestimate_with(
            fixed(vec![step1.clone()]),
            &s.target,
            &s.sources,
            &s.depth,
            &s.k,
            1,
            ReestimationOptions::default(),
        )
        .unwrap();
        let two = reestimate_with(
            fixed(vec![step1, vec![0.0; 12]]),
            &s.target,
            &s.sources,
            &s.depth,
            &s.k,
            2,
            ReestimationOptions::default(),
        )
        .unwrap();
        for src in 0..2 {
            assert_eq!(values(&one.warped[src]), values(&two.warped[src]));
            assert_eq!(
                values(&two.t_tgt_to_src[0][src]),
                values(&two.t_tgt_to_src[1][src])
            );
            // The motion is real: the warp differs from the source itself.
            assert!(max_abs_diff(&one.warped[src], &s.sources[src]) > 1e-2);
        }
    }

    #[test]
    fn options_skip_the_mask_decoder_and_the_final_warp_but_not_the_poses() {
        let s = snippet(DType::F32);
        let vm = VarMap::new();
        let vb = seeded_var_builder(&vm, 7, DType::F32, &Device::Cpu);
        let cfg = PoseNetConfig {
            num_frames: 3,
            width_mult: 0.0625,
            mask: true,
            activation: crate::layers::Activation::Relu,
        };
        let net = PoseNet::new(&cfg, vb).unwrap();
        let (t, src, d, k) = (
            &s.target.to_dtype(DType::F32).unwrap(),
            &s.sources
                .iter()
                .map(|x| x.to_dtype(DType::F32).unwrap())
                .collect::<Vec<_>>(),
            &s.depth.to_dtype(DType::F32).unwrap(),
            &s.k.to_dtype(DType::F32).unwrap(),
        );
        let full = compositional_reestimation(&net, t, src, d, k, 2).unwrap();
        let train =
            compositional_reestimation_with(&net, t, src, d, k, 2, ReestimationOptions::TRAINING)
                .unwrap();
        let poses =
            compositional_reestimation_with(&net, t, src, d, k, 2, ReestimationOptions::POSES_ONLY)
                .unwrap();
        assert_eq!(full.warped.len(), 2);
        assert!(train.warped.is_empty() && poses.warped.is_empty() && poses.valid.is_empty());
        assert!(full.masks.is_some() && train.masks.is_some() && poses.masks.is_none());
        for step in 0..2 {
            for k in 0..2 {
                assert_eq!(
                    values(&full.t_tgt_to_src[step][k]),
                    values(&train.t_tgt_to_src[step][k])
                );
                assert_eq!(
                    values(&full.t_tgt_to_src[step][k]),
                    values(&poses.t_tgt_to_src[step][k])
                );
            }
        }
        let (fm, tm) = (full.masks.unwrap(), train.masks.unwrap());
        assert_eq!(values(&fm[0]), values(&tm[0]));
    }

    #[test]
    fn increments_compose_on_the_left() {
        let s = snippet(DType::F64);
        let a = vec![
            0.05, 0.0, 0.02, 0.0, 0.03, 0.0, 0.01, 0.02, 0.0, 0.02, 0.0, 0.01,
        ];
        let b = vec![
            0.0, 0.03, 0.0, 0.04, 0.0, -0.02, 0.0, 0.0, 0.05, 0.0, 0.03, 0.0,
        ];
        let out = reestimate_with(
            fixed(vec![a.clone(), b.clone()]),
            &s.target,
            &s.sources,
            &s.depth,
            &s.k,
            2,
            ReestimationOptions::default(),
        )
        .unwrap();
        for src in 0..2 {
            let ta = pose_vec_to_mat(
                &Tensor::from_vec(a[6 * src..6 * src + 6].to_vec(), (1, 6), &Device::Cpu).unwrap(),
            )
            .unwrap();
            let tb = pose_vec_to_mat(
                &Tensor::from_vec(b[6 * src..6 * src + 6].to_vec(), (1, 6), &Device::Cpu).unwrap(),
            )
            .unwrap();
            let expect = tb.matmul(&ta).unwrap();
            let got = out.t_tgt_to_src[1][src].narrow(0, 0, 1).unwrap();
            assert!(max_abs_diff(&got, &expect) < 1e-12);
            let wrong = ta.matmul(&tb).unwrap();
            assert!(max_abs_diff(&got, &wrong) > 1e-5);
        }
    }

    #[test]
    fn zero_head_gives_identity_steps() {
        let s = snippet(DType::F32);
        let (mut vm, net) = pose_net(true, DType::F32);
        for name in ["pred.weight", "pred.bias"] {
            let z = vm.data().lock().unwrap()[name]
                .as_tensor()
                .zeros_like()
                .unwrap();
            vm.set_one(name, &z).unwrap();
        }
        let out =
            compositional_reestimation(&net, &s.target, &s.sources, &s.depth, &s.k, 3).unwrap();
        assert_eq!(out.t_tgt_to_src.len(), 3);
        let eye = Tensor::eye(4, DType::F32, &Device::Cpu)
            .unwrap()
            .unsqueeze(0)
            .unwrap();
        for step in &out.t_tgt_to_src {
            for t in step {
                assert_eq!(max_abs_diff(&t.narrow(0, 1, 1).unwrap(), &eye), 0.0);
            }
        }
        let masks = out.masks.unwrap();
        assert_eq!(masks[0].dims(), &[2, 2, H, W]);
        assert_eq!(out.valid[0].dims(), &[2, 1, H, W]);
    }

    #[test]
    fn one_step_equals_one_shot_sfmlearner() {
        let s = snippet(DType::F32);
        let (_, net) = pose_net(true, DType::F32);
        let out =
            compositional_reestimation(&net, &s.target, &s.sources, &s.depth, &s.k, 1).unwrap();
        let p = net.forward(&s.target, &s.sources, true).unwrap();
        for src in 0..2 {
            let t = pose_vec_to_mat(
                &p.pose_tgt_to_src
                    .narrow(1, src, 1)
                    .unwrap()
                    .squeeze(1)
                    .unwrap(),
            )
            .unwrap();
            let w = inverse_warp(&s.sources[src], &s.depth, &t, &s.k).unwrap();
            assert_eq!(values(&out.t_tgt_to_src[0][src]), values(&t));
            assert_eq!(values(&out.warped[src]), values(&w.warped));
            assert_eq!(values(&out.valid[src]), values(&w.valid));
        }
        let m0 = out.masks.unwrap();
        let m1 = p.masks.unwrap();
        assert_eq!(values(&m0[0]), values(&m1[0]));
    }

    #[test]
    fn gradients_flow_through_both_steps() {
        let s = snippet(DType::F32);
        let grad_of = |steps: usize| {
            let (vm, net) = pose_net(false, DType::F32);
            let out =
                compositional_reestimation(&net, &s.target, &s.sources, &s.depth, &s.k, steps)
                    .unwrap();
            let loss = (&out.warped[0] - &s.target)
                .unwrap()
                .abs()
                .unwrap()
                .mean_all()
                .unwrap();
            let grads = loss.backward().unwrap();
            let w = vm.data().lock().unwrap()["conv1.weight"]
                .as_tensor()
                .clone();
            values(grads.get(&w).expect("no gradient on conv1"))
        };
        let g1 = grad_of(1);
        let g2 = grad_of(2);
        assert!(g2.iter().any(|v| *v != 0.0));
        let diff = g1
            .iter()
            .zip(&g2)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(diff > 1e-9, "r = 2 gradient equals r = 1 gradient");
    }

    #[test]
    fn bad_inputs_error() {
        let s = snippet(DType::F32);
        let (_, net) = pose_net(false, DType::F32);
        let e = compositional_reestimation(&net, &s.target, &s.sources, &s.depth, &s.k, 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("at least 1 step"), "{e}");
        let small = s.depth.narrow(2, 0, 12).unwrap();
        let e = compositional_reestimation(&net, &s.target, &s.sources, &small, &s.k, 1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("target_depth must be [2, 1, 24, 40]"), "{e}");
        let e = compositional_reestimation(&net, &s.target, &s.sources[..1], &s.depth, &s.k, 1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("expects 2 sources"), "{e}");
        let k = s.k.narrow(1, 0, 2).unwrap();
        let e = compositional_reestimation(&net, &s.target, &s.sources, &s.depth, &k, 1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("geometry: inverse_warp"), "{e}");
    }
}
