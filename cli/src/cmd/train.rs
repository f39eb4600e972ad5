//! `vo train`: trains the depth and pose networks by view synthesis (docs/protocols.md §2, §5), in
//! a run directory holding `config.json`, `metrics.csv`, `validation.csv` and `checkpoint/`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use vo_data::layout::Layout;
use vo_data::synth::{generate, Preset};
use vo_geometry::warp::Padding;
use vo_kernels::device::{describe, DeviceSpec};
use vo_models::DepthArch;
use vo_train::config::StaticRemovalConfig;

use super::eval_model::open_device;
use signal_hook::consts::{SIGINT, SIGTERM};
use vo_train::{
    resolve_data_root, train_run_until, LrSchedule, RunOptions, RunStart, TrainConfig, PRESETS,
};

/// Where `vo train` without `--data` finds (or renders) the synthetic world.
const DEFAULT_SYNTH_DIR: &str = "data/synth/demo";

/// Arguments of `vo train`.
#[derive(clap::Args, Debug, Default)]
#[command(after_help = "\
Presets: paper (128x416, batch 4, 3 frames, r = 2, DispNet-VGG, the paper's loss weights),
paper-resnet (ResNet50 depth), paper-5frame (5-frame snippets), tiny (32x104, thin networks, \
ELU depth network, border-padded warps, pixel-centre principal point, disparity heads starting \
at bias -4, loss at 2 scales (32x104, 16x52), lr 5e-4, 12000 steps; for `make demo`, and tests \
with --steps).
A config file (JSON) may hold any subset of the fields of a run's config.json; they are merged over
the preset, and the flags below override both.

Examples:
  vo train --preset tiny --steps 200                 # synthetic world under data/synth/demo
  vo train --data kitti/odometry --preset paper --static-list splits/static_frames.txt
  vo train --resume runs/2026-12-13_170501_tiny --steps 400")]
pub struct Args {
    /// Training data: a synthetic world (from `vo synth`) or a KITTI odometry root (with
    /// `sequences/` and `poses/`). Default: data/synth/demo, rendered on first use.
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// How --data is organised: kitti (odometry root or synthetic world), sfmlearner (scene
    /// folders with cam.txt, listed by train.txt / val.txt) or folders (sequence folders, each
    /// with frames and cam.txt) [default: detected from the folder].
    #[arg(long, value_name = "L", value_parser = parse_layout, requires = "data")]
    pub layout: Option<Layout>,
    /// Starting configuration: paper, paper-resnet, paper-5frame or tiny [default: tiny, or the
    /// config file's `preset`].
    #[arg(long, value_name = "P")]
    pub preset: Option<String>,
    /// JSON file whose fields override the preset (same layout as a run's config.json).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Total optimiser steps (with --resume: the new total).
    #[arg(long, value_name = "N")]
    pub steps: Option<u64>,
    /// Run directory to create [default: runs/DATE_TIME_PRESET].
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "resume")]
    pub out: Option<PathBuf>,
    /// Continue the run in RUN_DIR from its last checkpoint, exactly as if never interrupted.
    #[arg(long, value_name = "RUN_DIR")]
    pub resume: Option<PathBuf>,
    /// Seed of the weight init and of the batch order / augmentation.
    #[arg(long, value_name = "S")]
    pub seed: Option<u64>,
    /// Snippets per batch.
    #[arg(long, value_name = "B")]
    pub batch_size: Option<usize>,
    /// Input height in pixels.
    #[arg(long, value_name = "H")]
    pub height: Option<usize>,
    /// Input width in pixels.
    #[arg(long, value_name = "W")]
    pub width: Option<usize>,
    /// AMSGrad learning rate.
    #[arg(long, value_name = "LR")]
    pub lr: Option<f64>,
    /// Learning-rate schedule over the run: constant, cosine:START:FINAL (the base rate until
    /// the fraction START of the run, then a half cosine to FINAL × the base rate) or step:AT:F.
    #[arg(long, value_name = "SCHED", value_parser = parse_lr_schedule)]
    pub lr_schedule: Option<LrSchedule>,
    /// Compositional re-estimation steps r.
    #[arg(long = "reest-steps", visible_alias = "steps-reest", value_name = "R")]
    pub reest_steps: Option<usize>,
    /// Frames per snippet (3 or 5).
    #[arg(long, value_name = "N")]
    pub frames: Option<usize>,
    /// Channel multiplier of both networks (1.0 = the published sizes).
    #[arg(long, value_name = "M")]
    pub width_mult: Option<f64>,
    /// Channel multiplier of the depth network only.
    #[arg(long, value_name = "M")]
    pub depth_width_mult: Option<f64>,
    /// Channel multiplier of the pose network only.
    #[arg(long, value_name = "M")]
    pub pose_width_mult: Option<f64>,
    /// Depth architecture: dispnet or resnet50.
    #[arg(long, value_name = "ARCH")]
    pub depth_arch: Option<String>,
    /// DispNet hidden nonlinearity: relu (the spec) or elu (never zero-gradient, so narrow layers
    /// cannot die)
    #[arg(long, value_name = "ACT", value_parser = vo_models::layers::Activation::parse)]
    pub depth_activation: Option<vo_models::layers::Activation>,
    /// Pose network hidden nonlinearity: relu (the spec) or elu
    #[arg(long, value_name = "ACT", value_parser = vo_models::layers::Activation::parse)]
    pub pose_activation: Option<vo_models::layers::Activation>,
    /// Train without the explainability-mask decoder (E = 1, no mask loss).
    #[arg(long)]
    pub no_mask: bool,
    /// What the warps' bilinear sampler reads outside the source image: zeros (the spec) or
    /// border (repeat the edge pixel; no dark fringe at the image border).
    #[arg(long, value_name = "MODE", value_parser = parse_padding)]
    pub warp_padding: Option<Padding>,
    /// How K's principal point follows the resize, flip and loss pyramid: scaled (cx·s, the spec)
    /// or pixel_centres ((cx + 0.5)·s − 0.5, where the resize really moves the optical axis)
    #[arg(long, value_name = "RULE", value_parser = vo_geometry::PrincipalPoint::parse)]
    pub principal_point: Option<vo_geometry::PrincipalPoint>,
    /// Loss scales, finest first (1-4; the spec uses all 4, fewer drops the coarsest).
    #[arg(long, value_name = "N")]
    pub loss_scales: Option<usize>,
    /// Write a checkpoint every N steps (0 = only at the end).
    #[arg(long, value_name = "N")]
    pub checkpoint_every: Option<u64>,
    /// Also write a checkpoint whenever M minutes of wall time passed since the last one
    /// (0 = off) [default: 10].
    #[arg(long, value_name = "M")]
    pub checkpoint_minutes: Option<f64>,
    /// Validate (snippet ATE) every N steps (0 = never).
    #[arg(long, value_name = "N")]
    pub validate_every: Option<u64>,
    /// Held-out sequence for validation.
    #[arg(long, value_name = "SEQ")]
    pub validation_seq: Option<String>,
    /// At most this many validation windows (0 = all).
    #[arg(long, value_name = "N")]
    pub validation_windows: Option<usize>,
    /// Held-out snippets drawn in the image strip written at every validation
    /// (RUN/images/val_stepSSSSSSS.png: target, disparity, warps, masks, error) [default: 3].
    #[arg(long, value_name = "N", conflicts_with = "no_images")]
    pub image_strips: Option<usize>,
    /// Write no image strips at validation (same as --image-strips 0).
    #[arg(long)]
    pub no_images: bool,
    /// Abort after K consecutive non-finite steps (each is skipped).
    #[arg(long, value_name = "K")]
    pub nan_patience: Option<usize>,
    /// Training sequences, comma-separated (e.g. 00,01,02).
    #[arg(long, value_name = "LIST", value_delimiter = ',')]
    pub train_seqs: Option<Vec<String>>,
    /// Loader threads (0 = decode on the training thread).
    #[arg(long, value_name = "N")]
    pub workers: Option<usize>,
    /// Disable the random scale-and-crop augmentation.
    #[arg(long)]
    pub no_augment: bool,
    /// Enable random horizontal flips.
    #[arg(long)]
    pub flip: bool,
    /// Remove the static frames listed in FILE (SfMLearner's list).
    #[arg(long, value_name = "FILE", conflicts_with_all = ["static_motion", "keep_static"])]
    pub static_list: Option<PathBuf>,
    /// Remove frames that moved less than M metres (needs GT poses).
    #[arg(long, value_name = "M", conflicts_with = "keep_static")]
    pub static_motion: Option<f64>,
    /// Keep every frame (no static-frame removal).
    #[arg(long)]
    pub keep_static: bool,
    /// Do not draw the progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Start from this run's weights (any run directory, or one `vo import` wrote) with a fresh
    /// optimiser at step 0; takes its networks and input size (override e.g. --reest-steps).
    #[arg(long, value_name = "RUN", conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// Data-parallel workers (issue 23): each takes batch-size / N snippets of every batch and
    /// they share one update per step. Without --rank, starts N worker processes here [default: 1].
    #[arg(long, value_name = "N")]
    pub world_size: Option<usize>,
    /// This process's rank, 0..N (a worker of a run started by hand or by a cluster launcher;
    /// rank 0 writes the run folder).
    #[arg(long, value_name = "R", requires = "world_size")]
    pub rank: Option<usize>,
    /// Where the workers meet: HOST:PORT (rank 0 listens there; other machines connect) or
    /// FILE (rank 0 writes its local address into it; one machine) [default with the
    /// launcher: RUN_DIR/.rendezvous].
    #[arg(long, value_name = "FILE|HOST:PORT", requires = "world_size")]
    pub rendezvous: Option<String>,
    /// Seconds a worker waits for another before failing with an error naming its rank
    /// [default: 600].
    #[arg(long, value_name = "S", requires = "world_size")]
    pub peer_timeout: Option<f64>,
    /// The device to train on.
    #[arg(long, value_name = "DEVICE", help = DEVICE_HELP)]
    pub device: Option<DeviceSpec>,
}

