//! A whole training run: run directory, loader, the step loop with its progress bar, metrics,
//! periodic checkpoints and validation, and resume.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::Device;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use vo_data::layout::{open_split, Layout};
use vo_data::loader::{Loader, Shard, SnippetDataset};
use vo_kernels::device::DeviceSpec;

use crate::checkpoint::{has_checkpoint, load_checkpoint, write_atomic};
use crate::collective::Collective;
use crate::config::TrainConfig;
use crate::losses::LossValues;
use crate::rundir::{MetricsRow, RunDir, RunLock, CONFIG_FILE};
use crate::trainer::{Result, StepOutcome, TrainError, TrainState, Trainer};
use crate::validation::{
    check_validation_data, collapse_check_due, dead_decoder_warning, disparity_collapse_warning,
    validate, write_image_strip, ValidationResult, ValidationRow,
};

/// Where a run starts from.
#[derive(Debug, Clone)]
pub enum RunStart {
    /// A new run with this configuration (its `data_root` must be set).
    New(Box<TrainConfig>),
    /// Continue the run in the directory; `steps` (if given) replaces the total step count.
    Resume {
        /// New total number of steps, if it changes.
        steps: Option<u64>,
    },
}

/// How to run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The run directory (created for a new run; must hold a checkpoint to resume).
    pub run_dir: PathBuf,
    /// New run or resume.
    pub start: RunStart,
    /// Draw a progress bar on stderr.
    pub progress: bool,
    /// Where the networks live.
    pub device: Device,
}

/// What a finished run reports (`vo train`'s closing lines), serialisable for tools that read
/// runs.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunSummary {
    /// The run directory.
    pub run_dir: PathBuf,
    /// The final checkpoint folder.
    pub checkpoint: PathBuf,
    /// Step the run started from (0 for a new run).
    pub start_step: u64,
    /// Step the run ended at.
    pub end_step: u64,
    /// Loss of the first step this invocation ran.
    pub first_loss: Option<LossValues>,
    /// Loss of the last step this invocation ran.
    pub last_loss: Option<LossValues>,
    /// Mean of the last min(10, n) finite totals (a less noisy "final loss").
    pub last_mean_total: Option<f64>,
    /// Steps skipped by the NaN/Inf guard.
    pub skipped: u64,
    /// Mean seconds per step (forward + backward + update).
    pub mean_step_s: f64,
    /// Total seconds spent waiting for data.
    pub data_wait_s: f64,
    /// The last validation's `validation.csv` row, if any ran.
    pub validation: Option<ValidationRow>,
    /// True when a stop request ended the run before its configured step count (the checkpoint
    /// then holds `end_step`, and `--resume` continues it).
    #[serde(default)]
    pub interrupted: bool,
}

fn progress_bar(show: bool, start: u64, total: u64) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
    let style =
        ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {per_sec}  eta {eta}  {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar());
    pb.set_style(style);
    pb.set_position(start);
    pb.reset_eta();
    pb
}

/// Runs (or resumes) training to the configured number of steps.
pub fn train_run(opts: RunOptions) -> Result<RunSummary> {
    train_run_until(opts, &AtomicBool::new(false))
}

/// Like [`train_run`], but ends early once `stop` is set: the current step finishes (with its
/// validation when one is due), a checkpoint of it is written and the summary says
/// `interrupted`, so `--resume` continues exactly as if never stopped.
pub fn train_run_until(opts: RunOptions, stop: &AtomicBool) -> Result<RunSummary> {
    run_loop(opts, stop, None)
}

/// One worker of a data-parallel run (docs/protocols.md §5 "Several workers"; issue 23): every
/// rank calls it with the same options and its member of `comm`. Each trains on its shard of
/// every batch and they share one update per step ([`crate::distributed`]); rank 0 alone locks
/// and writes the run directory (the others read its checkpoint on `--resume`). A stop request
/// on any rank stops every rank after the same step. A group of one is the single-worker run.
pub fn train_run_group(
    opts: RunOptions,
    stop: &AtomicBool,
    comm: &mut dyn Collective,
) -> Result<RunSummary> {
    if comm.world_size() == 1 {
        return run_loop(opts, stop, None);
    }
    run_loop(opts, stop, Some(comm))
}

