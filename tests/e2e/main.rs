//! End-to-end tests: run the `vo` binary on generated data and shared real files.
//! One module per area; each helper function lives in `common`.

mod bench;
mod common;
mod defaults;
mod demo;
mod eval_model;
mod eval_pose_files;
mod export_roundtrip;
mod fixture_run;
mod messages;
mod import;
mod layouts;
mod outputs;
mod scale;
mod ply;
mod strips;
mod report_html;
mod synth;
mod train;
mod train_signals;
mod video;
