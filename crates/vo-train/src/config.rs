//! The training configuration (`config.json` of a run) and its named presets.
//!
//! A configuration is a preset with any field overridden: from a JSON file (a partial object is
//! merged over the preset, so `{"steps": 10, "loader": {"batch_size": 2}}` is a valid file) and
//! then from command-line flags.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use vo_data::layout::Layout;
use vo_data::loader::{LoaderConfig, StaticRemoval};
use vo_kernels::device::DeviceSpec;
use vo_models::{DepthArch, DepthNetConfig, PoseNetConfig, VoModelConfig};

use crate::amsgrad::AmsGradConfig;
use crate::losses::{LossWeights, DEFAULT_LOSS_SCALES};

/// Errors of configuration files and presets.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The preset name is unknown.
    #[error("unknown preset '{0}' (expected one of: {list})", list = PRESETS.join(", "))]
    UnknownPreset(String),
    /// The config file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The config file is not valid JSON or does not describe a configuration.
    #[error("config file {path}: {msg}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What is wrong (with line and column for syntax errors).
        msg: String,
    },
    /// The configuration is inconsistent.
    #[error("invalid training configuration: {0}")]
    Invalid(String),
    /// The run named by `--init` cannot be loaded.
    #[error("--init {}: {source}", run.display())]
    Init {
        /// The run as given.
        run: PathBuf,
        /// Why it cannot be loaded.
        source: Box<vo_eval::EvalError>,
    },
    /// An inconsistent configuration or unknown preset read from a file.
    #[error("config file {}: {source}", path.display())]
    InFile {
        /// The file.
        path: PathBuf,
        /// What is wrong with its contents.
        #[source]
        source: Box<ConfigError>,
    },
}

/// Result alias for configurations.
pub type Result<T> = std::result::Result<T, ConfigError>;

/// The preset names.
pub const PRESETS: [&str; 4] = ["paper", "paper-resnet", "paper-5frame", "tiny"];

/// How static frames are removed before snippets are formed (docs/protocols.md §6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", deny_unknown_fields)]
pub enum StaticRemovalConfig {
    /// Keep every frame.
    None,
    /// SfMLearner's static-frame list (`DATE DRIVE FRAME` lines).
    List {
        /// The list file.
        path: PathBuf,
    },
    /// Drop frames that moved less than `min_m` metres from the last kept one (GT poses).
    Motion {
        /// Minimum motion in metres.
        min_m: f64,
    },
}

impl StaticRemovalConfig {
    /// The loader's form.
    pub fn to_loader(&self) -> StaticRemoval {
        match self {
            StaticRemovalConfig::None => StaticRemoval::None,
            StaticRemovalConfig::List { path } => StaticRemoval::List(path.clone()),
            StaticRemovalConfig::Motion { min_m } => StaticRemoval::MotionThreshold(*min_m),
        }
    }
}

/// Periodic validation: snippet ATE on a held-out sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValidationConfig {
    /// Odometry sequence (needs GT poses), e.g. `09`.
    pub sequence: String,
    /// Window length of the snippet ATE (5 in the published tables); a 3-frame model chains its
    /// pairwise poses to cover it.
    pub window: usize,
    /// At most this many windows, evenly spaced over the sequence (0 = all), to bound its cost.
    pub max_windows: usize,
    /// Held-out frames drawn as one PNG strip row each at every validation
    /// (`RUN/images/val_stepSSSSSSS.png`; 0 = none), issue 19.
    #[serde(default = "default_image_strips")]
    pub image_strips: usize,
}

/// Default of [`ValidationConfig::image_strips`]: a handful of frames keeps it cheap.
pub const DEFAULT_IMAGE_STRIPS: usize = 3;

fn default_image_strips() -> usize {
    DEFAULT_IMAGE_STRIPS
}

/// Default of [`TrainConfig::checkpoint_every_minutes`] (issue 21: at least every 10 minutes).
pub const DEFAULT_CHECKPOINT_MINUTES: f64 = 10.0;

fn default_checkpoint_minutes() -> f64 {
    DEFAULT_CHECKPOINT_MINUTES
}