/// How this `vo train` process takes part in a run (issue 23).
#[derive(Debug)]
enum Role {
    /// A single-worker run.
    Single,
    /// The local launcher of `world` workers.
    Launcher {
        /// Workers to start.
        world: usize,
    },
    /// One worker of a group.
    Worker {
        /// This rank.
        rank: usize,
        /// The group size.
        world: usize,
        /// Where the group meets.
        rendezvous: String,
        /// The peer timeout.
        timeout: std::time::Duration,
    },
}

impl Args {
    /// The validated --world-size / --rank / --rendezvous / --peer-timeout combination.
    fn role(&self) -> anyhow::Result<Role> {
        let Some(world) = self.world_size else {
            return Ok(Role::Single);
        };
        if world == 0 {
            bail!("--world-size must be at least 1, got 0");
        }
        let timeout = match self.peer_timeout {
            None => vo_train::collective::DEFAULT_PEER_TIMEOUT,
            Some(s) if s.is_finite() && s > 0.0 => std::time::Duration::from_secs_f64(s),
            Some(s) => bail!("--peer-timeout must be a positive number of seconds, got {s}"),
        };
        match self.rank {
            None if world == 1 => Ok(Role::Single),
            None => Ok(Role::Launcher { world }),
            Some(rank) if rank >= world => {
                bail!("--rank {rank} must be below --world-size {world} (ranks are 0..{world})")
            }
            Some(_) if world == 1 => Ok(Role::Single),
            Some(rank) => {
                let Some(at) = &self.rendezvous else {
                    bail!(
                        "--rank needs --rendezvous FILE|HOST:PORT when --world-size is above 1 \
                         (where the workers meet)"
                    );
                };
                Ok(Role::Worker {
                    rank,
                    world,
                    rendezvous: at.clone(),
                    timeout,
                })
            }
        }
    }
}

