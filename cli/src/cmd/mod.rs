//! One module per subcommand: each has `Args` (clap) and `run(Args) -> anyhow::Result<()>`.

pub mod bench;
pub mod eval_depth;
pub mod eval_model;
pub mod eval_pose;
pub mod export_trajectory;
pub mod export_weights;
pub mod import;
pub mod infer;
pub mod launch;
pub mod ply;
pub mod report;
pub mod synth;
pub mod train;