/// The step loop of a single worker (`comm` = `None`) or of one rank of a group.
fn run_loop(
    opts: RunOptions,
    stop: &AtomicBool,
    mut comm: Option<&mut dyn Collective>,
) -> Result<RunSummary> {
    let root = &opts.run_dir;
    let (rank, world) = comm.as_ref().map_or((0, 1), |c| (c.rank(), c.world_size()));
    let writer = rank == 0;
    // A resume reads the checkpoint the holder may be writing: it locks first. A new run locks
    // only once its inputs are checked (below), so a failed start creates no folder.
    let resume_lock = match opts.start {
        RunStart::Resume { .. } if writer && root.is_dir() => Some(RunLock::acquire(root)?),
        _ => None,
    };
    // Everything that can fail on user input (config, data, model) is checked before the run
    // directory is created, so a failed start leaves nothing behind.
    let Start {
        mut trainer,
        next_batch,
        resume_step,
    } = start_trainer(&opts)?;
    let cfg = trainer.config().clone();
    if cfg.world_size != world {
        return Err(TrainError::Resume {
            path: root.clone(),
            msg: format!(
                "the run trains with {} worker(s) (--world-size {}), this group has {world}",
                cfg.world_size, cfg.world_size
            ),
        });
    }
    let shard = Shard {
        index: rank,
        count: world,
    };
    let (data_root, mut loader) = open_data(&cfg, root, next_batch, shard, &opts.device)?;
    if let Some(c) = comm.as_deref_mut() {
        // Every rank has loaded its start (a resume: the checkpoint) before rank 0 writes.
        crate::distributed::broadcast_weights(&trainer, c)?;
    }
    // Taken before anything in the folder is written, and held until the run returns.
    let _lock = match resume_lock {
        Some(l) => Some(l),
        None if writer => Some(RunLock::acquire(root)?),
        None => None,
    };
    let mut run = if writer {
        let run = open_run_dir(root, &cfg, resume_step)?;
        for w in run.warnings() {
            eprintln!("{w}");
        }
        Some(run)
    } else {
        None
    };

    let start_step = trainer.step();
    let pb = progress_bar(opts.progress && writer, start_step, cfg.steps);
    let mut totals = LoopTotals::default();
    let mut validation = None;
    let mut checkpoint_dir = None;
    let mut interrupted = false;
    let mut timer = CheckpointTimer::new(cfg.checkpoint_every_minutes, Instant::now());
    while trainer.step() < cfg.steps {
        let wait0 = loader.wait_seconds();
        let batch = loader.next_batch()?;
        let data_wait = loader.wait_seconds() - wait0;
        let t0 = Instant::now();
        let (outcome, stop_all) = match comm.as_deref_mut() {
            Some(c) => {
                match crate::distributed::data_parallel_step(
                    &mut trainer,
                    &batch,
                    c,
                    stop.load(Ordering::SeqCst),
                ) {
                    Ok((o, s)) => (Ok(o), Some(s)),
                    Err(e) => (Err(e), None),
                }
            }
            None => (trainer.train_step(&batch), None),
        };
        let step_time = t0.elapsed().as_secs_f64();
        let outcome = match outcome {
            Ok(o) => o,
            Err(TrainError::Diverged { count, step }) if writer => {
                pb.abandon();
                // Skipped steps change no parameter: the trainer still holds the last finite
                // update's, so the checkpoint keeps them (and the run stays resumable).
                let checkpoint = trainer.save_checkpoint(root, loader.next_index())?;
                return Err(TrainError::DivergedSaved {
                    count,
                    step,
                    checkpoint,
                });
            }
            Err(e) => {
                pb.abandon();
                return Err(e);
            }
        };
        let step = trainer.step();
        if let Some(run) = run.as_mut() {
            run.log_metrics(&MetricsRow {
                step,
                loss: outcome.loss,
                lr: trainer.learning_rate(),
                step_time_s: step_time,
                data_wait_s: data_wait,
                skipped: outcome.skipped,
            })?;
        }
        totals.record(&outcome, step_time);
        if outcome.skipped {
            pb.println(format!(
                "step {step}: non-finite loss or gradient, update skipped ({} in a row)",
                trainer.nan_streak()
            ));
        }
        pb.set_message(format!("loss {:.4}", outcome.loss.total));
        pb.set_position(step);
        let at_end = step >= cfg.steps;
        // Validation comes before the step's checkpoint: a run killed between the two resumes
        // from the previous checkpoint and redoes (and re-logs) this validation, so every
        // validation row is written exactly once.
        if let Some(run) = run.as_mut() {
            if cfg.validate_every > 0 && (at_end || step % cfg.validate_every == 0) {
                let probe = Probe {
                    trainer: &trainer,
                    data_root: &data_root,
                    pb: &pb,
                    step,
                };
                validation = Some(probe.validate(run, &batch.target)?.row(step));
            }
        }
        // A group stops when any rank was asked to, all after the same step.
        let stopping = !at_end && stop_all.unwrap_or_else(|| stop.load(Ordering::SeqCst));
        let due = at_end
            || stopping
            || (cfg.checkpoint_every > 0 && step % cfg.checkpoint_every == 0)
            || timer.due(Instant::now());
        if due && writer {
            checkpoint_dir = Some(trainer.save_checkpoint(root, loader.next_index())?);
            timer.saved(Instant::now());
        }
        if stopping {
            interrupted = true;
            break;
        }
    }
    pb.finish_and_clear();
    // A resume with nothing left to do still reports the existing checkpoint; a new run of 0
    // steps writes its initial state, so it can be resumed rather than be a dead end. The other
    // ranks report where rank 0 writes it.
    let checkpoint = match checkpoint_dir {
        Some(d) => d,
        None if !writer => root.join(crate::checkpoint::CHECKPOINT_DIR),
        None if resume_step.is_some() => load_checkpoint::<TrainState>(root)?.dir,
        None => trainer.save_checkpoint(root, loader.next_index())?,
    };
    Ok(RunSummary {
        run_dir: root.clone(),
        checkpoint,
        start_step,
        end_step: trainer.step(),
        first_loss: totals.first_loss,
        last_loss: totals.last_loss,
        last_mean_total: totals.last_mean_total(),
        skipped: totals.skipped,
        mean_step_s: totals.mean_step_s(),
        data_wait_s: loader.wait_seconds(),
        validation,
        interrupted,
    })
}