/// `--help` of `vo train --device`.
const DEVICE_HELP: &str = "The device to train on: cpu, cuda (= cuda:0) or cuda:N, the N-th \
NVIDIA GPU. A GPU needs a vo built with `--features cuda` (scripts/cuda-env.sh); nothing picks \
one unless asked. Recorded in config.json [default: cpu, or the config file's `device`; with \
--resume: the device the run recorded, unless given]";

impl Args {
    /// True when any flag other than --steps / --quiet would change the configuration.
    fn has_overrides(&self) -> bool {
        self.data.is_some()
            || self.layout.is_some()
            || self.preset.is_some()
            || self.config.is_some()
            || self.seed.is_some()
            || self.batch_size.is_some()
            || self.height.is_some()
            || self.width.is_some()
            || self.lr.is_some()
            || self.lr_schedule.is_some()
            || self.reest_steps.is_some()
            || self.frames.is_some()
            || self.width_mult.is_some()
            || self.depth_width_mult.is_some()
            || self.pose_width_mult.is_some()
            || self.depth_arch.is_some()
            || self.no_mask
            || self.depth_activation.is_some()
            || self.pose_activation.is_some()
            || self.loss_scales.is_some()
            || self.warp_padding.is_some()
            || self.principal_point.is_some()
            || self.checkpoint_every.is_some()
            || self.checkpoint_minutes.is_some()
            || self.validate_every.is_some()
            || self.validation_seq.is_some()
            || self.validation_windows.is_some()
            || self.image_strips.is_some()
            || self.no_images
            || self.nan_patience.is_some()
            || self.train_seqs.is_some()
            || self.workers.is_some()
            || self.no_augment
            || self.flip
            || self.static_list.is_some()
            || self.static_motion.is_some()
            || self.keep_static
            || self.init.is_some()
    }

