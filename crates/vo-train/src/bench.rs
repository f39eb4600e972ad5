//! What `vo bench` times (issue 8): a reproducible synthetic batch at a configuration's size and
//! one training step split into its phases (depth forward, r pose steps, multi-scale loss,
//! backward, optimiser), built from the same model, loss and optimiser code as [`Trainer`].
//!
//! [`Trainer`]: crate::Trainer

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarMap};
use serde::{Deserialize, Serialize};
use vo_data::loader::{Batch, LoaderConfig};
use vo_geometry::rng::Pcg32;
use vo_models::{
    compositional_reestimation_with, seeded_var_builder, trainable_vars, ReestimationOptions,
    VoModel,
};

use crate::amsgrad::AmsGrad;
use crate::config::TrainConfig;
use crate::losses::{multiscale_loss, LossValues, LossWeights, MultiScaleInputs};
use crate::trainer::Result;

/// A batch shaped like `cfg` (batch size, frames, H×W) with uniform noise in [−1, 1] as the
/// target, each source the target shifted right by k + 1 pixels (circularly), and a KITTI-like K
/// (`fx = 0.58·W`, `fy = 1.92·H`, principal point at the centre), as the PyTorch anchor uses.
pub fn synthetic_batch(cfg: &LoaderConfig, seed: u64, device: &Device) -> Result<Batch> {
    let (b, h, w) = (cfg.batch_size, cfg.height, cfg.width);
    let mut rng = Pcg32::new(seed, 0x0062_656e_6368);
    let target: Vec<f32> = (0..b * 3 * h * w)
        .map(|_| rng.range(-1.0, 1.0) as f32)
        .collect();
    let n_src = cfg.num_frames.saturating_sub(1);
    let sources = (0..n_src)
        .map(|k| {
            let shift = (k + 1) % w.max(1);
            let rolled: Vec<f32> = target
                .chunks(w)
                .flat_map(|row| row[w - shift..].iter().chain(&row[..w - shift]).copied())
                .collect();
            Tensor::from_vec(rolled, (b, 3, h, w), device)
        })
        .collect::<candle_core::Result<Vec<_>>>()?;
    let (wf, hf) = (w as f32, h as f32);
    let k1 = [
        0.58 * wf,
        0.0,
        0.5 * wf,
        0.0,
        1.92 * hf,
        0.5 * hf,
        0.0,
        0.0,
        1.0,
    ];
    let intrinsics: Vec<f32> = (0..b).flat_map(|_| k1).collect();
    Ok(Batch {
        target: Tensor::from_vec(target, (b, 3, h, w), device)?,
        sources,
        intrinsics: Tensor::from_vec(intrinsics, (b, 3, 3), device)?,
        snippets: Vec::new(),
    })
}

/// Seconds spent in each phase of one training step.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PhaseTimes {
    /// Depth network forward on the target (all disparity scales).
    pub depth_forward_s: f64,
    /// The r re-estimation steps: pose network forwards and full-resolution warps.
    pub pose_steps_s: f64,
    /// Multi-scale loss (area resizes, per-scale warps, photometric, DSSIM, smoothness, BCE).
    pub loss_s: f64,
    /// `backward` of the total loss.
    pub backward_s: f64,
    /// The AMSGrad update.
    pub optimizer_s: f64,
    /// The whole step.
    pub total_s: f64,
    /// Of the step, inside the convolution kernels: conv forward and deconv input gradient.
    #[serde(default)]
    pub conv_kernel_s: f64,
    /// Inside the kernels: deconv forward and conv input gradient.
    #[serde(default)]
    pub adjoint_kernel_s: f64,
    /// Inside the kernels: weight gradients.
    #[serde(default)]
    pub filter_kernel_s: f64,
    /// Of the three, im2col.
    #[serde(default)]
    pub im2col_s: f64,
    /// Of the adjoint kernel, col2im.
    #[serde(default)]
    pub col2im_s: f64,
}

impl PhaseTimes {
    /// The element-wise median of several measurements (each field on its own).
    pub fn median(samples: &[PhaseTimes]) -> PhaseTimes {
        let med = |f: fn(&PhaseTimes) -> f64| median(&samples.iter().map(f).collect::<Vec<_>>());
        PhaseTimes {
            depth_forward_s: med(|p| p.depth_forward_s),
            pose_steps_s: med(|p| p.pose_steps_s),
            loss_s: med(|p| p.loss_s),
            backward_s: med(|p| p.backward_s),
            optimizer_s: med(|p| p.optimizer_s),
            total_s: med(|p| p.total_s),
            conv_kernel_s: med(|p| p.conv_kernel_s),
            adjoint_kernel_s: med(|p| p.adjoint_kernel_s),
            filter_kernel_s: med(|p| p.filter_kernel_s),
            im2col_s: med(|p| p.im2col_s),
            col2im_s: med(|p| p.col2im_s),
        }
    }
}

