//! The trainer: model + AMSGrad + loss on a `Device`, the NaN/Inf guard, checkpoints and resume.
//!
//! A step is `batch → forward (depth once, r pose steps) → multi-scale loss on the final Tʳ →
//! backward → guard → update`. Weight init is seeded ([`vo_models::seeded_var_builder`]) and
//! batch k is a function of (seed, k), so a run resumed from a checkpoint computes exactly the
//! losses the uninterrupted run would have.

use std::path::{Path, PathBuf};

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarMap};
use serde::{Deserialize, Serialize};
use vo_data::loader::Batch;
use vo_kernels::finite::all_finite;
use vo_models::{seeded_var_builder, trainable_vars, VoModel};

use crate::amsgrad::AmsGrad;
use crate::checkpoint::{self, LoadedCheckpoint};
use crate::config::TrainConfig;
use crate::losses::{multiscale_loss, LossValues, MultiScaleInputs};

/// Errors of the trainer.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The configuration is invalid.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// Building or running the networks failed.
    #[error("model: {0}")]
    Model(#[from] vo_models::ModelError),
    /// A tensor op failed.
    #[error("tensor op: {0}")]
    Candle(#[from] candle_core::Error),
    /// The loss could not be computed.
    #[error(transparent)]
    Loss(#[from] crate::losses::LossError),
    /// Reading or writing a checkpoint failed.
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::CheckpointError),
    /// The optimiser state could not be saved or restored.
    #[error(transparent)]
    Optimizer(#[from] crate::amsgrad::AmsGradError),
    /// The model weights in a checkpoint do not fit the model.
    #[error("model weights {path}: {msg}")]
    Weights {
        /// The weights file.
        path: PathBuf,
        /// What went wrong.
        msg: String,
    },
    /// The data could not be loaded.
    #[error("data: {0}")]
    Data(#[from] vo_data::DataError),
    /// Too many consecutive non-finite steps.
    #[error(
        "training diverged: {count} consecutive steps (up to step {step}) had a non-finite loss or \
         gradient; the last finite parameters are kept (try a lower --lr)"
    )]
    Diverged {
        /// Consecutive skipped steps.
        count: usize,
        /// The step at which training stopped.
        step: u64,
    },
    /// Training diverged and the run saved its last finite parameters.
    #[error(
        "training diverged: {count} consecutive steps (up to step {step}) had a non-finite loss or \
         gradient; the last finite parameters are saved in {checkpoint} (try a lower --lr)"
    )]
    DivergedSaved {
        /// Consecutive skipped steps.
        count: usize,
        /// The step at which training stopped.
        step: u64,
        /// The checkpoint holding the parameters of the last finite update.
        checkpoint: PathBuf,
    },
    /// `--resume` of a run that stopped before its first checkpoint.
    #[error(
        "no usable checkpoint in {run_dir}: the run stopped before its first one; start it afresh \
         with `vo train` and the same flags and --out {run_dir}"
    )]
    NeverCheckpointed {
        /// The run directory.
        run_dir: PathBuf,
    },
    /// Run-directory I/O failed.
    #[error(transparent)]
    RunDir(#[from] crate::rundir::RunDirError),
    /// The run to resume does not match this build or request.
    #[error("cannot resume {path}: {msg}")]
    Resume {
        /// The run directory.
        path: PathBuf,
        /// Why.
        msg: String,
    },
    /// Validation failed.
    #[error("validation: {0}")]
    Validation(String),
    /// The data-parallel group failed (a worker died, timed out or is out of step).
    #[error("data-parallel group: {0}")]
    Collective(#[from] crate::collective::CollectiveError),
}

/// Result alias for the trainer.
pub type Result<T> = std::result::Result<T, TrainError>;

/// What the checkpoint's `state.json` holds besides the file digests.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Optimiser steps taken (skipped steps included): the next step is `step + 1`.
    pub step: u64,
    /// Index of the next batch the loader yields (batch k is a function of seed and k).
    pub next_batch: u64,
    /// Consecutive non-finite steps at save time.
    pub nan_streak: usize,
    /// The configuration of the run.
    pub config: TrainConfig,
}

/// The outcome of one training step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// The loss terms of the step's batch (before the update).
    pub loss: LossValues,
    /// True when the NaN/Inf guard skipped the update.
    pub skipped: bool,
}

#[cfg(test)]
thread_local! {
    /// Test hook: from this step on, every loss counts as non-finite (divergence after finite
    /// updates, issue 21).
    pub(crate) static POISON_LOSS_FROM_STEP: std::cell::Cell<Option<u64>> =
        const { std::cell::Cell::new(None) };
    /// Test hook: the checkpoint of this step fails as a full disk would, after a partial write.
    pub(crate) static FULL_DISK_AT_STEP: std::cell::Cell<Option<u64>> =
        const { std::cell::Cell::new(None) };
}

