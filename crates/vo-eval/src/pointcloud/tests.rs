use super::*;
use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{DefaultElement, Encoding, Property};
use vo_data::image_io::{load_rgb, read_depth_png};
use vo_data::odometry::OdometrySequence;
use vo_data::synth::{generate, Preset};

/// Reads a PLY with the independent reader: comments, positions and colours.
fn read_back(path: &Path) -> (Vec<String>, PointCloud) {
    let mut f = std::fs::File::open(path).unwrap();
    let ply = Parser::<DefaultElement>::new().read_ply(&mut f).unwrap();
    assert_eq!(ply.header.encoding, Encoding::BinaryLittleEndian);
    let mut cloud = PointCloud::default();
    for v in ply
        .payload
        .get("vertex")
        .map(|v| v.as_slice())
        .unwrap_or(&[])
    {
        let f = |k: &str| match v.get(k) {
            Some(Property::Float(x)) => *x,
            other => panic!("{k}: {other:?}"),
        };
        let u = |k: &str| match v.get(k) {
            Some(Property::UChar(x)) => *x,
            other => panic!("{k}: {other:?}"),
        };
        cloud.xyz.push([f("x"), f("y"), f("z")]);
        cloud.rgb.push([u("red"), u("green"), u("blue")]);
    }
    (ply.header.comments, cloud)
}

fn flat_image(w: usize, h: usize, rgb: [f32; 3]) -> RgbImage {
    let mut data = Vec::with_capacity(3 * w * h);
    for c in rgb {
        data.extend(std::iter::repeat_n(c, w * h));
    }
    RgbImage {
        width: w,
        height: h,
        data,
    }
}

fn provenance(voxel: Option<f64>) -> CloudProvenance {
    CloudProvenance {
        source: "test".into(),
        frame: "camera".into(),
        scale: MODEL_UNITS.into(),
        voxel,
        max_depth: 5.0,
    }
}

#[test]
fn back_projection_inverts_the_pinhole_and_skips_invalid_depth() {
    let k = Intrinsics::new(10.0, 20.0, 2.0, 1.0);
    let mut depth = DepthMap {
        width: 5,
        height: 3,
        data: vec![4.0; 15],
    };
    depth.data[0] = 0.0;
    depth.data[1] = f32::NAN;
    depth.data[2] = 6.0; // beyond the cap
    depth.data[3] = -1.0;
    let img = flat_image(5, 3, [1.0, 0.5, 0.0]);
    let c = back_project(&depth, &img, &k, 5.0).unwrap();
    assert_eq!(c.len(), 11);
    // Pixel (x 2, y 1) is the principal point: on the optical axis.
    let i = c
        .xyz
        .iter()
        .position(|p| p[0] == 0.0 && p[1] == 0.0)
        .unwrap();
    assert_eq!(c.xyz[i][2], 4.0);
    assert_eq!(c.rgb[i], [255, 128, 0]);
    // Every point projects back to an integer pixel of the map.
    for p in &c.xyz {
        let u = 10.0 * p[0] / p[2] + 2.0;
        let v = 20.0 * p[1] / p[2] + 1.0;
        assert!((u - u.round()).abs() < 1e-5 && (v - v.round()).abs() < 1e-5);
    }
    let small = flat_image(4, 3, [0.0; 3]);
    let e = back_project(&depth, &small, &k, 5.0)
        .unwrap_err()
        .to_string();
    assert_eq!(e, "the colour image is 4×3 but the depth map is 5×3");
    let e = back_project(&depth, &img, &k, 0.0).unwrap_err().to_string();
    assert_eq!(e, "maximum depth 0 must be a positive number");
    assert_eq!(
        VoxelFuser::new(f64::NAN).unwrap_err().to_string(),
        "voxel size NaN must be a positive finite number"
    );
    assert!(check_voxel(-0.1).is_err() && check_max_depth(f64::INFINITY).is_ok());
}