/// The median of `values` (mean of the two middle ones for an even count; NaN when empty).
pub fn median(values: &[f64]) -> f64 {
    let mut v: Vec<f64> = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// The model, its optimiser and loss weights of a configuration, stepped with a timer
/// around each phase (the same calls [`crate::Trainer::train_step`] makes, without its
/// NaN/Inf guard).
pub struct ProfiledStep {
    varmap: VarMap,
    model: VoModel,
    optimizer: AmsGrad,
    loss: LossWeights,
    principal_point: vo_geometry::PrincipalPoint,
}

impl std::fmt::Debug for ProfiledStep {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ProfiledStep")
            .field("model", &self.model.config)
            .field("loss", &self.loss)
            .finish_non_exhaustive()
    }
}

impl ProfiledStep {
    /// Builds the networks (seeded from `config.seed`) and AMSGrad on `device`.
    pub fn new(config: &TrainConfig, device: &Device) -> Result<Self> {
        config.validate()?;
        let varmap = VarMap::new();
        let vb = seeded_var_builder(&varmap, config.seed, DType::F32, device);
        let model = VoModel::new(&config.model, vb)?;
        let optimizer = AmsGrad::new_named(trainable_vars(&varmap), config.optimizer)?;
        Ok(ProfiledStep {
            varmap,
            model,
            optimizer,
            loss: config.loss,
            principal_point: config.loader.principal_point,
        })
    }

    /// Every variable of the networks.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// One training step on `batch`, timed phase by phase; returns the loss before the update.
    pub fn step(&mut self, batch: &Batch) -> Result<(LossValues, PhaseTimes)> {
        // On rayon's pool, as `Trainer::train_step` runs.
        vo_kernels::pool::on_pool(|| self.step_on_pool(batch))
    }