/// When a checkpoint is due by wall time: `every` after the last one (or the run's start).
#[derive(Debug, Clone, Copy)]
struct CheckpointTimer {
    /// `None` when wall-time checkpoints are off.
    every: Option<Duration>,
    last: Instant,
}

impl CheckpointTimer {
    /// A timer of `minutes` (0 = off) started at `now`.
    fn new(minutes: f64, now: Instant) -> Self {
        let every = (minutes > 0.0).then(|| Duration::from_secs_f64(minutes * 60.0));
        CheckpointTimer { every, last: now }
    }

    /// True when at least `every` has passed since the last checkpoint.
    fn due(&self, now: Instant) -> bool {
        self.every
            .is_some_and(|e| now.saturating_duration_since(self.last) >= e)
    }

    /// Records a checkpoint written at `now`.
    fn saved(&mut self, now: Instant) {
        self.last = now;
    }
}

/// The trainer a run starts with and where its data stream resumes.
struct Start {
    /// A fresh trainer, or one restored from the run's checkpoint.
    trainer: Trainer,
    /// Loader index of the run's next batch.
    next_batch: u64,
    /// The checkpoint's step when resuming.
    resume_step: Option<u64>,
}

/// Validates a new run's config, or restores a resumed run's checkpoint (with its new step
/// count); touches nothing on disk.
fn start_trainer(opts: &RunOptions) -> Result<Start> {
    let root = &opts.run_dir;
    Ok(match &opts.start {
        RunStart::New(config) => {
            let mut config = (**config).clone();
            config.validate()?;
            // config.json names the device the run actually opened.
            config.device = DeviceSpec::of(&opts.device);
            let mut trainer = Trainer::new(config, opts.device.clone())?;
            trainer.load_init_weights()?;
            Start {
                trainer,
                next_batch: 0,
                resume_step: None,
            }
        }
        RunStart::Resume { steps } => {
            let mut ck = match load_checkpoint::<TrainState>(root) {
                Ok(ck) => ck,
                // A run that began (its config and log exist) but never checkpointed.
                Err(_) if !has_checkpoint(root) && root.join(CONFIG_FILE).is_file() => {
                    return Err(TrainError::NeverCheckpointed {
                        run_dir: root.clone(),
                    })
                }
                Err(e) => return Err(e.into()),
            };
            if let Some(s) = steps {
                if *s < ck.state.step {
                    return Err(TrainError::Resume {
                        path: root.clone(),
                        msg: format!(
                            "--steps {s} is below the checkpoint's step {}",
                            ck.state.step
                        ),
                    });
                }
                ck.state.config.steps = *s;
            }
            // A resume may move the run to another device (`--device`): its config says where
            // it runs now.
            ck.state.config.device = DeviceSpec::of(&opts.device);
            Start {
                trainer: Trainer::from_checkpoint(&ck, opts.device.clone())?,
                next_batch: ck.state.next_batch,
                resume_step: Some(ck.state.step),
            }
        }
    })
}

