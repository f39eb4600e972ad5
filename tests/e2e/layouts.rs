//! Training, inference and pose evaluation on the dataset layouts of issue 20, end to end: the
//! tiny synthetic world's sequences rearranged into SfMLearner's prepared layout (JPEG frames,
//! `cam.txt` as a 3×3 matrix, `train.txt` / `val.txt`, no GT) and into a folder of sequence
//! folders (PNG frames, one-line `fx fy cx cy`, a held-out sequence with `poses.txt`).

use std::path::Path;
use std::process::Output;

use crate::common::{json, run_vo, stderr, text, tiny_world};
use vo_data::calib::OdometryCalib;
use vo_geometry::Intrinsics;

fn ok(args: &[&str]) -> Output {
    let o = run_vo(args);
    assert!(o.status.success(), "vo {args:?} failed:\n{}", text(&o));
    o
}

fn fails(args: &[&str]) -> String {
    let o = run_vo(args);
    assert!(
        !o.status.success(),
        "vo {args:?} should fail:\n{}",
        text(&o)
    );
    stderr(&o)
}

/// Copies sequence `seq` of the world's odometry folder into `dir` (frames as PNG, or re-encoded
/// as JPEG) and returns its intrinsics.
fn copy_sequence(odo: &Path, seq: &str, dir: &Path, jpeg: bool) -> Intrinsics {
    std::fs::create_dir_all(dir).unwrap();
    let src = odo.join("sequences").join(seq);
    for e in std::fs::read_dir(src.join("image_2")).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap();
        if jpeg {
            let img = image::open(&p).unwrap().to_rgb8();
            let out = std::fs::File::create(dir.join(name).with_extension("jpg")).unwrap();
            image::codecs::jpeg::JpegEncoder::new_with_quality(out, 95)
                .encode_image(&img)
                .unwrap();
        } else {
            std::fs::copy(&p, dir.join(name)).unwrap();
        }
    }
    Intrinsics::from_projection(&OdometryCalib::read(&src.join("calib.txt")).unwrap().p2)
}

fn cam_matrix(k: &Intrinsics) -> String {
    format!("{:e} 0 {:e}\n0 {:e} {:e}\n0 0 1\n", k.fx, k.cx, k.fy, k.cy)
}