    /// [`ProfiledStep::step`]'s body.
    fn step_on_pool(&mut self, batch: &Batch) -> Result<(LossValues, PhaseTimes)> {
        vo_kernels::profile::take_kernel_times();
        let t0 = Instant::now();
        let depth = self.model.depth.forward(&batch.target, true)?;
        let target_depth = depth.depth(0)?;
        let t1 = Instant::now();
        let reest = compositional_reestimation_with(
            &self.model.pose,
            &batch.target,
            &batch.sources,
            &target_depth,
            &batch.intrinsics,
            self.model.config.steps,
            ReestimationOptions {
                padding: self.model.config.warp_padding,
                ..ReestimationOptions::TRAINING
            },
        )?;
        let t2 = Instant::now();
        let terms = multiscale_loss(
            self.loss,
            &MultiScaleInputs {
                target: &batch.target,
                sources: &batch.sources,
                intrinsics: &batch.intrinsics,
                disparities: &depth.disparities,
                t_tgt_to_src: reest.final_t_tgt_to_src(),
                masks: reest.masks.as_deref(),
                padding: self.model.config.warp_padding,
                principal_point: self.principal_point,
            },
        )?;
        let values = terms.values()?;
        let t3 = Instant::now();
        let grads = terms.total.backward()?;
        let t4 = Instant::now();
        self.optimizer.step(&grads)?;
        let t5 = Instant::now();
        let s = |a: Instant, b: Instant| (b - a).as_secs_f64();
        let k = vo_kernels::profile::take_kernel_times();
        Ok((
            values,
            PhaseTimes {
                depth_forward_s: s(t0, t1),
                pose_steps_s: s(t1, t2),
                loss_s: s(t2, t3),
                backward_s: s(t3, t4),
                optimizer_s: s(t4, t5),
                total_s: s(t0, t5),
                conv_kernel_s: k.conv_s,
                adjoint_kernel_s: k.adjoint_s,
                filter_kernel_s: k.filter_s,
                im2col_s: k.im2col_s,
                col2im_s: k.col2im_s,
            },
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Trainer;

    fn tiny() -> TrainConfig {
        let mut c = TrainConfig::preset("tiny").unwrap();
        c.loader.batch_size = 2;
        c
    }

    #[test]
    fn synthetic_batch_has_the_configured_shapes_and_rolled_sources() {
        let cfg = tiny().loader;
        let b = synthetic_batch(&cfg, 3, &Device::Cpu).unwrap();
        let (h, w) = (cfg.height, cfg.width);
        assert_eq!(b.target.dims(), [2, 3, h, w]);
        assert_eq!(b.sources.len(), cfg.num_frames - 1);
        assert_eq!(b.intrinsics.dims(), [2, 3, 3]);
        let t: Vec<f32> = b.target.flatten_all().unwrap().to_vec1().unwrap();
        assert!(t.iter().all(|v| (-1.0..=1.0).contains(v)));
        assert!(t.iter().any(|v| *v < -0.5) && t.iter().any(|v| *v > 0.5));
        for (k, src) in b.sources.iter().enumerate() {
            let s: Vec<f32> = src.flatten_all().unwrap().to_vec1().unwrap();
            // Row r of the source is row r of the target shifted right by k + 1 (wrapping).
            for row in [0, 5, 2 * 3 * h - 1] {
                for x in 0..w {
                    let from = (x + w - (k + 1)) % w;
                    assert_eq!(
                        s[row * w + x],
                        t[row * w + from],
                        "source {k} row {row} x {x}"
                    );
                }
            }
        }
        let k: Vec<f32> = b.intrinsics.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(&k[..9], &k[9..]);
        assert!((k[0] - 0.58 * w as f32).abs() < 1e-4 && (k[5] - 0.5 * h as f32).abs() < 1e-4);
        // Same seed, same batch; another seed, another batch.
        let again = synthetic_batch(&cfg, 3, &Device::Cpu).unwrap();
        let t2: Vec<f32> = again.target.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(t, t2);
        let other = synthetic_batch(&cfg, 4, &Device::Cpu).unwrap();
        let t3: Vec<f32> = other.target.flatten_all().unwrap().to_vec1().unwrap();
        assert_ne!(t, t3);
    }

    #[test]
    fn median_of_odd_even_and_empty() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(&[]).is_nan());
        let a = PhaseTimes {
            backward_s: 1.0,
            total_s: 5.0,
            ..Default::default()
        };
        let b = PhaseTimes {
            backward_s: 3.0,
            total_s: 1.0,
            ..Default::default()
        };
        let c = PhaseTimes {
            backward_s: 2.0,
            total_s: 2.0,
            ..Default::default()
        };
        let m = PhaseTimes::median(&[a, b, c]);
        assert_eq!((m.backward_s, m.total_s), (2.0, 2.0));
    }

    #[test]
    fn profiled_step_computes_the_trainers_loss_and_update() {
        let cfg = tiny();
        let batch = synthetic_batch(&cfg.loader, 0, &Device::Cpu).unwrap();
        let mut trainer = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
        let mut prof = ProfiledStep::new(&cfg, &Device::Cpu).unwrap();
        for _ in 0..2 {
            let want = trainer.train_step(&batch).unwrap();
            let (got, times) = prof.step(&batch).unwrap();
            assert!(!want.skipped);
            assert_eq!(
                got, want.loss,
                "same seed, same batch, same code: same loss"
            );
            let parts = times.depth_forward_s
                + times.pose_steps_s
                + times.loss_s
                + times.backward_s
                + times.optimizer_s;
            assert!(times.total_s > 0.0 && parts <= times.total_s * (1.0 + 1e-9));
            assert!(times.backward_s > 0.0 && times.depth_forward_s > 0.0);
            // Every kind of conv kernel ran (other tests' convs may add to these global counters).
            assert!(times.conv_kernel_s > 0.0 && times.adjoint_kernel_s > 0.0);
            assert!(times.filter_kernel_s > 0.0 && times.im2col_s > 0.0);
        }
        // Both took the same two updates: the parameters agree.
        let flat = |vm: &VarMap| -> Vec<f32> {
            trainable_vars(vm)
                .iter()
                .flat_map(|(_, v)| v.flatten_all().unwrap().to_vec1::<f32>().unwrap())
                .collect()
        };
        assert_eq!(flat(trainer.varmap()), flat(prof.varmap()));
    }

    #[test]
    fn invalid_config_is_an_error() {
        let mut cfg = tiny();
        cfg.model.steps = 0;
        let err = ProfiledStep::new(&cfg, &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(err.contains("re-estimation steps"), "{err}");
    }
}