/// Everything a training run needs; serialised as the run's `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// The preset this configuration started from.
    pub preset: String,
    /// Depth and pose networks and the number of re-estimation steps r.
    pub model: VoModelConfig,
    /// Image size, snippet length, batch size, augmentation and prefetching.
    pub loader: LoaderConfig,
    /// Static-frame removal.
    pub static_removal: StaticRemovalConfig,
    /// Loss weights.
    pub loss: LossWeights,
    /// AMSGrad hyper-parameters (`optimizer.lr` is the schedule's base rate).
    pub optimizer: AmsGradConfig,
    /// How the learning rate moves over the run (the paper: constant).
    #[serde(default)]
    pub lr_schedule: LrSchedule,
    /// Total optimiser steps of the run.
    pub steps: u64,
    /// Seed of the weight init and of the loader (batch k is a function of seed and k).
    pub seed: u64,
    /// Write a checkpoint every this many steps (and always at the end); 0 = only at the end.
    pub checkpoint_every: u64,
    /// Also write one when this many minutes of wall time passed since the last (0 = off), so a
    /// `kill -9` or a power cut costs at most that much of a long run.
    #[serde(default = "default_checkpoint_minutes")]
    pub checkpoint_every_minutes: f64,
    /// Validate every this many steps (and at the end); 0 = never.
    pub validate_every: u64,
    /// Validation sequence and window.
    pub validation: ValidationConfig,
    /// Abort after this many consecutive non-finite steps (K); each one is skipped.
    pub nan_patience: usize,
    /// KITTI odometry root (holding `sequences/` and `poses/`); `None` = the synthetic world.
    pub data_root: Option<PathBuf>,
    /// Training sequences.
    pub train_sequences: Vec<String>,
    /// The run (or imported run, `vo import`) whose weights a new run starts from, with a fresh
    /// optimiser at step 0 (`vo train --init`, issue 20); `None`: seeded random weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<PathBuf>,
    /// How `data_root` is organised (issue 20): `kitti` (KITTI odometry or a synthetic world),
    /// `sfmlearner` or `folders`; the last two take their training and validation scenes from
    /// the layout (docs/protocols.md §6), not from `train_sequences` / `validation.sequence`.
    #[serde(default)]
    pub layout: Layout,
    /// Data-parallel workers the run trains with (issue 23): each takes `loader.batch_size /
    /// world_size` snippets of every global batch (docs/protocols.md §5 "Several workers");
    /// 1 (not written to config.json) is the single-worker run.
    #[serde(default = "one_worker", skip_serializing_if = "is_one_worker")]
    pub world_size: usize,
    /// The device the run trains on (`vo train --device`, issue 23): the one its last
    /// invocation opened, and what `--resume` opens unless told otherwise; runs from before
    /// issue 23 have no such field and ran on the CPU.
    #[serde(default)]
    pub device: DeviceSpec,
}

fn one_worker() -> usize {
    1
}

fn is_one_worker(n: &usize) -> bool {
    *n == 1
}

/// How the learning rate moves over a run of `steps` optimiser steps; the base rate is
/// `optimizer.lr`. The paper trains at a constant rate; short runs at a high rate end while the
/// weights still hop around the optimum, and a final decay lets them settle
/// (docs/experiments/2026-12-14-preset-variants.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum LrSchedule {
    /// The base rate throughout.
    #[default]
    Constant,
    /// The base rate until the fraction `start` of the run, then a half cosine down to
    /// `final_factor` × the base rate at the last step.
    Cosine {
        /// Fraction of the run (0 ≤ start < 1) at which the decay begins.
        start: f64,
        /// Rate at the last step as a fraction of the base rate (0 ≤ final_factor ≤ 1).
        final_factor: f64,
    },
    /// The base rate until the fraction `at` of the run, then `factor` × the base rate.
    Step {
        /// Fraction of the run (0 ≤ at < 1) at which the rate drops.
        at: f64,
        /// Rate after the drop as a fraction of the base rate (0 < factor ≤ 1).
        factor: f64,
    },
}

impl LrSchedule {
    /// The multiplier of the base rate for the update that `step` (0-based) of a `total`-step run
    /// makes.
    pub fn factor(&self, step: u64, total: u64) -> f64 {
        let frac = if total <= 1 {
            1.0
        } else {
            (step as f64 / (total - 1) as f64).clamp(0.0, 1.0)
        };
        match *self {
            LrSchedule::Constant => 1.0,
            LrSchedule::Cosine {
                start,
                final_factor,
            } => {
                if frac <= start {
                    1.0
                } else {
                    let u = (frac - start) / (1.0 - start);
                    final_factor
                        + (1.0 - final_factor) * 0.5 * (1.0 + (std::f64::consts::PI * u).cos())
                }
            }
            LrSchedule::Step { at, factor } => {
                if frac < at {
                    1.0
                } else {
                    factor
                }
            }
        }
    }

    /// Why the schedule is unusable, if it is.
    fn check(&self) -> std::result::Result<(), String> {
        match *self {
            LrSchedule::Constant => Ok(()),
            LrSchedule::Cosine {
                start,
                final_factor,
            } => {
                if !(0.0..1.0).contains(&start) || !(0.0..=1.0).contains(&final_factor) {
                    return Err(format!(
                        "lr_schedule cosine needs 0 ≤ start < 1 and 0 ≤ final_factor ≤ 1, got start {start}, final_factor {final_factor}"
                    ));
                }
                Ok(())
            }
            LrSchedule::Step { at, factor } => {
                if !((0.0..1.0).contains(&at) && factor > 0.0 && factor <= 1.0) {
                    return Err(format!(
                        "lr_schedule step needs 0 ≤ at < 1 and 0 < factor ≤ 1, got at {at}, factor {factor}"
                    ));
                }
                Ok(())
            }
        }
    }

