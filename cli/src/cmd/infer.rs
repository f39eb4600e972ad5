//! `vo infer`: depth maps, relative poses and the chained trajectory for a folder of the user's
//! own frames (docs/protocols.md §2, §7, §8). Frames of any size are resized to the network's input
//! with the intrinsics scaled to match.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Serialize;
use vo_data::calib::{CamToCam, OdometryCalib};
use vo_data::image_io::{image_size, save_rgb, write_depth_png};
use vo_data::{DepthMap, RgbImage};
use vo_eval::scale::{scale_positions, trajectory_factor, ScaleInputs};
use vo_eval::ScaleMode;
use vo_eval::{
    check_input_size, predict_depth_files, predict_sequence_poses, LoadedModel, RunOptions,
};
use vo_geometry::intrinsics::Intrinsics;
use vo_geometry::npy::write_npy_f32;
use vo_metrics::{resize_bilinear, write_kitti, write_tum};

use super::eval_model::{self, ModelSource};

/// Arguments of `vo infer`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Folder of consecutive frames (PNG), taken in file-name order.
    #[arg(long, value_name = "DIR")]
    pub images: PathBuf,
    /// Camera intrinsics at the images' size, in pixels [default: a KITTI-like field of view,
    /// fx = fy = 0.58·width, principal point at the centre].
    #[arg(long, value_name = "fx,fy,cx,cy", conflicts_with = "calib")]
    pub intrinsics: Option<String>,
    /// Calibration file: a KITTI odometry calib.txt (P2) or a raw calib_cam_to_cam.txt (P_rect_02).
    #[arg(long, value_name = "FILE")]
    pub calib: Option<PathBuf>,
    /// Output folder.
    #[arg(long, value_name = "DIR", default_value = "infer_out")]
    pub out: PathBuf,
    /// The model.
    #[command(flatten)]
    pub model: ModelSource,
    /// Network input height [default: the training height].
    #[arg(long, value_name = "H")]
    pub height: Option<usize>,
    /// Network input width [default: the training width].
    #[arg(long, value_name = "W")]
    pub width: Option<usize>,
    /// Scale of the depth maps and the trajectory: none (the network's units) or
    /// camera-height:H (metres, from the ground plane in the predicted depth with the camera H
    /// metres above it, e.g. camera-height:1.65 for KITTI's car); median and gt need ground
    /// truth, which infer does not have [default: none].
    #[arg(long, value_name = "MODE", default_value = "none", value_parser = ScaleMode::parse)]
    pub scale: ScaleMode,
    /// Frame rate for the TUM trajectory's stamps (frame k at k / FPS s) [default: the
    /// sequence's times.txt beside or above the frames, else the frame index].
    #[arg(long, value_name = "FPS")]
    pub fps: Option<f64>,
    /// Also write coloured point clouds (binary PLY) to OUT/ply/: one per frame in its camera's
    /// frame and fused.ply along the chained trajectory in the first camera's frame.
    #[arg(long)]
    pub ply: bool,
    /// Point-cloud settings.
    #[command(flatten)]
    pub ply_options: super::ply::PlyOptions,
}

/// The TUM stamps of the frames and where they came from (a video reader fills them with the
/// frames' decode times).
#[derive(Debug, Clone, PartialEq)]
pub struct FrameTimes {
    /// One time in seconds per frame.
    pub stamps: Vec<f64>,
    /// Where they came from, as infer.json names it.
    pub source: String,
}

