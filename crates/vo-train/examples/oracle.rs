//! Diagnostic: is the photometric objective lowest at the ground truth on a synthetic world?
//!
//! For targets of one sequence it warps the neighbours with (a) the GT depth and GT motion,
//! (b) perturbations of them, and (c) a trained model's depth and motion, and prints the mean
//! full-resolution photometric loss (λ_ph·L1 + λ_d·DSSIM, no mask) of each. If a trained model
//! scores below the ground truth the objective, not the optimiser, limits what it can learn.
//!
//! `cargo run --release -p vo-train --example oracle -- SYNTH_DIR SEQ HEIGHT WIDTH [RUN_DIR]`
//!
//! Every 7th target is used (`ORACLE_STRIDE=N` to change); `ORACLE_VERBOSE=1` prints each
//! target's GT and predicted motion (the model's translation divided by its fitted scale).

use candle_core::{DType, Device, Tensor};
use nalgebra::Vector3;
use std::path::{Path, PathBuf};
use vo_data::image_io::read_depth_png;
use vo_data::odometry::OdometrySequence;
use vo_eval::{image_tensor, load_model, LoadedModel};
use vo_geometry::Se3;
use vo_models::reestimation::{compositional_reestimation_with, ReestimationOptions};
use vo_train::losses::{masked_dssim, photometric_l1};

type Res<T> = Result<T, Box<dyn std::error::Error>>;

fn mat_tensor(t_tgt_to_src: &Se3, dev: &Device) -> Res<Tensor> {
    let m = t_tgt_to_src.to_matrix4();
    let v: Vec<f32> = (0..16).map(|i| m[(i / 4, i % 4)] as f32).collect();
    Ok(Tensor::from_vec(v, (1, 4, 4), dev)?)
}

fn rot(axis: Vector3<f64>, deg: f64) -> Se3 {
    let r = nalgebra::Rotation3::from_axis_angle(
        &nalgebra::Unit::new_normalize(axis),
        deg.to_radians(),
    );
    Se3::new(r.into_inner(), Vector3::zeros())
}

/// Loss of warping `sources` into `target` with depth `depth` [1,1,h,w] and `t_tgt_to_src`.
fn loss(target: &Tensor, sources: &[Tensor], depth: &Tensor, t: &[Se3], k: &Tensor) -> Res<f64> {
    let mut total = 0.0;
    for (src, m) in sources.iter().zip(t) {
        let out = vo_geometry::warp::inverse_warp(src, depth, &mat_tensor(m, src.device())?, k)?;
        let l1 = photometric_l1(target, &out.warped, &out.valid, None)?.to_scalar::<f32>()? as f64;
        let ds = masked_dssim(target, &out.warped, &out.valid, None)?.to_scalar::<f32>()? as f64;
        total += 0.15 * l1 + 0.85 * ds;
    }
    Ok(total)
}

/// The sequence's intrinsics at the network size `(h, w)`, as a [1, 3, 3] tensor
/// (`ORACLE_HALF_PIXEL=1`: the principal point as the area resize moves pixel centres).
fn intrinsics_tensor(seq: &OdometrySequence, (h, w): (usize, usize), dev: &Device) -> Res<Tensor> {
    let img0 = seq.load_image(0)?;
    let k_full = seq.intrinsics();
    let (sx, sy) = (w as f64 / img0.width as f64, h as f64 / img0.height as f64);
    let mut kk = k_full.scaled(sx, sy);
    if std::env::var("ORACLE_HALF_PIXEL").is_ok_and(|v| v == "1") {
        kk.cx = (k_full.cx + 0.5) * sx - 0.5;
        kk.cy = (k_full.cy + 0.5) * sy - 0.5;
    }
    eprintln!(
        "K at {w}x{h}: fx {:.3} fy {:.3} cx {:.3} cy {:.3}",
        kk.fx, kk.fy, kk.cx, kk.cy
    );
    Ok(kk.to_tensor(dev)?.unsqueeze(0)?.to_dtype(DType::F32)?)
}

