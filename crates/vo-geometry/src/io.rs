//! Atomic file output: the one way every `vo` command writes a file (issue 21, "Every output is
//! written atomically").
//!
//! The bytes go to a temporary file beside the destination (same directory, so the rename never
//! crosses a filesystem), named after the destination and this process's id so that two processes
//! never share one; the temporary file is fsynced and renamed over the destination, and the
//! directory is fsynced so the rename itself survives a power cut. On any error the temporary file
//! is removed and the previous destination is left exactly as it was.

use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// A file that could not be written atomically; its message names the destination once.
#[derive(Debug, thiserror::Error)]
#[error("{}: {source}", path.display())]
pub struct AtomicWriteError {
    /// The destination that was not written (unchanged on disk).
    pub path: PathBuf,
    /// What went wrong.
    pub source: io::Error,
}

/// Writes `bytes` to `path` atomically (temp file in the same directory, fsync, rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), AtomicWriteError> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

/// Writes `path` atomically from a closure that streams the contents into a writer.
///
/// The closure is also the seam tests use to inject a failure part-way through a write.
pub fn write_atomic_with<F>(path: &Path, fill: F) -> Result<(), AtomicWriteError>
where
    F: FnOnce(&mut dyn Write) -> io::Result<()>,
{
    let fail = |source| AtomicWriteError {
        path: path.to_path_buf(),
        source,
    };
    let tmp = temp_path(path).map_err(fail)?;
    let written = write_temp(&tmp, fill).and_then(|()| fs::rename(&tmp, path));
    if let Err(e) = written {
        // The temp file may not exist (create failed); either way nothing may be left behind.
        let _ = fs::remove_file(&tmp);
        return Err(fail(e));
    }
    sync_dir(path).map_err(fail)
}

/// `dir/.name.<pid>.tmp`: hidden, in the destination's directory, unique per process.
fn temp_path(path: &Path) -> io::Result<PathBuf> {
    let name = path.file_name().ok_or_else(|| {
        io::Error::new(
            io::ErrorKind::InvalidInput,
            "not a file name (the path ends in `..` or is empty)",
        )
    })?;
    let tmp_name = format!(".{}.{}.tmp", name.to_string_lossy(), std::process::id());
    Ok(path.with_file_name(tmp_name))
}

fn write_temp<F>(tmp: &Path, fill: F) -> io::Result<()>
where
    F: FnOnce(&mut dyn Write) -> io::Result<()>,
{
    let file = File::create(tmp)?;
    let mut w = io::BufWriter::new(file);
    fill(&mut w)?;
    let file = w.into_inner().map_err(|e| e.into_error())?;
    file.sync_all()
}

/// Fsyncs the destination's directory so the rename is durable; a no-op where directories
/// cannot be opened (not Unix).
fn sync_dir(path: &Path) -> io::Result<()> {
    #[cfg(unix)]
    {
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        File::open(dir)?.sync_all()?;
    }
    #[cfg(not(unix))]
    let _ = path;
    Ok(())
}

/// An output flag that names a file the same command reads (issue 21: no command overwrites
/// one of its own inputs).
#[derive(Debug, thiserror::Error)]
#[error(
    "{output_role} {} is the {input_role} this command reads; refusing to overwrite an input \
     (write the output to another file)",
    path.display()
)]
pub struct OverwritesInput {
    /// The output's role, e.g. `--json`.
    pub output_role: String,
    /// The input's role, e.g. `ground truth (--gt)`.
    pub input_role: String,
    /// The output path as given.
    pub path: PathBuf,
}

