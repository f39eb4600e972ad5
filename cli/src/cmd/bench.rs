//! `vo bench` (issue 8): after warm-up, the median of K iterations of a full training step at a
//! preset's size, of inference on one snippet (depth + r pose steps, batch 1), the loader's
//! throughput on real PNG files, and the process's peak resident memory; optionally a
//! phase-by-phase profile of the training step. Prints a summary and writes JSON with `--json`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::Device;
use serde_json::json;
use vo_data::loader::{Loader, LoaderConfig, SnippetDataset, StaticRemoval};
use vo_data::synth::{generate, Preset, SequenceSpec};
use vo_kernels::device::{describe, DeviceSpec};
use vo_train::bench::{median, synthetic_batch, PhaseTimes, ProfiledStep};
use vo_train::{resolve_data_root, TrainConfig, Trainer, PRESETS};

/// Arguments of `vo bench`.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Times, after warm-up, the median of K iterations of: a training step of the preset (forward, r \
re-estimation steps, the loss over 4 scales, backward, AMSGrad) on a synthetic batch of the \
preset's size; inference on one snippet (depth + r pose steps, batch 1); the loader (decoded, \
resized, augmented snippets per second, from PNG files). peak_rss_mb is the process's VmHWM.
Threads: RAYON_NUM_THREADS (or --threads) sets the thread count of every kernel. candle's own pool for elementwise ops stays on the calling thread (CANDLE_NUM_THREADS=1) unless CANDLE_NUM_THREADS is set: its spinning workers slowed the step.
Per layer: VO_CONV_TRACE=1 prints every convolution kernel call (product, shape, milliseconds) to stderr.

Examples:
  vo bench --preset tiny --iters 2 --json bench.json
  RAYON_NUM_THREADS=2 vo bench --preset paper --profile")]
pub struct Args {
    /// Configuration to time: paper, paper-resnet, paper-5frame or tiny.
    #[arg(long, default_value = "paper", value_name = "P")]
    pub preset: String,
    /// Timed iterations K of each measurement (the median is reported).
    #[arg(long, default_value_t = 5, value_name = "K")]
    pub iters: usize,
    /// Untimed iterations before the timed ones.
    #[arg(long, default_value_t = 2, value_name = "N")]
    pub warmup: usize,
    /// Do not time the loader (no world is rendered).
    #[arg(long)]
    pub skip_loader: bool,
    /// Time the loader on this world or KITTI odometry root instead of a freshly rendered
    /// synthetic world at KITTI's frame size.
    #[arg(long, value_name = "DIR", conflicts_with = "skip_loader")]
    pub data: Option<PathBuf>,
    /// Also time each phase of the training step (depth, pose steps, loss, backward, optimiser).
    #[arg(long)]
    pub profile: bool,
    /// Worker threads of the kernels (sets RAYON_NUM_THREADS; default: the physical cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Write the results as JSON to this file.
    #[arg(long, value_name = "OUT")]
    pub json: Option<PathBuf>,
    /// The device the training step and inference run on (the loader always decodes on the CPU).
    #[arg(long, value_name = "DEVICE", default_value = "cpu", help = super::eval_model::DEVICE_HELP)]
    pub device: DeviceSpec,
}

/// The process's peak resident set size (VmHWM) in MiB, if /proc tells it.
fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// CPU seconds (user + system, all threads) this process has used, from /proc/self/stat.
fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    // USER_HZ is 100 on every Linux ABI candle supports.
    Some(ticks / 100.0)
}

/// Resets VmHWM to the current RSS so the next phase's peak can be read on its own.
fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// The 1-minute load average, to judge how noisy the timings are on a shared machine.
fn load_average() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/loadavg").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

/// Wall-clock and CPU seconds of the timed iterations.
struct Timings {
    wall: Vec<f64>,
    cpu: Vec<f64>,
}