/// The run's odometry root and its loader positioned at `next_batch`; checks the validation
/// sequence up front when the run validates.
fn open_data(
    cfg: &TrainConfig,
    root: &Path,
    next_batch: u64,
    shard: Shard,
    device: &Device,
) -> Result<(PathBuf, Loader)> {
    let data_root = cfg.data_root.clone().ok_or_else(|| TrainError::Resume {
        path: root.to_path_buf(),
        msg: "the configuration has no data_root".into(),
    })?;
    let dataset = match cfg.layout {
        Layout::Kitti => SnippetDataset::from_odometry(
            &data_root,
            &cfg.train_sequences,
            cfg.loader.num_frames,
            &cfg.static_removal.to_loader(),
        )?,
        // SfMLearner / folders (issue 20): the layout names its training scenes.
        layout => SnippetDataset::from_sequences(
            open_split(&data_root, layout)?.train,
            cfg.loader.num_frames,
            &cfg.static_removal.to_loader(),
        )?,
    };
    let loader = Loader::new_shard(
        Arc::new(dataset),
        cfg.loader.clone(),
        cfg.seed,
        next_batch,
        shard,
        device.clone(),
    )?;
    if cfg.validate_every > 0 {
        check_validation_data(&data_root, cfg)?;
    }
    Ok((data_root, loader))
}

/// Creates the run directory of a new run, or reopens a resumed one at its checkpoint's step
/// (rewriting `config.json`, whose step count may have changed).
fn open_run_dir(root: &Path, cfg: &TrainConfig, resume_step: Option<u64>) -> Result<RunDir> {
    Ok(match resume_step {
        None => RunDir::create(root, &cfg.to_json())?,
        Some(step) => {
            write_atomic(&root.join(CONFIG_FILE), cfg.to_json().as_bytes())?;
            RunDir::reopen(root, step)?
        }
    })
}

/// The losses and timings of the steps this invocation ran.
#[derive(Debug, Default)]
struct LoopTotals {
    first_loss: Option<LossValues>,
    last_loss: Option<LossValues>,
    /// The last (at most 10) finite totals.
    recent: Vec<f64>,
    skipped: u64,
    steps: u64,
    step_time_total: f64,
}

impl LoopTotals {
    /// Adds one step that took `step_time` seconds.
    fn record(&mut self, outcome: &StepOutcome, step_time: f64) {
        self.steps += 1;
        self.step_time_total += step_time;
        if outcome.skipped {
            self.skipped += 1;
            return;
        }
        self.first_loss.get_or_insert(outcome.loss);
        self.last_loss = Some(outcome.loss);
        self.recent.push(outcome.loss.total);
        if self.recent.len() > 10 {
            self.recent.remove(0);
        }
    }

    /// Mean of the recent finite totals (a less noisy "final loss").
    fn last_mean_total(&self) -> Option<f64> {
        let recent = &self.recent;
        (!recent.is_empty()).then(|| recent.iter().sum::<f64>() / recent.len() as f64)
    }

    /// Mean seconds per step, 0 when no step ran.
    fn mean_step_s(&self) -> f64 {
        if self.steps > 0 {
            self.step_time_total / self.steps as f64
        } else {
            0.0
        }
    }
}

/// A periodic validation: what it reads and where it reports.
struct Probe<'a> {
    trainer: &'a Trainer,
    data_root: &'a Path,
    pb: &'a ProgressBar,
    step: u64,
}

impl Probe<'_> {
    /// Validates, logs the result to `validation.csv` and the progress bar, and warns on stderr
    /// about a collapsed disparity or a dead decoder seen on the step's `target` batch.
    fn validate(&self, run: &mut RunDir, target: &candle_core::Tensor) -> Result<ValidationResult> {
        let (step, pb) = (self.step, self.pb);
        let v = validate(self.trainer, self.data_root)?;
        run.log_validation(&v.csv_line(step))?;
        if self.trainer.config().validation.image_strips > 0 {
            write_image_strip(self.trainer, self.data_root, run.root(), step)?;
        }
        pb.println(match v.photometric {
            Some(p) if v.ate.count() == 0 => format!(
                "step {step}: validation photometric loss on held-out {} (no GT poses): {p:.5}",
                v.sequence
            ),
            _ => format!(
                "step {step}: validation snippet ATE ({} {}, {} windows of {}) {:.4} ± {:.4}",
                v.sequence,
                v.method.name(),
                v.ate.count(),
                v.ate.len,
                v.ate.mean.unwrap_or(f64::NAN),
                v.ate.std.unwrap_or(f64::NAN)
            ),
        });
        // On stderr even with --quiet: these are failures of the run, not progress.
        if collapse_check_due(step) {
            if let Some(w) = disparity_collapse_warning(self.trainer, target)? {
                pb.suspend(|| eprintln!("step {step}: {w}"));
            }
        }
        if let Some(w) = dead_decoder_warning(self.trainer, target)? {
            pb.suspend(|| eprintln!("step {step}: {w}"));
        }
        Ok(v)
    }
}