/// Refuses when any output names the same file as any input (canonicalised paths, so `./a`,
/// `a` and symlinks to it compare equal). Missing paths cannot be inputs and pass.
pub fn refuse_overwriting_inputs(
    outputs: &[(&str, Option<&Path>)],
    inputs: &[(&str, Option<&Path>)],
) -> Result<(), OverwritesInput> {
    let canon: Vec<(&str, PathBuf)> = inputs
        .iter()
        .filter_map(|(role, p)| Some((*role, fs::canonicalize((*p)?).ok()?)))
        .collect();
    for (out_role, out) in outputs {
        let Some(out) = out else { continue };
        let Ok(out_canon) = fs::canonicalize(out) else {
            continue;
        };
        if let Some((in_role, _)) = canon.iter().find(|(_, c)| *c == out_canon) {
            return Err(OverwritesInput {
                output_role: out_role.to_string(),
                input_role: in_role.to_string(),
                path: out.to_path_buf(),
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn leftovers(dir: &Path) -> Vec<String> {
        fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".tmp"))
            .collect()
    }

    #[test]
    fn writes_and_replaces_whole_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.txt");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two two").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"two two");
        assert!(leftovers(dir.path()).is_empty());
    }

    #[test]
    fn injected_write_error_keeps_previous_file_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("report.json");
        write_atomic(&p, b"previous").unwrap();
        let err = write_atomic_with(&p, |w| {
            w.write_all(b"half of the new")?;
            Err(io::Error::new(
                io::ErrorKind::StorageFull,
                "No space left on device",
            ))
        })
        .unwrap_err();
        assert_eq!(fs::read(&p).unwrap(), b"previous");
        assert!(
            leftovers(dir.path()).is_empty(),
            "{:?}",
            leftovers(dir.path())
        );
        let msg = err.to_string();
        let shown = p.display().to_string();
        assert_eq!(msg.matches(&shown).count(), 1, "{msg}");
        assert!(msg.contains("No space left on device"), "{msg}");
    }

    #[test]
    fn missing_directory_names_the_destination() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("no-such-dir").join("x.txt");
        let msg = write_atomic(&p, b"x").unwrap_err().to_string();
        assert!(msg.starts_with(&p.display().to_string()), "{msg}");
        assert_eq!(msg.matches("x.txt").count(), 1, "{msg}");
    }

    #[test]
    fn outputs_naming_an_input_are_refused_with_both_roles() {
        let dir = tempfile::tempdir().unwrap();
        let gt = dir.path().join("gt.txt");
        fs::write(&gt, "x").unwrap();
        let spelled = dir.path().join(".").join("gt.txt");
        let fresh = dir.path().join("out.json");
        let err = refuse_overwriting_inputs(
            &[("--plot", Some(&fresh)), ("--json", Some(&spelled))],
            &[
                ("estimate (--pred)", None),
                ("ground truth (--gt)", Some(&gt)),
            ],
        )
        .unwrap_err();
        let msg = err.to_string();
        assert!(msg.starts_with("--json "), "{msg}");
        assert!(msg.contains("ground truth (--gt)"), "{msg}");
        assert_eq!(err.path, spelled);
        refuse_overwriting_inputs(&[("--json", Some(&fresh))], &[("gt", Some(&gt))]).unwrap();
    }

    #[test]
    fn temp_names_are_per_process_and_hidden() {
        let t = temp_path(Path::new("/d/out.txt")).unwrap();
        assert_eq!(
            t,
            PathBuf::from(format!("/d/.out.txt.{}.tmp", std::process::id()))
        );
        assert!(temp_path(Path::new("/d/..")).is_err());
    }

    /// A real full filesystem: a 64 KiB tmpfs. Mounting needs privileges the test may not have;
    /// without them the test says so and passes (the injected-error test covers the logic).
    #[cfg(target_os = "linux")]
    #[test]
    fn full_filesystem_keeps_previous_file() {
        let dir = tempfile::tempdir().unwrap();
        let mnt = dir.path();
        let mounted = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", "size=64k", "tmpfs"])
            .arg(mnt)
            .stderr(std::process::Stdio::null())
            .status()
            .map(|s| s.success())
            .unwrap_or(false);
        if !mounted {
            eprintln!("skipped: cannot mount a tmpfs here (needs CAP_SYS_ADMIN)");
            return;
        }
        let p = mnt.join("traj.txt");
        let outcome = std::panic::catch_unwind(|| {
            write_atomic(&p, b"previous").unwrap();
            let big = vec![b'x'; 1 << 20];
            let err = write_atomic(&p, &big).unwrap_err();
            assert_eq!(fs::read(&p).unwrap(), b"previous");
            assert!(leftovers(mnt).is_empty());
            assert_eq!(err.source.kind(), io::ErrorKind::StorageFull, "{err}");
        });
        let _ = std::process::Command::new("umount").arg(mnt).status();
        if let Err(panic) = outcome {
            std::panic::resume_unwind(panic);
        }
    }
}
