//! `vo train --world-size N` without `--rank`: the local launcher of a data-parallel run
//! (issue 23; docs/protocols.md §5 "Several workers"). It starts N worker processes of this
//! binary with the same arguments plus `--rank R --rendezvous FILE` (FILE in the run folder,
//! unless `--rendezvous` was given), forwards SIGINT / SIGTERM to them once each, and exits with
//! the first failing worker's code (the rest get a grace period to fail on their own, since a
//! dead peer makes them fail at their next all-reduce, then are killed).

use std::ffi::OsString;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use signal_hook::consts::{SIGINT, SIGTERM};
use vo_kernels::device::DeviceSpec;

/// The rendezvous file the launcher's workers meet through, inside the run folder.
pub const RENDEZVOUS_FILE: &str = ".rendezvous";
/// How long the other workers may take to fail on their own after the first failure.
const GRACE: Duration = Duration::from_secs(10);

/// What the launcher starts.
#[derive(Debug)]
pub struct Launch {
    /// Workers to start.
    pub world: usize,
    /// The run folder every worker trains in.
    pub run_dir: PathBuf,
    /// `--rendezvous` as given; `None`: a file in the run folder.
    pub rendezvous: Option<String>,
    /// `--device` as given: a GPU (`cuda`, i.e. `cuda:0`) puts rank R on `cuda:R`, the node's
    /// GPUs in order; the CPU or none is passed on unchanged.
    pub device: Option<DeviceSpec>,
    /// Pass `--out RUN_DIR` to the workers (a new run whose folder the launcher named).
    pub pass_out: bool,
}

/// The `--device` of worker `rank`: GPU R for rank R when the launcher was given a GPU (one
/// process per GPU, as NCCL wants); `None` to pass the user's flags on unchanged.
pub fn worker_device(
    device: Option<DeviceSpec>,
    rank: usize,
) -> anyhow::Result<Option<DeviceSpec>> {
    match device {
        Some(DeviceSpec::Cuda(0)) => Ok(Some(DeviceSpec::Cuda(rank))),
        Some(DeviceSpec::Cuda(n)) => anyhow::bail!(
            "--device cuda:{n} with --world-size: the launcher puts rank R on GPU R (give \
             --device cuda), or start each worker by hand with --rank, --rendezvous and its own \
             --device cuda:N"
        ),
        Some(DeviceSpec::Cpu) | None => Ok(None),
    }
}

/// The exit code a worker's status stands for (128 + signal when a signal ended it).
fn exit_code(status: ExitStatus) -> i32 {
    use std::os::unix::process::ExitStatusExt;
    status
        .code()
        .or_else(|| status.signal().map(|s| 128 + s))
        .unwrap_or(1)
}

/// Starts worker `rank`.
fn spawn(l: &Launch, rank: usize, rdv: &str, args: &[OsString]) -> anyhow::Result<Child> {
    use std::os::unix::process::CommandExt;
    let exe = std::env::current_exe().context("finding the vo binary to start the workers")?;
    let mut cmd = Command::new(exe);
    let gpu = worker_device(l.device, rank)?;
    let args = match gpu {
        Some(_) => without_flag(args.iter().cloned(), "--device"),
        None => args.to_vec(),
    };
    cmd.args(&args)
        .args(["--rank", &rank.to_string(), "--rendezvous", rdv]);
    if let Some(spec) = gpu {
        cmd.args(["--device", &spec.to_string()]);
    }
    if l.pass_out {
        cmd.arg("--out").arg(&l.run_dir);
    }
    if rank > 0 {
        // Rank 0 prints the run's summary; the others' stdout would repeat it.
        if !args.iter().any(|a| a == "--quiet") {
            cmd.arg("--quiet");
        }
        cmd.stdout(Stdio::null());
    }
    // Their own process group: a terminal's Ctrl-C reaches the launcher only, which forwards
    // it once (a second signal would make a worker exit without its checkpoint).
    cmd.process_group(0);
    cmd.spawn()
        .with_context(|| format!("starting worker rank {rank} of {}", l.world))
}