    /// Applies the flags to a configuration.
    fn apply(&self, c: &mut TrainConfig) -> anyhow::Result<()> {
        if let Some(v) = self.steps {
            c.steps = v;
        }
        if let Some(v) = self.device {
            c.device = v;
        }
        if let Some(v) = self.seed {
            c.seed = v;
        }
        if let Some(v) = self.batch_size {
            c.loader.batch_size = v;
        }
        if let Some(v) = self.height {
            c.loader.height = v;
        }
        if let Some(v) = self.width {
            c.loader.width = v;
        }
        if let Some(v) = self.lr {
            c.optimizer.lr = v;
        }
        if let Some(v) = self.lr_schedule {
            c.lr_schedule = v;
        }
        if let Some(v) = self.reest_steps {
            c.model.steps = v;
        }
        if let Some(v) = self.frames {
            c.loader.num_frames = v;
            c.model.pose.num_frames = v;
        }
        if let Some(v) = self.width_mult {
            c.model.depth.width_mult = v;
            c.model.pose.width_mult = v;
        }
        if let Some(v) = self.depth_width_mult {
            c.model.depth.width_mult = v;
        }
        if let Some(v) = self.pose_width_mult {
            c.model.pose.width_mult = v;
        }
        if let Some(a) = &self.depth_arch {
            c.model.depth.arch = match a.as_str() {
                "dispnet" => DepthArch::DispNet,
                "resnet50" => DepthArch::ResNet50,
                other => bail!("unknown --depth-arch '{other}' (expected dispnet or resnet50)"),
            };
            // The tiny preset's ELU is a DispNet option; ResNet50 keeps its ReLU unless asked.
            if c.model.depth.arch == DepthArch::ResNet50 && self.depth_activation.is_none() {
                c.model.depth.activation = vo_models::layers::Activation::Relu;
            }
        }
        if self.no_mask {
            c.model.pose.mask = false;
        }
        if let Some(v) = self.depth_activation {
            c.model.depth.activation = v;
        }
        if let Some(v) = self.pose_activation {
            c.model.pose.activation = v;
        }
        if let Some(v) = self.warp_padding {
            c.model.warp_padding = v;
        }
        if let Some(v) = self.principal_point {
            c.loader.principal_point = v;
        }
        if let Some(v) = self.loss_scales {
            c.loss.scales = v;
        }
        if let Some(v) = self.checkpoint_every {
            c.checkpoint_every = v;
        }
        if let Some(v) = self.checkpoint_minutes {
            c.checkpoint_every_minutes = v;
        }
        if let Some(v) = self.validate_every {
            c.validate_every = v;
        }
        if let Some(v) = &self.validation_seq {
            c.validation.sequence = v.clone();
        }
        if let Some(v) = self.validation_windows {
            c.validation.max_windows = v;
        }
        if let Some(v) = self.image_strips {
            c.validation.image_strips = v;
        }
        if self.no_images {
            c.validation.image_strips = 0;
        }
        if let Some(v) = self.nan_patience {
            c.nan_patience = v;
        }
        if let Some(v) = &self.train_seqs {
            c.train_sequences = v.iter().map(|s| s.trim().to_string()).collect();
        }
        if let Some(v) = self.workers {
            c.loader.workers = v;
            c.loader.prefetch = 2 * v;
        }
        if self.no_augment {
            c.loader.augment = false;
        }
        if self.flip {
            c.loader.flip = true;
        }
        if let Some(p) = &self.static_list {
            c.static_removal = StaticRemovalConfig::List { path: p.clone() };
        }
        if let Some(m) = self.static_motion {
            c.static_removal = StaticRemovalConfig::Motion { min_m: m };
        }
        if self.keep_static {
            c.static_removal = StaticRemovalConfig::None;
        }
        Ok(())
    }
}