#[test]
fn the_ply_reads_back_in_an_independent_reader() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = PointCloud {
        xyz: vec![[1.5, -2.0, 3.25], [0.0, 1e-3, 40.0]],
        rgb: vec![[1, 2, 3], [255, 0, 128]],
    };
    let path = dir.path().join("c.ply");
    write_ply(&path, &cloud, &provenance(Some(0.25))).unwrap();
    let (comments, back) = read_back(&path);
    assert_eq!(back, cloud);
    assert_eq!(comments, provenance(Some(0.25)).comments());
    assert!(comments[0].starts_with("vo 0."), "{comments:?}");
    assert!(comments
        .iter()
        .any(|c| c == "voxel size: 0.25 (mean of the points in each voxel)"));
    assert!(comments.iter().any(|c| c.starts_with("scale: model units")));
    // An empty cloud is still a valid file.
    write_ply(&path, &PointCloud::default(), &provenance(None)).unwrap();
    assert!(read_back(&path).1.is_empty());
    // A comment with a line break would end the header early: refused, the old file kept.
    let mut bad = provenance(None);
    bad.source = "a\nb".into();
    let e = write_ply(&path, &cloud, &bad).unwrap_err().to_string();
    assert!(e.contains("line break"), "{e}");
    assert!(read_back(&path).1.is_empty());
    let e = write_ply(
        &dir.path().join("no/such/dir.ply"),
        &cloud,
        &provenance(None),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("no/such/dir.ply"), "{e}");
}

#[test]
fn voxel_fusion_averages_each_cell_and_moves_points_by_the_pose() {
    let mut f = VoxelFuser::new(1.0).unwrap();
    let c = PointCloud {
        xyz: vec![[0.2, 0.2, 0.2], [0.4, 0.6, 0.8], [1.5, 0.5, 0.5]],
        rgb: vec![[0, 0, 0], [100, 200, 255], [7, 7, 7]],
    };
    f.add(&c, &Se3::identity());
    let shift = Se3::new(nalgebra::Matrix3::identity(), Vector3::new(10.0, 0.0, 0.0));
    f.add(&c, &shift);
    let out = f.finish();
    assert_eq!(out.len(), 4);
    assert_eq!(out.xyz[0], [0.3, 0.4, 0.5]);
    assert_eq!(out.rgb[0], [50, 100, 128]);
    assert_eq!(out.xyz[1], [1.5, 0.5, 0.5]);
    assert_eq!(out.xyz[2], [10.3, 0.4, 0.5]);
}

/// The tiny synthetic world, rendered once per test process.
fn tiny_world() -> &'static Path {
    static WORLD: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    WORLD.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("vo-eval-cloud-world-{}", std::process::id()));
        generate(&dir, &Preset::Tiny.config(0), false).expect("render the tiny world");
        dir.join("odometry")
    })
}

/// The GT depth, colours, intrinsics and colour-camera trajectory of sequence `seq`.
struct GtSequence {
    depths: Vec<DepthMap>,
    images: Vec<RgbImage>,
    k: Intrinsics,
    t_world_cam2: Vec<Se3>,
}

fn gt_sequence(seq: &str) -> GtSequence {
    let s = OdometrySequence::open(tiny_world(), seq).unwrap();
    let dir = s
        .image_path(0)
        .parent()
        .unwrap()
        .parent()
        .unwrap()
        .to_path_buf();
    let depths: Vec<DepthMap> = (0..s.len())
        .map(|i| read_depth_png(&dir.join(format!("depth_2/{i:06}.png"))).unwrap())
        .collect();
    let images = (0..s.len())
        .map(|i| load_rgb(&s.image_path(i)).unwrap())
        .collect();
    let k = s.intrinsics();
    // The poses are of cam0; the colour camera sits at X_cam2 = X_cam0 + b with b = P2[3] / fx
    // along x (P2 = K [I | b]), so T_{world←cam2_i} = C · T_{0←i} · C⁻¹ with C = (I, b).
    let b = s.calib().p2[3] / k.fx;
    let c = Se3::new(nalgebra::Matrix3::identity(), Vector3::new(b, 0.0, 0.0));
    let t_world_cam2 = s
        .gt_poses()
        .unwrap()
        .iter()
        .map(|t| c.compose(t).compose(&c.inverse()))
        .collect();
    GtSequence {
        depths,
        images,
        k,
        t_world_cam2,
    }
}

