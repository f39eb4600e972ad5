//! Pose prediction over a sequence (docs/protocols.md §2, §7): depth + r re-estimation steps over
//! every snippet (batched, with a progress bar) keeping every step's `T_{t→s}`, pairwise
//! relative poses from the snippets that hold each pair, the chained trajectory
//! `G_{k+1} = G_k·inv(T_{k→k+1})`, the snippet ATE (native or chained) and the
//! constant-velocity baseline.

use std::collections::BTreeMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use nalgebra::Matrix4;
use rayon::prelude::*;
use serde::Serialize;
use vo_data::image_io::FrameSource;
use vo_data::{DepthMap, RgbImage};
use vo_geometry::intrinsics::{Intrinsics, PrincipalPoint};
use vo_geometry::warp::Padding;
use vo_geometry::{chain_t_k_to_next, Se3};
use vo_metrics::{
    median, snippet_ate, snippet_ate_window, window_positions,
    window_positions_from_pose_tgt_to_src, Associated, SnippetAte,
};
use vo_models::reestimation::reestimate_poses;
use vo_models::VoModel;

use crate::error::{EvalError, Result};
use crate::model::{check_input_size, image_tensor, progress_bar, LoadedModel, RunOptions};

/// One snippet's poses: every step's `T_{t→s}` for its sources.
#[derive(Debug, Clone, PartialEq)]
pub struct SnippetPoses {
    /// The target (middle) frame.
    pub target: usize,
    /// `[step][source]`: accumulated `Tⁱ_{t→s}` after step i+1, sources in temporal order.
    pub t_tgt_to_src: Vec<Vec<Se3>>,
}

impl SnippetPoses {
    /// `T_{t→k}` for every frame k of the snippet after `step` (1-based), identity at the target.
    pub fn window_t_tgt_to_src(&self, step: usize) -> Vec<Se3> {
        let src = &self.t_tgt_to_src[step - 1];
        let half = src.len() / 2;
        let mut all = Vec::with_capacity(src.len() + 1);
        all.extend_from_slice(&src[..half]);
        all.push(Se3::identity());
        all.extend_from_slice(&src[half..]);
        all
    }
}

/// The poses of every full snippet of a sequence (targets `half..frames−half`, in order).
#[derive(Debug, Clone, PartialEq)]
pub struct SequencePoses {
    /// Frames in the sequence.
    pub frames: usize,
    /// Frames per snippet (the pose network's N).
    pub snippet_len: usize,
    /// Re-estimation steps that were run.
    pub steps: usize,
    /// Which snippets' estimates make each consecutive pair's relative pose.
    pub pairs: PairSource,
    /// One entry per target frame, in order.
    pub snippets: Vec<SnippetPoses>,
}

/// Which network snippets give the relative pose of two consecutive frames when a 3-frame
/// model's poses are chained (docs/protocols.md §7 leaves the choice open and asks that it be
/// named).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PairSource {
    /// The snippet centred on the pair's first frame (the last snippet at the end).
    Nearest,
    /// The mean over every snippet that holds both frames (two for a 3-frame model):
    /// translations averaged, rotations by their chordal mean. Each pair is seen from two
    /// targets whose depth maps differ, so independent errors partly cancel.
    #[default]
    Mean,
}

impl PairSource {
    /// Parses `nearest` or `mean` (the `--pairs` flag).
    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        match text {
            "nearest" => Ok(PairSource::Nearest),
            "mean" => Ok(PairSource::Mean),
            other => Err(format!("pair source '{other}': expected nearest or mean")),
        }
    }

    /// How reports name it.
    pub fn describe(self) -> &'static str {
        match self {
            PairSource::Nearest => "each pair from the snippet centred on its first frame",
            PairSource::Mean => "each pair the mean of every snippet holding it",
        }
    }
}

/// How the snippet-ATE windows were obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SnippetMethod {
    /// One network snippet as long as the window.
    Native,
    /// Windows chained from pairwise relative poses.
    Chained,
}

impl SequencePoses {
    fn check_step(&self, step: usize) -> Result<()> {
        if step == 0 || step > self.steps {
            return Err(EvalError::Input(format!(
                "step {step} requested but steps 1..={} were run",
                self.steps
            )));
        }
        if self.snippets.len() + self.snippet_len != self.frames + 1 {
            return Err(EvalError::Input(format!(
                "{} snippets of {} frames do not cover a {}-frame sequence",
                self.snippets.len(),
                self.snippet_len,
                self.frames
            )));
        }
        Ok(())
    }