/// Days since 1970-01-01 → (year, month, day) in the proleptic Gregorian calendar.
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

/// `runs/YYYY-MM-DD_HHMMSS_PRESET` (UTC), with a numeric suffix if it exists already.
fn default_run_dir(preset: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    let (y, mo, d) = civil_from_days(secs.div_euclid(86_400));
    let t = secs.rem_euclid(86_400);
    let base = format!(
        "{y:04}-{mo:02}-{d:02}_{:02}{:02}{:02}_{preset}",
        t / 3600,
        (t / 60) % 60,
        t % 60
    );
    let mut dir = Path::new("runs").join(&base);
    let mut n = 2;
    while dir.exists() {
        dir = Path::new("runs").join(format!("{base}-{n}"));
        n += 1;
    }
    dir
}

/// The data root to train on: `--data`, or the default synthetic world (rendered if absent).
fn data_root(arg: Option<&Path>, quiet: bool) -> anyhow::Result<PathBuf> {
    let dir = match arg {
        Some(d) => {
            if !d.exists() {
                bail!("--data {}: no such folder", d.display());
            }
            d.to_path_buf()
        }
        None => {
            let d = PathBuf::from(DEFAULT_SYNTH_DIR);
            if !d.join("synth.json").is_file() {
                eprintln!(
                    "no --data given: rendering the synthetic 'demo' world into {} (once)",
                    d.display()
                );
                generate(&d, &Preset::Demo.config(0), !quiet).with_context(|| {
                    format!("rendering the synthetic world into {}", d.display())
                })?;
            }
            d
        }
    };
    resolve_data_root(&dir).map_err(|m| anyhow::anyhow!(m))
}

/// The data root and its layout: `--layout`, or detected from `--data` (issue 20); KITTI roots
/// and synthetic worlds resolve as [`data_root`] does.
fn data_and_layout(args: &Args) -> anyhow::Result<(PathBuf, Layout)> {
    if let Some(d) = args.data.as_deref().filter(|d| d.exists()) {
        let layout = match args.layout {
            Some(l) => l,
            None => Layout::detect(d).with_context(|| format!("--data {}", d.display()))?,
        };
        if layout != Layout::Kitti {
            return Ok((d.to_path_buf(), layout));
        }
    }
    Ok((data_root(args.data.as_deref(), args.quiet)?, Layout::Kitti))
}

/// Parses `--layout`.
fn parse_layout(text: &str) -> Result<Layout, String> {
    Layout::parse(text).ok_or_else(|| format!("'{text}': expected kitti, sfmlearner or folders"))
}

