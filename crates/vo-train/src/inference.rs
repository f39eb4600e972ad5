//! Tests that what the trainer writes, vo-eval loads and predicts with (docs/protocols.md §2, §7):
//! they need the `Trainer`, which sits above vo-eval, so they live here.

mod tests {
    use crate::checkpoint::{CHECKPOINT_DIR, MODEL_FILE};
    use crate::config::TrainConfig;
    use crate::trainer::Trainer;
    use candle_core::Device;
    use std::path::{Path, PathBuf};
    use vo_data::image_io::load_rgb;
    use vo_data::RgbImage;
    use vo_eval::*;
    use vo_geometry::intrinsics::Intrinsics;
    use vo_geometry::Se3;

    fn max_pose_diff(a: &[Se3], b: &[Se3]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| x.max_abs_diff(y))
            .fold(0.0, f64::max)
    }

    fn tiny_trainer() -> Trainer {
        let mut cfg = TrainConfig::preset("tiny").unwrap();
        cfg.loader.height = 16;
        cfg.loader.width = 32;
        Trainer::new(cfg, Device::Cpu).unwrap()
    }

    fn write_frames(dir: &Path, n: usize, w: usize, h: usize) -> Vec<PathBuf> {
        (0..n)
            .map(|i| {
                let mut data = Vec::with_capacity(3 * w * h);
                for c in 0..3 {
                    for y in 0..h {
                        for x in 0..w {
                            let v = 0.5
                                + 0.4
                                    * ((0.3 * (x + 2 * i) as f32 + c as f32).sin()
                                        * (0.2 * y as f32).cos());
                            data.push(v);
                        }
                    }
                }
                let p = dir.join(format!("{i:06}.png"));
                vo_data::image_io::save_rgb(
                    &p,
                    &RgbImage {
                        width: w,
                        height: h,
                        data,
                    },
                )
                .unwrap();
                p
            })
            .collect()
    }

    #[test]
    fn loads_run_dirs_and_files_and_runs_batched() {
        let dir = tempfile::tempdir().unwrap();
        let trainer = tiny_trainer();
        let run = dir.path().join("run");
        std::fs::create_dir_all(&run).unwrap();
        trainer.save_checkpoint(&run, 0).unwrap();
        let dev = Device::Cpu;
        let from_run = load_model(&run, &dev).unwrap();
        assert_eq!(from_run.step, Some(0));
        assert_eq!(from_run.input_size(), (16, 32));
        let file = run.join(CHECKPOINT_DIR).join(MODEL_FILE);
        let from_file = load_model(&file, &dev).unwrap();
        assert_eq!(from_file.weights, file);
        assert_eq!(latest_run(dir.path()).unwrap(), run);

        let frames = write_frames(dir.path(), 6, 40, 20);
        let k = Intrinsics::new(24.0, 24.0, 19.5, 9.5);
        let run_with = |batch| {
            let o = RunOptions {
                steps: 2,
                batch_size: batch,
                progress: false,
                pairs: PairSource::Nearest,
            };
            predict_sequence_poses(&from_run, &frames, &k, &o).unwrap()
        };
        let a = run_with(1);
        let b = run_with(3);
        assert_eq!(a.snippets.len(), 4);
        assert_eq!(a.snippets[0].target, 1);
        assert_eq!(a.snippets[0].t_tgt_to_src.len(), 2);
        assert_eq!(a.snippets[0].t_tgt_to_src[1].len(), 2);
        for (x, y) in a.snippets.iter().zip(&b.snippets) {
            for (sx, sy) in x.t_tgt_to_src.iter().zip(&y.t_tgt_to_src) {
                assert!(max_pose_diff(sx, sy) < 1e-5, "batching changed the poses");
            }
        }
        // Step 1 of a two-step run is what a one-step run predicts.
        let one = predict_sequence_poses(
            &from_file,
            &frames,
            &k,
            &RunOptions {
                steps: 1,
                batch_size: 2,
                progress: false,
                pairs: PairSource::Nearest,
            },
        )
        .unwrap();
        for (x, y) in a.snippets.iter().zip(&one.snippets) {
            assert!(max_pose_diff(&x.t_tgt_to_src[0], &y.t_tgt_to_src[0]) < 1e-5);
        }
        assert_eq!(a.trajectory(2).unwrap().len(), 6);

        let imgs: Vec<RgbImage> = frames[..2].iter().map(|p| load_rgb(p).unwrap()).collect();
        let d = predict_depth(&from_run, &imgs).unwrap();
        assert_eq!((d.len(), d[0].height, d[0].width), (2, 16, 32));
        let want = trainer
            .model()
            .depth
            .forward(&image_tensor(&imgs[1], 16, 32, &dev).unwrap(), false)
            .unwrap()
            .depth(0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let diff = want
            .iter()
            .zip(&d[1].data)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(diff < 1e-4, "loaded weights differ: {diff}");
        let files = predict_depth_files(
            &from_run,
            &frames[..3],
            &RunOptions {
                steps: 1,
                batch_size: 2,
                progress: false,
                pairs: PairSource::Nearest,
            },
        )
        .unwrap();
        assert_eq!(files.len(), 3);
        assert_eq!(files[1].data, d[1].data);
    }

    #[test]
    fn bad_checkpoints_and_inputs_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let dev = Device::Cpu;
        let e = load_model(&dir.path().join("nope"), &dev)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("nope") && e.contains("no such checkpoint"),
            "{e}"
        );
        let e = load_model(dir.path(), &dev).unwrap_err().to_string();
        assert!(e.contains("holds no checkpoint"), "{e}");
        let e = latest_run(dir.path()).unwrap_err().to_string();
        assert!(e.contains("no trained run found"), "{e}");
        let lone = dir.path().join("w.safetensors");
        std::fs::write(&lone, b"x").unwrap();
        let e = load_model(&lone, &dev).unwrap_err().to_string();
        assert!(e.contains("no model configuration found"), "{e}");
        let txt = dir.path().join("w.txt");
        std::fs::write(&txt, b"x").unwrap();
        let e = load_model(&txt, &dev).unwrap_err().to_string();
        assert!(e.contains("not a .safetensors"), "{e}");
        // Weights of another model size do not load.
        let trainer = tiny_trainer();
        let run = dir.path().join("run");
        std::fs::create_dir_all(&run).unwrap();
        trainer.save_checkpoint(&run, 0).unwrap();
        let mut cfg = trainer.config().clone();
        cfg.model.depth.width_mult = 0.25;
        std::fs::write(dir.path().join(CONFIG_FILE), cfg.to_json()).unwrap();
        std::fs::copy(
            run.join(CHECKPOINT_DIR).join(MODEL_FILE),
            dir.path().join("m.safetensors"),
        )
        .unwrap();
        let e = load_model(&dir.path().join("m.safetensors"), &dev)
            .unwrap_err()
            .to_string();
        assert!(e.contains("do not fit the configured model"), "{e}");

        let model = load_model(&run, &dev).unwrap();
        let frames = write_frames(dir.path(), 3, 40, 20);
        let odd = write_frames(
            &{
                let d = dir.path().join("odd");
                std::fs::create_dir_all(&d).unwrap();
                d
            },
            1,
            30,
            20,
        );
        let k = Intrinsics::new(24.0, 24.0, 19.5, 9.5);
        let o = RunOptions {
            steps: 1,
            batch_size: 4,
            progress: false,
            pairs: PairSource::Nearest,
        };
        let mixed = vec![frames[0].clone(), frames[1].clone(), odd[0].clone()];
        let e = predict_sequence_poses(&model, &mixed, &k, &o)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("odd") && e.contains("30×20 but the first frame is 40×20"),
            "{e}"
        );
        let e = predict_sequence_poses(&model, &frames[..2], &k, &o)
            .unwrap_err()
            .to_string();
        assert!(e.contains("needs at least 3"), "{e}");
        let e = check_input_size(8, 64).unwrap_err().to_string();
        assert!(e.contains("8×64") && e.contains("at least 16"), "{e}");
    }
}