    /// `T_{t→k}` for every frame k of snippet `s` after `step` (1-based), identity at the target.
    pub fn window_t_tgt_to_src(&self, s: &SnippetPoses, step: usize) -> Vec<Se3> {
        s.window_t_tgt_to_src(step)
    }

    /// `T_{k→k+1}` for k = 0..frames−2 after `step`, from the snippets `self.pairs` names:
    /// the one centred nearest k (`T_{k→k+1} = T_{c→k+1}·inv(T_{c→k})`), or the mean over every
    /// snippet that holds both frames.
    pub fn relative_t_k_to_next(&self, step: usize) -> Result<Vec<Se3>> {
        self.check_step(step)?;
        let half = self.snippet_len / 2;
        // One window per snippet, built once: each is read by up to snippet_len − 1 pairs.
        let windows: Vec<Vec<Se3>> = self
            .snippets
            .iter()
            .map(|s| self.window_t_tgt_to_src(s, step))
            .collect();
        let estimate = |c: usize, k: usize| {
            let (w, first) = (&windows[c - half], c - half);
            w[k + 1 - first].compose(&w[k - first].inverse())
        };
        let mut out = Vec::with_capacity(self.frames - 1);
        for k in 0..self.frames - 1 {
            match self.pairs {
                PairSource::Nearest => out.push(estimate(k.clamp(half, self.frames - 1 - half), k)),
                PairSource::Mean => {
                    // Centres c with c − half ≤ k and k + 1 ≤ c + half, among the full snippets.
                    let lo = (k + 1).saturating_sub(half).max(half);
                    let hi = (k + half).min(self.frames - 1 - half);
                    let all: Vec<Se3> = (lo..=hi).map(|c| estimate(c, k)).collect();
                    out.push(Se3::chordal_mean(&all));
                }
            }
        }
        Ok(out)
    }

    /// The chained trajectory `t_world_cam` after `step` (frame 0 at the origin).
    pub fn trajectory(&self, step: usize) -> Result<Vec<Se3>> {
        Ok(chain_t_k_to_next(&self.relative_t_k_to_next(step)?))
    }

    /// Snippet ATE after `step` over windows of `len` frames against `gt` (`t_world_cam`, one per
    /// frame): native when `len` equals the snippet length, else chained pairwise poses.
    pub fn snippet_ate(
        &self,
        step: usize,
        gt: &[Se3],
        len: usize,
    ) -> Result<(SnippetAte, SnippetMethod)> {
        self.check_step(step)?;
        if gt.len() != self.frames {
            return Err(EvalError::Input(format!(
                "{} ground-truth poses for a {}-frame sequence",
                gt.len(),
                self.frames
            )));
        }
        if len == self.snippet_len {
            let half = len / 2;
            let errors = self
                .snippets
                .iter()
                .map(|s| {
                    let g = window_positions(&gt[s.target - half..=s.target + half]);
                    let p =
                        window_positions_from_pose_tgt_to_src(&self.window_t_tgt_to_src(s, step));
                    snippet_ate_window(&g, &p)
                })
                .collect::<vo_metrics::Result<Vec<f64>>>()?;
            return Ok((
                SnippetAte::from_window_errors(len, errors),
                SnippetMethod::Native,
            ));
        }
        let assoc = Associated::from_poses(gt.to_vec(), self.trajectory(step)?)?;
        Ok((snippet_ate(&assoc, len)?, SnippetMethod::Chained))
    }

    /// How the snippet ATE of `len`-frame windows is labelled in reports.
    pub fn snippet_source(&self, len: usize) -> String {
        if len == self.snippet_len {
            format!("native {len}-frame snippets of a {len}-frame pose model")
        } else {
            format!(
                "chained pairwise poses of a {}-frame pose model, {}",
                self.snippet_len,
                self.pairs.describe()
            )
        }
    }
}

/// A pose network ready to run on image files: the networks, the input size they were trained
/// at and how the intrinsics and the warps between re-estimation steps are set up. One loop
/// serves `vo eval-pose` (a [`LoadedModel`]) and the trainer's validation (its in-memory model).
#[derive(Debug, Clone, Copy)]
pub struct PosePredictor<'a> {
    /// The networks.
    pub model: &'a VoModel,
    /// Network input height.
    pub height: usize,
    /// Network input width.
    pub width: usize,
    /// How the principal point follows a resize (training's convention).
    pub principal_point: PrincipalPoint,
    /// The sampler's out-of-image rule for the warps between re-estimation steps.
    pub padding: Padding,
    /// Where the networks live.
    pub device: &'a Device,
}

