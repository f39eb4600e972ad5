//! Weight names, shapes and seeded initial values of every preset's networks, against a manifest
//! written by the code before the one-house refactor (issue 22): checkpoints outlive refactors, so
//! a renamed or reshaped variable is a broken checkpoint. `VO_BLESS=1` rewrites the manifest.

use std::fmt::Write as _;
use std::path::PathBuf;

use candle_core::{DType, Device};
use vo_models::VoModel;
use vo_train::{TrainConfig, PRESETS};

fn manifest_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/weight_manifest.txt")
}

/// One line per variable: preset, name, shape, and the sum of its seed-0 values (f64, 9 digits).
fn manifest() -> String {
    let mut out = String::new();
    for preset in PRESETS {
        let cfg = TrainConfig::preset(preset).expect("preset");
        let (varmap, _model) =
            VoModel::new_seeded(&cfg.model, 0, DType::F32, &Device::Cpu).expect("model");
        let data = varmap.data().lock().expect("varmap");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        for name in names {
            let t = data[name].as_tensor();
            let sum = t
                .to_dtype(DType::F64)
                .and_then(|t| t.sum_all())
                .and_then(|s| s.to_scalar::<f64>())
                .expect("sum");
            writeln!(out, "{preset} {name} {:?} {sum:.9e}", t.dims()).unwrap();
        }
    }
    out
}

#[test]
fn every_preset_keeps_its_weight_names_shapes_and_init() {
    let got = manifest();
    let path = manifest_path();
    if std::env::var_os("VO_BLESS").is_some() {
        std::fs::write(&path, &got).expect("write manifest");
    }
    let want = std::fs::read_to_string(&path).expect("read manifest");
    let (got_lines, want_lines): (Vec<&str>, Vec<&str>) =
        (got.lines().collect(), want.lines().collect());
    for w in &want_lines {
        assert!(got_lines.contains(w), "variable changed or missing: {w}");
    }
    assert_eq!(got_lines.len(), want_lines.len(), "variables added");
}
