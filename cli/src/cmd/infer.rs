//! `vo infer`: depth maps, relative poses and the chained trajectory for a folder of the user's
//! own frames or a video (docs/protocols.md §2, §7, §8, §9; issue 20), with point clouds on
//! request (issue 19). Frames of any size are resized to the network's input with the intrinsics
//! scaled to match.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::Device;
use rayon::prelude::*;
use serde::Serialize;
use vo_data::calib::{CamToCam, OdometryCalib};
use vo_data::image_io::{image_size, save_rgb, write_depth_png, FrameSource};
use vo_data::video::{decode_resized, DecodedVideo, VideoOptions};
use vo_data::{DepthMap, RgbImage};
use vo_eval::scale::{scale_positions, trajectory_factor, ScaleInputs};
use vo_eval::ScaleMode;
use vo_eval::{
    check_input_size, predict_depth_frames, predict_sequence_poses_with_depths, LoadedModel,
    RunOptions,
};
use vo_geometry::intrinsics::Intrinsics;
use vo_geometry::npy::write_npy_f32;
use vo_metrics::{resize_bilinear, write_kitti, write_tum};

use super::eval_model::{self, ModelSource};

/// Arguments of `vo infer`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Folder of consecutive frames (PNG or JPEG), taken in file-name order; a `cam.txt` in it
    /// gives the intrinsics when neither --intrinsics nor --calib is given.
    #[arg(
        long,
        value_name = "DIR",
        required_unless_present = "video",
        conflicts_with = "video"
    )]
    pub images: Option<PathBuf>,
    /// A video file instead of --images, decoded through ffmpeg on the PATH; the frames' times
    /// become the trajectory's timestamps (trajectory_tum.txt, infer.json).
    #[arg(long, value_name = "FILE")]
    pub video: Option<PathBuf>,
    /// With --video: keep every K-th frame of the selected time range [default: 1].
    #[arg(long, value_name = "K")]
    pub stride: Option<usize>,
    /// With --video: seconds into the video of the first frame [default: 0].
    #[arg(long, value_name = "SECONDS")]
    pub start: Option<f64>,
    /// With --video: seconds of video to read from --start [default: to the end].
    #[arg(long, value_name = "SECONDS")]
    pub duration: Option<f64>,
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
    /// Where the networks ran (issue 23): `cpu`, `cuda:N (GPU name)`.
    device: String,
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
    /// The video the frames came from (absent for --images).
    #[serde(skip_serializing_if = "Option::is_none")]
    video: Option<VideoSummary>,
    /// Wall-clock seconds of each phase.
    timing: InferTiming,
}

/// Where `vo infer`'s time went (wall-clock seconds), so that a long video's throughput can be
/// read off and compared between builds and machines.
#[derive(Debug, Default, Serialize)]
struct InferTiming {
    /// Opening the frames (listing, or decoding the video) and loading the model.
    load_s: f64,
    /// The depth network over every frame.
    depth_s: f64,
    /// The pose network with re-estimation over every snippet, and the trajectory files.
    poses_s: f64,
    /// Writing the depth maps (16-bit PNG, .npy) and disparity images.
    write_s: f64,
    /// `--ply`'s point clouds (0 without it).
    clouds_s: f64,
    /// The whole command, up to writing `infer.json`.
    total_s: f64,
    /// Frames per second over the whole command.
    frames_per_s: f64,
}

impl InferTiming {
    /// The one-line summary printed at the end.
    fn line(&self, frames: usize) -> String {
        let clouds = if self.clouds_s > 0.0 {
            format!(", point clouds {:.2} s", self.clouds_s)
        } else {
            String::new()
        };
        format!(
            "time: {:.2} s for {frames} frames ({:.1} frames/s): loading {:.2} s, depth {:.2} s, \
             poses {:.2} s, writing {:.2} s{clouds}",
            self.total_s, self.frames_per_s, self.load_s, self.depth_s, self.poses_s, self.write_s
        )
    }
}