/// The stamps of `n` frames in `dir`: `--fps`, else a times.txt in the folder or its parent (a
/// KITTI odometry sequence's `image_2/..`) with one line per frame, else the frame index.
pub fn frame_times(dir: &Path, n: usize, fps: Option<f64>) -> Result<FrameTimes> {
    if let Some(f) = fps {
        if !(f.is_finite() && f > 0.0) {
            bail!("--fps {f}: must be a positive number of frames per second");
        }
        return Ok(FrameTimes {
            stamps: (0..n).map(|k| k as f64 / f).collect(),
            source: format!("frame index / --fps {f}"),
        });
    }
    let candidates = [
        Some(dir.join("times.txt")),
        dir.parent().map(|p| p.join("times.txt")),
    ];
    if let Some(path) = candidates.into_iter().flatten().find(|p| p.is_file()) {
        let stamps = vo_data::odometry::read_times(&path)?;
        if stamps.len() != n {
            bail!(
                "{}: {} timestamps for {n} frames in {} (fix it, or pass --fps)",
                path.display(),
                stamps.len(),
                dir.display()
            );
        }
        return Ok(FrameTimes {
            stamps,
            source: path.display().to_string(),
        });
    }
    Ok(FrameTimes {
        stamps: (0..n).map(|k| k as f64).collect(),
        source: "frame index (no times.txt and no --fps)".to_string(),
    })
}

/// Multiplies every depth by `factor` (the `--scale` factor; 1 leaves them as they are).
fn scale_depths(depths: &mut [DepthMap], factor: f64) {
    if factor != 1.0 {
        for d in depths {
            d.data
                .iter_mut()
                .for_each(|v| *v = (*v as f64 * factor) as f32);
        }
    }
}

/// The `--scale` factor for the predicted depths (at the network's size, `k_net`).
fn infer_scale(mode: ScaleMode, depths: &[DepthMap], k_net: &Intrinsics) -> Result<(f64, String)> {
    let inputs = ScaleInputs {
        depths: Some(depths),
        k_depth: Some(*k_net),
        ..ScaleInputs::default()
    };
    Ok(trajectory_factor(mode, &[], &inputs, "vo infer")?)
}

/// Writes one depth map as a float32 `.npy` (h×w, the PNG's depth without its 1/256 steps).
fn write_depth_npy(path: &Path, depth: &DepthMap) -> Result<()> {
    write_npy_f32(path, &[depth.height, depth.width], &depth.data)
        .with_context(|| format!("writing {}", path.display()))
}

/// `infer.json`: what was run on what.
#[derive(Debug, Serialize)]
struct InferSummary {
    images: Vec<String>,
    image_size: [usize; 2],
    intrinsics: [f64; 4],
    intrinsics_source: String,
    network_input: [usize; 2],
    checkpoint: String,
    steps: Option<usize>,
    /// How consecutive pairs were chained (absent when no poses were written).
    pairs: Option<String>,
    depth_dir: String,
    disparity_dir: String,
    relative_poses: Option<String>,
    trajectory: Option<String>,
    /// The `--scale` mode, its factor and the units of depths and trajectory.
    scale_mode: ScaleMode,
    scale_factor: f64,
    scale_how: String,
    units: String,
    /// Float32 depth maps (.npy, h×w, in `units`).
    depth_npy_dir: String,
    /// The TUM trajectory and where its stamps came from.
    trajectory_tum: Option<String>,
    timestamps: String,
    /// The `--ply` folder, absent without `--ply`.
    #[serde(skip_serializing_if = "Option::is_none")]
    point_clouds: Option<super::ply::CloudSummary>,
}

/// Parses `fx,fy,cx,cy` (four finite numbers, positive focal lengths).
pub fn parse_intrinsics(text: &str) -> Result<Intrinsics> {
    let bad = |why: String| {
        anyhow::anyhow!("--intrinsics '{text}': {why} (expected fx,fy,cx,cy in pixels, e.g. 718.9,718.9,607.2,185.2)")
    };
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    if parts.len() != 4 {
        return Err(bad(format!("{} value(s), need 4", parts.len())));
    }
    let mut v = [0.0; 4];
    for (i, p) in parts.iter().enumerate() {
        v[i] = p
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| bad(format!("value {} ('{p}') is not a finite number", i + 1)))?;
    }
    if v[0] <= 0.0 || v[1] <= 0.0 {
        return Err(bad("focal lengths must be positive".into()));
    }
    Ok(Intrinsics::new(v[0], v[1], v[2], v[3]))
}