/// Runs `f` `warmup + iters` times and times the last `iters` runs (wall clock and process CPU
/// time: on a shared machine the CPU time is the steadier of the two).
fn time_iters(
    warmup: usize,
    iters: usize,
    mut f: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<Timings> {
    let mut t = Timings {
        wall: Vec::with_capacity(iters),
        cpu: Vec::with_capacity(iters),
    };
    for i in 0..warmup + iters {
        let c0 = process_cpu_s();
        let t0 = Instant::now();
        f()?;
        if i >= warmup {
            t.wall.push(t0.elapsed().as_secs_f64());
            if let (Some(a), Some(b)) = (c0, process_cpu_s()) {
                t.cpu.push(b - a);
            }
        }
    }
    Ok(t)
}

fn min_of(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
}

/// Renders a small synthetic world under `dir`: at KITTI's frame size (so the loader decodes and
/// resizes frames as large as real ones) for inputs above 64×208, else at the tiny world's size.
fn render_world(dir: &Path, frames: usize, loader: &LoaderConfig) -> anyhow::Result<PathBuf> {
    let small = loader.height <= 64 && loader.width <= 208;
    let mut cfg = if small {
        Preset::Tiny.config(0)
    } else {
        Preset::Demo.config(0)
    };
    cfg.preset = "bench".into();
    if !small {
        cfg.width = 1242;
        cfg.height = 375;
    }
    cfg.lidar_azimuth_steps = 64;
    cfg.sequences = (0..=10u32)
        .map(|id| SequenceSpec {
            id,
            frames: if id <= 8 { frames } else { 2 },
        })
        .collect();
    generate(dir, &cfg, false)
        .with_context(|| format!("cannot render the benchmark world in {}", dir.display()))?;
    Ok(dir.join("odometry"))
}

/// The training sequences of `config` present under the odometry `root` (all sequences there
/// if none of them is).
fn sequences_in(root: &Path, config: &TrainConfig) -> anyhow::Result<Vec<String>> {
    let seq_dir = root.join("sequences");
    let present: Vec<String> = config
        .train_sequences
        .iter()
        .filter(|s| seq_dir.join(s).is_dir())
        .cloned()
        .collect();
    if !present.is_empty() {
        return Ok(present);
    }
    let mut all: Vec<String> = std::fs::read_dir(&seq_dir)
        .with_context(|| format!("cannot list {}", seq_dir.display()))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .filter_map(|e| e.file_name().to_str().map(str::to_string))
        .collect();
    all.sort();
    if all.is_empty() {
        bail!("{} holds no sequences", seq_dir.display());
    }
    Ok(all)
}

/// Snippets per second of the loader with the preset's settings over `batches` batches (after
/// one batch that starts the workers).
fn loader_throughput(
    root: &Path,
    config: &TrainConfig,
    batches: usize,
) -> anyhow::Result<(f64, usize)> {
    let seqs = sequences_in(root, config)?;
    let ds =
        SnippetDataset::from_odometry(root, &seqs, config.loader.num_frames, &StaticRemoval::None)
            .with_context(|| format!("cannot read the sequences under {}", root.display()))?;
    let n_snippets = ds.len();
    let mut loader = Loader::new(
        std::sync::Arc::new(ds),
        config.loader.clone(),
        config.seed,
        0,
        // The loader's own rate: decoding on the host, no upload.
        Device::Cpu,
    )
    .context("cannot start the loader")?;
    loader.next_batch().context("loader")?;
    let t0 = Instant::now();
    for _ in 0..batches {
        loader.next_batch().context("loader")?;
    }
    let dt = t0.elapsed().as_secs_f64();
    Ok(((batches * config.loader.batch_size) as f64 / dt, n_snippets))
}

/// Runs `vo bench`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let device = super::eval_model::open_device(args.device)?;
    if args.iters == 0 {
        bail!("--iters must be at least 1");
    }
    if let Some(n) = args.threads {
        if n == 0 {
            bail!("--threads must be at least 1");
        }
        // Before any kernel runs: rayon's global pool and candle read it once.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    if !PRESETS.contains(&args.preset.as_str()) {
        bail!(
            "unknown preset '{}' (expected one of: {})",
            args.preset,
            PRESETS.join(", ")
        );
    }
    let config = TrainConfig::preset(&args.preset)?;
    let threads = candle_core::utils::get_num_threads();
    let load_before = load_average();
    let lc = &config.loader;
    eprintln!(
        "vo bench: preset {} ({}x{}, batch {}, {} frames, r = {}) on {}, {} threads, {} warm-up + {} timed iterations",
        config.preset,
        lc.height,
        lc.width,
        lc.batch_size,
        lc.num_frames,
        config.model.steps,
        describe(&device),
        threads,
        args.warmup,
        args.iters
    );

    // The world is rendered before anything is timed so that its memory and threads do not
    // disturb the measurements.
    let world_dir = std::env::temp_dir().join(format!("vo-bench-world-{}", std::process::id()));
    let loader_root = match (&args.data, args.skip_loader) {
        (_, true) => None,
        (Some(d), false) => {
            Some(resolve_data_root(d).map_err(|e| anyhow::anyhow!("--data {}: {e}", d.display()))?)
        }
        (None, false) => {
            let frames = (config.loader.num_frames + 2).max(8);
            Some(render_world(&world_dir, frames, &config.loader)?)
        }
    };
    let result = measure(&args, &config, &device, threads, loader_root.as_deref());
    if args.data.is_none() && world_dir.exists() {
        let _ = std::fs::remove_dir_all(&world_dir);
    }
    let mut report = result?;
    if let (Some(obj), Some(l0), Some(l1)) = (report.as_object_mut(), load_before, load_average()) {
        obj.insert("load_avg_1m".into(), json!([l0, l1]));
    }
    let text = serde_json::to_string_pretty(&report)?;
    if let Some(out) = &args.json {
        vo_geometry::io::write_atomic(out, format!("{text}\n").as_bytes())?;
        eprintln!("wrote {}", out.display());
    }
    outln!("{text}")?;
    Ok(())
}