impl<'a> PosePredictor<'a> {
    /// The predictor of a loaded checkpoint: the warps between re-estimation steps read outside
    /// the sources as the model was trained to (`model.warp_padding`, docs/protocols.md §3), so
    /// evaluation sees the inputs training did.
    pub fn for_loaded(model: &'a LoadedModel) -> Self {
        let (height, width) = model.input_size();
        PosePredictor {
            model: &model.model,
            height,
            width,
            principal_point: model.config.loader.principal_point,
            padding: model.config.model.warp_padding,
            device: &model.device,
        }
    }

    /// Frames per snippet of the pose network.
    pub fn num_frames(&self) -> usize {
        self.model.config.pose.num_frames
    }

    /// Runs depth + `steps` re-estimation steps on the snippets centred at `targets` (sorted and
    /// deduplicated here) of the frames in `paths` (one sequence, all one size; `k_full` are the
    /// intrinsics at that size), `batch_size` snippets per forward pass. The snippets come back
    /// in ascending target order.
    pub fn predict_snippets(
        &self,
        paths: &[PathBuf],
        k_full: &Intrinsics,
        targets: &[usize],
        steps: usize,
        batch_size: usize,
        progress: bool,
    ) -> Result<Vec<SnippetPoses>> {
        self.predict_snippets_from(paths, k_full, targets, steps, batch_size, progress)
    }

    /// [`Self::predict_snippets`] over any frame source (image files, or a video's frames held
    /// in memory; issue 20).
    pub fn predict_snippets_from<F: FrameSource + ?Sized>(
        &self,
        frames: &F,
        k_full: &Intrinsics,
        targets: &[usize],
        steps: usize,
        batch_size: usize,
        progress: bool,
    ) -> Result<Vec<SnippetPoses>> {
        let batch = SnippetBatching {
            steps,
            batch_size,
            progress,
        };
        self.predict_snippets_core(frames, k_full, targets, batch, None)
    }

    /// The one prediction loop (issue 24: forward only, `batch.batch_size` snippets per pass):
    /// each target's depth comes from `depths` (one map per frame at the network's size, as
    /// [`crate::depth::predict_depth_frames`] gives them) when the caller has them, else it is
    /// predicted with the snippet.
    fn predict_snippets_core<F: FrameSource + ?Sized>(
        &self,
        frames: &F,
        k_full: &Intrinsics,
        targets: &[usize],
        batch: SnippetBatching,
        depths: Option<&[DepthMap]>,
    ) -> Result<Vec<SnippetPoses>> {
        let SnippetBatching {
            steps,
            batch_size,
            progress,
        } = batch;
        let n_model = self.num_frames();
        let half = n_model / 2;
        let n = frames.frame_count();
        if steps == 0 || batch_size == 0 {
            return Err(EvalError::Input(format!(
                "steps ({steps}) and batch size ({batch_size}) must be at least 1"
            )));
        }
        let mut targets = targets.to_vec();
        targets.sort_unstable();
        targets.dedup();
        if let Some(&bad) = targets.iter().find(|&&t| t < half || t + half >= n) {
            return Err(EvalError::Input(format!(
                "no full {n_model}-frame snippet is centred at frame {bad} of {n}"
            )));
        }
        let (h, w) = (self.height, self.width);
        check_input_size(h, w)?;
        if let Some(d) = depths {
            check_depths(d, n, (h, w))?;
        }
        let size = frames.frame_size(0)?;
        let k = k_full.resized(
            w as f64 / size.0 as f64,
            h as f64 / size.1 as f64,
            self.principal_point,
        );
        let dev = self.device;
        let k_t = k.to_tensor(dev)?.unsqueeze(0)?;
        let pb = progress_bar(progress, targets.len(), "snippets");
        // Targets ascend, so a frame below the chunk's first snippet is never read again.
        let mut cache: BTreeMap<usize, Tensor> = BTreeMap::new();
        let mut snippets = Vec::with_capacity(targets.len());
        for chunk in targets.chunks(batch_size) {
            let lo = chunk[0] - half;
            cache.retain(|&i, _| i >= lo);
            let missing: Vec<usize> = chunk
                .iter()
                .flat_map(|&c| c - half..=c + half)
                .collect::<std::collections::BTreeSet<usize>>()
                .into_iter()
                .filter(|i| !cache.contains_key(i))
                .collect();
            let imgs = missing
                .par_iter()
                .map(|&i| frame_checked(frames, i, size))
                .collect::<Result<Vec<_>>>()?;
            for (i, img) in missing.into_iter().zip(&imgs) {
                cache.insert(i, image_tensor(img, h, w, dev)?);
            }
            let b = chunk.len();
            let (target, sources) = snippet_batch(&cache, chunk, n_model);
            let (target, sources) = (target?, sources?);
            // Forward only: the finest depth, then poses alone (VoModel::infer_poses's path,
            // with this predictor's warp padding).
            let depth = match depths {
                Some(d) => depth_batch(d, chunk, (h, w), dev)?,
                None => self.model.infer_depth(&target)?.depth()?,
            };
            let k_b = k_t.repeat((b, 1, 1))?;
            let t_tgt_to_src = reestimate_poses(
                &self.model.pose,
                &target,
                &sources,
                &depth,
                &k_b,
                steps,
                self.padding,
            )?;
            drop((target, sources, depth));
            snippets.extend(snippet_poses(&t_tgt_to_src, chunk)?);
            pb.inc(b as u64);
        }
        pb.finish_and_clear();
        Ok(snippets)
    }

