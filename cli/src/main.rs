//! `vo`: unsupervised monocular visual odometry and depth with compositional re-estimation, the
//! method of "Unsupervised Learning of Camera Pose with Compositional Re-estimation" (WACV); what it
//! computes is docs/protocols.md, how the crates fit together docs/architecture.md.

// Every stdout write goes through `outln!` / `out!` (cli/src/out.rs), which cannot panic.
#![deny(clippy::print_stdout)]

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

#[macro_use]
mod out;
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
    /// Turn another project's checkpoints (SfmLearner-Pytorch) into a vo run directory.
    Import(cmd::import::Args),
    /// Write a run's weights in another project's format (SfmLearner-Pytorch .pth.tar).
    ExportWeights(cmd::export_weights::Args),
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

/// Lets every flag that takes a value take a negative number (`--rpe-delta -1` reaches the
/// validation that names the bad delta instead of clap's "unexpected argument '-1'").
fn allow_negative_values(cmd: clap::Command) -> clap::Command {
    cmd.mut_args(|arg| {
        if !arg.get_action().takes_values() {
            return arg;
        }
        // A comma-separated list of numbers (`--intrinsics fx,fy,cx,cy`) may start with a minus
        // sign too; it is not a number to clap, so it needs hyphen values.
        let number_list = arg
            .get_value_names()
            .is_some_and(|names| names.iter().any(|n| n.as_str().contains(',')));
        arg.allow_negative_numbers(true)
            .allow_hyphen_values(number_list)
    })
    .mut_subcommands(allow_negative_values)
}

/// Parses the command line; help and version go to stdout through a checked write (a full
/// stdout is exit 1, not a panic), usage errors to stderr with clap's exit code (2).
fn parse_cli() -> Result<Cli, i32> {
    let matches = allow_negative_values(Cli::command()).try_get_matches();
    let err = match matches.and_then(|m| Cli::from_arg_matches(&m)) {
        Ok(cli) => return Ok(cli),
        Err(err) => err,
    };
    let text = err.render().to_string();
    if err.use_stderr() {
        eprint!("{text}");
        return Err(err.exit_code());
    }
    match out!("{text}") {
        Ok(()) => Err(0),
        Err(e) => {
            report(&anyhow::Error::new(e));
            Err(1)
        }
    }
}

/// Prints an error and its causes on one line, `error: outer: inner: ...`, from their Display
/// texts: never `{:?}`, so no backtrace even with `RUST_BACKTRACE` / `RUST_LIB_BACKTRACE` set.
fn report(err: &anyhow::Error) {
    let mut line = String::from("error: ");
    let mut shown = String::new();
    for cause in err.chain() {
        // Library errors often embed their source in their own message: say it once.
        let text = cause.to_string();
        if shown.contains(&text) {
            continue;
        }
        if !shown.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
        shown = text;
    }
    eprintln!("{line}");
}

fn main() {
    configure_allocator();
    configure_threads();
    let cli = match parse_cli() {
        Ok(cli) => cli,
        Err(code) => std::process::exit(code),
    };
    let result = match cli.command {
        Command::Synth(args) => cmd::synth::run(args),
        Command::Train(args) => cmd::train::run(*args),
        Command::EvalPose(args) => cmd::eval_pose::run(args),
        Command::EvalDepth(args) => cmd::eval_depth::run(args),
        Command::ExportTrajectory(args) => cmd::export_trajectory::run(args),
        Command::Infer(args) => cmd::infer::run(args),
        Command::Bench(args) => cmd::bench::run(args),
        Command::Report(args) => cmd::report::run(args),
        Command::Import(args) => cmd::import::run(args),
        Command::ExportWeights(args) => cmd::export_weights::run(args),
    };
    if let Err(err) = result {
        // A reader that closed the pipe (`vo ... | head -c1`) asked for no more: exit 1 quietly.
        let closed = err
            .downcast_ref::<out::StdoutError>()
            .is_some_and(out::StdoutError::is_broken_pipe);
        if !closed {
            report(&err);
        }
        std::process::exit(1);
    }
}
