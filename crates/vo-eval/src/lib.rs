//! vo-eval: running a trained model and scoring it (docs/protocols.md §2, §7), below vo-train and
//! the CLI: it reads run directories and checkpoints but needs no trainer state.
//!
//! - `checkpoint`: the on-disk checkpoint format (atomic folder swap, FNV-1a digests) — vo-train
//!   writes it, everything loads it.
//! - `model`: `load_model` for a run directory, checkpoint folder or `.safetensors` file,
//!   `latest_run` (any depth under the runs folder), `RunConfig` (the configuration fields
//!   inference needs), input tensors.
//! - `poses`: snippet prediction (`PosePredictor`, the one loop for a loaded checkpoint and for
//!   the trainer's in-memory model), pair chaining (`PairSource`), the snippet ATE, the
//!   constant-velocity baseline — §7.
//! - `depth`: depth prediction for images and image files — §2.
//! - `pointcloud`: back-projected, fused (voxel grid) coloured point clouds and their binary
//!   PLY files — §9.
//! - `report`: the model-mode report of `vo eval-pose` — §7.
//! - `scale`: the `--scale` modes and units, the camera-height scale from a ground plane fitted
//!   to predicted depth — §7 "Scale and units" (issue 20).
//! - `validation`: the trainer's periodic snippet ATE on a held-out sequence (native or chained
//!   3-frame windows) through the same predictor, and the typed `validation.csv` row — §7.
//! - `vis`: the validation image strip (one forward pass on a few held-out snippets: target,
//!   disparity with its scale bar, GT disparity on the synthetic world, final warps, masks,
//!   photometric error), its colour maps and panel layout — §9.
//! - `plot`: the figures (trajectories, training curves, KITTI drift, the ATE-coloured path)
//!   as PNG bytes or SVG text, for the CLI's files and the report page (issue 19).
//! - `html`: `vo report --html`, the self-contained run report page (issue 19).
//! - `summary`: the results table of `vo report` — its records (`vo report --json`), reading
//!   the pose and depth reports and run directories into them, the targets, the tables — §7.
//!
//! - `import`: `vo import --from sfmlearner-pytorch` (checkpoints → run directory) and
//!   `vo export-weights --to sfmlearner-pytorch` (run → checkpoints) — §4, issue 20.
//!
//! Every report type here (and vo-metrics' `PoseReport`) derives `Serialize + Deserialize`.

pub mod checkpoint;
pub mod depth;
pub mod error;
pub mod html;
pub mod import;
pub mod model;
pub mod plot;
pub mod pointcloud;
pub mod poses;
pub mod report;
pub mod scale;
pub mod summary;
pub mod validation;
pub mod vis;

/// The run directory's configuration file (written by `vo train`, read here).
pub const CONFIG_FILE: &str = "config.json";

pub use depth::{
    predict_depth, predict_depth_files, predict_depth_frames, score_depth, DepthReport, DepthScore,
};
pub use error::{EvalError, Result};
pub use model::{
    check_input_size, image_tensor, latest_run, load_model, LoadedModel, RunConfig, RunOptions,
};
pub use poses::{
    constant_velocity_baseline, predict_sequence_poses, predict_sequence_poses_from,
    predict_sequence_poses_with_depths, ConstantVelocity, PairSource, PosePredictor, SequencePoses,
    SnippetMethod, SnippetPoses,
};
pub use report::{evaluate_model_poses, BaselineReport, ModelPoseReport, StepAte};
pub use scale::{ScaleError, ScaleMode};
pub use validation::{
    parse_validation_csv, validate_windows, ValidationMethod, ValidationRow, ValidationRowError,
    ValidationWindows, VALIDATION_CSV_HEADER,
};