    /// Parses `constant`, `cosine:START:FINAL_FACTOR` or `step:AT:FACTOR` (the `--lr-schedule`
    /// syntax), checking the ranges.
    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        let parts: Vec<&str> = text.trim().split(':').collect();
        let num = |s: &str, what: &str| {
            s.trim()
                .parse::<f64>()
                .map_err(|_| format!("lr schedule '{text}': {what} '{s}' is not a number"))
        };
        let sched = match parts.as_slice() {
            ["constant"] => LrSchedule::Constant,
            ["cosine", a, b] => LrSchedule::Cosine {
                start: num(a, "start")?,
                final_factor: num(b, "final factor")?,
            },
            ["step", a, b] => LrSchedule::Step {
                at: num(a, "at")?,
                factor: num(b, "factor")?,
            },
            _ => {
                return Err(format!(
                    "lr schedule '{text}': expected constant, cosine:START:FINAL_FACTOR or step:AT:FACTOR"
                ))
            }
        };
        sched.check()?;
        Ok(sched)
    }

    /// A short name for tables: `constant`, `cosine(0.5→0.05)`, `step(0.8×0.1)`.
    pub fn label(&self) -> String {
        match *self {
            LrSchedule::Constant => "constant".into(),
            LrSchedule::Cosine {
                start,
                final_factor,
            } => format!("cosine({start}→{final_factor})"),
            LrSchedule::Step { at, factor } => format!("step({at}×{factor})"),
        }
    }
}

/// The tiny preset's training budget. At 6000 steps the demo's snippet-ATE ratios were 0.57 / 0.51
/// (pairs chained as means); 12000 steps reached 0.46 / 0.44, under the 0.5 target on both
/// held-out sequences (docs/results.md).
pub const TINY_STEPS: u64 = 12000;

/// The tiny preset's disparity-head bias: `10·sigmoid(−4) + 0.01 ≈ 0.19`, i.e. depths near 5
/// at the start instead of the 0.1–0.2 that a zero bias gives a 1/8-width DispNet.
pub const TINY_DISP_BIAS_INIT: f64 = -4.0;

/// The tiny preset's loss scales: 32×104 and 16×52. The paper's coarsest loss image is 16×52
/// (1/8 of 128×416); at 32×104 the spec's 1/4 and 1/8 scales are 8×26 and 4×13 images whose
/// terms are mostly border, and with them the disparity often collapses to a constant.
pub const TINY_LOSS_SCALES: usize = 2;

/// The tiny preset's pose-network width: 1/2 of the paper's channels (8 in the first layer
/// instead of 4 at 1/4). Over 6000 steps it took the snippet-ATE ratios from 0.90 / 0.84 to
/// 0.78 / 0.64; full width (1.0) was slower and no better
/// (docs/experiments/2026-12-14-preset-variants.md).
pub const TINY_POSE_WIDTH: f64 = 0.5;

/// The tiny preset's warp padding: border instead of the spec's zeros. With zeros, a sample
/// within a pixel of the source border blends toward black, and the gradient of that fringe
/// pushes peripheral depths away until their samples stay inside: the bottom corners (near road
/// and kerb) came out far, with abs_rel 0.84 there against 0.20 elsewhere
/// (docs/experiments/2026-12-14-depth-error-corners.md).
pub const TINY_WARP_PADDING: vo_geometry::warp::Padding = vo_geometry::warp::Padding::Border;

/// The tiny preset's depth activation: ELU instead of the spec's ReLU. Under ReLU its 4–16
/// channel decoder layers died early in 5 of 6 training seeds (whole layers such as iconv2 4/4
/// never firing again), leaving a flat disparity and a pose that drifted (snippet-ATE ratio
/// 10.3 on 09 for seed 1); with ELU all six seeds trained
/// (docs/experiments/2026-12-14-relu-dead-layers.md).
pub const TINY_DEPTH_ACTIVATION: vo_models::layers::Activation = vo_models::layers::Activation::Elu;

/// The tiny preset's principal-point rule: pixel centres instead of the spec's `cx·s`. At
/// 416 → 104 the spec's rule puts the principal point 0.375 px off, and the network learned
/// translations tilted by about 0.006 rad to match; the correct rule took the seed-0 snippet-ATE
/// ratios from 0.885 / 0.754 to 0.651 / 0.578 (docs/experiments/2026-12-14-principal-point.md).
pub const TINY_PRINCIPAL_POINT: vo_geometry::PrincipalPoint =
    vo_geometry::PrincipalPoint::PixelCentres;

/// The tiny preset's learning rate: 2.5× the paper's 2e-4, which the thin networks take without
/// collapsing when the loss stops at 16×52 (1e-3 collapses;
/// docs/experiments/2026-12-14-preset-variants.md).
pub const TINY_LR: f64 = 5e-4;

fn kitti_train_sequences() -> Vec<String> {
    (0..=8).map(|i| format!("{i:02}")).collect()
}