/// The training-step timings of [`time_train_step`].
struct TrainTimes {
    timings: Timings,
    /// Peak RSS right after the timed steps.
    peak_rss_mb: Option<f64>,
    /// The loss of the last step.
    last_loss: f64,
}

/// Times the training step exactly as `vo train` runs it (NaN/Inf guard included); returns the
/// trainer for the inference timing.
fn time_train_step(
    args: &Args,
    config: &TrainConfig,
    device: &Device,
    batch: &vo_data::loader::Batch,
) -> anyhow::Result<(Trainer, TrainTimes)> {
    let mut trainer = Trainer::new(config.clone(), device.clone())?;
    let mut last_loss = f64::NAN;
    let timings = time_iters(args.warmup, args.iters, || {
        let out = trainer.train_step(batch)?;
        last_loss = out.loss.total;
        Ok(())
    })?;
    let peak_rss_mb = peak_rss_mb();
    eprintln!(
        "train step: median {:.4} s, min {:.4} s, CPU {:.2} s (loss {last_loss:.5})",
        median(&timings.wall),
        min_of(&timings.wall),
        median(&timings.cpu)
    );
    let times = TrainTimes {
        timings,
        peak_rss_mb,
        last_loss,
    };
    Ok((trainer, times))
}

/// The medians of a phase-by-phase profile of the training step (`--profile`), with the time
/// inside the convolution kernels.
fn profile_step(
    args: &Args,
    config: &TrainConfig,
    device: &Device,
    batch: &vo_data::loader::Batch,
) -> anyhow::Result<PhaseTimes> {
    let mut prof = ProfiledStep::new(config, device)?;
    let mut phases = Vec::with_capacity(args.iters);
    for i in 0..args.warmup + args.iters {
        let (_, t) = prof.step(batch)?;
        if i >= args.warmup {
            phases.push(t);
        }
    }
    let m = PhaseTimes::median(&phases);
    eprintln!(
        "profile (medians): depth forward {:.4} s, pose steps {:.4} s, loss {:.4} s, \
         backward {:.4} s, optimiser {:.4} s, step {:.4} s",
        m.depth_forward_s, m.pose_steps_s, m.loss_s, m.backward_s, m.optimizer_s, m.total_s
    );
    eprintln!(
        "  inside the conv kernels: conv {:.4} s, adjoint {:.4} s, filter grads {:.4} s \
         (of which im2col {:.4} s, col2im {:.4} s); outside them {:.4} s",
        m.conv_kernel_s,
        m.adjoint_kernel_s,
        m.filter_kernel_s,
        m.im2col_s,
        m.col2im_s,
        m.total_s - m.conv_kernel_s - m.adjoint_kernel_s - m.filter_kernel_s
    );
    Ok(m)
}

/// Times inference on the batch's first snippet: depth, then r pose steps with their warps, as
/// `vo infer` and the evaluations run it (the forward-only path, issue 24), and beside it the
/// training graph's forward in eval mode (all disparity scales, the mask decoder, the final
/// warps) that inference ran before, so the JSON shows what the forward-only path saves.
fn time_inference(
    args: &Args,
    trainer: &Trainer,
    batch: &vo_data::loader::Batch,
) -> anyhow::Result<InferenceTimings> {
    let one = |t: &candle_core::Tensor| t.narrow(0, 0, 1);
    let target = one(&batch.target)?;
    let sources = batch
        .sources
        .iter()
        .map(one)
        .collect::<candle_core::Result<Vec<_>>>()?;
    let k = one(&batch.intrinsics)?;
    // Weights loaded as plain tensors, so no op records a backward graph (the trainer's
    // variables would).
    let model = &trainer.inference_model()?;
    let steps = model.config.steps;
    // Read the final pose back, as a caller would: the work is done when it is on the host.
    let read_back = |last: &[candle_core::Tensor]| -> candle_core::Result<()> {
        if let Some(t) = last.first() {
            t.flatten_all()?.to_vec1::<f32>()?;
        }
        Ok(())
    };
    let forward_only = time_iters(args.warmup, args.iters, || {
        let depth = model.infer_depth(&target)?.depth()?;
        let out = model.infer_poses(&target, &sources, &k, steps, Some(&depth))?;
        read_back(out.final_t_tgt_to_src())?;
        Ok(())
    })?;
    let training_forward = time_iters(args.warmup, args.iters, || {
        let out = model.forward(&target, &sources, &k, false)?;
        read_back(out.reestimation.final_t_tgt_to_src())?;
        Ok(())
    })?;
    eprintln!(
        "inference: median {:.4} s per snippet, min {:.4} s, CPU {:.3} s (the training graph's \
         forward: median {:.4} s)",
        median(&forward_only.wall),
        min_of(&forward_only.wall),
        median(&forward_only.cpu),
        median(&training_forward.wall)
    );
    Ok(InferenceTimings {
        forward_only,
        training_forward,
    })
}