/// One target with its two neighbours, its dense GT depth and the intrinsics.
struct Target<'a> {
    tgt: Tensor,
    srcs: [Tensor; 2],
    gt_depth: Tensor,
    dv: Vec<f32>,
    k: &'a Tensor,
}

/// Loads target `t`, its neighbours and its GT depth at `(h, w)` (nearest sample at each output
/// pixel's centre; sky, stored as 0, is far away).
fn load_target<'a>(
    seq: &OdometrySequence,
    depth_dir: &Path,
    t: usize,
    (h, w): (usize, usize),
    k: &'a Tensor,
) -> Res<Target<'a>> {
    let dev = k.device();
    let tgt = image_tensor(&seq.load_image(t)?, h, w, dev)?;
    let srcs = [
        image_tensor(&seq.load_image(t - 1)?, h, w, dev)?,
        image_tensor(&seq.load_image(t + 1)?, h, w, dev)?,
    ];
    let d = read_depth_png(&depth_dir.join(format!("{t:06}.png")))?;
    let mut dv = vec![0f32; h * w];
    for y in 0..h {
        for x in 0..w {
            let sy = (((y as f64 + 0.5) * d.height as f64 / h as f64) as usize).min(d.height - 1);
            let sx = (((x as f64 + 0.5) * d.width as f64 / w as f64) as usize).min(d.width - 1);
            let v = d.get(sy, sx);
            dv[y * w + x] = if v > 0.0 { v } else { 1.0e4 };
        }
    }
    let gt_depth = Tensor::from_vec(dv.clone(), (1, 1, h, w), dev)?;
    Ok(Target {
        tgt,
        srcs,
        gt_depth,
        dv,
        k,
    })
}

/// The colour camera's GT `T_{t→s}` for s = t−1, t+1 (`ORACLE_TILT=θ` tilts the translations
/// by θ rad in x and y, t += −θ·tz·(1, 1, 0): the direction bias a principal-point offset of
/// θ·fx pixels would teach a network).
fn gt_motion(gt: &[Se3], c02: &Se3, t: usize) -> Vec<Se3> {
    let c20 = c02.inverse();
    let mut t_gt: Vec<Se3> = [t - 1, t + 1]
        .iter()
        .map(|&s| *c02 * gt[s].inverse() * gt[t] * c20)
        .collect();
    if let Some(theta) = std::env::var("ORACLE_TILT")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
    {
        for m in t_gt.iter_mut() {
            let tz = m.translation.z;
            m.translation.x -= theta * tz;
            m.translation.y -= theta * tz;
        }
    }
    t_gt
}

/// Every motion of `t_gt` with its translation scaled by `f`.
fn scale_translation(t_gt: &[Se3], f: f64) -> Vec<Se3> {
    t_gt.iter()
        .map(|m| Se3::new(m.rotation, m.translation * f))
        .collect()
}

/// The eight GT-based variants of one target (GT depth and motion, perturbed).
fn gt_variants(sn: &Target<'_>, t_gt: &[Se3]) -> Res<[f64; 8]> {
    let pre = |r: Se3| -> Vec<Se3> { t_gt.iter().map(|m| r * *m).collect() };
    let ident = vec![Se3::identity(); 2];
    let l = |depth: &Tensor, t: &[Se3]| loss(&sn.tgt, &sn.srcs, depth, t, sn.k);
    Ok([
        l(&sn.gt_depth, t_gt)?,
        l(&sn.gt_depth, &ident)?,
        l(&sn.gt_depth, &scale_translation(t_gt, 0.8))?,
        l(&sn.gt_depth, &scale_translation(t_gt, 1.2))?,
        l(&sn.gt_depth, &pre(rot(Vector3::y(), 0.2)))?,
        l(&sn.gt_depth, &pre(rot(Vector3::x(), 0.2)))?,
        l(&sn.gt_depth.affine(0.8, 0.0)?, t_gt)?,
        l(&sn.gt_depth.ones_like()?.affine(15.0, 0.0)?, t_gt)?,
    ])
}