/// Runs `vo train`.
/// `--data` (or the built-in world) and its layout into `config`; an SfMLearner or folders
/// dataset also names its scenes there.
fn apply_data(args: &Args, config: &mut TrainConfig) -> anyhow::Result<()> {
    if args.data.is_some() || config.data_root.is_none() {
        let (root, layout) = data_and_layout(args)?;
        if layout != Layout::Kitti {
            // config.json names the scenes the layout gave (read here, so that a bad
            // dataset fails before the run folder exists).
            let split = vo_data::layout::open_split(&root, layout)
                .with_context(|| format!("--data {}", root.display()))?;
            config.train_sequences = split.train.iter().map(|s| s.name.clone()).collect();
            if let Some(v) = split.val.first() {
                config.validation.sequence = v.name.clone();
            }
            let no_gt = split.train.iter().any(|s| s.t_world_cam.is_none());
            if no_gt
                && args.static_motion.is_none()
                && matches!(config.static_removal, StaticRemovalConfig::Motion { .. })
            {
                eprintln!(
                    "note: the {} layout's scenes have no GT poses to find static frames \
                     by motion: keeping every frame",
                    layout.name()
                );
                config.static_removal = StaticRemovalConfig::None;
            }
        }
        config.data_root = Some(root);
        config.layout = layout;
    }
    Ok(())
}

/// The configuration and run folder of a new run: preset or `--config`, `--init`, the flags,
/// the dataset and its layout, validated before any folder exists.
fn new_run(args: &Args) -> anyhow::Result<(PathBuf, RunStart)> {
    let default_preset = args.preset.as_deref().unwrap_or("tiny");
    if !PRESETS.contains(&default_preset) {
        bail!(
            "unknown preset '{default_preset}' (expected one of: {})",
            PRESETS.join(", ")
        );
    }
    let mut config = match &args.config {
        Some(f) => {
            let c = TrainConfig::from_file(f, default_preset)?;
            if let Some(p) = &args.preset {
                if &c.preset != p {
                    bail!(
                        "--preset {p} contradicts the config file's preset '{}' ({})",
                        c.preset,
                        f.display()
                    );
                }
            }
            c
        }
        None => TrainConfig::preset(default_preset)?,
    };
    if let Some(init) = &args.init {
        config.init_from(init)?;
    }
    args.apply(&mut config)?;
    config.world_size = args.world_size.unwrap_or(1);
    apply_data(args, &mut config)?;
    config.validate()?;
    let dir = args
        .out
        .clone()
        .unwrap_or_else(|| default_run_dir(&config.preset));
    Ok((dir, RunStart::New(Box::new(config))))
}