impl TrainConfig {
    /// The named preset.
    pub fn preset(name: &str) -> Result<Self> {
        let paper = TrainConfig {
            preset: name.to_string(),
            model: VoModelConfig {
                depth: DepthNetConfig {
                    arch: DepthArch::DispNet,
                    width_mult: 1.0,
                    disp_bias_init: 0.0,
                    min_channels: vo_models::layers::MIN_CHANNELS,
                    activation: vo_models::layers::Activation::Relu,
                },
                pose: PoseNetConfig {
                    num_frames: 3,
                    width_mult: 1.0,
                    mask: true,
                    activation: vo_models::layers::Activation::Relu,
                },
                steps: 2,
                warp_padding: vo_geometry::warp::Padding::Zeros,
            },
            loader: LoaderConfig {
                height: 128,
                width: 416,
                num_frames: 3,
                batch_size: 4,
                augment: true,
                flip: false,
                prefetch: 4,
                workers: 2,
                principal_point: vo_geometry::PrincipalPoint::Scaled,
            },
            static_removal: StaticRemovalConfig::None,
            loss: LossWeights::default(),
            optimizer: AmsGradConfig::default(),
            lr_schedule: LrSchedule::Constant,
            steps: 200_000,
            seed: 0,
            checkpoint_every: 5_000,
            checkpoint_every_minutes: DEFAULT_CHECKPOINT_MINUTES,
            world_size: 1,
            validate_every: 5_000,
            validation: ValidationConfig {
                sequence: "09".into(),
                window: 5,
                max_windows: 200,
                image_strips: DEFAULT_IMAGE_STRIPS,
            },
            nan_patience: 20,
            data_root: None,
            train_sequences: kitti_train_sequences(),
            init: None,
            layout: Layout::Kitti,
            device: DeviceSpec::Cpu,
        };
        Ok(match name {
            "paper" => paper,
            "paper-resnet" => {
                let mut c = paper;
                c.model.depth.arch = DepthArch::ResNet50;
                c
            }
            "paper-5frame" => {
                let mut c = paper;
                c.model.pose.num_frames = 5;
                c.loader.num_frames = 5;
                c
            }
            "tiny" => {
                let mut c = paper;
                c.model.depth.width_mult = 0.125;
                c.model.pose.width_mult = TINY_POSE_WIDTH;
                c.model.warp_padding = TINY_WARP_PADDING;
                c.model.depth.activation = TINY_DEPTH_ACTIVATION;
                c.loader.principal_point = TINY_PRINCIPAL_POINT;
                c.model.depth.disp_bias_init = TINY_DISP_BIAS_INIT;
                c.loss.scales = TINY_LOSS_SCALES;
                c.optimizer.lr = TINY_LR;
                c.loader.height = 32;
                c.loader.width = 104;
                c.loader.prefetch = 2;
                c.loader.workers = 1;
                c.static_removal = StaticRemovalConfig::Motion { min_m: 0.1 };
                // `make demo`'s budget: ~11 min of steps on an idle 2-core machine (0.11 s each);
                // 200 steps (the earlier budget) learn nothing useful (docs/results.md).
                c.steps = TINY_STEPS;
                c.checkpoint_every = 1000;
                c.validate_every = 500;
                c.validation.max_windows = 32;
                c.nan_patience = 5;
                c
            }
            other => return Err(ConfigError::UnknownPreset(other.to_string())),
        })
    }

    /// Starts from `run`'s weights (`vo train --init`): takes its networks, input size and
    /// snippet length, so the weights fit; later overrides may still change them (re-estimation
    /// steps freely; a shape change is refused when the weights are loaded).
    pub fn init_from(&mut self, run: &Path) -> Result<()> {
        let src =
            vo_eval::load_model(run, &candle_core::Device::Cpu).map_err(|e| ConfigError::Init {
                run: run.to_path_buf(),
                source: Box::new(e),
            })?;
        self.model = src.config.model;
        self.loader.height = src.config.loader.height;
        self.loader.width = src.config.loader.width;
        self.loader.num_frames = src.config.loader.num_frames;
        self.init = Some(run.to_path_buf());
        Ok(())
    }

