//! vo-metrics: trajectory I/O and the evaluation protocols of docs/protocols.md §7–8 — KITTI / TUM
//! trajectory files and their association, alignment (none, origin, scale, SE(3), Sim(3)), the
//! SfMLearner snippet ATE, full-trajectory ATE, evo-style RPE, KITTI devkit drift, the Eigen
//! depth metrics with OpenCV-style resizing, and the shared pose report (JSON + table). Poses
//! are `vo_geometry::Se3` throughout (`t_world_cam`).

pub mod align;
pub mod ate;
pub mod depth;
pub mod error;
pub mod kitti;
pub mod report;
pub mod rpe;
pub mod stats;
pub mod traj;

pub use align::{fit_alignment, umeyama, Alignment, Sim3};
pub use ate::{
    ate, snippet_ate, snippet_ate_window, window_positions, window_positions_from_pose_tgt_to_src,
    Ate, SnippetAte,
};
pub use depth::{
    depth_errors, garg_crop_bounds, resize_bilinear, DepthAccumulator, DepthErrors,
    DepthEvalOptions,
};
pub use error::{MetricsError, Result};
pub use kitti::{kitti_drift, kitti_drift_partial, KittiDrift};
pub use report::{evaluate, EvalOptions, PoseReport, ScaleNote};
pub use rpe::{rpe, Rpe, RpeUnit};
pub use stats::{median, summarize, Summary};
pub use traj::{
    associate, parse_trajectory, read_trajectory, write_kitti, write_trajectory, write_tum,
    Associated, FormatHint, FrameKeys, TrajFormat, Trajectory,
};