/// What one rank's half of a step computed: its loss, gradients and finiteness.
pub(crate) struct LocalGradients {
    /// The loss terms of the batch.
    pub(crate) loss: LossValues,
    /// The gradients, when the loss was finite.
    pub(crate) grads: Option<GradStore>,
    /// True when the loss and every trainable gradient are finite.
    pub(crate) finite: bool,
}

/// Depth and pose networks with their optimiser.
pub struct Trainer {
    config: TrainConfig,
    device: Device,
    varmap: VarMap,
    model: VoModel,
    optimizer: AmsGrad,
    step: u64,
    nan_streak: usize,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("step", &self.step)
            .field("nan_streak", &self.nan_streak)
            .field("preset", &self.config.preset)
            .finish_non_exhaustive()
    }
}

impl Trainer {
    /// A trainer with freshly (deterministically, from `config.seed`) initialised networks.
    pub fn new(config: TrainConfig, device: Device) -> Result<Self> {
        config.validate()?;
        let varmap = VarMap::new();
        let vb = seeded_var_builder(&varmap, config.seed, DType::F32, &device);
        let model = VoModel::new(&config.model, vb)?;
        let optimizer = AmsGrad::new_named(trainable_vars(&varmap), config.optimizer)?;
        Ok(Trainer {
            config,
            device,
            varmap,
            model,
            optimizer,
            step: 0,
            nan_streak: 0,
        })
    }

    /// A trainer continuing from a verified checkpoint (weights, optimiser state, step).
    pub fn from_checkpoint(ck: &LoadedCheckpoint<TrainState>, device: Device) -> Result<Self> {
        let mut t = Trainer::new(ck.state.config.clone(), device)?;
        t.load_weights(&ck.model_path())?;
        t.optimizer.load(&ck.optimizer_path())?;
        t.step = ck.state.step;
        t.nan_streak = ck.state.nan_streak;
        Ok(t)
    }

    /// Sets the weights of `config.init`'s run (`vo train --init`), if the config names one;
    /// every variable must be there with the shape this run's networks have.
    pub fn load_init_weights(&mut self) -> Result<()> {
        let Some(run) = self.config.init.clone() else {
            return Ok(());
        };
        let src = vo_eval::load_model(&run, &self.device).map_err(|e| {
            crate::config::ConfigError::Init {
                run: run.clone(),
                source: Box::new(e),
            }
        })?;
        self.load_weights(&src.weights)
    }