    /// Every full snippet of the frames in `paths` (see [`predict_sequence_poses`]).
    pub fn predict_sequence(
        &self,
        paths: &[PathBuf],
        k_full: &Intrinsics,
        opts: &RunOptions,
    ) -> Result<SequencePoses> {
        self.predict_sequence_from(paths, k_full, opts)
    }

    /// [`Self::predict_sequence`] over any frame source.
    pub fn predict_sequence_from<F: FrameSource + ?Sized>(
        &self,
        frames: &F,
        k_full: &Intrinsics,
        opts: &RunOptions,
    ) -> Result<SequencePoses> {
        self.sequence_core(frames, k_full, opts, None)
    }

    /// [`Self::predict_sequence_from`] with every frame's depth already predicted (`depths`: one
    /// unscaled map per frame at the network's size, from
    /// [`crate::depth::predict_depth_frames`]): the depth network does not run again on the
    /// snippets' targets (issue 24).
    pub fn predict_sequence_with_depths<F: FrameSource + ?Sized>(
        &self,
        frames: &F,
        k_full: &Intrinsics,
        opts: &RunOptions,
        depths: &[DepthMap],
    ) -> Result<SequencePoses> {
        self.sequence_core(frames, k_full, opts, Some(depths))
    }

    /// Every full snippet of `frames`, depths from `depths` when given.
    fn sequence_core<F: FrameSource + ?Sized>(
        &self,
        frames: &F,
        k_full: &Intrinsics,
        opts: &RunOptions,
        depths: Option<&[DepthMap]>,
    ) -> Result<SequencePoses> {
        let n_model = self.num_frames();
        let half = n_model / 2;
        let n = frames.frame_count();
        if n < n_model {
            return Err(EvalError::Input(format!(
                "{n} frame(s): the {n_model}-frame pose model needs at least {n_model}"
            )));
        }
        let targets: Vec<usize> = (half..n - half).collect();
        let batch = SnippetBatching {
            steps: opts.steps,
            batch_size: opts.batch_size,
            progress: opts.progress,
        };
        let snippets = self.predict_snippets_core(frames, k_full, &targets, batch, depths)?;
        Ok(SequencePoses {
            frames: n,
            snippet_len: n_model,
            steps: opts.steps,
            pairs: opts.pairs,
            snippets,
        })
    }
}

/// How [`PosePredictor`]'s loop runs: steps, snippets per forward pass, progress bar.
#[derive(Debug, Clone, Copy)]
struct SnippetBatching {
    steps: usize,
    batch_size: usize,
    progress: bool,
}

/// The batch's targets `[b,3,H,W]` and its N−1 sources (temporal order) from the frame cache.
fn snippet_batch(
    cache: &BTreeMap<usize, Tensor>,
    chunk: &[usize],
    n_model: usize,
) -> (Result<Tensor>, Result<Vec<Tensor>>) {
    let half = n_model / 2;
    let cat = |offset: usize| -> Result<Tensor> {
        let frames: Vec<Tensor> = chunk
            .iter()
            .map(|c| cache[&(c - half + offset)].clone())
            .collect();
        Ok(Tensor::cat(&frames, 0)?)
    };
    let target = cat(half);
    let sources = (0..n_model).filter(|&off| off != half).map(cat).collect();
    (target, sources)
}

/// Checks that `depths` holds one `h`×`w` map per frame of an `n`-frame sequence.
fn check_depths(depths: &[DepthMap], n: usize, (h, w): (usize, usize)) -> Result<()> {
    if depths.len() != n {
        return Err(EvalError::Input(format!(
            "{} depth maps given for a {n}-frame sequence (one per frame)",
            depths.len()
        )));
    }
    if let Some((i, d)) = depths
        .iter()
        .enumerate()
        .find(|(_, d)| (d.width, d.height) != (w, h) || d.data.len() != w * h)
    {
        return Err(EvalError::Input(format!(
            "depth map {i} is {}×{} but the network's input is {w}×{h}",
            d.width, d.height
        )));
    }
    Ok(())
}