/// The four model variants of one target (final step, step 1, GT motion at the model's scale,
/// the model's motion at GT scale); adds the target's depth error to `depth_err`.
fn model_variants(
    m: &LoadedModel,
    sn: &Target<'_>,
    t_gt: &[Se3],
    t: usize,
    depth_err: &mut (f64, usize),
) -> Res<[f64; 4]> {
    let mut vals = [0.0; 4];
    let depth = m.model.depth.forward(&sn.tgt, false)?.depth(0)?;
    let out = compositional_reestimation_with(
        &m.model.pose,
        &sn.tgt,
        &sn.srcs,
        &depth,
        sn.k,
        2,
        ReestimationOptions::POSES_ONLY,
    )?;
    let mats = |step: usize| -> Res<Vec<Se3>> {
        out.t_tgt_to_src[step]
            .iter()
            .map(|x| {
                let v = x.to_dtype(DType::F64)?.to_vec3::<f64>()?;
                Ok(Se3::from_matrix4(&nalgebra::Matrix4::from_fn(|r, c| {
                    v[0][r][c]
                })))
            })
            .collect()
    };
    let last = mats(out.t_tgt_to_src.len() - 1)?;
    let first = mats(0)?;
    // Model depth scale relative to GT (median ratio over non-sky pixels).
    let md: Vec<f32> = depth.flatten_all()?.to_vec1()?;
    if std::env::var("ORACLE_VERBOSE").is_ok() {
        let disp: Vec<f64> = md.iter().map(|d| 1.0 / *d as f64).collect();
        let mean = disp.iter().sum::<f64>() / disp.len() as f64;
        let var = disp.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / disp.len() as f64;
        let (lo, hi) = disp
            .iter()
            .fold((f64::MAX, f64::MIN), |a, &x| (a.0.min(x), a.1.max(x)));
        println!(
            "t={t} disparity mean {mean:.4} cv {:.4} min {lo:.4} max {hi:.4}",
            var.sqrt() / mean
        );
    }
    let mut ratios: Vec<f64> = md
        .iter()
        .zip(&sn.dv)
        .filter(|(_, g)| **g < 1.0e3)
        .map(|(m, g)| *g as f64 / *m as f64)
        .collect();
    ratios.sort_by(|a, b| a.total_cmp(b));
    let s_d = *ratios
        .get(ratios.len() / 2)
        .ok_or("target has no GT depth")?;
    let mut abs_rel = 0.0;
    let mut cnt = 0;
    for (m, g) in md.iter().zip(&sn.dv) {
        if *g < 80.0 && *g > 1e-3 {
            abs_rel += ((*m as f64 * s_d) - *g as f64).abs() / *g as f64;
            cnt += 1;
        }
    }
    if cnt > 0 {
        depth_err.0 += abs_rel / cnt as f64;
        depth_err.1 += 1;
    }
    let gt_norm: f64 = t_gt.iter().map(|m| m.translation.norm()).sum();
    let md_norm: f64 = last.iter().map(|m| m.translation.norm()).sum();
    let s_t = if gt_norm > 1e-6 {
        md_norm / gt_norm
    } else {
        1.0
    };
    if std::env::var("ORACLE_VERBOSE").is_ok() {
        // s_d·s_t is 1 when the motion's scale matches the target depth's own scale.
        println!(
            "t={t} scales depth {s_d:.4} motion {s_t:.4} product {:.4}",
            s_d * s_t
        );
        for (g, m) in t_gt.iter().zip(&last) {
            let ga = nalgebra::Rotation3::from_matrix(&g.rotation).scaled_axis();
            let ma = nalgebra::Rotation3::from_matrix(&m.rotation).scaled_axis();
            let (gt_t, md_t) = (g.translation, m.translation / s_t);
            println!(
                "t={t} gt t=({:+.3},{:+.3},{:+.3}) r=({:+.4},{:+.4},{:+.4})  model t=({:+.3},{:+.3},{:+.3})x{:.2} r=({:+.4},{:+.4},{:+.4})",
                gt_t.x, gt_t.y, gt_t.z, ga[0], ga[1], ga[2],
                md_t.x, md_t.y, md_t.z, s_t, ma[0], ma[1], ma[2]
            );
        }
    }
    vals[0] = loss(&sn.tgt, &sn.srcs, &depth, &last, sn.k)?;
    vals[1] = loss(&sn.tgt, &sn.srcs, &depth, &first, sn.k)?;
    vals[2] = loss(
        &sn.tgt,
        &sn.srcs,
        &depth,
        &scale_translation(t_gt, s_t),
        sn.k,
    )?;
    let inv = if md_norm > 1e-9 {
        gt_norm / md_norm
    } else {
        1.0
    };
    let scaled: Vec<Se3> = last
        .iter()
        .map(|m| Se3::new(m.rotation, m.translation * inv))
        .collect();
    vals[3] = loss(&sn.tgt, &sn.srcs, &sn.gt_depth, &scaled, sn.k)?;
    Ok(vals)
}

