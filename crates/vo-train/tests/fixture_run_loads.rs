//! The run directory written by `vo train` before the one-house refactor (issue 22,
//! `tests/fixtures/run_tiny_v0/`) still fits today's networks exactly: the model built from its
//! `config.json` has every tensor of its `model.safetensors`, with the same shape and dtype, and
//! no variable the file lacks. A rename or reshape would strand every existing checkpoint.

use std::collections::BTreeMap;
use std::path::PathBuf;

use candle_core::{DType, Device};
use vo_models::VoModel;
use vo_train::TrainConfig;

fn run_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/run_tiny_v0")
}

#[test]
fn the_v0_tiny_run_loads_strictly_into_the_model_of_its_config() {
    let dir = run_dir();
    let cfg = TrainConfig::from_file(&dir.join("config.json"), "tiny").expect("config.json");
    let (mut varmap, _model) =
        VoModel::new_seeded(&cfg.model, 0, DType::F32, &Device::Cpu).expect("build the model");
    let weights = dir.join("checkpoint/model.safetensors");
    let file = candle_core::safetensors::load(&weights, &Device::Cpu).expect("model.safetensors");
    let file: BTreeMap<_, _> = file.into_iter().collect();

    let vars = varmap.data().lock().expect("varmap");
    let missing: Vec<&String> = vars.keys().filter(|n| !file.contains_key(*n)).collect();
    let unused: Vec<&String> = file.keys().filter(|n| !vars.contains_key(*n)).collect();
    assert!(
        missing.is_empty(),
        "variables the checkpoint lacks: {missing:?}"
    );
    assert!(
        unused.is_empty(),
        "checkpoint tensors no variable takes: {unused:?}"
    );
    for (name, t) in &file {
        let v = vars[name].as_tensor();
        assert_eq!(t.dims(), v.dims(), "shape of {name}");
        assert_eq!(t.dtype(), v.dtype(), "dtype of {name}");
    }
    drop(vars);

    // The values land where the names say: after loading, every variable equals its tensor.
    varmap.load(&weights).expect("VarMap::load");
    let vars = varmap.data().lock().expect("varmap");
    for (name, t) in &file {
        let diff = (vars[name].as_tensor() - t)
            .and_then(|d| d.abs())
            .and_then(|d| d.flatten_all())
            .and_then(|d| d.max(0))
            .and_then(|d| d.to_dtype(DType::F64))
            .and_then(|d| d.to_scalar::<f64>())
            .expect("compare");
        assert_eq!(diff, 0.0, "{name} after loading");
    }
    assert!(
        file.len() > 50,
        "only {} tensors in the checkpoint",
        file.len()
    );
}
