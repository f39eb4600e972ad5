//! Diagnostic: which DispNet layers of a trained run have dead ReLU channels?
//!
//! Runs the run's depth network on every 20th frame of one sequence and prints, per layer,
//! the output channels that were zero on every pixel of every frame, and the disparity's
//! coefficient of variation (a flat map has CV near 0), then the same for the pose encoder.
//!
//! `cargo run --release -p vo-train --example relu_health -- SYNTH_DIR SEQ RUN_DIR`

use candle_core::{Device, Tensor};
use std::path::{Path, PathBuf};
use vo_data::odometry::OdometrySequence;
use vo_eval::{image_tensor, load_model};
use vo_models::DepthNet;

type Res<T> = Result<T, Box<dyn std::error::Error>>;

fn main() -> Res<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 4 {
        return Err("usage: relu_health SYNTH_DIR SEQ RUN_DIR".into());
    }
    let seq = OdometrySequence::open(&PathBuf::from(&args[1]).join("odometry"), &args[2])?;
    let dev = Device::Cpu;
    let loaded = load_model(Path::new(&args[3]), &dev)?;
    let (h, w) = (loaded.config.loader.height, loaded.config.loader.width);
    let frames: Vec<Tensor> = (0..seq.len())
        .step_by(20)
        .map(|i| image_tensor(&seq.load_image(i)?, h, w, &dev).map_err(|e| e.into()))
        .collect::<Res<_>>()?;
    let batch = Tensor::cat(&frames, 0)?;
    let DepthNet::DispNet(net) = &loaded.model.depth else {
        return Err("only DispNet runs are inspected".into());
    };
    for l in net.relu_activity(&batch)? {
        println!("{:>8} {:>2}/{:<3} dead", l.layer, l.dead, l.channels);
    }
    let disp = net.forward(&batch)?.disparities[0].flatten_all()?;
    let v: Vec<f32> = disp.to_vec1()?;
    let mean = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / v.len() as f64;
    println!(
        "disparity mean {mean:.4}, CV {:.4} over {} frames",
        var.sqrt() / mean,
        frames.len()
    );
    // The pose encoder on 3-frame snippets centred on the same frames.
    let load = |i: usize| image_tensor(&seq.load_image(i)?, h, w, &dev);
    let centres: Vec<usize> = (1..seq.len() - 1).step_by(20).collect();
    let mut snip = [Vec::new(), Vec::new(), Vec::new()];
    for &c in &centres {
        for (k, part) in snip.iter_mut().enumerate() {
            part.push(load(c + k - 1)?);
        }
    }
    let [prev, tgt, next] = snip.map(|p| Tensor::cat(&p, 0));
    println!("pose network ({} 3-frame snippets):", centres.len());
    for l in loaded.model.pose.relu_activity(&tgt?, &[prev?, next?])? {
        println!("{:>8} {:>3}/{:<3} dead", l.layer, l.dead, l.channels);
    }
    Ok(())
}