/// The depths of the batch's targets as `[b,1,h,w]` (checked by [`check_depths`]).
fn depth_batch(
    depths: &[DepthMap],
    chunk: &[usize],
    (h, w): (usize, usize),
    dev: &Device,
) -> Result<Tensor> {
    let data: Vec<f32> = chunk
        .iter()
        .flat_map(|&c| depths[c].data.iter().copied())
        .collect();
    Ok(Tensor::from_vec(data, (chunk.len(), 1, h, w), dev)?)
}

/// One [`SnippetPoses`] per target of a batch from the network's `[step][source]` `[B, 4, 4]`
/// transforms.
fn snippet_poses(t_tgt_to_src: &[Vec<Tensor>], targets: &[usize]) -> Result<Vec<SnippetPoses>> {
    let mats: Vec<Vec<Vec<Vec<Vec<f64>>>>> = t_tgt_to_src
        .iter()
        .map(|per_src| {
            per_src
                .iter()
                .map(|t| t.to_dtype(DType::F64)?.to_vec3::<f64>())
                .collect::<candle_core::Result<Vec<_>>>()
        })
        .collect::<candle_core::Result<_>>()?;
    Ok(targets
        .iter()
        .enumerate()
        .map(|(bi, &c)| SnippetPoses {
            target: c,
            t_tgt_to_src: mats
                .iter()
                .map(|per_src| {
                    per_src
                        .iter()
                        .map(|m| Se3::from_matrix4(&Matrix4::from_fn(|r, col| m[bi][r][col])))
                        .collect()
                })
                .collect(),
        })
        .collect())
}

/// Runs depth + `opts.steps` re-estimation steps on every full snippet of the frames in
/// `paths` (one sequence, all the same size); `k_full` are the intrinsics at the images' size.
pub fn predict_sequence_poses(
    model: &LoadedModel,
    paths: &[PathBuf],
    k_full: &Intrinsics,
    opts: &RunOptions,
) -> Result<SequencePoses> {
    PosePredictor::for_loaded(model).predict_sequence(paths, k_full, opts)
}

/// [`predict_sequence_poses`] over any frame source (e.g. `vo infer --video`'s decoded frames).
pub fn predict_sequence_poses_from<F: FrameSource + ?Sized>(
    model: &LoadedModel,
    frames: &F,
    k_full: &Intrinsics,
    opts: &RunOptions,
) -> Result<SequencePoses> {
    PosePredictor::for_loaded(model).predict_sequence_from(frames, k_full, opts)
}

/// [`predict_sequence_poses_from`] with every frame's depth already predicted (see
/// [`PosePredictor::predict_sequence_with_depths`]).
pub fn predict_sequence_poses_with_depths<F: FrameSource + ?Sized>(
    model: &LoadedModel,
    frames: &F,
    k_full: &Intrinsics,
    opts: &RunOptions,
    depths: &[DepthMap],
) -> Result<SequencePoses> {
    PosePredictor::for_loaded(model).predict_sequence_with_depths(frames, k_full, opts, depths)
}

/// Frame `i` of `frames`, which must be `size` like the first frame.
fn frame_checked<F: FrameSource + ?Sized>(
    frames: &F,
    i: usize,
    size: (usize, usize),
) -> Result<RgbImage> {
    let img = frames.frame(i)?;
    if (img.width, img.height) != size {
        return Err(EvalError::Input(format!(
            "{}: image is {}×{} but the first frame is {}×{} (every frame of a sequence must have \
             one size)",
            frames.frame_name(i),
            img.width,
            img.height,
            size.0,
            size.1
        )));
    }
    Ok(img)
}

/// The constant-velocity baseline: every frame repeats the sequence's median forward step.
#[derive(Debug, Clone, PartialEq)]
pub struct ConstantVelocity {
    /// Median over frames of the GT forward (camera z) step, metres.
    pub forward_step_m: f64,
    /// The baseline trajectory: straight ahead, `G_k = [I | (0, 0, k·step)]`.
    pub t_world_cam: Vec<Se3>,
}