/// The one validation row of a run, as its columns.
fn validation_row(run: &Path) -> Vec<String> {
    let csv = std::fs::read_to_string(run.join("validation.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next().unwrap(),
        "step,sequence,windows,frames,method,ate_mean,ate_std,photometric"
    );
    lines.last().unwrap().split(',').map(String::from).collect()
}

#[test]
fn train_infer_and_eval_pose_on_sfmlearner_and_folder_layouts() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tiny_world(tmp.path());
    let odo = Path::new(&world).join("odometry");
    let s = |p: &Path| p.to_str().unwrap().to_string();

    // SfMLearner's layout: JPEG scenes, 3×3 cam.txt, lists, no GT poses.
    let sfm = tmp.path().join("sfm");
    for (seq, scene) in [("00", "s00_02"), ("01", "s01_02"), ("09", "s09_02")] {
        let k = copy_sequence(&odo, seq, &sfm.join(scene), true);
        std::fs::write(sfm.join(scene).join("cam.txt"), cam_matrix(&k)).unwrap();
    }
    std::fs::write(sfm.join("train.txt"), "s00_02\ns01_02\n").unwrap();
    std::fs::write(sfm.join("val.txt"), "s09_02\n").unwrap();
    let run_sfm = tmp.path().join("run_sfm");
    let train = |data: &Path, run: &Path| {
        ok(&[
            "train",
            "--data",
            &s(data),
            "--preset",
            "tiny",
            "--steps",
            "2",
            "--validate-every",
            "2",
            "--validation-windows",
            "4",
            "--out",
            &s(run),
            "--quiet",
        ])
    };
    let o = train(&sfm, &run_sfm);
    assert!(
        String::from_utf8_lossy(&o.stdout)
            .contains("validation photometric loss on held-out s09_02"),
        "{}",
        text(&o)
    );
    let cfg = json(&run_sfm.join("config.json"));
    assert_eq!(cfg["layout"], "sfmlearner");
    assert_eq!(
        cfg["train_sequences"],
        serde_json::json!(["s00_02", "s01_02"])
    );
    let row = validation_row(&run_sfm);
    assert_eq!(
        (row[1].as_str(), row[5].as_str()),
        ("s09_02", "NaN"),
        "{row:?}"
    );
    let photometric: f64 = row[7].parse().unwrap();
    assert!(photometric.is_finite() && photometric > 0.0, "{row:?}");

    // Without GT, eval-pose says what is missing; infer reads the scene's cam.txt.
    let e = fails(&[
        "eval-pose",
        "--checkpoint",
        &s(&run_sfm),
        "--data",
        &s(&sfm),
    ]);
    assert!(
        e.contains("scene s09_02 has no ground-truth poses") && e.contains("poses.txt"),
        "{e}"
    );
    let inf = tmp.path().join("inf");
    ok(&[
        "infer",
        "--images",
        &s(&sfm.join("s09_02")),
        "--checkpoint",
        &s(&run_sfm),
        "--out",
        &s(&inf),
    ]);
    let summary = json(&inf.join("infer.json"));
    assert!(summary["intrinsics_source"]
        .as_str()
        .unwrap()
        .ends_with("cam.txt"));
    assert_eq!(summary["images"].as_array().unwrap().len(), 14);
    assert!(summary["images"][0].as_str().unwrap().ends_with(".jpg"));

    // Sequence folders: PNG frames, one-line intrinsics, the held-out (last) one with poses.
    let folders = tmp.path().join("folders");
    let k = copy_sequence(&odo, "00", &folders.join("a_drive"), false);
    std::fs::write(
        folders.join("a_drive/cam.txt"),
        format!("{} {} {} {}\n", k.fx, k.fy, k.cx, k.cy),
    )
    .unwrap();
    let k = copy_sequence(&odo, "09", &folders.join("b_drive"), false);
    std::fs::write(folders.join("b_drive/intrinsics.txt"), cam_matrix(&k)).unwrap();
    std::fs::copy(odo.join("poses/09.txt"), folders.join("b_drive/poses.txt")).unwrap();
    let run_f = tmp.path().join("run_folders");
    train(&folders, &run_f);
    assert_eq!(json(&run_f.join("config.json"))["layout"], "folders");
    let row = validation_row(&run_f);
    assert_eq!(row[1], "b_drive");
    assert!(
        row[5].parse::<f64>().unwrap().is_finite(),
        "ATE with GT: {row:?}"
    );
    assert!(row[7].parse::<f64>().unwrap().is_finite(), "{row:?}");
    let ep = tmp.path().join("ep.json");
    ok(&[
        "eval-pose",
        "--checkpoint",
        &s(&run_f),
        "--data",
        &s(&folders),
        "--seq",
        "b_drive",
        "--json",
        &s(&ep),
    ]);
    assert!(json(&ep).is_object());
    let e = fails(&[
        "eval-pose",
        "--checkpoint",
        &s(&run_f),
        "--data",
        &s(&folders),
        "--seq",
        "zzz",
    ]);
    assert!(
        e.contains("unknown scene 'zzz'") && e.contains("b_drive, a_drive"),
        "{e}"
    );

    // A malformed cam.txt is named with its line; so is a listed scene that is not there.
    std::fs::write(sfm.join("s01_02/cam.txt"), "1 0 2\n0 one 3\n0 0 1\n").unwrap();
    let e = fails(&[
        "train",
        "--data",
        &s(&sfm),
        "--preset",
        "tiny",
        "--steps",
        "1",
        "--out",
        &s(&tmp.path().join("r3")),
        "--quiet",
    ]);
    assert!(
        e.contains("s01_02/cam.txt:2:") && e.contains("`one` is not a finite number"),
        "{e}"
    );
    std::fs::write(sfm.join("train.txt"), "s00_02\nnope\n").unwrap();
    let e = fails(&[
        "train",
        "--data",
        &s(&sfm),
        "--layout",
        "sfmlearner",
        "--preset",
        "tiny",
        "--steps",
        "1",
        "--out",
        &s(&tmp.path().join("r4")),
        "--quiet",
    ]);
    assert!(
        e.contains("train.txt:2:") && e.contains("`nope` not found"),
        "{e}"
    );
    let e = fails(&[
        "train",
        "--data",
        &s(&sfm),
        "--layout",
        "tum",
        "--steps",
        "1",
    ]);
    assert!(e.contains("expected kitti, sfmlearner or folders"), "{e}");
}
