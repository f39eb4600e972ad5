//! Renders a PLY point cloud to a PNG from an elevated viewpoint behind the cloud (docs images
//! for issue 19), and can first fuse a synthetic world's GT depth along its GT poses into one.
//!
//! ```text
//! cargo run --release -p vo-eval --example render_cloud -- CLOUD.ply OUT.png
//! cargo run --release -p vo-eval --example render_cloud -- --synth-gt WORLD/odometry SEQ CLOUD.ply
//! ```

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{DefaultElement, Property};
use vo_data::image_io::{load_rgb, read_depth_png, save_rgb};
use vo_data::odometry::OdometrySequence;
use vo_data::RgbImage;
use vo_eval::pointcloud::{write_sequence_clouds, CloudFrame, CloudSettings, PointCloud};
use vo_geometry::Se3;

const WIDTH: usize = 800;
const HEIGHT: usize = 450;

fn read_cloud(path: &Path) -> Result<PointCloud, String> {
    let mut f = std::fs::File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let ply = Parser::<DefaultElement>::new()
        .read_ply(&mut f)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let mut cloud = PointCloud::default();
    for v in ply.payload.get("vertex").map(Vec::as_slice).unwrap_or(&[]) {
        let f = |k: &str| match v.get(k) {
            Some(Property::Float(x)) => *x,
            _ => f32::NAN,
        };
        let u = |k: &str| match v.get(k) {
            Some(Property::UChar(x)) => *x,
            _ => 255,
        };
        cloud.xyz.push([f("x"), f("y"), f("z")]);
        cloud.rgb.push([u("red"), u("green"), u("blue")]);
    }
    Ok(cloud)
}

fn percentile(mut v: Vec<f32>, q: f64) -> f64 {
    v.retain(|x| x.is_finite());
    v.sort_by(f32::total_cmp);
    v.get(((v.len().max(1) - 1) as f64 * q) as usize)
        .copied()
        .unwrap_or(0.0) as f64
}

/// Perspective render, z-buffered, each point a 2×2 splat; camera frames have y down.
fn render(cloud: &PointCloud) -> RgbImage {
    let axis = |i: usize, q: f64| percentile(cloud.xyz.iter().map(|p| p[i]).collect(), q);
    let (x_mid, z_lo, z_hi) = (axis(0, 0.5), axis(2, 0.02), axis(2, 0.98));
    let y_ground = axis(1, 0.9);
    let len = (z_hi - z_lo).max(1.0);
    let eye = Vector3::new(x_mid, y_ground - 0.45 * len, z_lo - 0.35 * len);
    let target = Vector3::new(x_mid, y_ground, z_lo + 0.45 * len);
    let f = (target - eye).normalize();
    let up = Vector3::new(0.0, -1.0, 0.0);
    let x = f.cross(&up).normalize();
    let y = f.cross(&x);
    let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), f.transpose()]);
    let focal = 0.9 * WIDTH as f64;
    let n = WIDTH * HEIGHT;
    let mut zbuf = vec![f64::INFINITY; n];
    let mut data = vec![0.08f32; 3 * n];
    for (p, c) in cloud.xyz.iter().zip(&cloud.rgb) {
        let q = r * (Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - eye);
        if q.z <= 0.1 || !q.z.is_finite() {
            continue;
        }
        let u = (focal * q.x / q.z + WIDTH as f64 / 2.0) as i64;
        let v = (focal * q.y / q.z + HEIGHT as f64 / 2.0) as i64;
        for (du, dv) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let (uu, vv) = (u + du, v + dv);
            if uu < 0 || vv < 0 || uu >= WIDTH as i64 || vv >= HEIGHT as i64 {
                continue;
            }
            let i = vv as usize * WIDTH + uu as usize;
            if q.z < zbuf[i] {
                zbuf[i] = q.z;
                for ch in 0..3 {
                    data[ch * n + i] = c[ch] as f32 / 255.0;
                }
            }
        }
    }
    RgbImage {
        width: WIDTH,
        height: HEIGHT,
        data,
    }
}

/// Fuses sequence `seq`'s GT depth (`depth_2/`) along its GT poses (moved to the colour camera).
fn synth_gt(root: &Path, seq: &str, out: &Path) -> Result<(), String> {
    let s = OdometrySequence::open(root, seq).map_err(|e| e.to_string())?;
    let k = s.intrinsics();
    let b = s.calib().p2[3] / k.fx;
    let c = Se3::new(Matrix3::identity(), Vector3::new(b, 0.0, 0.0));
    let poses = s.gt_poses().ok_or("the sequence has no GT poses")?;
    let t_world_cam: Vec<Se3> = poses
        .iter()
        .map(|t| c.compose(t).compose(&c.inverse()))
        .collect();
    let seq_dir = s
        .image_path(0)
        .parent()
        .and_then(Path::parent)
        .map(Path::to_path_buf);
    let seq_dir = seq_dir.ok_or("no sequence folder")?;
    let mut depths = Vec::new();
    let mut images = Vec::new();
    for i in 0..s.len() {
        let p = seq_dir.join(format!("depth_2/{i:06}.png"));
        depths.push(read_depth_png(&p).map_err(|e| e.to_string())?);
        images.push(load_rgb(&s.image_path(i)).map_err(|e| e.to_string())?);
    }
    let frames: Vec<CloudFrame> = (0..s.len())
        .map(|i| CloudFrame {
            name: format!("{i:06}"),
            depth: &depths[i],
            image: images[i].clone(),
            k,
        })
        .collect();
    let dir = std::env::temp_dir().join(format!("vo-render-cloud-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let settings = CloudSettings {
        source: format!("synthetic GT depth of sequence {seq} ({})", root.display()),
        scale: "metres (ground truth)".into(),
        voxel: 0.1,
        max_depth: 40.0,
    };
    let outputs = write_sequence_clouds(&dir, &frames, Some(t_world_cam.as_slice()), &settings)
        .map_err(|e| e.to_string())?;
    let fused: PathBuf = outputs.fused.ok_or("nothing fused")?;
    std::fs::copy(&fused, out).map_err(|e| format!("{}: {e}", out.display()))?;
    let _ = std::fs::remove_dir_all(&dir);
    println!("wrote {} ({} points)", out.display(), outputs.fused_points);
    Ok(())
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = match args.as_slice() {
        [flag, root, seq, out] if flag == "--synth-gt" => {
            synth_gt(Path::new(root), seq, Path::new(out))
        }
        [cloud, out] => read_cloud(Path::new(cloud)).and_then(|c| {
            save_rgb(Path::new(out), &render(&c)).map_err(|e| e.to_string())?;
            println!("wrote {} ({} points, {WIDTH}×{HEIGHT})", out, c.len());
            Ok(())
        }),
        _ => Err(
            "usage: render_cloud CLOUD.ply OUT.png | --synth-gt ODOMETRY_ROOT SEQ OUT.ply".into(),
        ),
    };
    if let Err(e) = result {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