    /// The preset named in `file` (key `preset`, else `default_preset`) with the file's fields
    /// merged over it.
    pub fn from_file(path: &Path, default_preset: &str) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse_json_at(&text, path, default_preset)
    }

    /// As [`TrainConfig::from_json_str`], with every error naming `path` (used only in
    /// messages).
    pub fn parse_json_at(text: &str, path: &Path, default_preset: &str) -> Result<Self> {
        Self::from_json_str(text, default_preset).map_err(|e| match e {
            ConfigError::Parse { msg, .. } => ConfigError::Parse {
                path: path.to_path_buf(),
                msg,
            },
            other @ (ConfigError::Invalid(_) | ConfigError::UnknownPreset(_)) => {
                ConfigError::InFile {
                    path: path.to_path_buf(),
                    source: Box::new(other),
                }
            }
            other => other,
        })
    }

    /// As [`TrainConfig::from_file`], from JSON text.
    pub fn from_json_str(text: &str, default_preset: &str) -> Result<Self> {
        let parse = |msg: String| ConfigError::Parse {
            path: PathBuf::from("<json>"),
            msg,
        };
        // A UTF-8 byte-order mark (Windows editors) is not part of the JSON.
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        let patch: serde_json::Value =
            serde_json::from_str(text).map_err(|e| parse(e.to_string()))?;
        let obj = patch
            .as_object()
            .ok_or_else(|| parse("expected a JSON object at the top level".into()))?;
        let preset = match obj.get("preset") {
            None => default_preset.to_string(),
            Some(serde_json::Value::String(s)) => s.clone(),
            Some(other) => return Err(parse(format!("`preset` must be a string, got {other}"))),
        };
        let base = Self::preset(&preset)?;
        let mut value = serde_json::to_value(&base).map_err(|e| parse(e.to_string()))?;
        merge_json(&mut value, &patch, "").map_err(parse)?;
        let cfg: TrainConfig = serde_json::from_value(value).map_err(|e| parse(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks the fields fit together (frames, sizes, weights).
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        if self.model.pose.num_frames != self.loader.num_frames {
            return bad(format!(
                "model.pose.num_frames = {} but loader.num_frames = {}",
                self.model.pose.num_frames, self.loader.num_frames
            ));
        }
        if self.loader.num_frames < 3 || self.loader.num_frames & 1 == 0 {
            return bad(format!(
                "loader.num_frames must be odd and ≥ 3, got {}",
                self.loader.num_frames
            ));
        }
        if self.model.steps == 0 {
            return bad("model.steps (re-estimation steps r) must be ≥ 1".into());
        }
        // Below 16 pixels the 1/8 scale of the loss has at most one pixel per row or column.
        if self.loader.height < 16 || self.loader.width < 16 {
            return bad(format!(
                "images must be at least 16×16, got {}×{}",
                self.loader.height, self.loader.width
            ));
        }
        if self.loader.batch_size == 0 {
            return bad("loader.batch_size must be ≥ 1".into());
        }
        if self.world_size == 0 || !self.loader.batch_size.is_multiple_of(self.world_size) {
            return bad(format!(
                "the batch size {} must be a multiple of the world size {} (every worker takes \
                 an equal share of each batch)",
                self.loader.batch_size, self.world_size
            ));
        }
        // Before anything is allocated: a huge size is an error naming the estimate (issue 21).
        let (h, w) = (self.loader.height, self.loader.width);
        let width_mult = self.model.depth.width_mult.max(self.model.pose.width_mult);
        let estimate = vo_models::MemoryEstimate::training(
            h,
            w,
            self.loader.batch_size,
            self.loader.num_frames,
            width_mult,
        );
        if let Err(e) = estimate.check(h, w, vo_models::memory_limit_bytes()) {
            return bad(format!("loader.height × loader.width: {e}"));
        }
        if self.model.depth.arch == DepthArch::ResNet50
            && self.model.depth.activation != vo_models::layers::Activation::Relu
        {
            return bad(
                "model.depth.activation elu is a DispNet option; the ResNet50 depth network \
                 has only the ReLU activation (set model.depth.activation to relu)"
                    .into(),
            );
        }
        if !(self.optimizer.lr > 0.0 && self.optimizer.lr.is_finite()) {
            return bad(format!(
                "optimizer.lr must be > 0, got {}",
                self.optimizer.lr
            ));
        }
        if let Err(msg) = self.lr_schedule.check() {
            return bad(msg);
        }
        let w = self.loss;
        if [w.photometric, w.ssim, w.smoothness, w.mask]
            .iter()
            .any(|x| !(x.is_finite() && *x >= 0.0))
        {
            return bad(format!("loss weights must be finite and ≥ 0, got {w:?}"));
        }
        if !(1..=DEFAULT_LOSS_SCALES).contains(&w.scales) {
            return bad(format!(
                "loss.scales must be 1 to {}, got {}",
                DEFAULT_LOSS_SCALES, w.scales
            ));
        }
        if self.model.depth.width_mult <= 0.0 || self.model.pose.width_mult <= 0.0 {
            return bad("width multipliers must be > 0".into());
        }
        let m = self.checkpoint_every_minutes;
        if !(m.is_finite() && m >= 0.0) {
            return bad(format!(
                "checkpoint_every_minutes must be finite and ≥ 0 (0 = off), got {m}"
            ));
        }
        if self.nan_patience == 0 {
            return bad("nan_patience must be ≥ 1".into());
        }
        if self.train_sequences.is_empty() {
            return bad("train_sequences is empty".into());
        }
        if self.validate_every > 0 && self.validation.window < 2 {
            return bad(format!(
                "validation.window must be ≥ 2, got {}",
                self.validation.window
            ));
        }
        Ok(())
    }

    /// The device recorded in `run_dir/config.json`, which `vo train --resume` opens unless
    /// `--device` overrides it: `cpu` for runs from before issue 23 (no `device` field) and for
    /// a folder without a config.json (whose resume then fails on its own terms).
    pub fn recorded_device(run_dir: &Path) -> Result<DeviceSpec> {
        let path = run_dir.join(crate::rundir::CONFIG_FILE);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(DeviceSpec::Cpu),
            Err(source) => return Err(ConfigError::Read { path, source }),
        };
        let parse = |msg: String| ConfigError::Parse {
            path: path.clone(),
            msg,
        };
        let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
        let v: serde_json::Value = serde_json::from_str(text).map_err(|e| parse(e.to_string()))?;
        match v.get("device") {
            None => Ok(DeviceSpec::Cpu),
            Some(d) => DeviceSpec::deserialize(d).map_err(|e| parse(format!("`device`: {e}"))),
        }
    }

    /// Pretty JSON (the run's `config.json`).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("TrainConfig serialises")
    }
}

