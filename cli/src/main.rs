//! `vo`: unsupervised monocular visual odometry and depth with compositional re-estimation, the
//! method of "Unsupervised Learning of Camera Pose with Compositional Re-estimation" (WACV); what it
//! computes is docs/protocols.md, how the crates fit together docs/architecture.md.

use clap::{Parser, Subcommand};

mod cmd;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Unsupervised monocular visual odometry and depth (compositional re-estimation).
#[derive(Parser)]
#[command(
    name = "vo",
    version,
    about = "Unsupervised monocular visual odometry and depth with compositional re-estimation",
    long_about = None
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render the synthetic driving world in KITTI odometry and raw layouts.
    Synth(cmd::synth::Args),
    /// Train depth and pose networks from video (photometric view synthesis).
    Train(Box<cmd::train::Args>),
    /// Evaluate a trajectory (files) or a trained model (--seq) against ground truth.
    EvalPose(cmd::eval_pose::Args),
    /// Evaluate predicted depth on the Eigen split (or another split file).
    EvalDepth(cmd::eval_depth::Args),
    /// Write a trained model's chained trajectory (KITTI or TUM) and an optional plot.
    ExportTrajectory(cmd::export_trajectory::Args),
    /// Predict depth and poses for a folder of your own frames.
    Infer(cmd::infer::Args),
    /// Time a training step, inference and the loader; report peak memory.
    Bench(cmd::bench::Args),
    /// Print one results table from eval-pose / eval-depth JSON and run directories.
    Report(cmd::report::Args),
}

/// `mi_option_purge_delay` in mimalloc's `mimalloc.h` (v2 and v3).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps freed memory mapped: a training step frees and re-allocates the same large activation
/// buffers every iteration, and returning them to the OS made every step re-fault and re-zero
/// them (about 10 % of a `paper` step). Peak resident memory is unchanged.
fn configure_allocator() {
    // SAFETY: sets a plain integer option of the allocator; called before any thread starts.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
}

/// candle's own worker pool for its elementwise binary ops: the thread count it uses, unless the
/// user has set `CANDLE_NUM_THREADS`.
const CANDLE_POOL_THREADS: &str = "1";

/// Keeps candle's barrier pool to the calling thread. Its workers spin for 25 000 iterations
/// after every elementwise op before parking, and on a machine with as many cores as kernel
/// threads that spinning takes a core from the convolution kernels' rayon workers: a `paper`
/// training step took 12 % longer with the pool than without it (four interleaved rounds,
/// 2 cores), and the elementwise ops it parallelised are a few percent of the step. Matrix
/// products and vo's own kernels use rayon's pool (`RAYON_NUM_THREADS`), which this leaves alone.
fn configure_threads() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // Before any thread starts and before candle builds its pool (on its first binary op).
        std::env::set_var("CANDLE_NUM_THREADS", CANDLE_POOL_THREADS);
    }
}

fn main() {
    configure_allocator();
    configure_threads();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Synth(args) => cmd::synth::run(args),
        Command::Train(args) => cmd::train::run(*args),
        Command::EvalPose(args) => cmd::eval_pose::run(args),
        Command::EvalDepth(args) => cmd::eval_depth::run(args),
        Command::ExportTrajectory(args) => cmd::export_trajectory::run(args),
        Command::Infer(args) => cmd::infer::run(args),
        Command::Bench(args) => cmd::bench::run(args),
        Command::Report(args) => cmd::report::run(args),
    };
    if let Err(err) = result {
        let mut shown = err.to_string();
        eprintln!("error: {shown}");
        for cause in err.chain().skip(1) {
            // Library errors often embed their source in their own message: say it once.
            let text = cause.to_string();
            if !shown.contains(&text) {
                eprintln!("  caused by: {text}");
            }
            shown = text;
        }
        std::process::exit(1);
    }
}
