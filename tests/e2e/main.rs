//! End-to-end tests: run the `vo` binary on generated data and shared real files.
//! One module per area; each helper function lives in `common`.

mod bench;
mod common;
mod data_parallel;
mod defaults;
mod demo;
mod device;
mod eval_model;
mod eval_pose_files;
mod export_roundtrip;
mod fixture_run;
mod import;
mod layouts;
mod messages;
mod outputs;
mod ply;
mod report_html;
mod scale;
mod strips;
mod synth;
mod train;
mod train_signals;
mod video;