fn main() -> Res<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 5 {
        return Err("usage: oracle SYNTH_DIR SEQ HEIGHT WIDTH [RUN_DIR]".into());
    }
    let root = PathBuf::from(&args[1]).join("odometry");
    let seq = OdometrySequence::open(&root, &args[2])?;
    let (h, w): (usize, usize) = (args[3].parse()?, args[4].parse()?);
    let dev = Device::Cpu;
    let model: Option<LoadedModel> = match args.get(5) {
        Some(p) => Some(load_model(Path::new(p), &dev)?),
        None => None,
    };
    let gt: Vec<Se3> = seq.gt_poses().ok_or("no GT poses")?;
    let p2 = seq.calib().projection(2).ok_or("no P2")?;
    // cam0 → cam2: x_cam2 = x_cam0 + P2[3]/fx.
    let c02 = Se3::new(
        nalgebra::Matrix3::identity(),
        Vector3::new(p2[3] / p2[0], 0.0, 0.0),
    );
    let k = intrinsics_tensor(&seq, (h, w), &dev)?;
    let depth_dir = root.join("sequences").join(&args[2]).join("depth_2");

    let variants = [
        "GT depth, GT motion",
        "GT depth, identity motion",
        "GT depth, translation x0.8",
        "GT depth, translation x1.2",
        "GT depth, yaw +0.2 deg",
        "GT depth, pitch +0.2 deg",
        "GT motion, depth x0.8",
        "GT motion, constant depth 15 m",
        "model depth, model motion (final step)",
        "model depth, model motion (step 1)",
        "model depth, GT motion at model scale",
        "GT depth, model motion at GT scale",
    ];
    let mut sums = vec![0.0f64; variants.len()];
    let mut counts = vec![0usize; variants.len()];
    let mut depth_err = (0.0f64, 0usize);
    let n = seq.len();
    if n < 3 || gt.len() != n {
        return Err(format!("sequence {} needs ≥ 3 frames with GT poses", args[2]).into());
    }
    for t in (1..n - 1).step_by(
        std::env::var("ORACLE_STRIDE")
            .ok()
            .and_then(|s| s.parse::<usize>().ok().filter(|&k| k > 0))
            .unwrap_or(7),
    ) {
        let sn = load_target(&seq, &depth_dir, t, (h, w), &k)?;
        let t_gt = gt_motion(&gt, &c02, t);
        let mut vals: Vec<Option<f64>> = gt_variants(&sn, &t_gt)?
            .into_iter()
            .map(Some)
            .chain([None; 4])
            .collect();
        if let Some(m) = &model {
            let mv = model_variants(m, &sn, &t_gt, t, &mut depth_err)?;
            for (v, x) in vals[8..].iter_mut().zip(mv) {
                *v = Some(x);
            }
        }
        for (i, v) in vals.iter().enumerate() {
            if let Some(v) = v {
                sums[i] += v;
                counts[i] += 1;
            }
        }
    }
    println!("sequence {} at {h}x{w}, {} targets", args[2], counts[0]);
    for (i, name) in variants.iter().enumerate() {
        if counts[i] > 0 {
            println!("  {:<42} {:.5}", name, sums[i] / counts[i] as f64);
        }
    }
    if depth_err.1 > 0 {
        println!(
            "  model depth abs_rel vs dense GT (median-scaled, <80 m): {:.4}",
            depth_err.0 / depth_err.1 as f64
        );
    }
    Ok(())
}