/// Median over the fused points of their distance, along the viewing ray of camera `j`, to the
/// surface that camera sees. Its GT depth is the exact ray-cast distance to the nearest surface;
/// between pixels it is interpolated as inverse depth, which is affine in the pixel coordinates on
/// a plane (the road, walls, facades, box faces), so the lookup adds no error there.
fn median_surface_distance(cloud: &PointCloud, gt: &GtSequence, j: usize) -> (f64, usize) {
    let t_cam_world = gt.t_world_cam2[j].inverse();
    let d = &gt.depths[j];
    let mut dist = Vec::new();
    for p in &cloud.xyz {
        let q = t_cam_world.transform_point(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        if q.z <= 0.1 {
            continue;
        }
        let u = gt.k.fx * q.x / q.z + gt.k.cx;
        let v = gt.k.fy * q.y / q.z + gt.k.cy;
        if u < 0.0 || v < 0.0 || u >= (d.width - 1) as f64 || v >= (d.height - 1) as f64 {
            continue;
        }
        let (x0, y0) = (u.floor() as usize, v.floor() as usize);
        let (a, b) = (u - x0 as f64, v - y0 as f64);
        let corners = [(y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)];
        let z: Vec<f64> = corners.iter().map(|&(y, x)| d.get(y, x) as f64).collect();
        if z.iter().any(|&z| z <= 0.0) {
            continue;
        }
        let w = [(1.0 - a) * (1.0 - b), a * (1.0 - b), (1.0 - a) * b, a * b];
        let disp: f64 = z.iter().zip(w).map(|(z, w)| w / z).sum();
        let seen = 1.0 / disp;
        // The point's distance along the ray to where camera j sees the surface.
        dist.push((q.norm() / q.z) * (q.z - seen).abs());
    }
    dist.sort_by(f64::total_cmp);
    (
        dist.get(dist.len() / 2).copied().unwrap_or(f64::INFINITY),
        dist.len(),
    )
}

#[test]
fn gt_depth_fused_along_gt_poses_lies_on_the_synthetic_worlds_surfaces() {
    let gt = gt_sequence("09");
    let n = gt.depths.len();
    let dir = tempfile::tempdir().unwrap();
    let frames: Vec<CloudFrame> = (0..n)
        .map(|i| CloudFrame {
            name: format!("{i:06}"),
            depth: &gt.depths[i],
            image: gt.images[i].clone(),
            k: gt.k,
        })
        .collect();
    let settings = CloudSettings {
        source: "synthetic GT depth".into(),
        scale: "metres (GT)".into(),
        voxel: 0.05,
        max_depth: 30.0,
    };
    let out = write_sequence_clouds(
        dir.path(),
        &frames,
        Some(gt.t_world_cam2.as_slice()),
        &settings,
    )
    .unwrap();
    assert_eq!(out.frames.len(), n);
    let (comments, fused) = read_back(out.fused.as_ref().unwrap());
    assert_eq!(fused.len(), out.fused_points);
    assert!(fused.len() > 1000, "{} fused points", fused.len());
    assert!(
        comments
            .iter()
            .any(|c| c.starts_with("frame: first camera")),
        "{comments:?}"
    );
    // Each point is checked against the surface seen by a camera other than most of those it
    // came from (the first, middle and last), so a wrong pose convention shows.
    let tol = 0.01;
    for j in [0, n / 2, n - 1] {
        let (med, count) = median_surface_distance(&fused, &gt, j);
        assert!(count > 500, "camera {j}: {count} points in view");
        eprintln!("camera {j}: median distance {med:.4} m over {count} points");
        assert!(
            med < tol,
            "camera {j}: median distance {med:.4} m ≥ {tol} m"
        );
    }
    // The control: fused with the inverted poses, the points miss the surfaces.
    let wrong: Vec<Se3> = gt.t_world_cam2.iter().map(Se3::inverse).collect();
    let mut f = VoxelFuser::new(0.05).unwrap();
    for (i, fr) in frames.iter().enumerate() {
        f.add(
            &back_project(fr.depth, &fr.image, &fr.k, 30.0).unwrap(),
            &wrong[i],
        );
    }
    let (med, _) = median_surface_distance(&f.finish(), &gt, n - 1);
    assert!(med > 5.0 * tol, "inverted poses: median {med:.4} m");
}
