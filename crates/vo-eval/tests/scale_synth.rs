//! The camera-height scale on the synthetic world (issue 20): its camera rides 1.65 m above the
//! road (± 2 cm of bumps), so ground-truth depth multiplied by an unknown factor must come back
//! to metres within 2 % — at the images' size and at a network's smaller input size.

use vo_data::image_io::read_depth_png;
use vo_data::odometry::OdometrySequence;
use vo_data::synth::{generate, Preset};
use vo_data::DepthMap;
use vo_eval::scale::{camera_height_scale, sequence_camera_height_scale};

/// Nearest-neighbour downsampling (bilinear would blend sky zeros into the depths).
fn nearest(d: &DepthMap, h: usize, w: usize) -> DepthMap {
    let data = (0..h * w)
        .map(|i| {
            let (r, c) = (i / w, i % w);
            let (sr, sc) = (r * d.height / h, c * d.width / w);
            d.data[sr * d.width + sc]
        })
        .collect();
    DepthMap {
        width: w,
        height: h,
        data,
    }
}

#[test]
fn camera_height_recovers_the_synthetic_worlds_scale() {
    let dir = tempfile::tempdir().unwrap();
    generate(dir.path(), &Preset::Tiny.config(1), false).unwrap();
    let root = dir.path().join("odometry");
    let unknown = 0.37f32;
    let mut worst: f64 = 0.0;
    for name in ["09", "10"] {
        let seq = OdometrySequence::open(&root, name).unwrap();
        let k = seq.intrinsics();
        let depths: Vec<DepthMap> = (0..seq.len())
            .map(|i| {
                let p = root.join(format!("sequences/{name}/depth_2/{i:06}.png"));
                let mut d = read_depth_png(&p).unwrap();
                d.data.iter_mut().for_each(|v| *v *= unknown);
                d
            })
            .collect();
        for (i, d) in depths.iter().enumerate() {
            let (s, fit) = camera_height_scale(d, &k, 1.65, &format!("{name}/{i}")).unwrap();
            let err = (s * unknown as f64 - 1.0).abs();
            worst = worst.max(err);
            assert!(
                err < 0.02,
                "{name} frame {i}: scale error {:.3} % ({} of {} inliers)",
                100.0 * err,
                fit.inliers,
                fit.points
            );
        }
        let (s, used) = sequence_camera_height_scale(&depths, &k, 1.65).unwrap();
        let err = (s * unknown as f64 - 1.0).abs();
        println!(
            "sequence {name}: {used} frames, median scale error {:.3} %",
            100.0 * err
        );
        assert_eq!(used, depths.len());
        assert!(err < 0.02, "{err}");
        // At a network's input size (32×104), with the intrinsics scaled to match.
        let (h, w) = (32, 104);
        let k_small = k.scaled(
            w as f64 / depths[0].width as f64,
            h as f64 / depths[0].height as f64,
        );
        let small: Vec<DepthMap> = depths.iter().map(|d| nearest(d, h, w)).collect();
        let (s, _) = sequence_camera_height_scale(&small, &k_small, 1.65).unwrap();
        let err_small = (s * unknown as f64 - 1.0).abs();
        println!(
            "sequence {name} at {h}×{w}: scale error {:.3} %",
            100.0 * err_small
        );
        assert!(err_small < 0.02, "{err_small}");
    }
    println!("worst per-frame scale error {:.3} %", 100.0 * worst);
}