/// Intrinsics of the colour camera from a calibration file of either KITTI kind.
fn calib_intrinsics(path: &Path) -> Result<Intrinsics> {
    match OdometryCalib::read(path) {
        Ok(c) => Ok(Intrinsics::from_projection(&c.p2)),
        Err(odo) => match CamToCam::read(path) {
            Ok(c) => Ok(Intrinsics::from_projection(&c.cams[2].p_rect)),
            Err(raw) => bail!(
                "--calib {}: neither an odometry calib.txt ({odo}) nor a raw calib_cam_to_cam.txt ({raw})",
                path.display()
            ),
        },
    }
}

/// The PNG frames of `dir`, sorted by name.
fn list_frames(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir)
        .with_context(|| format!("--images {}: cannot read the folder", dir.display()))?;
    let mut pngs = Vec::new();
    let mut others = 0usize;
    for e in rd.flatten() {
        let p = e.path();
        if !p.is_file() {
            continue;
        }
        match p
            .extension()
            .and_then(|x| x.to_str())
            .map(|x| x.to_ascii_lowercase())
            .as_deref()
        {
            Some("png") => pngs.push(p),
            Some("jpg") | Some("jpeg") | Some("bmp") | Some("tif") | Some("tiff") => others += 1,
            _ => {}
        }
    }
    pngs.sort();
    if pngs.is_empty() {
        if others > 0 {
            bail!(
                "--images {}: {others} non-PNG image(s) but no PNG; vo reads PNG frames only \
                 (convert them, e.g. `mogrify -format png *.jpg`)",
                dir.display()
            );
        }
        bail!("--images {}: no .png frames found", dir.display());
    }
    Ok(pngs)
}