/// The finished run's numbers on stdout.
fn print_summary(summary: &vo_train::RunSummary) -> anyhow::Result<()> {
    let fmt = |l: &vo_train::LossValues| {
        format!(
            "total {:.5} (photometric {:.5}, ssim {:.5}, smoothness {:.5}, mask {:.5})",
            l.total, l.photometric, l.ssim, l.smoothness, l.mask
        )
    };
    outln!(
        "steps {}..{} in {:.3} s/step ({:.1} s waiting for data), {} skipped",
        summary.start_step,
        summary.end_step,
        summary.mean_step_s,
        summary.data_wait_s,
        summary.skipped
    )?;
    if let Some(l) = &summary.first_loss {
        outln!("first loss: {}", fmt(l))?;
    }
    if let Some(l) = &summary.last_loss {
        outln!("final loss: {}", fmt(l))?;
    }
    if let Some(m) = summary.last_mean_total {
        outln!("final loss (mean of the last 10 steps): {m:.5}")?;
    }
    if let Some(v) = &summary.validation {
        if let Some(p) = v.photometric {
            outln!(
                "validation photometric loss on held-out {}: {p:.5} (photometric + DSSIM terms, \
                 unaugmented snippets)",
                v.sequence
            )?;
        }
        if v.photometric.is_none() || v.windows > 0 {
            outln!(
                "validation snippet ATE on {} ({}, {} windows of {} frames): {:.4} ± {:.4}",
                v.sequence,
                v.method.name(),
                v.windows,
                v.frames,
                v.ate_mean.unwrap_or(f64::NAN),
                v.ate_std.unwrap_or(f64::NAN)
            )?;
        }
    }
    outln!("checkpoint: {}", summary.checkpoint.display())?;
    outln!("run directory: {}", summary.run_dir.display())?;
    Ok(())
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let role = args.role()?;
    // A device named on the command line is opened before any data is read or rendered. The
    // launcher opens none: each worker opens its own from the same flags (or the recorded spec).
    let asked = match role {
        Role::Launcher { .. } => {
            // A GPU is opened by the workers only (one context each). A device this build
            // cannot open at all is still refused here, before any data is rendered.
            if let Some(spec) = args.device {
                if spec == DeviceSpec::Cpu || !cfg!(feature = "cuda") {
                    open_device(spec)?;
                }
            }
            None
        }
        _ => args.device.map(open_device).transpose()?,
    };
    let (run_dir, start) = match &args.resume {
        Some(dir) => {
            if args.has_overrides() {
                bail!(
                    "--resume continues a run with its saved configuration: only --steps, \
                     --device (and --quiet, and the --world-size / --rank / --rendezvous / \
                     --peer-timeout of its workers) may be given with it"
                );
            }
            (dir.clone(), RunStart::Resume { steps: args.steps })
        }
        None => new_run(&args)?,
    };
    if let Role::Launcher { world } = role {
        // The device the workers will open (the flag, else the new run's or the recorded one),
        // so that a GPU run puts rank R on GPU R on resume as well.
        let device = match (args.device, &start) {
            (Some(spec), _) => spec,
            (None, RunStart::New(config)) => config.device,
            (None, RunStart::Resume { .. }) => TrainConfig::recorded_device(&run_dir)?,
        };
        let code = super::launch::launch(&super::launch::Launch {
            world,
            run_dir: run_dir.clone(),
            rendezvous: args.rendezvous.clone(),
            device: Some(device),
            pass_out: args.resume.is_none() && args.out.is_none(),
        })?;
        if code != 0 {
            let _ = std::io::stdout().flush();
            std::process::exit(code);
        }
        return Ok(());
    }
    let device = match asked {
        Some(d) => d,
        None => open_device(match &start {
            RunStart::New(config) => config.device,
            RunStart::Resume { .. } => TrainConfig::recorded_device(&run_dir)?,
        })?,
    };
    outln!(
        "{} run {} on {}",
        if args.resume.is_some() {
            "resuming"
        } else {
            "training"
        },
        run_dir.display(),
        describe(&device)
    )?;
    let stop = StopSignals::install()?;
    let opts = RunOptions {
        run_dir: run_dir.clone(),
        start,
        progress: !args.quiet,
        device,
    };
    let summary = match role {
        Role::Worker {
            rank,
            world,
            rendezvous,
            timeout,
        } => {
            let mut group = join_group(&opts.device, (rank, world), &rendezvous, timeout)
                .with_context(|| format!("worker rank {rank} of {world}"))?;
            vo_train::train_run_group(opts, &stop.requested, group.as_mut()).with_context(|| {
                format!(
                    "training run {} (rank {rank} of {world})",
                    run_dir.display()
                )
            })?
        }
        _ => train_run_until(opts, &stop.requested)
            .with_context(|| format!("training run {}", run_dir.display()))?,
    };
    print_summary(&summary)?;
    if summary.interrupted {
        let (name, code) = stop.received();
        eprintln!(
            "{name}: stopped after step {} (checkpoint {}); resume with:\n  vo train --resume {}",
            summary.end_step,
            summary.checkpoint.display(),
            shell_word(&summary.run_dir.display().to_string())
        );
        // Nothing is buffered past this point: exit with the conventional 128 + signal code.
        let _ = std::io::stdout().flush();
        std::process::exit(code);
    }
    Ok(())
}

