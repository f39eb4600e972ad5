//! Parity with PyTorch and the round trip, on the committed fixture
//! `tests/fixtures/sfmlearner_tiny` (written by `tools/sfmlearner_parity.py make-fixture`:
//! DispNetS and PoseExpNet at width 1/16 with seeded weights, a 64×208 snippet and the outputs
//! PyTorch computed for it).

use super::*;
use std::path::PathBuf;
use vo_geometry::npy::read_npy;

/// Largest |vo − PyTorch| allowed on any output (float32, different summation orders: the
/// measured worst is 3.8e-6, on disparities up to 10).
const PARITY_TOL: f32 = 1e-4;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/sfmlearner_tiny")
        .join(name)
}

fn npy_tensor(name: &str) -> Tensor {
    let a = read_npy(&fixture(name)).unwrap();
    Tensor::from_vec(a.data, a.shape.as_slice(), &Device::Cpu).unwrap()
}

fn import_to(out: &Path) -> ImportSummary {
    import_sfmlearner(&ImportOptions {
        disp: fixture(SFM_DISP_FILE),
        pose: fixture(SFM_POSE_FILE),
        out: out.to_path_buf(),
        height: 64,
        width: 208,
        steps: 1,
    })
    .unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn imported_networks_compute_what_pytorch_computed() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("imported");
    let s = import_to(&run);
    assert_eq!(s.model.depth.width_mult, 0.0625);
    assert_eq!((s.model.pose.num_frames, s.model.pose.mask), (3, true));
    assert_eq!((s.disp.epoch, s.disp.container), (Some(3), PthFormat::Zip));
    let model = load_model(&run, &Device::Cpu).unwrap();
    assert_eq!(model.input_size(), (64, 208));
    let target = npy_tensor("input_target.npy");
    let sources = npy_tensor("input_sources.npy");
    let sources: Vec<Tensor> = (0..2)
        .map(|i| {
            sources
                .get(0)
                .unwrap()
                .get(i)
                .unwrap()
                .unsqueeze(0)
                .unwrap()
        })
        .collect();
    let depth = model.model.depth.forward(&target, false).unwrap();
    let pose = model.model.pose.forward(&target, &sources, true).unwrap();
    let mut worst = 0f32;
    for s in 0..4 {
        let d = max_abs_diff(
            &depth.disparities[s],
            &npy_tensor(&format!("expected_disp{}.npy", s + 1)),
        );
        let masks = pose.masks.as_ref().unwrap();
        let m = max_abs_diff(
            &masks[s],
            &npy_tensor(&format!("expected_mask{}.npy", s + 1)),
        );
        worst = worst.max(d).max(m);
    }
    let p = max_abs_diff(&pose.pose_tgt_to_src, &npy_tensor("expected_pose.npy"));
    worst = worst.max(p);
    eprintln!("worst |vo - pytorch| = {worst:e}");
    assert!(worst < PARITY_TOL, "worst |vo - pytorch| = {worst}");
}

fn safetensors_of(run: &Path) -> HashMap<String, Tensor> {
    let m = load_model(run, &Device::Cpu).unwrap();
    candle_core::safetensors::load(&m.weights, &Device::Cpu).unwrap()
}

#[test]
fn import_export_import_gives_identical_tensors() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a");
    import_to(&a);
    let exported = dir.path().join("exported");
    let ex = export_sfmlearner(&a, &exported).unwrap();
    assert!(
        ex.notes.iter().any(|n| n.contains("reduced-width")),
        "{:?}",
        ex.notes
    );
    let b = dir.path().join("b");
    import_sfmlearner(&ImportOptions {
        disp: ex.disp.clone(),
        pose: ex.pose.clone(),
        out: b.clone(),
        height: 64,
        width: 208,
        steps: 1,
    })
    .unwrap();
    let (ta, tb) = (safetensors_of(&a), safetensors_of(&b));
    assert_eq!(ta.len(), tb.len());
    for (name, t) in &ta {
        let u = &tb[name];
        assert_eq!(t.dims(), u.dims(), "{name}");
        let (x, y) = (
            t.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            u.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        assert_eq!(x, y, "{name}");
    }
    // The export is byte-for-byte what the fixture's tensors give (same order, same values).
    let orig = read_pth(&fixture(SFM_POSE_FILE)).unwrap();
    let back = read_pth(&ex.pose).unwrap();
    assert_eq!(orig.tensors, back.tensors);
}

#[test]
fn the_legacy_format_reads_as_the_zip_format() {
    let zip = read_pth(&fixture(SFM_POSE_FILE)).unwrap();
    let legacy = read_pth(&fixture("exp_pose_legacy.pth.tar")).unwrap();
    assert_eq!(legacy.format, PthFormat::Legacy);
    assert_eq!(legacy.epoch, Some(3));
    assert_eq!(zip.tensors, legacy.tensors);
}

#[test]
fn hostile_truncated_and_mismatched_checkpoints_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let opts = |disp: PathBuf, pose: PathBuf, out: &str| ImportOptions {
        disp,
        pose,
        out: dir.path().join(out),
        height: 64,
        width: 208,
        steps: 1,
    };
    // torch.save of an object whose __reduce__ is os.system (posix.system on Linux).
    let hostile = fixture("hostile_os_system.pth.tar");
    let e = import_sfmlearner(&opts(hostile, fixture(SFM_POSE_FILE), "h")).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, EvalError::Checkpoint { .. }), "{msg}");
    assert!(
        msg.contains("hostile_os_system.pth.tar")
            && msg.contains("refusing pickle global `posix.system`")
            && msg.contains("data, not code"),
        "{msg}"
    );
    assert!(
        !dir.path().join("h").exists(),
        "nothing is written on error"
    );
    // Truncated: half the file.
    let bytes = std::fs::read(fixture(SFM_DISP_FILE)).unwrap();
    let cut = dir.path().join("cut.pth.tar");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = import_sfmlearner(&opts(cut, fixture(SFM_POSE_FILE), "c")).unwrap_err();
    assert!(e.to_string().contains("cut.pth.tar"), "{e}");
    // Missing, extra and misshapen tensors: every one named.
    let mut pose = read_pth(&fixture(SFM_POSE_FILE)).unwrap().tensors;
    pose.retain(|(n, _)| n != "pose_pred.bias" && n != "conv3.0.weight");
    pose.push((
        "conv8.0.weight".into(),
        vo_models::torch::TorchTensor {
            shape: vec![1],
            data: vec![0.0],
        },
    ));
    let bad = dir.path().join("bad_pose.pth.tar");
    std::fs::write(&bad, write_pth(&pose, 1).unwrap()).unwrap();
    let e = import_sfmlearner(&opts(fixture(SFM_DISP_FILE), bad, "m"))
        .unwrap_err()
        .to_string();
    for part in [
        "bad_pose.pth.tar",
        "missing 2: conv3.0.weight [4, 4, 3, 3], pose_pred.bias [12]",
        "unexpected 1: conv8.0.weight",
    ] {
        assert!(e.contains(part), "{part} not in {e}");
    }
    // An existing run is never overwritten.
    import_to(&dir.path().join("ok"));
    let e = import_sfmlearner(&opts(fixture(SFM_DISP_FILE), fixture(SFM_POSE_FILE), "ok"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("already holds a run"), "{e}");
}