fn lerp(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// A magma-like colour for `t` in [0, 1] (dark = far, bright = near).
fn colormap(t: f32) -> [f32; 3] {
    const STOPS: [[f32; 3]; 5] = [
        [0.001, 0.000, 0.014],
        [0.316, 0.071, 0.485],
        [0.716, 0.215, 0.475],
        [0.987, 0.536, 0.382],
        [0.987, 0.991, 0.750],
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    } * 4.0;
    let i = (t.floor() as usize).min(3);
    lerp(STOPS[i], STOPS[i + 1], t - i as f32)
}

/// Disparity (1/depth) normalised by its 95th percentile and colour-mapped.
fn disparity_image(depth: &DepthMap) -> RgbImage {
    let disp: Vec<f32> = depth
        .data
        .iter()
        .map(|&d| {
            if d > 0.0 && d.is_finite() {
                1.0 / d
            } else {
                0.0
            }
        })
        .collect();
    let mut sorted = disp.clone();
    sorted.sort_by(f32::total_cmp);
    let p95 = sorted[((sorted.len() - 1) as f64 * 0.95) as usize].max(1e-12);
    let n = depth.width * depth.height;
    let mut data = vec![0.0f32; 3 * n];
    for (i, d) in disp.iter().enumerate() {
        let c = colormap(d / p95);
        for ch in 0..3 {
            data[ch * n + i] = c[ch];
        }
    }
    RgbImage {
        width: depth.width,
        height: depth.height,
        data,
    }
}

fn mkdir(p: &Path) -> Result<()> {
    std::fs::create_dir_all(p).with_context(|| format!("creating {}", p.display()))
}

/// The intrinsics at the frames' size and where they came from.
fn frame_intrinsics(args: &Args, iw: usize, ih: usize) -> Result<(Intrinsics, String)> {
    Ok(match (&args.intrinsics, &args.calib) {
        (Some(s), _) => (parse_intrinsics(s)?, "--intrinsics".to_string()),
        (None, Some(c)) => (calib_intrinsics(c)?, c.display().to_string()),
        (None, None) => {
            let f = 0.58 * iw as f64;
            eprintln!(
                "note: no --intrinsics or --calib; assuming a KITTI-like field of view \
                 (fx = fy = {f:.1}, principal point at the centre): poses are only as good as this guess"
            );
            (
                Intrinsics::new(f, f, (iw as f64 - 1.0) / 2.0, (ih as f64 - 1.0) / 2.0),
                "default (KITTI-like field of view)".to_string(),
            )
        }
    })
}

/// Loads the model and sets its input size to `--height`/`--width` (default: training's);
/// returns the model, its run options and the network input `(h, w)`.
fn load_at_size(args: &Args, (iw, ih): (usize, usize)) -> Result<(LoadedModel, RunOptions)> {
    let mut model = eval_model::load(&args.model)?;
    let opts = eval_model::run_options(&args.model, &model)?;
    let (h, w) = (
        args.height.unwrap_or(model.config.loader.height),
        args.width.unwrap_or(model.config.loader.width),
    );
    check_input_size(h, w).context("choose another --height/--width")?;
    if (h, w) != model.input_size() {
        eprintln!(
            "note: running at {h}×{w}; the model was trained at {}×{}",
            model.input_size().0,
            model.input_size().1
        );
    }
    model.config.loader.height = h;
    model.config.loader.width = w;
    let (ar_img, ar_net) = (iw as f64 / ih as f64, w as f64 / h as f64);
    if (ar_img / ar_net - 1.0).abs() > 0.25 {
        eprintln!(
            "note: frames are {iw}×{ih} (aspect {ar_img:.2}) but the network takes {w}×{h} \
             (aspect {ar_net:.2}): they are stretched, with the intrinsics scaled to match"
        );
    }
    Ok((model, opts))
}

/// Every frame must have the first frame's size.
fn check_frame_sizes(frames: &[PathBuf], (iw, ih): (usize, usize)) -> Result<()> {
    for p in &frames[1..] {
        let s = image_size(p)?;
        if s != (iw, ih) {
            bail!(
                "{}: {}×{} but the first frame is {iw}×{ih}; every frame must have one size",
                p.display(),
                s.0,
                s.1
            );
        }
    }
    Ok(())
}

/// Writes each frame's depth (16-bit PNG at the frame's size) and disparity image; returns the
/// frames' file names.
fn write_depths(
    frames: &[PathBuf],
    depths: &[DepthMap],
    (iw, ih): (usize, usize),
    (depth_dir, disp_dir, npy_dir): (&Path, &Path, &Path),
) -> Result<Vec<String>> {
    let mut names = Vec::with_capacity(frames.len());
    for (p, d) in frames.iter().zip(depths) {
        let stem = p
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let full = DepthMap {
            width: iw,
            height: ih,
            data: resize_bilinear(&d.data, d.height, d.width, ih, iw)?,
        };
        write_depth_png(&depth_dir.join(format!("{stem}.png")), &full)?;
        write_depth_npy(&npy_dir.join(format!("{stem}.npy")), &full)?;
        save_rgb(
            &disp_dir.join(format!("{stem}.png")),
            &disparity_image(&full),
        )?;
        names.push(
            p.file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
        );
    }
    Ok(names)
}

/// What [`write_poses`] wrote (all `None` when there are fewer frames than a snippet).
#[derive(Default)]
struct PosesWritten {
    /// The relative poses file.
    relative: Option<String>,
    /// The chained KITTI trajectory file.
    trajectory: Option<String>,
    /// The chained trajectory as written (scaled), for `--ply`'s fusion.
    t_world_cam: Option<Vec<vo_geometry::Se3>>,
}

/// Writes the relative poses and the chained trajectory (KITTI and TUM), scaled by `factor`.
fn write_poses(
    args: &Args,
    model: &LoadedModel,
    frames: &[PathBuf],
    (k_full, opts): (&Intrinsics, &RunOptions),
    (factor, times): (f64, &FrameTimes),
) -> Result<PosesWritten> {
    let n_model = model.num_frames();
    if frames.len() < n_model {
        eprintln!(
            "note: {} frame(s), fewer than the {n_model} a pose snippet needs: no poses written",
            frames.len()
        );
        return Ok(PosesWritten::default());
    }
    let poses = predict_sequence_poses(model, frames, k_full, opts)?;
    let rel = poses.relative_t_k_to_next(poses.steps)?;
    // Line k: frame k+1's camera in frame k's coordinates (the camera motion).
    let motion: Vec<_> = rel.iter().map(|t| t.inverse()).collect();
    let motion = scale_positions(&motion, factor);
    let traj = scale_positions(&poses.trajectory(poses.steps)?, factor);
    let rp = args.out.join("relative_poses.txt");
    let tp = args.out.join("trajectory.txt");
    write_kitti(&rp, &motion)?;
    write_kitti(&tp, &traj)?;
    let tum = args.out.join("trajectory.tum.txt");
    write_tum(&tum, &times.stamps, &traj)?;
    outln!("wrote {} (stamps: {})", tum.display(), times.source)?;
    outln!(
        "wrote {} (line k: frame k+1 in frame k) and {} (KITTI format, r = {} steps)",
        rp.display(),
        tp.display(),
        poses.steps
    )?;
    Ok(PosesWritten {
        relative: Some(rp.display().to_string()),
        trajectory: Some(tp.display().to_string()),
        t_world_cam: Some(traj),
    })
}

/// `--ply`: the clouds of `frames` (their depths already brought to `--scale`), fused along the
/// trajectory just written (when there is one, scaled by the same factor).
fn write_infer_clouds(
    args: &Args,
    model: &LoadedModel,
    frames: &[PathBuf],
    depths: &[DepthMap],
    (k_full, opts): (&Intrinsics, &RunOptions),
    (t_world_cam, mode, factor): (Option<&[vo_geometry::Se3]>, ScaleMode, f64),
) -> Result<Option<super::ply::CloudSummary>> {
    if !args.ply {
        return Ok(None);
    }
    let dir = args.out.join("ply");
    let job = super::ply::CloudJob {
        dir: &dir,
        frames,
        depths: Some(depths),
        depth_factor: 1.0,
        units: super::ply::units(mode, factor),
        k_full,
        t_world_cam,
        frames_source: args.images.display().to_string(),
    };
    let out = super::ply::write_clouds(&job, model, opts, &args.ply_options)?;
    Ok(Some(super::ply::CloudSummary::new(
        &dir,
        &out,
        &args.ply_options,
    )))
}

/// Runs `vo infer`.
pub fn run(args: Args) -> Result<()> {
    let mode = args
        .scale
        .require_no_gt("vo infer", "none or camera-height:H")?;
    if args.ply {
        args.ply_options.check()?;
    }
    let frames = list_frames(&args.images)?;
    let times = frame_times(&args.images, frames.len(), args.fps)?;
    let (iw, ih) = image_size(&frames[0])?;
    let (k_full, k_source) = frame_intrinsics(&args, iw, ih)?;
    let (model, opts) = load_at_size(&args, (iw, ih))?;
    let (h, w) = model.input_size();
    eprintln!(
        "{} frames of {iw}×{ih} from {}",
        frames.len(),
        args.images.display()
    );
    let depth_dir = args.out.join("depth");
    let disp_dir = args.out.join("disp");
    let npy_dir = args.out.join("depth_npy");
    let outputs = [
        "infer.json",
        "relative_poses.txt",
        "trajectory.txt",
        "trajectory.tum.txt",
    ]
    .map(|n| args.out.join(n));
    vo_geometry::io::refuse_overwriting_inputs(
        &[
            ("--out depth folder", Some(&depth_dir)),
            ("--out disparity folder", Some(&disp_dir)),
            ("--out summary", Some(&outputs[0])),
            ("--out relative poses", Some(&outputs[1])),
            ("--out trajectory", Some(&outputs[2])),
            ("--out TUM trajectory", Some(&outputs[3])),
            ("--out .npy depth folder", Some(&npy_dir)),
            (
                "--out point clouds",
                args.ply.then(|| args.out.join("ply")).as_deref(),
            ),
        ],
        &[
            ("image folder (--images)", Some(&args.images)),
            ("calibration (--calib)", args.calib.as_deref()),
            ("checkpoint weights", Some(&model.weights)),
        ],
    )?;
    mkdir(&depth_dir)?;
    mkdir(&disp_dir)?;
    mkdir(&npy_dir)?;
    check_frame_sizes(&frames, (iw, ih))?;
    let mut depths = predict_depth_files(&model, &frames, &opts)?;
    let k_net = k_full.scaled(w as f64 / iw as f64, h as f64 / ih as f64);
    let (factor, scale_how) = infer_scale(mode, &depths, &k_net)?;
    scale_depths(&mut depths, factor);
    let names = write_depths(
        &frames,
        &depths,
        (iw, ih),
        (&depth_dir, &disp_dir, &npy_dir),
    )?;
    outln!(
        "wrote {} depth maps (16-bit PNG, depth·256) to {}, float32 .npy to {} and disparity \
         images to {}; scale {mode} (factor {factor:.6}), {}",
        depths.len(),
        depth_dir.display(),
        npy_dir.display(),
        disp_dir.display(),
        mode.units()
    )?;
    let poses_out =
        write_poses(&args, &model, &frames, (&k_full, &opts), (factor, &times))?;
    let point_clouds = write_infer_clouds(
        &args,
        &model,
        &frames,
        &depths,
        (&k_full, &opts),
        (poses_out.t_world_cam.as_deref(), mode, factor),
    )?;
    let (rel_path, traj_path) = (poses_out.relative, poses_out.trajectory);
    let summary = InferSummary {
        images: names,
        image_size: [iw, ih],
        intrinsics: [k_full.fx, k_full.fy, k_full.cx, k_full.cy],
        intrinsics_source: k_source,
        network_input: [w, h],
        checkpoint: model.weights.display().to_string(),
        steps: traj_path.as_ref().map(|_| opts.steps),
        pairs: traj_path
            .as_ref()
            .map(|_| opts.pairs.describe().to_string()),
        depth_dir: depth_dir.display().to_string(),
        disparity_dir: disp_dir.display().to_string(),
        trajectory_tum: traj_path.as_ref().map(|_| outputs[3].display().to_string()),
        relative_poses: rel_path,
        trajectory: traj_path,
        scale_mode: mode,
        scale_factor: factor,
        scale_how,
        units: mode.units(),
        depth_npy_dir: npy_dir.display().to_string(),
        timestamps: times.source,
        point_clouds,
    };
    let sp = args.out.join("infer.json");
    let text = serde_json::to_string_pretty(&summary)? + "\n";
    vo_geometry::io::write_atomic(&sp, text.as_bytes())?;
    outln!("wrote {}", sp.display())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_parse_and_explain_errors() {
        let k = parse_intrinsics("100, 101.5,50,25").unwrap();
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (100.0, 101.5, 50.0, 25.0));
        for (bad, why) in [
            ("1,2,3", "3 value(s), need 4"),
            ("1,2,x,4", "value 3 ('x') is not a finite number"),
            ("1,2,3,inf", "value 4"),
            ("0,2,3,4", "focal lengths must be positive"),
        ] {
            let e = parse_intrinsics(bad).unwrap_err().to_string();
            assert!(e.contains(why) && e.contains("fx,fy,cx,cy"), "{bad}: {e}");
        }
    }

    #[test]
    fn colormap_spans_dark_to_bright() {
        let lo = colormap(0.0);
        let hi = colormap(1.0);
        assert!(lo.iter().sum::<f32>() < 0.1 && hi.iter().sum::<f32>() > 2.5);
        assert_eq!(colormap(f32::NAN), lo);
        let d = DepthMap {
            width: 20,
            height: 1,
            data: (1..=20).map(|v| v as f32).collect(),
        };
        let img = disparity_image(&d);
        let bright = |x: usize| (0..3).map(|c| img.get(c, 0, x)).sum::<f32>();
        // Near (depth 1) is brighter than far (depth 20), and brightness falls with depth.
        assert!(
            bright(0) > 2.5 && bright(19) < 0.5,
            "{} {}",
            bright(0),
            bright(19)
        );
        assert!((1..20).all(|x| bright(x) <= bright(x - 1) + 1e-6));
    }
}