/// The collective of a worker (docs/protocols.md §5 "Several workers"): NCCL when the worker
/// trains on a GPU in a build with `nccl`, else TCP through the host (the CPU workers' group,
/// and a GPU worker's where NCCL is not built in: correct, but every step's gradients then
/// cross the host).
fn join_group(
    device: &candle_core::Device,
    (rank, world): (usize, usize),
    rendezvous: &str,
    timeout: std::time::Duration,
) -> anyhow::Result<Box<dyn vo_train::collective::Collective>> {
    #[cfg(feature = "nccl")]
    if device.is_cuda() {
        use vo_train::collective::nccl::{NcclGroup, NcclRendezvous};
        let at = NcclRendezvous::parse(rendezvous);
        return Ok(Box::new(NcclGroup::join(
            device, rank, world, &at, timeout,
        )?));
    }
    if device.is_cuda() {
        eprintln!(
            "note: rank {rank}: this vo was built without NCCL, so the workers sum their \
             gradients over TCP through the host (rebuild with --features cuda,nccl)"
        );
    }
    let at = vo_train::collective::Rendezvous::parse(rendezvous);
    Ok(Box::new(vo_train::collective::TcpGroup::connect(
        rank, world, &at, timeout,
    )?))
}

/// SIGINT / SIGTERM handling of `vo train`: the first signal asks the run to stop after its
/// current step (with a checkpoint); a second one exits at once with 128 + its number.
struct StopSignals {
    /// Set by the first signal; the training loop polls it after each step.
    requested: Arc<AtomicBool>,
    /// The number of the signal that set `requested`.
    signal: Arc<AtomicUsize>,
}

impl StopSignals {
    /// Registers the handlers (for the life of the process).
    fn install() -> anyhow::Result<Self> {
        let requested = Arc::new(AtomicBool::new(false));
        let signal = Arc::new(AtomicUsize::new(0));
        for sig in [SIGINT, SIGTERM] {
            // Registered first, so it sees the flag as the previous signal left it: a second
            // signal exits before the flag is set again.
            signal_hook::flag::register_conditional_shutdown(sig, 128 + sig, requested.clone())
                .context("installing the signal handlers")?;
            signal_hook::flag::register_usize(sig, signal.clone(), sig as usize)
                .context("installing the signal handlers")?;
            signal_hook::flag::register(sig, requested.clone())
                .context("installing the signal handlers")?;
        }
        let stop = StopSignals { requested, signal };
        stop.acknowledge_in_background();
        Ok(stop)
    }

    /// Says on stderr, as soon as the first signal lands, that the run is stopping and that a
    /// second signal exits at once. Without it a user waiting out a long step sees nothing, and
    /// a second signal sent before the first was handled would merge with it (POSIX signals do
    /// not queue).
    fn acknowledge_in_background(&self) {
        let requested = self.requested.clone();
        let signal = self.signal.clone();
        std::thread::spawn(move || {
            while !requested.load(Ordering::SeqCst) {
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            let name = match signal.load(Ordering::SeqCst) as i32 {
                SIGTERM => "SIGTERM",
                _ => "SIGINT",
            };
            eprintln!(
                "{name} received: finishing this step and checkpointing (send it again to exit at once)"
            );
        });
    }

    /// Name and exit code (128 + number) of the signal that stopped the run.
    fn received(&self) -> (&'static str, i32) {
        match self.signal.load(Ordering::SeqCst) as i32 {
            SIGTERM => ("SIGTERM", 128 + SIGTERM),
            _ => ("SIGINT", 128 + SIGINT),
        }
    }
}

/// `word` quoted for a POSIX shell when it holds anything but plain path characters.
fn shell_word(word: &str) -> String {
    let plain = word
        .chars()
        .all(|c| c.is_ascii_alphanumeric() || "/._-+=:,@".contains(c));
    if plain && !word.is_empty() {
        word.to_string()
    } else {
        format!("'{}'", word.replace('\'', "'\\''"))
    }
}

/// `--warp-padding`'s parser.
fn parse_padding(text: &str) -> Result<Padding, String> {
    match text {
        "zeros" => Ok(Padding::Zeros),
        "border" => Ok(Padding::Border),
        other => Err(format!("'{other}': expected zeros or border")),
    }
}

/// `--lr-schedule`'s parser (clap shows its message on a bad value).
fn parse_lr_schedule(text: &str) -> Result<LrSchedule, String> {
    LrSchedule::parse(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn civil_dates() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(19_723), (2024, 1, 1));
        assert_eq!(civil_from_days(20_800), (2026, 12, 13));
    }
}
