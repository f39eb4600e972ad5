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
    /// Pass `--out RUN_DIR` to the workers (a new run whose folder the launcher named).
    pub pass_out: bool,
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
    cmd.args(args)
        .args(["--rank", &rank.to_string(), "--rendezvous", rdv]);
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
    let args = without_rendezvous(std::env::args_os().skip(1));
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

/// `args` without `--rendezvous X` / `--rendezvous=X` (clap refuses a flag given twice).
fn without_rendezvous(args: impl Iterator<Item = OsString>) -> Vec<OsString> {
    let mut out = Vec::new();
    let mut skip_value = false;
    for a in args {
        if skip_value {
            skip_value = false;
        } else if a == "--rendezvous" {
            skip_value = true;
        } else if !a.to_string_lossy().starts_with("--rendezvous=") {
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
        let kept = without_rendezvous(args.iter().map(OsString::from));
        assert_eq!(kept, ["train", "--steps", "2", "--quiet"]);
    }
}
