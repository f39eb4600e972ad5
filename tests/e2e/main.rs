//! End-to-end tests: run the `vo` binary on generated data and shared real files.
//! One module per area; each helper function lives in `common`.

mod bench;
mod common;
mod defaults;
mod demo;
mod eval_model;
mod eval_pose_files;
mod fixture_run;
mod outputs;
mod report_html;
mod synth;
mod train;
mod train_signals;