/// [`time_inference`]'s two measurements.
struct InferenceTimings {
    /// The forward-only path (`VoModel::infer_depth` + `infer_poses`): what `vo infer` runs.
    forward_only: Timings,
    /// `VoModel::forward` in eval mode, for comparison.
    training_forward: Timings,
}

/// The loader's throughput (snippets per second) and dataset size on `root`, if given.
fn time_loader(
    args: &Args,
    config: &TrainConfig,
    loader_root: Option<&Path>,
    peak: &mut f64,
) -> anyhow::Result<(Option<f64>, Option<usize>)> {
    let Some(root) = loader_root else {
        return Ok((None, None));
    };
    reset_peak_rss();
    let batches = (args.iters * 4).max(8);
    let (rate, n) = loader_throughput(root, config, batches)?;
    *peak = peak.max(peak_rss_mb().unwrap_or(0.0));
    eprintln!(
        "loader: {rate:.1} snippets/s ({} workers, {} snippets in {})",
        config.loader.workers,
        n,
        root.display()
    );
    Ok((Some(rate), Some(n)))
}

/// Every measurement, as the JSON report.
fn measure(
    args: &Args,
    config: &TrainConfig,
    device: &Device,
    threads: usize,
    loader_root: Option<&Path>,
) -> anyhow::Result<serde_json::Value> {
    let batch = synthetic_batch(&config.loader, config.seed, device)?;
    let mut peak = peak_rss_mb().unwrap_or(0.0);

    let (mut trainer, train) = time_train_step(args, config, device, &batch)?;
    peak = peak.max(train.peak_rss_mb.unwrap_or(0.0));
    let profile = if args.profile {
        drop(trainer);
        let m = profile_step(args, config, device, &batch)?;
        peak = peak.max(peak_rss_mb().unwrap_or(0.0));
        trainer = Trainer::new(config.clone(), device.clone())?;
        Some(m)
    } else {
        None
    };

    reset_peak_rss();
    let inference = time_inference(args, &trainer, &batch)?;
    let infer = &inference.forward_only;
    peak = peak.max(peak_rss_mb().unwrap_or(0.0));
    drop(trainer);

    let (loader_rate, loader_snippets) = time_loader(args, config, loader_root, &mut peak)?;
    eprintln!("peak RSS: {peak:.0} MiB");

    let lc = &config.loader;
    let isa = vo_kernels::isa::kernel_isa();
    Ok(json!({
        "preset": config.preset,
        "device": describe(device),
        "cpu": vo_kernels::isa::cpu_model(),
        "kernels": {
            "conv_direct": isa.conv_direct,
            "gemm": isa.gemm,
            "conv_deep_batch1": isa.conv_deep_batch1,
            "conv_winograd": isa.conv_winograd,
            "by_width": isa.by_width,
        },
        "threads": threads,
        "candle_pool_threads": std::env::var("CANDLE_NUM_THREADS").ok(),
        "train_step_s": median(&train.timings.wall),
        "infer_snippet_s": median(&infer.wall),
        "loader_snippets_per_s": loader_rate,
        "peak_rss_mb": peak,
        "train_peak_rss_mb": train.peak_rss_mb,
        "train_step_min_s": min_of(&train.timings.wall),
        "train_step_times_s": train.timings.wall,
        "train_step_cpu_s": median(&train.timings.cpu),
        "infer_snippet_min_s": min_of(&infer.wall),
        "infer_snippet_times_s": infer.wall,
        "infer_snippet_cpu_s": median(&infer.cpu),
        "infer_snippet_training_forward_s": median(&inference.training_forward.wall),
        "loss": train.last_loss,
        "profile": profile,
        "iters": args.iters,
        "warmup": args.warmup,
        "height": lc.height,
        "width": lc.width,
        "batch": lc.batch_size,
        "frames": lc.num_frames,
        "steps": config.model.steps,
        "loader_workers": lc.workers,
        "loader_dataset_snippets": loader_snippets,
    }))
}