/// The constant-velocity baseline for a GT trajectory (`t_world_cam`, at least two poses).
pub fn constant_velocity_baseline(gt: &[Se3]) -> Result<ConstantVelocity> {
    if gt.len() < 2 {
        return Err(EvalError::Input(format!(
            "the constant-velocity baseline needs at least 2 poses, got {}",
            gt.len()
        )));
    }
    let forward: Vec<f64> = gt
        .windows(2)
        .map(|p| p[0].inverse().compose(&p[1]).translation.z)
        .collect();
    let mut step = median(&forward);
    if step.abs() < 1e-9 {
        // A mostly static sequence: fall back to the median step length so the path is not a point.
        let lengths: Vec<f64> = gt
            .windows(2)
            .map(|p| (p[1].translation - p[0].translation).norm())
            .collect();
        step = median(&lengths).max(1e-3);
    }
    let t_world_cam = (0..gt.len())
        .map(|k| {
            let mut m = Se3::identity();
            m.translation.z = k as f64 * step;
            m
        })
        .collect();
    Ok(ConstantVelocity {
        forward_step_m: step,
        t_world_cam,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::evaluate_model_poses;
    use vo_geometry::pose_vec::euler_to_rotation;
    use vo_metrics::EvalOptions;

    /// A curving GT path: yaw and forward motion vary per frame.
    fn gt_path(n: usize) -> Vec<Se3> {
        let mut g = Se3::identity();
        let mut out = vec![g];
        for k in 1..n {
            let r = euler_to_rotation(0.01, 0.05 * (k as f64 * 0.7).sin(), 0.002);
            let step = Se3::new(
                r,
                nalgebra::Vector3::new(0.05, 0.0, 1.0 + 0.3 * (k as f64 * 0.4).cos()),
            );
            g = g * step;
            out.push(g);
        }
        out
    }

    /// Exact network outputs for `gt`: `T_{t→s} = inv(G_s)·G_t`, every step the same, except
    /// that steps before the last are perturbed by `noise` metres along x.
    fn exact_poses(gt: &[Se3], n_model: usize, steps: usize, noise: f64) -> SequencePoses {
        let half = n_model / 2;
        let snippets = (half..gt.len() - half)
            .map(|t| {
                let t_tgt_to_src = (1..=steps)
                    .map(|step| {
                        (t - half..=t + half)
                            .filter(|&s| s != t)
                            .map(|s| {
                                let mut m = gt[s].inverse() * gt[t];
                                if step < steps {
                                    m.translation.x += noise * (s as f64 - t as f64);
                                }
                                m
                            })
                            .collect()
                    })
                    .collect();
                SnippetPoses {
                    target: t,
                    t_tgt_to_src,
                }
            })
            .collect();
        SequencePoses {
            frames: gt.len(),
            snippet_len: n_model,
            steps,
            pairs: PairSource::Nearest,
            snippets,
        }
    }

    #[test]
    fn a_loaded_model_is_evaluated_with_its_training_padding() {
        // Regression: eval-pose warped between re-estimation steps with zeros even for a model
        // trained with border padding (the tiny preset), so it saw inputs training never did.
        let run = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/fixtures/run_tiny_v0");
        let loaded = crate::load_model(&run, &candle_core::Device::Cpu).unwrap();
        assert_eq!(loaded.config.model.warp_padding, Padding::Border);
        assert_eq!(PosePredictor::for_loaded(&loaded).padding, Padding::Border);
    }

    #[test]
    fn poses_from_already_predicted_depths_equal_poses_predicting_them() {
        // `vo infer` predicts every frame's depth first and hands it to the pose loop (issue
        // 24); the trajectory must be the one the loop gets when it runs the depth network on
        // each target itself.
        let run = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/fixtures/run_tiny_v0");
        let loaded = crate::load_model(&run, &candle_core::Device::Cpu).unwrap();
        let (h, w) = loaded.input_size();
        let frames: Vec<RgbImage> = (0..6)
            .map(|f| RgbImage {
                width: w,
                height: h,
                data: (0..3 * h * w)
                    .map(|i| (0.5 + 0.4 * ((i as f64 * 0.013 + f as f64 * 0.3).sin())) as f32)
                    .collect(),
            })
            .collect();
        let k = Intrinsics::new(
            0.9 * w as f64,
            0.9 * w as f64,
            w as f64 / 2.0,
            h as f64 / 2.0,
        );
        let opts = RunOptions {
            steps: loaded.trained_steps(),
            batch_size: 2,
            progress: false,
            pairs: PairSource::Mean,
        };
        let depths = crate::depth::predict_depth_frames(&loaded, &frames, &opts).unwrap();
        let own = predict_sequence_poses_from(&loaded, &frames, &k, &opts).unwrap();
        let given =
            predict_sequence_poses_with_depths(&loaded, &frames, &k, &opts, &depths).unwrap();
        let (a, b) = (
            own.trajectory(opts.steps).unwrap(),
            given.trajectory(opts.steps).unwrap(),
        );
        assert_eq!(a.len(), 6);
        let diff = max_pose_diff(&a, &b);
        assert!(diff < 1e-5, "trajectories differ by {diff:e}");
        // A depth list of the wrong length is an error, not a panic.
        let err = predict_sequence_poses_with_depths(&loaded, &frames, &k, &opts, &depths[..3])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("3 depth maps given for a 6-frame sequence"),
            "{err}"
        );
    }

    fn max_pose_diff(a: &[Se3], b: &[Se3]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| x.max_abs_diff(y))
            .fold(0.0, f64::max)
    }

    #[test]
    fn exact_poses_chain_back_to_the_ground_truth() {
        let gt = gt_path(12);
        let inv0 = gt[0].inverse();
        let rebased: Vec<_> = gt.iter().map(|g| inv0 * *g).collect();
        for (n_model, pairs) in [3, 5]
            .into_iter()
            .flat_map(|n| [(n, PairSource::Nearest), (n, PairSource::Mean)])
        {
            let mut poses = exact_poses(&gt, n_model, 2, 0.0);
            poses.pairs = pairs;
            let rel = poses.relative_t_k_to_next(2).unwrap();
            assert_eq!(rel.len(), 11);
            for (k, t) in rel.iter().enumerate() {
                let want = gt[k + 1].inverse() * gt[k];
                assert!(t.max_abs_diff(&want) < 1e-9, "n {n_model}, k {k}");
            }
            let traj = poses.trajectory(2).unwrap();
            assert!(max_pose_diff(&traj, &rebased) < 1e-9, "n {n_model}");
            for len in [3, 5] {
                let (s, method) = poses.snippet_ate(2, &gt, len).unwrap();
                assert_eq!(s.count(), 12 - len + 1);
                assert!(
                    s.mean.unwrap() < 1e-9,
                    "n {n_model} len {len}: {:?}",
                    s.mean
                );
                let want = if len == n_model {
                    SnippetMethod::Native
                } else {
                    SnippetMethod::Chained
                };
                assert_eq!(method, want);
            }
        }
    }

    #[test]
    fn chaining_composes_inverse_relative_poses() {
        let mut t = Se3::identity();
        t.translation.z = -2.0; // X_{k+1} = X_k − 2 z: the camera moved 2 m forward.
        let traj = chain_t_k_to_next(&[t, t]);
        assert_eq!(traj.len(), 3);
        assert!((traj[2].translation.z - 4.0).abs() < 1e-12);
    }

    #[test]
    fn mean_pairs_average_the_two_snippets_that_hold_a_pair() {
        // Snippet c's estimate of each of its pairs is off by +e (even c) or −e (odd c) along
        // x: the mean of the two snippets holding a pair cancels it, the nearest keeps it.
        let gt = gt_path(10);
        let e = 0.05;
        let mut poses = exact_poses(&gt, 3, 1, 0.0);
        for s in &mut poses.snippets {
            let sign = if s.target % 2 == 0 { 1.0 } else { -1.0 };
            // T_{c→c+1} picks up sign·e; T_{c→c−1} is set so that T_{c−1→c} does too.
            let [prev, next] = [0, 1].map(|i| s.t_tgt_to_src[0][i]);
            let mut shift = Se3::identity();
            shift.translation.x = sign * e;
            s.t_tgt_to_src[0][1] = shift * next;
            s.t_tgt_to_src[0][0] = prev * shift.inverse();
        }
        let want: Vec<Se3> = (0..9).map(|k| gt[k + 1].inverse() * gt[k]).collect();
        poses.pairs = PairSource::Nearest;
        let nearest = poses.relative_t_k_to_next(1).unwrap();
        assert!((max_pose_diff(&nearest, &want) - e).abs() < 1e-9);
        poses.pairs = PairSource::Mean;
        let mean = poses.relative_t_k_to_next(1).unwrap();
        // The first and last pairs are held by one snippet only.
        assert!(max_pose_diff(&mean[1..8], &want[1..8]) < 1e-9);
        assert!((max_pose_diff(&mean[..1], &want[..1]) - e).abs() < 1e-9);
        assert!(poses.snippet_source(5).contains("mean of every snippet"));
    }

    #[test]
    fn chordal_mean_is_a_rotation_between_its_inputs() {
        let mk = |yaw: f64, tx: f64| {
            Se3::new(
                euler_to_rotation(0.0, yaw, 0.0),
                nalgebra::Vector3::new(tx, 0.0, 0.0),
            )
        };
        let m = Se3::chordal_mean(&[mk(0.1, 1.0), mk(0.3, 3.0)]);
        assert!(m.max_abs_diff(&mk(0.2, 2.0)) < 1e-12);
        let id = Se3::chordal_mean(&[mk(0.2, -1.0), mk(-0.2, 1.0)]);
        assert!(id.max_abs_diff(&Se3::identity()) < 1e-12);
        assert_eq!(Se3::chordal_mean(&[mk(0.4, 5.0)]), mk(0.4, 5.0));
        assert_eq!(PairSource::parse("mean"), Ok(PairSource::Mean));
        assert_eq!(PairSource::parse("nearest"), Ok(PairSource::Nearest));
        assert!(PairSource::parse("both")
            .unwrap_err()
            .contains("expected nearest or mean"));
        assert_eq!(PairSource::default(), PairSource::Mean);
    }

    #[test]
    fn native_window_positions_follow_the_protocol() {
        // One 5-frame snippet; P_k = T_{t→first}·inv(T_{t→k}) must equal inv(G_first)·G_k.
        let gt = gt_path(5);
        let poses = exact_poses(&gt, 5, 1, 0.0);
        let w = poses.window_t_tgt_to_src(&poses.snippets[0], 1);
        assert_eq!(w[2], Se3::identity());
        let p = window_positions_from_pose_tgt_to_src(&w);
        let g = window_positions(&gt);
        for (a, b) in p.iter().zip(&g) {
            assert!((a - b).norm() < 1e-9);
        }
    }

    #[test]
    fn per_step_report_and_baseline() {
        let gt = gt_path(14);
        for n_model in [3, 5] {
            let poses = exact_poses(&gt, n_model, 3, 0.2);
            let opts = EvalOptions::default();
            let r = evaluate_model_poses(&poses, &gt, &opts, "09", "run/x").unwrap();
            assert_eq!(r.per_step.len(), 3);
            let m: Vec<f64> = r
                .per_step
                .iter()
                .map(|p| p.snippet_ate_mean.unwrap())
                .collect();
            assert!(m[0] > 1e-3 && m[1] > 1e-3 && m[2] < 1e-9, "{m:?}");
            assert_eq!(r.report.snippet_ate.mean, r.per_step[2].snippet_ate_mean);
            assert_eq!(r.report.snippet_ate.count, 10);
            assert!(r.report.ate.rmse < 1e-6, "{}", r.report.ate.rmse);
            // A curving path: straight-ahead motion is visibly worse than exact poses.
            assert!(r.baseline.ate.rmse > 1e-3 && r.baseline.snippet_ate.mean.unwrap() > 1e-4);
            assert_eq!(r.baseline.snippet_ate.count, 10);
            let json: serde_json::Value = serde_json::from_str(&r.to_json()).unwrap();
            for key in ["snippet_ate", "ate", "kitti", "rpe", "per_step", "baseline"] {
                assert!(json.get(key).is_some(), "missing {key}");
            }
            assert_eq!(json["per_step"][0]["step"], 1);
            assert!(json["per_step"][2]["snippet_ate_mean"].as_f64().unwrap() < 1e-9);
            assert!(json["baseline"]["snippet_ate"]["mean"].is_number());
            assert!(json["baseline"]["ate"]["rmse"].is_number());
            let src = json["snippet_ate"]["source"].as_str().unwrap();
            assert!(
                src.contains(if n_model == 3 { "chained" } else { "native" }),
                "{src}"
            );
            let table = r.table();
            assert!(
                table.contains("after each re-estimation step")
                    && table.contains("constant velocity")
            );
        }
    }

    #[test]
    fn bad_steps_and_gt_lengths_are_errors() {
        let gt = gt_path(8);
        let poses = exact_poses(&gt, 3, 2, 0.0);
        let e = poses.trajectory(3).unwrap_err().to_string();
        assert!(e.contains("steps 1..=2"), "{e}");
        let e = poses.snippet_ate(1, &gt[..7], 5).unwrap_err().to_string();
        assert!(e.contains("7 ground-truth poses for a 8-frame"), "{e}");
    }

    #[test]
    fn constant_velocity_uses_the_median_forward_step() {
        let mut gt = Vec::new();
        for (k, z) in [0.0, 1.0, 2.0, 2.0, 4.0, 5.5].iter().enumerate() {
            let mut m = Se3::identity();
            m.translation.z = *z;
            m.translation.x = 0.01 * k as f64;
            gt.push(m);
        }
        // Forward steps 1, 1, 0, 2, 1.5 → median 1.
        let cv = constant_velocity_baseline(&gt).unwrap();
        assert!((cv.forward_step_m - 1.0).abs() < 1e-12);
        assert_eq!(cv.t_world_cam.len(), 6);
        assert!((cv.t_world_cam[5].translation.z - 5.0).abs() < 1e-12);
        let e = constant_velocity_baseline(&gt[..1])
            .unwrap_err()
            .to_string();
        assert!(e.contains("at least 2 poses"), "{e}");
    }
}