    /// Loads model weights (every variable must be present with its shape).
    pub fn load_weights(&mut self, path: &Path) -> Result<()> {
        let err = |msg: String| TrainError::Weights {
            path: path.to_path_buf(),
            msg,
        };
        let tensors =
            candle_core::safetensors::load(path, &self.device).map_err(|e| err(e.to_string()))?;
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| err("variable store poisoned".into()))?;
        for (name, var) in data.iter() {
            let t = tensors
                .get(name)
                .ok_or_else(|| err(format!("missing variable `{name}`")))?;
            if t.dims() != var.dims() {
                return Err(err(format!(
                    "`{name}` has shape {:?}, the model expects {:?}",
                    t.dims(),
                    var.dims()
                )));
            }
            var.set(&t.to_dtype(var.dtype())?)
                .map_err(|e| err(e.to_string()))?;
        }
        Ok(())
    }

    /// The configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.config
    }

    /// The device the networks live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The networks.
    pub fn model(&self) -> &VoModel {
        &self.model
    }

    /// The networks over detached copies of the current weights, as `vo infer` and the
    /// evaluations load a checkpoint: no op records a backward graph.
    pub fn inference_model(&self) -> Result<VoModel> {
        let tensors: std::collections::HashMap<String, Tensor> = {
            let data = self.varmap.data().lock().map_err(|_| {
                candle_core::Error::Msg("the variable map's lock is poisoned".into())
            })?;
            data.iter()
                .map(|(name, var)| Ok((name.clone(), var.as_tensor().detach().copy()?)))
                .collect::<Result<_>>()?
        };
        let vb = candle_nn::VarBuilder::from_tensors(tensors, DType::F32, &self.device);
        Ok(VoModel::new(&self.config.model, vb)?)
    }

    /// Every variable (weights and BatchNorm statistics).
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Steps taken so far.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The current learning rate.
    pub fn learning_rate(&self) -> f64 {
        self.optimizer.learning_rate()
    }

    /// Consecutive non-finite steps so far.
    pub fn nan_streak(&self) -> usize {
        self.nan_streak
    }

    /// The loss of a batch with the current weights (training-mode forward, no update).
    pub fn loss(&self, batch: &Batch) -> Result<crate::losses::LossTerms> {
        let out = self
            .model
            .forward(&batch.target, &batch.sources, &batch.intrinsics, true)?;
        let last = out.reestimation.final_t_tgt_to_src();
        let masks = out.reestimation.masks.as_deref();
        Ok(multiscale_loss(
            self.config.loss,
            &MultiScaleInputs {
                target: &batch.target,
                sources: &batch.sources,
                intrinsics: &batch.intrinsics,
                disparities: &out.depth.disparities,
                t_tgt_to_src: last,
                masks,
                padding: self.config.model.warp_padding,
                principal_point: self.config.loader.principal_point,
            },
        )?)
    }

    /// One step: loss, backward, and the update unless the loss or a gradient is not finite
    /// (then nothing changes but the streak; `nan_patience` such steps in a row is an error).
    ///
    /// Runs on rayon's pool ([`vo_kernels::pool::on_pool`]; about 2 % of a `paper` step on 2
    /// cores): the step's ~300 kernels are forked and joined there.
    pub fn train_step(&mut self, batch: &Batch) -> Result<StepOutcome> {
        // Read on the calling thread: the step itself runs on another.
        let poisoned = self.poisoned_for_tests();
        vo_kernels::pool::on_pool(|| {
            let local = self.gradients(batch, poisoned)?;
            self.apply_update(local.loss, local.grads.as_ref(), local.finite)
        })
    }

    /// The loss of `batch`, its gradients (when the loss is finite) and whether the loss and
    /// every trainable variable's gradient are finite; changes nothing. On the calling thread:
    /// the data-parallel workers each call it from their own.
    pub(crate) fn local_gradients(&self, batch: &Batch) -> Result<LocalGradients> {
        self.gradients(batch, self.poisoned_for_tests())
    }

    /// Whether a test has asked this step's loss to count as not finite.
    fn poisoned_for_tests(&self) -> bool {
        #[cfg(test)]
        return POISON_LOSS_FROM_STEP
            .get()
            .is_some_and(|k| self.step + 1 >= k);
        #[cfg(not(test))]
        false
    }

    /// [`Trainer::local_gradients`], with the loss counted as not finite when `poisoned`.
    fn gradients(&self, batch: &Batch, poisoned: bool) -> Result<LocalGradients> {
        let terms = self.loss(batch)?;
        let loss = terms.values()?;
        let mut finite = loss.is_finite() && !poisoned;
        let grads = if finite {
            // The fused convolutions' parameter gradients skip candle's zero-fill-and-add.
            Some(vo_kernels::capture::backward_capturing(&terms.total)?)
        } else {
            None
        };
        if let Some(g) = &grads {
            for (_, var) in trainable_vars(&self.varmap) {
                if let Some(gr) = g.get(&var) {
                    if !all_finite(gr)? {
                        finite = false;
                        break;
                    }
                }
            }
        }
        Ok(LocalGradients {
            loss,
            grads,
            finite,
        })
    }

    /// Counts the step and applies `grads` with AMSGrad when `finite` (else only the NaN streak
    /// moves; `nan_patience` such steps in a row is [`TrainError::Diverged`]).
    pub(crate) fn apply_update(
        &mut self,
        loss: LossValues,
        grads: Option<&GradStore>,
        finite: bool,
    ) -> Result<StepOutcome> {
        let lr =
            self.config.optimizer.lr * self.config.lr_schedule.factor(self.step, self.config.steps);
        self.optimizer.set_learning_rate(lr);
        self.step += 1;
        let grads = grads.filter(|_| finite);
        match grads {
            Some(g) => {
                self.optimizer.step(g)?;
                self.nan_streak = 0;
            }
            None => {
                self.nan_streak += 1;
                if self.nan_streak >= self.config.nan_patience {
                    return Err(TrainError::Diverged {
                        count: self.nan_streak,
                        step: self.step,
                    });
                }
            }
        }
        Ok(StepOutcome {
            loss,
            skipped: grads.is_none(),
        })
    }

    /// Writes a crash-safe checkpoint into `run_dir` (see [`crate::checkpoint`]).
    pub fn save_checkpoint(&self, run_dir: &Path, next_batch: u64) -> Result<PathBuf> {
        let state = TrainState {
            step: self.step,
            next_batch,
            nan_streak: self.nan_streak,
            config: self.config.clone(),
        };
        Ok(checkpoint::save_checkpoint(
            run_dir,
            &state,
            |p| {
                #[cfg(test)]
                if FULL_DISK_AT_STEP.get() == Some(self.step) {
                    std::fs::write(p, b"partial").map_err(|e| e.to_string())?;
                    return Err(std::io::Error::from_raw_os_error(28).to_string());
                }
                self.varmap.save(p).map_err(|e| e.to_string())
            },
            |p| self.optimizer.save(p).map_err(|e| e.to_string()),
        )?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::tests::{tiny_config, tiny_world};
    use std::sync::Arc;
    use vo_data::loader::{batch_at, SnippetDataset};

    fn first_batch(cfg: &TrainConfig) -> Batch {
        let ds = SnippetDataset::from_odometry(
            tiny_world(),
            &cfg.train_sequences,
            cfg.loader.num_frames,
            &cfg.static_removal.to_loader(),
        )
        .unwrap();
        batch_at(&Arc::new(ds), &cfg.loader, cfg.seed, 0, &Device::Cpu).unwrap()
    }

    fn weights(t: &Trainer) -> Vec<f32> {
        trainable_vars(t.varmap())
            .iter()
            .flat_map(|(_, v)| v.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect()
    }

    #[test]
    fn nan_guard_skips_updates_then_aborts() {
        let mut cfg = tiny_config(10);
        cfg.nan_patience = 3;
        let mut t = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
        let good = first_batch(&cfg);
        let mut bad = good.clone();
        bad.target = (bad.target.clone() * f64::NAN).unwrap();
        let w0 = weights(&t);
        let o = t.train_step(&bad).unwrap();
        assert!(o.skipped && !o.loss.is_finite());
        assert_eq!(
            weights(&t),
            w0,
            "a skipped step must not change the parameters"
        );
        assert_eq!((t.step(), t.nan_streak()), (1, 1));
        // A finite step resets the streak and updates.
        let o = t.train_step(&good).unwrap();
        assert!(!o.skipped && o.loss.is_finite());
        assert_ne!(weights(&t), w0);
        assert_eq!(t.nan_streak(), 0);
        t.train_step(&bad).unwrap();
        t.train_step(&bad).unwrap();
        let err = t.train_step(&bad).unwrap_err().to_string();
        assert!(
            err.contains("3 consecutive steps") && err.contains("step 5"),
            "{err}"
        );
    }

    #[test]
    fn same_seed_same_init_and_loss() {
        let cfg = tiny_config(1);
        let a = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
        let b = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
        assert_eq!(weights(&a), weights(&b));
        let batch = first_batch(&cfg);
        let la = a.loss(&batch).unwrap().values().unwrap();
        let lb = b.loss(&batch).unwrap().values().unwrap();
        assert_eq!(la, lb);
        assert!(la.total > 0.0 && la.photometric > 0.0 && la.ssim > 0.0 && la.mask > 0.0);
        let mut other = cfg;
        other.seed = 1;
        assert_ne!(
            weights(&Trainer::new(other, Device::Cpu).unwrap()),
            weights(&a)
        );
    }

    #[test]
    fn inference_model_matches_the_trained_networks_on_detached_weights() {
        let cfg = tiny_config(2);
        let mut t = Trainer::new(cfg.clone(), Device::Cpu).unwrap();
        let batch = first_batch(&cfg);
        t.train_step(&batch).unwrap();
        let inf = t.inference_model().unwrap();
        let a = t
            .model()
            .forward(&batch.target, &batch.sources, &batch.intrinsics, false)
            .unwrap();
        let b = inf
            .forward(&batch.target, &batch.sources, &batch.intrinsics, false)
            .unwrap();
        let flat = |x: &Tensor| x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(flat(&a.depth.disparities[0]), flat(&b.depth.disparities[0]));
        let (pa, pb) = (
            a.reestimation.final_t_tgt_to_src(),
            b.reestimation.final_t_tgt_to_src(),
        );
        assert_eq!(flat(&pa[0]), flat(&pb[0]));
        // Detached copies: a later step does not move the inference model's weights.
        t.train_step(&batch).unwrap();
        let c = inf
            .forward(&batch.target, &batch.sources, &batch.intrinsics, false)
            .unwrap();
        assert_eq!(flat(&c.depth.disparities[0]), flat(&b.depth.disparities[0]));
    }

    #[test]
    fn weights_file_mismatch_is_a_clear_error() {
        let cfg = tiny_config(1);
        let mut t = Trainer::new(cfg, Device::Cpu).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("w.safetensors");
        let one = Tensor::zeros((2, 2), DType::F32, &Device::Cpu).unwrap();
        candle_core::safetensors::save(&[("x".to_string(), one)].into_iter().collect(), &p)
            .unwrap();
        let err = t.load_weights(&p).unwrap_err().to_string();
        assert!(
            err.contains("w.safetensors") && err.contains("missing variable"),
            "{err}"
        );
    }
}