/// Seconds since `*mark`, which moves to now.
fn lap(mark: &mut std::time::Instant) -> f64 {
    let now = std::time::Instant::now();
    let s = now.duration_since(*mark).as_secs_f64();
    *mark = now;
    s
}

/// The video part of `infer.json`: which frames were read and when they were shown.
#[derive(Debug, Serialize)]
struct VideoSummary {
    file: String,
    /// How the frames were chosen (stride, start, duration).
    selection: String,
    /// Presentation time in seconds of each frame, in the order of `images` (also the stamps
    /// of the TUM trajectory).
    frame_times: Vec<f64>,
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

/// The PNG and JPEG frames of `dir`, sorted by name.
fn list_frames(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir)
        .with_context(|| format!("--images {}: cannot read the folder", dir.display()))?;
    let mut frames = Vec::new();
    let mut others = 0usize;
    for e in rd.flatten() {
        let p = e.path();
        if !p.is_file() {
            continue;
        }
        if vo_data::image_io::is_frame_file(&p) {
            frames.push(p);
        } else if p.extension().and_then(|x| x.to_str()).is_some_and(|x| {
            ["bmp", "tif", "tiff", "webp"].contains(&x.to_ascii_lowercase().as_str())
        }) {
            others += 1;
        }
    }
    frames.sort();
    if frames.is_empty() {
        if others > 0 {
            bail!(
                "--images {}: {others} image(s) but no PNG or JPEG; vo reads PNG and JPEG frames \
                 (convert them, e.g. `mogrify -format png *.tif`)",
                dir.display()
            );
        }
        bail!("--images {}: no .png or .jpg frames found", dir.display());
    }
    Ok(frames)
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
    // The 95th percentile is one order statistic: a selection, not a sort.
    let mut order = disp.clone();
    let at = ((order.len() - 1) as f64 * 0.95) as usize;
    let p95 = order
        .select_nth_unstable_by(at, f32::total_cmp)
        .1
        .max(1e-12);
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

/// The `cam.txt` (or `intrinsics.txt`) of an SfMLearner scene or sequence folder given as
/// --images (issue 20).
fn folder_intrinsics(args: &Args) -> Option<PathBuf> {
    vo_data::layout::folders::intrinsics_file(args.images.as_deref()?)
}

/// The intrinsics at the frames' size and where they came from.
fn frame_intrinsics(args: &Args, iw: usize, ih: usize) -> Result<(Intrinsics, String)> {
    Ok(match (&args.intrinsics, &args.calib) {
        (Some(s), _) => (parse_intrinsics(s)?, "--intrinsics".to_string()),
        (None, Some(c)) => (calib_intrinsics(c)?, c.display().to_string()),
        (None, None) => match folder_intrinsics(args) {
            Some(f) => (
                vo_data::layout::read_intrinsics_file(&f)?,
                f.display().to_string(),
            ),
            None => default_intrinsics(iw, ih),
        },
    })
}

/// A KITTI-like field of view (fx = fy = 0.58·width, principal point at the centre), with a
/// note that poses are only as good as this guess.
fn default_intrinsics(iw: usize, ih: usize) -> (Intrinsics, String) {
    let f = 0.58 * iw as f64;
    eprintln!(
        "note: no --intrinsics or --calib; assuming a KITTI-like field of view (fx = fy = \
         {f:.1}, principal point at the centre): poses are only as good as this guess"
    );
    (
        Intrinsics::new(f, f, (iw as f64 - 1.0) / 2.0, (ih as f64 - 1.0) / 2.0),
        "default (KITTI-like field of view)".to_string(),
    )
}

/// Loads the model and sets its input size to `--height`/`--width` (default: training's);
/// returns the model and its run options.
fn load_at_size(args: &Args, device: &Device) -> Result<(LoadedModel, RunOptions)> {
    let mut model = eval_model::load(&args.model, device)?;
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
    Ok((model, opts))
}

/// Says so when the frames are stretched noticeably to the network's aspect ratio.
fn aspect_note((iw, ih): (usize, usize), (h, w): (usize, usize)) {
    let (ar_img, ar_net) = (iw as f64 / ih as f64, w as f64 / h as f64);
    if (ar_img / ar_net - 1.0).abs() > 0.25 {
        eprintln!(
            "note: frames are {iw}×{ih} (aspect {ar_img:.2}) but the network takes {w}×{h} \
             (aspect {ar_net:.2}): they are stretched, with the intrinsics scaled to match"
        );
    }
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

/// Where the frames come from.
enum Frames {
    /// Image files (--images), decoded as the predictors need them.
    Files(Vec<PathBuf>),
    /// A decoded video (--video), its frames already at the network's input size.
    Video(DecodedVideo),
}

impl Frames {
    /// The names in `infer.json` (file names, or the depth files of a video's frames).
    fn names(&self) -> Vec<String> {
        match self {
            Frames::Files(p) => p
                .iter()
                .map(|p| {
                    p.file_name()
                        .map(|s| s.to_string_lossy().into_owned())
                        .unwrap_or_default()
                })
                .collect(),
            Frames::Video(v) => (0..v.frames.len()).map(|k| format!("{k:06}.png")).collect(),
        }
    }

    /// The output file stem of each frame.
    fn stems(&self) -> Vec<String> {
        match self {
            Frames::Files(p) => p
                .iter()
                .map(|p| {
                    p.file_stem()
                        .map(|s| s.to_string_lossy().into_owned())
                        .unwrap_or_default()
                })
                .collect(),
            Frames::Video(v) => (0..v.frames.len()).map(|k| format!("{k:06}")).collect(),
        }
    }

    /// The intrinsics at the size the predictors see the frames: `k_full` (at the frames' own
    /// size) for files, scaled to the network's input for a video's pre-resized frames.
    fn predictor_intrinsics(&self, k_full: &Intrinsics, model: &LoadedModel) -> Intrinsics {
        match self {
            Frames::Files(_) => *k_full,
            Frames::Video(v) => {
                let (h, w) = model.input_size();
                k_full.resized(
                    w as f64 / v.frame_size.0 as f64,
                    h as f64 / v.frame_size.1 as f64,
                    model.config.loader.principal_point,
                )
            }
        }
    }
}

/// The video's frame selection from the flags.
fn video_options(args: &Args) -> VideoOptions {
    VideoOptions {
        stride: args.stride.unwrap_or(1),
        start: args.start.unwrap_or(0.0),
        duration: args.duration,
        ..VideoOptions::default()
    }
}

/// Reads the frames (listing a folder, or decoding the video at the network's input size) and
/// loads the model; returns the frames, their own size, the model and its run options.
fn open_frames(
    args: &Args,
    device: &Device,
) -> Result<(Frames, (usize, usize), LoadedModel, RunOptions)> {
    if let Some(video) = &args.video {
        let vopts = video_options(args);
        vopts.validate()?;
        let (model, opts) = load_at_size(args, device)?;
        let decoded = decode_resized(video, &vopts, model.input_size(), true)?;
        let size = decoded.frame_size;
        eprintln!(
            "{} frames of {}×{} from {} ({})",
            decoded.frames.len(),
            size.0,
            size.1,
            video.display(),
            describe_selection(&vopts)
        );
        return Ok((Frames::Video(decoded), size, model, opts));
    }
    let dir = args
        .images
        .as_ref()
        .context("give --images DIR or --video FILE")?;
    let paths = list_frames(dir)?;
    let size = image_size(&paths[0])?;
    let (model, opts) = load_at_size(args, device)?;
    eprintln!(
        "{} frames of {}×{} from {}",
        paths.len(),
        size.0,
        size.1,
        dir.display()
    );
    Ok((Frames::Files(paths), size, model, opts))
}

/// The frame selection in words, for the console and `infer.json`.
fn describe_selection(v: &VideoOptions) -> String {
    let every = match v.stride {
        1 => "every frame".to_string(),
        k => format!("1 frame in {k}"),
    };
    let span = match v.duration {
        Some(d) => format!("{d} s from {} s", v.start),
        None => format!("from {} s to the end", v.start),
    };
    format!("{every}, {span}; times from ffmpeg's presentation timestamps")
}

/// Writes each frame's depth (16-bit PNG and float32 `.npy` at the frame's size) and disparity
/// image.
fn write_depths(
    stems: &[String],
    depths: &[DepthMap],
    (iw, ih): (usize, usize),
    (depth_dir, disp_dir, npy_dir): (&Path, &Path, &Path),
) -> Result<()> {
    // Frame by frame on every core: each frame's files are independent, and encoding and
    // syncing them one at a time left a core idle for seconds on a long sequence.
    stems
        .par_iter()
        .zip(depths)
        .try_for_each(|(stem, d)| -> Result<()> {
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
            Ok(())
        })
}

/// What [`write_poses`] wrote (all `None` when there are fewer frames than a snippet).
#[derive(Default)]
struct PosesWritten {
    /// The relative poses file.
    relative: Option<String>,
    /// The chained KITTI trajectory file.
    trajectory: Option<String>,
    /// The chained TUM trajectory file.
    trajectory_tum: Option<String>,
    /// The chained trajectory as written (scaled), for `--ply`'s fusion.
    t_world_cam: Option<Vec<vo_geometry::Se3>>,
}

/// Writes the relative poses and the chained trajectory (KITTI, and TUM stamped with `times`),
/// positions scaled by `factor`; `k` are the intrinsics at the frames' size. `depths` are every
/// frame's network-size depths as predicted (before `--scale`): the re-estimation warps with
/// them instead of running the depth network again on each snippet's target (issue 24).
fn write_poses<F: FrameSource + ?Sized>(
    args: &Args,
    model: &LoadedModel,
    (frames, depths): (&F, &[DepthMap]),
    (k, opts): (&Intrinsics, &RunOptions),
    (factor, times): (f64, &FrameTimes),
) -> Result<PosesWritten> {
    let n_model = model.num_frames();
    if frames.frame_count() < n_model {
        eprintln!(
            "note: {} frame(s), fewer than the {n_model} a pose snippet needs: no poses written",
            frames.frame_count()
        );
        return Ok(PosesWritten::default());
    }
    let poses = predict_sequence_poses_with_depths(model, frames, k, opts, depths)?;
    let rel = poses.relative_t_k_to_next(poses.steps)?;
    // Line k: frame k+1's camera in frame k's coordinates (the camera motion).
    let motion: Vec<_> = rel.iter().map(|t| t.inverse()).collect();
    let motion = scale_positions(&motion, factor);
    let traj = scale_positions(&poses.trajectory(poses.steps)?, factor);
    let rp = args.out.join("relative_poses.txt");
    let tp = args.out.join("trajectory.txt");
    let tum = args.out.join("trajectory.tum.txt");
    write_kitti(&rp, &motion)?;
    write_kitti(&tp, &traj)?;
    write_tum(&tum, &times.stamps, &traj)?;
    outln!(
        "wrote {} (line k: frame k+1 in frame k) and {} (KITTI format, r = {} steps)",
        rp.display(),
        tp.display(),
        poses.steps
    )?;
    outln!("wrote {} (stamps: {})", tum.display(), times.source)?;
    Ok(PosesWritten {
        relative: Some(rp.display().to_string()),
        trajectory: Some(tp.display().to_string()),
        trajectory_tum: Some(tum.display().to_string()),
        t_world_cam: Some(traj),
    })
}

/// `--ply`: the clouds of `frames` (their depths already brought to `--scale`), fused along the
/// trajectory just written (when there is one, scaled by the same factor); `k` are the
/// intrinsics at the frames' size.
fn write_infer_clouds(
    args: &Args,
    model: &LoadedModel,
    (frames, stems): (&dyn FrameSource, &[String]),
    depths: &[DepthMap],
    (k, opts): (&Intrinsics, &RunOptions),
    (t_world_cam, mode, factor): (Option<&[vo_geometry::Se3]>, ScaleMode, f64),
) -> Result<Option<super::ply::CloudSummary>> {
    if !args.ply {
        return Ok(None);
    }
    let dir = args.out.join("ply");
    let source = match (&args.images, &args.video) {
        (Some(p), _) | (None, Some(p)) => p.display().to_string(),
        (None, None) => String::new(),
    };
    let job = super::ply::CloudJob {
        dir: &dir,
        frames,
        stems,
        depths: Some(depths),
        depth_factor: 1.0,
        units: super::ply::units(mode, factor),
        k_full: k,
        t_world_cam,
        frames_source: source,
    };
    let out = super::ply::write_clouds(&job, model, opts, &args.ply_options)?;
    Ok(Some(super::ply::CloudSummary::new(
        &dir,
        &out,
        &args.ply_options,
    )))
}

/// The frames' TUM stamps: a video's own frame times, else the folder's (`file_times`).
fn stamps_of(frames: &Frames, file_times: Option<FrameTimes>) -> Result<FrameTimes> {
    match (frames, file_times) {
        (Frames::Video(v), _) => Ok(FrameTimes {
            stamps: v.times.clone(),
            source: "the video's frame times (ffmpeg's presentation timestamps)".to_string(),
        }),
        (Frames::Files(_), Some(t)) => Ok(t),
        (Frames::Files(_), None) => bail!("give --images DIR or --video FILE"),
    }
}

/// The flags that need no model, checked before loading it (a typo costs nothing); returns the
/// TUM stamps of an image folder (a video's come with its frames).
fn check_flags(args: &Args) -> Result<Option<FrameTimes>> {
    if args.video.is_none()
        && (args.stride.is_some() || args.start.is_some() || args.duration.is_some())
    {
        bail!(
            "--stride, --start and --duration select frames of a --video; --images takes every \
             frame"
        );
    }
    if args.ply {
        args.ply_options.check()?;
    }
    if let Some(s) = &args.intrinsics {
        parse_intrinsics(s)?;
    }
    if let Some(f) = args.fps {
        if args.video.is_some() {
            bail!("--fps stamps the frames of --images; a --video has its own frame times");
        }
        if !(f.is_finite() && f > 0.0) {
            bail!("--fps {f}: must be a positive number of frames per second");
        }
    }
    match (&args.images, &args.video) {
        (Some(dir), None) => Ok(Some(frame_times(dir, list_frames(dir)?.len(), args.fps)?)),
        _ => Ok(None),
    }
}

/// Runs `vo infer`.
pub fn run(args: Args) -> Result<()> {
    let start = std::time::Instant::now();
    let mut mark = start;
    let mut timing = InferTiming::default();
    let device = eval_model::open_device(args.model.device)?;
    let mode = args
        .scale
        .require_no_gt("vo infer", "none or camera-height:H")?;
    let file_times = check_flags(&args)?;
    let (frames, (iw, ih), model, opts) = open_frames(&args, &device)?;
    let times = stamps_of(&frames, file_times)?;
    let (h, w) = model.input_size();
    aspect_note((iw, ih), (h, w));
    let (k_full, k_source) = frame_intrinsics(&args, iw, ih)?;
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
            ("image folder (--images)", args.images.as_deref()),
            ("video (--video)", args.video.as_deref()),
            ("calibration (--calib)", args.calib.as_deref()),
            ("checkpoint weights", Some(&model.weights)),
        ],
    )?;
    mkdir(&depth_dir)?;
    mkdir(&disp_dir)?;
    mkdir(&npy_dir)?;
    if let Frames::Files(paths) = &frames {
        check_frame_sizes(paths, (iw, ih))?;
    }
    let source: &dyn FrameSource = match &frames {
        Frames::Files(p) => p,
        Frames::Video(v) => &v.frames,
    };
    timing.load_s = lap(&mut mark);
    let mut depths = predict_depth_frames(&model, source, &opts)?;
    timing.depth_s = lap(&mut mark);
    let k_net = k_full.scaled(w as f64 / iw as f64, h as f64 / ih as f64);
    let (factor, scale_how) = infer_scale(mode, &depths, &k_net)?;
    // Poses first: they warp with the depths as the network predicted them (unscaled).
    let k_pred = frames.predictor_intrinsics(&k_full, &model);
    let poses = write_poses(
        &args,
        &model,
        (source, &depths),
        (&k_pred, &opts),
        (factor, &times),
    )?;
    timing.poses_s = lap(&mut mark);
    scale_depths(&mut depths, factor);
    let stems = frames.stems();
    write_depths(&stems, &depths, (iw, ih), (&depth_dir, &disp_dir, &npy_dir))?;
    timing.write_s = lap(&mut mark);
    outln!(
        "wrote {} depth maps (16-bit PNG, depth·256) to {}, float32 .npy to {} and disparity \
         images to {}; scale {mode} (factor {factor:.6}), {}",
        depths.len(),
        depth_dir.display(),
        npy_dir.display(),
        disp_dir.display(),
        mode.units()
    )?;
    let point_clouds = write_infer_clouds(
        &args,
        &model,
        (source, &stems),
        &depths,
        (&k_pred, &opts),
        (poses.t_world_cam.as_deref(), mode, factor),
    )?;
    timing.clouds_s = lap(&mut mark);
    let total_s = start.elapsed().as_secs_f64();
    let has_poses = poses.trajectory.is_some();
    let video = match (&frames, &args.video) {
        (Frames::Video(v), Some(path)) => Some(VideoSummary {
            file: path.display().to_string(),
            selection: describe_selection(&video_options(&args)),
            frame_times: v.times.clone(),
        }),
        _ => None,
    };
    let summary = InferSummary {
        images: frames.names(),
        image_size: [iw, ih],
        intrinsics: [k_full.fx, k_full.fy, k_full.cx, k_full.cy],
        intrinsics_source: k_source,
        network_input: [w, h],
        checkpoint: model.weights.display().to_string(),
        device: vo_kernels::device::describe(&model.device),
        steps: has_poses.then_some(opts.steps),
        pairs: has_poses.then(|| opts.pairs.describe().to_string()),
        depth_dir: depth_dir.display().to_string(),
        disparity_dir: disp_dir.display().to_string(),
        relative_poses: poses.relative,
        trajectory: poses.trajectory,
        scale_mode: mode,
        scale_factor: factor,
        scale_how,
        units: mode.units(),
        depth_npy_dir: npy_dir.display().to_string(),
        trajectory_tum: poses.trajectory_tum,
        timestamps: times.source,
        point_clouds,
        video,
        timing: InferTiming {
            total_s,
            frames_per_s: depths.len() as f64 / total_s.max(1e-9),
            ..timing
        },
    };
    let sp = args.out.join("infer.json");
    let text = serde_json::to_string_pretty(&summary)? + "\n";
    vo_geometry::io::write_atomic(&sp, text.as_bytes())?;
    outln!("wrote {}", sp.display())?;
    outln!("{}", summary.timing.line(depths.len()))?;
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
    fn disparity_is_normalised_by_its_95th_percentile() {
        // Disparities 1/100 … 1/1 in a shuffled order: the 95th percentile (order statistic
        // ⌊0.95·99⌋ = 94 of the sorted disparities) is the disparity of depth 6.
        let mut depths: Vec<f32> = (1..=100).map(|v| v as f32).collect();
        depths.reverse();
        depths.swap(3, 70);
        depths.swap(10, 99);
        let d = DepthMap {
            width: 100,
            height: 1,
            data: depths.clone(),
        };
        let img = disparity_image(&d);
        let colour = |x: usize| [0, 1, 2].map(|c| img.get(c, 0, x));
        let top = colormap(1.0);
        for (x, &depth) in depths.iter().enumerate() {
            if depth <= 6.0 {
                assert_eq!(colour(x), top, "depth {depth} is at or past the percentile");
            } else {
                let want = colormap((1.0 / depth) / (1.0 / 6.0));
                assert_eq!(colour(x), want, "depth {depth}");
                assert_ne!(colour(x), top, "depth {depth}");
            }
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