/// Resolves a `--data` folder: a synthetic world (holding `synth.json`) trains on its
/// `odometry/` folder; anything else must be a KITTI odometry root (holding `sequences/`).
pub fn resolve_data_root(dir: &Path) -> std::result::Result<PathBuf, String> {
    if dir.join("synth.json").is_file() {
        return Ok(dir.join("odometry"));
    }
    if dir.join("sequences").is_dir() {
        return Ok(dir.to_path_buf());
    }
    if dir.join("odometry").join("sequences").is_dir() {
        return Ok(dir.join("odometry"));
    }
    Err(format!(
        "{} is neither a synthetic world (synth.json) nor a KITTI odometry root (sequences/)",
        dir.display()
    ))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::rundir::{read_metrics, METRICS_FILE};
    use std::sync::OnceLock;
    use vo_data::synth::{generate, Preset};

    /// The tiny synthetic world, rendered once per test binary.
    pub(crate) fn tiny_world() -> &'static Path {
        static WORLD: OnceLock<PathBuf> = OnceLock::new();
        WORLD.get_or_init(|| {
            let dir =
                std::env::temp_dir().join(format!("vo-train-tiny-world-{}", std::process::id()));
            generate(&dir, &Preset::Tiny.config(0), false).expect("render the tiny world");
            dir.join("odometry")
        })
    }

    pub(crate) fn tiny_config(steps: u64) -> TrainConfig {
        let mut c = TrainConfig::preset("tiny").unwrap();
        c.steps = steps;
        c.checkpoint_every = 3;
        c.validate_every = 0;
        c.data_root = Some(tiny_world().to_path_buf());
        c
    }

    fn run(dir: &Path, start: RunStart) -> Result<RunSummary> {
        train_run(RunOptions {
            run_dir: dir.to_path_buf(),
            start,
            progress: false,
            device: Device::Cpu,
        })
    }

    #[test]
    fn resumed_run_matches_an_uninterrupted_one() {
        let tmp = tempfile::tempdir().unwrap();
        let (straight, split) = (tmp.path().join("straight"), tmp.path().join("split"));
        let a = run(&straight, RunStart::New(Box::new(tiny_config(6)))).unwrap();
        assert_eq!((a.start_step, a.end_step), (0, 6));
        // config.json names the device the run opened, whatever the configuration said.
        let mut on_gpu = tiny_config(3);
        on_gpu.device = DeviceSpec::Cuda(1);
        let b = run(&split, RunStart::New(Box::new(on_gpu))).unwrap();
        assert_eq!(b.end_step, 3);
        let recorded = || TrainConfig::recorded_device(&split).unwrap();
        assert_eq!(recorded(), DeviceSpec::Cpu);
        let c = run(&split, RunStart::Resume { steps: Some(6) }).unwrap();
        assert_eq!((c.start_step, c.end_step), (3, 6));
        assert_eq!(recorded(), DeviceSpec::Cpu);
        let ra = read_metrics(&straight.join(METRICS_FILE)).unwrap();
        let rb = read_metrics(&split.join(METRICS_FILE)).unwrap();
        assert_eq!(ra.len(), 6);
        assert_eq!(rb.len(), 6);
        for (x, y) in ra.iter().zip(&rb) {
            assert_eq!(x.step, y.step);
            assert_eq!(x.loss, y.loss, "step {}", x.step);
        }
        // The run really trains: the losses are not all equal.
        assert!(ra.windows(2).any(|w| w[0].loss.total != w[1].loss.total));
        // Resuming a finished run is a no-op that reports its checkpoint.
        let d = run(&split, RunStart::Resume { steps: None }).unwrap();
        assert_eq!((d.start_step, d.end_step), (6, 6));
        assert!(d.checkpoint.ends_with("checkpoint"));
        let err = run(&split, RunStart::Resume { steps: Some(2) })
            .unwrap_err()
            .to_string();
        assert!(err.contains("below the checkpoint's step 6"), "{err}");
    }

    #[test]
    fn resume_without_checkpoint_and_reused_out_are_errors() {
        let tmp = tempfile::tempdir().unwrap();
        let err = run(tmp.path(), RunStart::Resume { steps: None })
            .unwrap_err()
            .to_string();
        assert!(err.contains("no usable checkpoint"), "{err}");
        let dir = tmp.path().join("r");
        run(&dir, RunStart::New(Box::new(tiny_config(1)))).unwrap();
        let err = run(&dir, RunStart::New(Box::new(tiny_config(1))))
            .unwrap_err()
            .to_string();
        assert!(err.contains("already holds a run"), "{err}");
        let mut bad = tiny_config(1);
        bad.data_root = Some(tmp.path().join("nowhere"));
        let err = run(&tmp.path().join("x"), RunStart::New(Box::new(bad)))
            .unwrap_err()
            .to_string();
        assert!(err.contains("nowhere"), "{err}");
    }

    #[test]
    fn the_summary_carries_the_last_validation_row() {
        let tmp = tempfile::tempdir().unwrap();
        let mut cfg = tiny_config(2);
        cfg.validate_every = 1;
        cfg.validation.max_windows = 2;
        let s = run(tmp.path(), RunStart::New(Box::new(cfg))).unwrap();
        let csv = std::fs::read_to_string(tmp.path().join(crate::rundir::VALIDATION_FILE)).unwrap();
        let rows: Vec<ValidationRow> = csv
            .lines()
            .skip(1)
            .map(|l| ValidationRow::parse_csv_line(l).unwrap())
            .collect();
        assert_eq!(rows.iter().map(|r| r.step).collect::<Vec<_>>(), [1, 2]);
        assert_eq!(s.validation.as_ref(), rows.last());
        // serde_json (without its float_roundtrip feature) may move a float's last digit.
        let json = serde_json::to_string(&s).unwrap();
        let back: RunSummary = serde_json::from_str(&json).unwrap();
        assert_eq!((back.run_dir, back.end_step), (s.run_dir.clone(), 2));
        let (b, v) = (back.validation.unwrap(), s.validation.unwrap());
        assert_eq!((b.step, b.windows, b.method), (v.step, v.windows, v.method));
        assert!((b.ate_mean.unwrap() - v.ate_mean.unwrap()).abs() < 1e-12);
    }

    /// Every trainable value of a trainer, in a fixed order.
    fn all_weights(t: &Trainer) -> Vec<f32> {
        let data = t.varmap().data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        names
            .iter()
            .flat_map(|n| data[*n].flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect()
    }

    #[test]
    fn a_zero_step_run_checkpoints_and_resumes_like_a_straight_one() {
        let tmp = tempfile::tempdir().unwrap();
        let (straight, split) = (tmp.path().join("straight"), tmp.path().join("split"));
        run(&straight, RunStart::New(Box::new(tiny_config(2)))).unwrap();
        let z = run(&split, RunStart::New(Box::new(tiny_config(0)))).unwrap();
        assert_eq!((z.end_step, z.interrupted), (0, false));
        assert!(z.checkpoint.ends_with("checkpoint"));
        let r = run(&split, RunStart::Resume { steps: Some(2) }).unwrap();
        assert_eq!((r.start_step, r.end_step), (0, 2));
        let ra = read_metrics(&straight.join(METRICS_FILE)).unwrap();
        let rb = read_metrics(&split.join(METRICS_FILE)).unwrap();
        assert_eq!(ra.len(), 2);
        for (x, y) in ra.iter().zip(&rb) {
            assert_eq!((x.step, x.loss), (y.step, y.loss));
        }
    }

    #[test]
    fn a_run_without_a_checkpoint_restarts_in_the_same_folder() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("r");
        run(&dir, RunStart::New(Box::new(tiny_config(2)))).unwrap();
        // As if it had failed before its first checkpoint: logs, no checkpoint.
        std::fs::remove_dir_all(dir.join(crate::checkpoint::CHECKPOINT_DIR)).unwrap();
        let err = run(&dir, RunStart::Resume { steps: None }).unwrap_err();
        assert!(matches!(err, TrainError::NeverCheckpointed { .. }), "{err}");
        let err = err.to_string();
        assert!(
            err.contains("no usable checkpoint")
                && err.contains("stopped before its first one")
                && err.contains(&format!("same flags and --out {}", dir.display())),
            "{err}"
        );
        let s = run(&dir, RunStart::New(Box::new(tiny_config(1)))).unwrap();
        assert_eq!(s.end_step, 1);
        let rows = read_metrics(&dir.join(METRICS_FILE)).unwrap();
        assert_eq!(rows.iter().map(|r| r.step).collect::<Vec<_>>(), [1]);
    }

    #[test]
    fn divergence_saves_the_last_finite_parameters() {
        let tmp = tempfile::tempdir().unwrap();
        let mut cfg = tiny_config(6);
        cfg.nan_patience = 2;
        // Beyond f32: every loss is infinite, so no update is ever applied.
        cfg.loss.photometric = 1e300;
        let init = all_weights(&Trainer::new(cfg.clone(), Device::Cpu).unwrap());
        let err = run(tmp.path(), RunStart::New(Box::new(cfg))).unwrap_err();
        assert!(
            matches!(
                err,
                TrainError::DivergedSaved {
                    count: 2,
                    step: 2,
                    ..
                }
            ),
            "{err}"
        );
        let msg = err.to_string();
        let ck = tmp.path().join(crate::checkpoint::CHECKPOINT_DIR);
        assert!(
            msg.contains("training diverged: 2 consecutive steps (up to step 2)")
                && msg.contains(&format!("saved in {}", ck.display())),
            "{msg}"
        );
        let loaded = load_checkpoint::<TrainState>(tmp.path()).unwrap();
        assert_eq!(loaded.state.step, 2);
        let restored = Trainer::from_checkpoint(&loaded, Device::Cpu).unwrap();
        assert!(
            all_weights(&restored) == init,
            "saved weights are not the last finite ones"
        );
    }

    #[test]
    fn divergence_after_finite_updates_saves_the_last_finite_parameters() {
        let tmp = tempfile::tempdir().unwrap();
        let (diverged, stopped) = (tmp.path().join("diverged"), tmp.path().join("stopped"));
        let mut cfg = tiny_config(6);
        cfg.nan_patience = 2;
        cfg.checkpoint_every = 100;
        cfg.checkpoint_every_minutes = 0.0;
        // Steps 1-3 update the parameters; steps 4 and 5 have a non-finite loss.
        crate::trainer::POISON_LOSS_FROM_STEP.set(Some(4));
        let err = run(&diverged, RunStart::New(Box::new(cfg.clone()))).unwrap_err();
        crate::trainer::POISON_LOSS_FROM_STEP.set(None);
        assert!(
            matches!(
                err,
                TrainError::DivergedSaved {
                    count: 2,
                    step: 5,
                    ..
                }
            ),
            "{err}"
        );
        let msg = err.to_string();
        let ck = diverged.join(crate::checkpoint::CHECKPOINT_DIR);
        assert!(
            msg.contains("training diverged: 2 consecutive steps (up to step 5)")
                && msg.contains(&format!("saved in {}", ck.display())),
            "{msg}"
        );
        // The same run stopped after step 3 (k − 1): the parameters it saved are the same bits.
        crate::trainer::POISON_LOSS_FROM_STEP.set(Some(u64::MAX));
        let mut cfg3 = cfg.clone();
        cfg3.steps = 3;
        run(&stopped, RunStart::New(Box::new(cfg3))).unwrap();
        crate::trainer::POISON_LOSS_FROM_STEP.set(None);
        let a = load_checkpoint::<TrainState>(&diverged).unwrap();
        let b = load_checkpoint::<TrainState>(&stopped).unwrap();
        assert_eq!((a.state.step, b.state.step), (5, 3));
        let wa = all_weights(&Trainer::from_checkpoint(&a, Device::Cpu).unwrap());
        let wb = all_weights(&Trainer::from_checkpoint(&b, Device::Cpu).unwrap());
        assert!(
            wa == wb,
            "the saved weights are not those of the last finite step"
        );
        let init = all_weights(&Trainer::new(cfg, Device::Cpu).unwrap());
        assert!(wa != init, "the finite steps must have changed the weights");
    }

    #[test]
    fn a_full_disk_at_a_checkpoint_keeps_the_previous_one_and_the_run_resumes() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("r");
        let mut cfg = tiny_config(6);
        cfg.checkpoint_every = 3;
        cfg.checkpoint_every_minutes = 0.0;
        crate::trainer::FULL_DISK_AT_STEP.set(Some(6));
        let err = run(&dir, RunStart::New(Box::new(cfg))).unwrap_err();
        crate::trainer::FULL_DISK_AT_STEP.set(None);
        let msg = err.to_string();
        let tmp_model = dir
            .join(crate::checkpoint::TMP_CHECKPOINT_DIR)
            .join(crate::checkpoint::MODEL_FILE);
        let named = tmp_model.display().to_string();
        assert!(
            msg.contains(&named) && msg.contains("No space left on device"),
            "{msg}"
        );
        assert_eq!(
            msg.matches(&named).count(),
            1,
            "the path is named once: {msg}"
        );
        assert!(
            !dir.join(crate::checkpoint::TMP_CHECKPOINT_DIR).exists(),
            "no temp folder is left"
        );
        let kept = load_checkpoint::<TrainState>(&dir).unwrap();
        assert_eq!(kept.state.step, 3, "the previous checkpoint is intact");
        let r = run(&dir, RunStart::Resume { steps: None }).unwrap();
        assert_eq!((r.start_step, r.end_step), (3, 6));
        let rows = read_metrics(&dir.join(METRICS_FILE)).unwrap();
        assert_eq!(
            rows.iter().map(|r| r.step).collect::<Vec<_>>(),
            [1, 2, 3, 4, 5, 6]
        );
    }

    #[test]
    fn a_resumed_run_has_every_validation_row_once() {
        let tmp = tempfile::tempdir().unwrap();
        let mut cfg = tiny_config(2);
        cfg.validate_every = 1;
        cfg.checkpoint_every = 2;
        cfg.validation.max_windows = 2;
        run(tmp.path(), RunStart::New(Box::new(cfg))).unwrap();
        // A run killed after step 3's validation but before its checkpoint left its row.
        let vpath = tmp.path().join(crate::rundir::VALIDATION_FILE);
        let mut text = std::fs::read_to_string(&vpath).unwrap();
        let row3 = text.lines().last().unwrap().replacen("2,", "3,", 1);
        text.push_str(&format!("{row3}\n"));
        std::fs::write(&vpath, text).unwrap();
        run(tmp.path(), RunStart::Resume { steps: Some(4) }).unwrap();
        let steps: Vec<u64> = std::fs::read_to_string(&vpath)
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| ValidationRow::parse_csv_line(l).unwrap().step)
            .collect();
        assert_eq!(steps, [1, 2, 3, 4]);
    }

    fn strip_names(run_dir: &Path) -> Vec<String> {
        let Ok(rd) = std::fs::read_dir(run_dir.join(crate::validation::IMAGES_DIR)) else {
            return Vec::new();
        };
        let mut names: Vec<String> = rd
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    #[test]
    fn image_strips_follow_every_validation_through_a_resume_and_are_off_at_zero() {
        let tmp = tempfile::tempdir().unwrap();
        let mut cfg = tiny_config(2);
        cfg.validate_every = 1;
        cfg.checkpoint_every = 2;
        cfg.validation.max_windows = 1;
        cfg.validation.image_strips = 1;
        let dir = tmp.path().join("on");
        run(&dir, RunStart::New(Box::new(cfg.clone()))).unwrap();
        assert_eq!(
            strip_names(&dir),
            ["val_step0000001.png", "val_step0000002.png"]
        );
        // A resumed run adds the strips of its own validations and keeps the earlier ones.
        run(&dir, RunStart::Resume { steps: Some(3) }).unwrap();
        assert_eq!(
            strip_names(&dir),
            [
                "val_step0000001.png",
                "val_step0000002.png",
                "val_step0000003.png"
            ]
        );
        cfg.validation.image_strips = 0;
        let off = tmp.path().join("off");
        run(&off, RunStart::New(Box::new(cfg))).unwrap();
        assert!(!off.join(crate::validation::IMAGES_DIR).exists());
    }

    #[test]
    fn wall_time_checkpoints_fall_due_after_their_interval() {
        let t0 = Instant::now();
        let at = |s: u64| t0 + Duration::from_secs(s);
        let mut timer = CheckpointTimer::new(10.0, t0);
        assert!(!timer.due(t0) && !timer.due(at(599)));
        assert!(timer.due(at(600)) && timer.due(at(5000)));
        // A checkpoint (by steps or by time) restarts the interval.
        timer.saved(at(400));
        assert!(!timer.due(at(999)) && timer.due(at(1000)));
        // A clock read before the last checkpoint is not "due" (no underflow).
        assert!(!timer.due(t0));
        let off = CheckpointTimer::new(0.0, t0);
        assert!(!off.due(at(1_000_000)));
        let fractional = CheckpointTimer::new(0.5, t0);
        assert!(!fractional.due(at(29)) && fractional.due(at(30)));
    }

    #[test]
    fn checkpoint_minutes_are_named_in_the_config_and_checked() {
        let c = tiny_config(1);
        assert_eq!(c.checkpoint_every_minutes, 10.0);
        let json: serde_json::Value = serde_json::from_str(&c.to_json()).unwrap();
        assert_eq!(json["checkpoint_every_minutes"], 10.0);
        for bad in [-1.0, f64::NAN, f64::INFINITY] {
            let mut b = tiny_config(1);
            b.checkpoint_every_minutes = bad;
            let err = b.validate().unwrap_err().to_string();
            assert!(
                err.contains("checkpoint_every_minutes must be finite and ≥ 0"),
                "{err}"
            );
        }
        // A config.json written before the field existed loads with the default.
        let mut old = json.clone();
        old.as_object_mut()
            .unwrap()
            .remove("checkpoint_every_minutes");
        let back: TrainConfig = serde_json::from_value(old).unwrap();
        assert_eq!(back.checkpoint_every_minutes, 10.0);
    }

    #[test]
    fn data_root_resolution() {
        let world = tiny_world().parent().unwrap();
        assert_eq!(resolve_data_root(world).unwrap(), world.join("odometry"));
        assert_eq!(resolve_data_root(tiny_world()).unwrap(), tiny_world());
        let tmp = tempfile::tempdir().unwrap();
        let err = resolve_data_root(tmp.path()).unwrap_err();
        assert!(err.contains("neither a synthetic world"), "{err}");
    }
}