/// What a number or boolean field wants when the patch gives another JSON kind (`null` is left
/// to serde: it is valid for optional fields), so the message names the field.
fn scalar_kind_mismatch(
    base: &serde_json::Value,
    patch: &serde_json::Value,
) -> Option<&'static str> {
    match (base, patch) {
        (_, serde_json::Value::Null) => None,
        (serde_json::Value::Number(_), p) if !p.is_number() => Some("a number"),
        (serde_json::Value::Bool(_), p) if !p.is_boolean() => Some("true or false"),
        _ => None,
    }
}

/// Merges `patch` into `base` recursively (objects merge, everything else replaces); a key that
/// `base` lacks is an error naming its path, so typos are caught.
fn merge_json(
    base: &mut serde_json::Value,
    patch: &serde_json::Value,
    path: &str,
) -> std::result::Result<(), String> {
    match (base, patch) {
        (serde_json::Value::Object(b), serde_json::Value::Object(p)) => {
            for (k, v) in p {
                let sub = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                match b.get_mut(k) {
                    // A tagged enum (`kind`) whose kind changes takes the patch whole: the old
                    // variant's fields mean nothing to the new one.
                    Some(slot)
                        if slot.is_object()
                            && v.is_object()
                            && v.get("kind").is_some_and(|k| Some(k) != slot.get("kind")) =>
                    {
                        *slot = v.clone()
                    }
                    Some(slot) if slot.is_object() && v.is_object() => merge_json(slot, v, &sub)?,
                    Some(slot) => {
                        if let Some(want) = scalar_kind_mismatch(slot, v) {
                            return Err(format!("`{sub}`: invalid type: {v}, expected {want}"));
                        }
                        *slot = v.clone()
                    }
                    None => {
                        let known: Vec<&str> = b.keys().map(|s| s.as_str()).collect();
                        return Err(format!(
                            "unknown field `{sub}` (known here: {})",
                            known.join(", ")
                        ));
                    }
                }
            }
            Ok(())
        }
        (b, p) => {
            *b = p.clone();
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_device_defaults_to_cpu_is_recorded_and_read_back() {
        // A run from before issue 23 has no `device`: it loads, as a CPU run.
        let fixture =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/run_tiny_v0");
        let old = std::fs::read_to_string(fixture.join("config.json")).unwrap();
        assert!(!old.contains("\"device\""));
        let cfg: TrainConfig = serde_json::from_str(&old).unwrap();
        assert_eq!(cfg.device, DeviceSpec::Cpu);
        assert_eq!(
            TrainConfig::recorded_device(&fixture).unwrap(),
            DeviceSpec::Cpu
        );
        // Every preset is a CPU run, and config.json names it.
        let tiny = TrainConfig::preset("tiny").unwrap();
        assert_eq!(tiny.device, DeviceSpec::Cpu);
        let v: serde_json::Value = serde_json::from_str(&tiny.to_json()).unwrap();
        assert_eq!(v["device"], "cpu");
        // A config file may name a GPU; a bad name is refused with what is expected.
        let c = TrainConfig::from_json_str(r#"{"device": "cuda:2"}"#, "tiny").unwrap();
        assert_eq!(c.device, DeviceSpec::Cuda(2));
        let e = TrainConfig::from_json_str(r#"{"device": "gpu"}"#, "tiny").unwrap_err();
        assert!(e.to_string().contains("unknown device 'gpu'"), "{e}");

        let tmp = tempfile::tempdir().unwrap();
        assert_eq!(
            TrainConfig::recorded_device(tmp.path()).unwrap(),
            DeviceSpec::Cpu
        );
        let cfg_file = tmp.path().join("config.json");
        std::fs::write(&cfg_file, c.to_json()).unwrap();
        assert_eq!(
            TrainConfig::recorded_device(tmp.path()).unwrap(),
            DeviceSpec::Cuda(2)
        );
        std::fs::write(&cfg_file, r#"{"device": "cuda:x"}"#).unwrap();
        let e = TrainConfig::recorded_device(tmp.path())
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            format!(
                "config file {}: `device`: device 'cuda:x': 'x' is not a GPU number (expected \
                 cuda:N, N = 0, 1, …)",
                cfg_file.display()
            )
        );
        std::fs::write(&cfg_file, "{").unwrap();
        let e = TrainConfig::recorded_device(tmp.path())
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with(&format!("config file {}: ", cfg_file.display())),
            "{e}"
        );
    }

    #[test]
    fn a_value_of_the_wrong_kind_names_its_field_and_the_file() {
        let path = Path::new("runs/a/config.json");
        let mut v: serde_json::Value =
            serde_json::from_str(&TrainConfig::preset("tiny").unwrap().to_json()).unwrap();
        let obj = v.as_object_mut().unwrap();
        let (key, leaf) = obj
            .iter()
            .find_map(|(k, x)| {
                x.as_object()?
                    .iter()
                    .find(|(_, y)| y.is_number())
                    .map(|(l, _)| (k.clone(), l.clone()))
            })
            .expect("a nested number field");
        let text = format!("{{\"{key}\": {{\"{leaf}\": \"abc\"}}}}");
        let e = TrainConfig::parse_json_at(&text, path, "tiny")
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            format!(
                "config file runs/a/config.json: `{key}.{leaf}`: invalid type: \"abc\", expected a number"
            )
        );
    }

    #[test]
    fn presets_are_valid_and_distinct() {
        for name in PRESETS {
            let c = TrainConfig::preset(name).unwrap();
            c.validate().unwrap();
            assert_eq!(c.preset, name);
            let back: TrainConfig = serde_json::from_str(&c.to_json()).unwrap();
            assert_eq!(back, c);
        }
        let p = TrainConfig::preset("paper").unwrap();
        assert_eq!(
            (p.loader.height, p.loader.width, p.loader.batch_size),
            (128, 416, 4)
        );
        assert_eq!((p.loader.num_frames, p.model.steps), (3, 2));
        assert_eq!(p.optimizer.lr, 2e-4);
        assert_eq!(p.loss.ssim, 0.85);
        assert_eq!(p.model.depth.disp_bias_init, 0.0);
        let tiny = TrainConfig::preset("tiny").unwrap();
        assert_eq!(tiny.model.depth.disp_bias_init, TINY_DISP_BIAS_INIT);
        assert!(tiny.to_json().contains("\"disp_bias_init\": -4.0"));
        assert_eq!((tiny.loss.scales, tiny.optimizer.lr), (2, 5e-4));
        assert_eq!(tiny.model.pose.width_mult, TINY_POSE_WIDTH);
        assert_eq!(tiny.model.warp_padding, TINY_WARP_PADDING);
        assert_eq!(tiny.model.depth.activation, TINY_DEPTH_ACTIVATION);
        assert_eq!(
            p.model.depth.activation,
            vo_models::layers::Activation::Relu
        );
        assert!(tiny.to_json().contains("\"warp_padding\": \"border\""));
        assert!(p.to_json().contains("\"warp_padding\": \"zeros\""));
        assert!(tiny.to_json().contains("\"scales\": 2"));
        let c =
            TrainConfig::from_json_str(r#"{"model": {"depth": {"disp_bias_init": -2}}}"#, "tiny")
                .unwrap();
        assert_eq!(c.model.depth.disp_bias_init, -2.0);
        assert_eq!(
            TrainConfig::preset("paper-resnet")
                .unwrap()
                .model
                .depth
                .arch,
            DepthArch::ResNet50
        );
        let five = TrainConfig::preset("paper-5frame").unwrap();
        assert_eq!((five.loader.num_frames, five.model.pose.num_frames), (5, 5));
        let err = TrainConfig::preset("huge").unwrap_err().to_string();
        assert!(
            err.contains("unknown preset 'huge'") && err.contains("paper-resnet"),
            "{err}"
        );
    }

    #[test]
    fn lr_schedules_move_the_rate_as_documented() {
        assert_eq!(LrSchedule::Constant.factor(999, 1000), 1.0);
        let cos = LrSchedule::Cosine {
            start: 0.5,
            final_factor: 0.1,
        };
        // Flat to the start, half-way down at 3/4 of the run, the final factor at the last step.
        assert_eq!(cos.factor(0, 101), 1.0);
        assert_eq!(cos.factor(50, 101), 1.0);
        assert!((cos.factor(75, 101) - 0.55).abs() < 1e-12);
        assert!((cos.factor(100, 101) - 0.1).abs() < 1e-12);
        let mut prev = 1.0;
        for k in 0..101 {
            let f = cos.factor(k, 101);
            assert!(f <= prev + 1e-15 && f >= 0.1 - 1e-12, "step {k}: {f}");
            prev = f;
        }
        let step = LrSchedule::Step {
            at: 0.8,
            factor: 0.1,
        };
        assert_eq!(step.factor(79, 100), 1.0);
        assert_eq!(step.factor(80, 100), 0.1);
        // A one-step run takes the schedule's final rate; steps past the end stay there.
        assert!((cos.factor(0, 1) - 0.1).abs() < 1e-12);
        assert!((cos.factor(500, 101) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn lr_schedules_parse_check_and_default_to_constant() {
        assert_eq!(LrSchedule::parse("constant"), Ok(LrSchedule::Constant));
        assert_eq!(
            LrSchedule::parse("cosine:0.5:0.05"),
            Ok(LrSchedule::Cosine {
                start: 0.5,
                final_factor: 0.05
            })
        );
        assert_eq!(
            LrSchedule::parse("step:0.8:0.1"),
            Ok(LrSchedule::Step {
                at: 0.8,
                factor: 0.1
            })
        );
        for (bad, want) in [
            ("linear", "expected constant"),
            ("cosine:0.5", "expected constant"),
            ("cosine:x:0.1", "start 'x' is not a number"),
            ("cosine:1.0:0.1", "0 ≤ start < 1"),
            ("step:0.5:0", "0 < factor ≤ 1"),
            ("step:0.5:NaN", "0 < factor ≤ 1"),
        ] {
            let err = LrSchedule::parse(bad).unwrap_err();
            assert!(err.contains(want), "{bad}: {err}");
        }
        let paper = TrainConfig::preset("paper").unwrap();
        assert_eq!(paper.lr_schedule, LrSchedule::Constant);
        assert!(paper.to_json().contains("\"kind\": \"constant\""));
        // A config.json written before the field existed still loads, at a constant rate.
        let mut v: serde_json::Value = serde_json::from_str(&paper.to_json()).unwrap();
        v.as_object_mut().unwrap().remove("lr_schedule");
        let old: TrainConfig = serde_json::from_value(v).unwrap();
        assert_eq!(old, paper);
        // A patch names the kind and its fields; a bad range is a validation error.
        let c = TrainConfig::from_json_str(
            r#"{"lr_schedule": {"kind": "cosine", "start": 0.25, "final_factor": 0.0}}"#,
            "tiny",
        )
        .unwrap();
        assert_eq!(c.lr_schedule.label(), "cosine(0.25→0)");
        c.validate().unwrap();
        let err = TrainConfig::from_json_str(
            r#"{"lr_schedule": {"kind": "step", "at": 2.0, "factor": 0.5}}"#,
            "tiny",
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("0 ≤ at < 1"), "{err}");
        // Back from a cosine to a constant rate: the cosine's fields do not linger.
        let mut base = serde_json::json!({"lr_schedule": {"kind": "cosine", "start": 0.5, "final_factor": 0.1}});
        merge_json(
            &mut base,
            &serde_json::json!({"lr_schedule": {"kind": "constant"}}),
            "",
        )
        .unwrap();
        assert_eq!(
            base,
            serde_json::json!({"lr_schedule": {"kind": "constant"}})
        );
        merge_json(
            &mut base,
            &serde_json::json!({"lr_schedule": {"kind": "constant"}}),
            "",
        )
        .unwrap();
        assert_eq!(
            base,
            serde_json::json!({"lr_schedule": {"kind": "constant"}})
        );
    }

    #[test]
    fn loss_scales_default_to_four_and_are_checked() {
        let paper = TrainConfig::preset("paper").unwrap();
        assert_eq!(paper.loss.scales, DEFAULT_LOSS_SCALES);
        // A config.json written before the field existed still loads, with the spec's 4 scales.
        let mut v: serde_json::Value = serde_json::from_str(&paper.to_json()).unwrap();
        v["loss"].as_object_mut().unwrap().remove("scales");
        let old: TrainConfig = serde_json::from_value(v).unwrap();
        assert_eq!(old, paper);
        for bad in [0, 5] {
            let err =
                TrainConfig::from_json_str(&format!(r#"{{"loss": {{"scales": {bad}}}}}"#), "paper")
                    .and_then(|c| c.validate().map(|_| c))
                    .unwrap_err()
                    .to_string();
            assert!(
                err.contains(&format!("loss.scales must be 1 to 4, got {bad}")),
                "{err}"
            );
        }
    }

    #[test]
    fn partial_file_merges_over_the_preset() {
        let c = TrainConfig::from_json_str(
            r#"{"preset": "tiny", "steps": 7, "loader": {"batch_size": 2}, "seed": 3}"#,
            "paper",
        )
        .unwrap();
        assert_eq!((c.steps, c.loader.batch_size, c.seed), (7, 2, 3));
        assert_eq!(c.loader.height, 32);
        let c = TrainConfig::from_json_str(r#"{"steps": 7}"#, "paper").unwrap();
        assert_eq!((c.preset.as_str(), c.loader.height), ("paper", 128));
    }

    #[test]
    fn bad_files_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.json");
        std::fs::write(
            &p,
            "{\n  \"steps\": 3,\n  \"loader\": {\"batch_size\": }\n}",
        )
        .unwrap();
        let err = TrainConfig::from_file(&p, "tiny").unwrap_err().to_string();
        assert!(err.contains("bad.json") && err.contains("line 3"), "{err}");
        std::fs::write(&p, r#"{"loader": {"batchsize": 2}}"#).unwrap();
        let err = TrainConfig::from_file(&p, "tiny").unwrap_err().to_string();
        assert!(err.contains("unknown field `loader.batchsize`"), "{err}");
        std::fs::write(&p, r#"{"steps": "many"}"#).unwrap();
        let err = TrainConfig::from_file(&p, "tiny").unwrap_err().to_string();
        assert!(
            err.contains("bad.json") && err.contains("invalid type"),
            "{err}"
        );
        std::fs::write(&p, r#"{"loader": {"num_frames": 5}}"#).unwrap();
        let err = TrainConfig::from_file(&p, "tiny").unwrap_err().to_string();
        assert!(err.contains("loader.num_frames = 5"), "{err}");
        std::fs::write(&p, r#"{"model": {"depth": {"arch": "resnet50"}}}"#).unwrap();
        let err = TrainConfig::from_file(&p, "tiny").unwrap_err().to_string();
        assert!(err.contains("only the ReLU activation"), "{err}");
        std::fs::write(&p, r#"{"model": {"depth": {"activation": "gelu"}}}"#).unwrap();
        let err = TrainConfig::from_file(&p, "tiny").unwrap_err().to_string();
        assert!(err.contains("bad.json") && err.contains("gelu"), "{err}");
        std::fs::write(&p, "[1]").unwrap();
        let err = TrainConfig::from_file(&p, "tiny").unwrap_err().to_string();
        assert!(err.contains("JSON object"), "{err}");
        let err = TrainConfig::from_file(&dir.path().join("none.json"), "tiny")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("cannot read config file") && err.contains("none.json"),
            "{err}"
        );
    }
}