/// Runs the workers to the end; returns the code `vo train` exits with.
pub fn launch(l: &Launch) -> anyhow::Result<i32> {
    let fresh_dir = !l.run_dir.exists();
    std::fs::create_dir_all(&l.run_dir)
        .with_context(|| format!("creating the run folder {}", l.run_dir.display()))?;
    let own_file = l.run_dir.join(RENDEZVOUS_FILE);
    let rdv = match &l.rendezvous {
        Some(r) => r.clone(),
        None => {
            // A file left by an earlier launch would send the workers to a dead address.
            let _ = std::fs::remove_file(&own_file);
            own_file.display().to_string()
        }
    };
    let signal = Arc::new(AtomicUsize::new(0));
    for sig in [SIGINT, SIGTERM] {
        signal_hook::flag::register_usize(sig, signal.clone(), sig as usize)
            .context("installing the signal handlers")?;
    }
    // Everything after the program name (the subcommand and its flags), as the user gave it,
    // less a --rendezvous of the launcher's: each worker is given it once, with its --rank.
    let args = without_flag(std::env::args_os().skip(1), "--rendezvous");
    // A GPU spec the launcher cannot map to its ranks is refused before any worker starts.
    worker_device(l.device, 0)?;
    eprintln!(
        "launching {} workers for {} (rendezvous {rdv})",
        l.world,
        l.run_dir.display()
    );
    let mut children = Vec::with_capacity(l.world);
    for rank in 0..l.world {
        match spawn(l, rank, &rdv, &args) {
            Ok(c) => children.push(Some(c)),
            Err(e) => {
                kill_all(&mut children);
                return Err(e);
            }
        }
    }
    let code = supervise(&mut children, &signal)?;
    if l.rendezvous.is_none() {
        let _ = std::fs::remove_file(&own_file);
    }
    if fresh_dir {
        // A start that failed before the run began leaves no empty folder behind.
        let _ = std::fs::remove_dir(&l.run_dir);
    }
    Ok(code)
}

/// `args` without `FLAG X` / `FLAG=X` (clap refuses a flag given twice).
fn without_flag(args: impl Iterator<Item = OsString>, flag: &str) -> Vec<OsString> {
    let mut out = Vec::new();
    let mut skip_value = false;
    let with_value = format!("{flag}=");
    for a in args {
        if skip_value {
            skip_value = false;
        } else if a == flag {
            skip_value = true;
        } else if !a.to_string_lossy().starts_with(&with_value) {
            out.push(a);
        }
    }
    out
}

/// Waits for every worker, forwarding signals; the first failure's code, or 0.
fn supervise(children: &mut [Option<Child>], signal: &AtomicUsize) -> anyhow::Result<i32> {
    let world = children.len();
    let mut first_failure: Option<(usize, i32, Instant)> = None;
    loop {
        let sig = signal.swap(0, Ordering::SeqCst);
        if sig != 0 {
            for c in children.iter().flatten() {
                // SAFETY: kill(2) on a child's PID that has not been reaped yet (still ours).
                unsafe {
                    libc::kill(c.id() as libc::pid_t, sig as libc::c_int);
                }
            }
        }
        for (rank, slot) in children.iter_mut().enumerate() {
            let Some(child) = slot else { continue };
            if let Some(status) = child.try_wait().context("waiting for a worker")? {
                *slot = None;
                let code = exit_code(status);
                if code != 0 && first_failure.is_none() {
                    eprintln!("worker rank {rank} of {world} exited with code {code}");
                    first_failure = Some((rank, code, Instant::now()));
                }
            }
        }
        if children.iter().all(Option::is_none) {
            return Ok(first_failure.map_or(0, |(_, code, _)| code));
        }
        if let Some((rank, _, at)) = first_failure {
            if at.elapsed() > GRACE {
                eprintln!(
                    "stopping the workers still running {} s after rank {rank} failed",
                    GRACE.as_secs()
                );
                kill_all(children);
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Kills every worker still running (and reaps it).
fn kill_all(children: &mut [Option<Child>]) {
    for c in children.iter_mut().flatten() {
        let _ = c.kill();
        let _ = c.wait();
    }
    for c in children.iter_mut() {
        *c = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_launchers_rendezvous_is_not_forwarded_twice() {
        let args = [
            "train",
            "--rendezvous",
            "h:1",
            "--steps",
            "2",
            "--rendezvous=f",
            "--quiet",
        ];
        let kept = without_flag(args.iter().map(OsString::from), "--rendezvous");
        assert_eq!(kept, ["train", "--steps", "2", "--quiet"]);
    }

    #[test]
    fn a_launched_gpu_run_puts_rank_r_on_gpu_r() {
        let cuda = Some(DeviceSpec::Cuda(0));
        assert_eq!(worker_device(cuda, 0).unwrap(), Some(DeviceSpec::Cuda(0)));
        assert_eq!(worker_device(cuda, 3).unwrap(), Some(DeviceSpec::Cuda(3)));
        assert_eq!(worker_device(Some(DeviceSpec::Cpu), 1).unwrap(), None);
        assert_eq!(worker_device(None, 1).unwrap(), None);
        let err = worker_device(Some(DeviceSpec::Cuda(2)), 0)
            .unwrap_err()
            .to_string();
        assert!(err.contains("the launcher puts rank R on GPU R"), "{err}");
        // The user's --device is replaced, in either spelling.
        let args = [
            "train",
            "--device",
            "cuda",
            "--steps",
            "2",
            "--device=cuda:0",
        ];
        let kept = without_flag(args.iter().map(OsString::from), "--device");
        assert_eq!(kept, ["train", "--steps", "2"]);
    }
}
