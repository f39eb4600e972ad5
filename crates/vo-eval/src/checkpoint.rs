//! Crash-safe checkpoints in a run directory.
//!
//! A checkpoint is the folder `RUN/checkpoint/` holding `model.safetensors`,
//! `optimizer.safetensors` and `state.json` (the caller's state plus the size and FNV-1a hash of
//! both tensor files). It is written as a whole into `RUN/.checkpoint.tmp/` (each file fsynced),
//! then swapped in by renames: `checkpoint → checkpoint.old`, `.checkpoint.tmp → checkpoint`,
//! and the old one removed. A run killed at any point leaves either a complete `checkpoint/` or a
//! complete `checkpoint.old/`; loading verifies the hashes, ignores the temporary folder and
//! falls back to `checkpoint.old/`, so a half-written file is never loaded.

use std::fs::{self, File};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// The folder of the current checkpoint inside a run directory.
pub const CHECKPOINT_DIR: &str = "checkpoint";
/// The previous checkpoint while a new one is being swapped in.
pub const OLD_CHECKPOINT_DIR: &str = "checkpoint.old";
/// Where a checkpoint is assembled before it is swapped in.
pub const TMP_CHECKPOINT_DIR: &str = ".checkpoint.tmp";
/// Model weights inside a checkpoint folder.
pub const MODEL_FILE: &str = "model.safetensors";
/// Optimiser state inside a checkpoint folder.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// Step, RNG/loader state and config inside a checkpoint folder.
pub const STATE_FILE: &str = "state.json";

/// Errors of checkpoint I/O.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// A file-system operation failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Writing a tensor file failed.
    #[error("writing {path}: {msg}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        msg: String,
    },
    /// No usable checkpoint was found.
    #[error("no usable checkpoint in {run_dir}: {reasons}")]
    NotFound {
        /// The run directory.
        run_dir: PathBuf,
        /// Why each candidate folder was rejected.
        reasons: String,
    },
}

/// Result alias for checkpoints.
pub type Result<T> = std::result::Result<T, CheckpointError>;

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Size and FNV-1a 64 hash of one checkpoint file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileDigest {
    /// File name inside the checkpoint folder.
    pub name: String,
    /// Length in bytes.
    pub bytes: u64,
    /// FNV-1a 64 of the contents, as 16 hex digits.
    pub fnv1a64: String,
}

/// What `state.json` holds: the caller's state and the digests of the tensor files.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Manifest<S> {
    format: u32,
    state: S,
    files: Vec<FileDigest>,
}

const MANIFEST_FORMAT: u32 = 1;

/// FNV-1a 64 of a file, streamed.
fn digest_file(path: &Path, name: &str) -> Result<FileDigest> {
    let mut f = File::open(path).map_err(io_err(path))?;
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut buf = vec![0u8; 1 << 20];
    let mut bytes = 0u64;
    loop {
        let n = f.read(&mut buf).map_err(io_err(path))?;
        if n == 0 {
            break;
        }
        bytes += n as u64;
        for &b in &buf[..n] {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    Ok(FileDigest {
        name: name.to_string(),
        bytes,
        fnv1a64: format!("{h:016x}"),
    })
}

fn fsync_path(path: &Path) -> Result<()> {
    File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(io_err(path))
}

/// Writes `bytes` to `path` and fsyncs it.
fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = File::create(path).map_err(io_err(path))?;
    f.write_all(bytes).map_err(io_err(path))?;
    f.sync_all().map_err(io_err(path))
}

/// Writes `bytes` to `path` atomically (the one helper every output of vo uses,
/// `vo_geometry::io::write_atomic`: per-process temp file, fsync, rename, nothing left on error).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    vo_geometry::io::write_atomic(path, bytes).map_err(|e| CheckpointError::Io {
        path: e.path,
        source: e.source,
    })
}

/// Writes the checkpoint's three files into the temp folder `tmp`, each fsynced.
fn assemble<S, FM, FO>(tmp: &Path, state: &S, write_model: FM, write_optimizer: FO) -> Result<()>
where
    S: Serialize,
    FM: FnOnce(&Path) -> std::result::Result<(), String>,
    FO: FnOnce(&Path) -> std::result::Result<(), String>,
{
    fs::create_dir_all(tmp).map_err(io_err(tmp))?;
    let model = tmp.join(MODEL_FILE);
    write_model(&model).map_err(|msg| CheckpointError::Write {
        path: model.clone(),
        msg,
    })?;
    fsync_path(&model)?;
    let opt = tmp.join(OPTIMIZER_FILE);
    write_optimizer(&opt).map_err(|msg| CheckpointError::Write {
        path: opt.clone(),
        msg,
    })?;
    fsync_path(&opt)?;
    let manifest = Manifest {
        format: MANIFEST_FORMAT,
        state,
        files: vec![
            digest_file(&model, MODEL_FILE)?,
            digest_file(&opt, OPTIMIZER_FILE)?,
        ],
    };
    let json = serde_json::to_vec_pretty(&manifest).map_err(|e| CheckpointError::Write {
        path: tmp.join(STATE_FILE),
        msg: e.to_string(),
    })?;
    write_synced(&tmp.join(STATE_FILE), &json)?;
    fsync_path(tmp)
}

/// Writes a checkpoint into `run_dir` crash-safely.
///
/// `write_model` and `write_optimizer` receive the path to write their safetensors file to.
pub fn save_checkpoint<S, FM, FO>(
    run_dir: &Path,
    state: &S,
    write_model: FM,
    write_optimizer: FO,
) -> Result<PathBuf>
where
    S: Serialize,
    FM: FnOnce(&Path) -> std::result::Result<(), String>,
    FO: FnOnce(&Path) -> std::result::Result<(), String>,
{
    let tmp = run_dir.join(TMP_CHECKPOINT_DIR);
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    // A failed write (a full disk) leaves the previous checkpoint as it was and no temp folder.
    if let Err(e) = assemble(&tmp, state, write_model, write_optimizer) {
        let _ = fs::remove_dir_all(&tmp);
        return Err(e);
    }

    let current = run_dir.join(CHECKPOINT_DIR);
    let old = run_dir.join(OLD_CHECKPOINT_DIR);
    if current.exists() {
        if old.exists() {
            fs::remove_dir_all(&old).map_err(io_err(&old))?;
        }
        fs::rename(&current, &old).map_err(io_err(&current))?;
    }
    fs::rename(&tmp, &current).map_err(io_err(&current))?;
    fsync_path(run_dir)?;
    if old.exists() {
        fs::remove_dir_all(&old).map_err(io_err(&old))?;
    }
    Ok(current)
}

/// A verified checkpoint: its folder (holding `model.safetensors` and `optimizer.safetensors`)
/// and the caller's state.
#[derive(Debug, Clone)]
pub struct LoadedCheckpoint<S> {
    /// The checkpoint folder.
    pub dir: PathBuf,
    /// The state saved with it.
    pub state: S,
}

impl<S> LoadedCheckpoint<S> {
    /// Path of the model weights.
    pub fn model_path(&self) -> PathBuf {
        self.dir.join(MODEL_FILE)
    }

    /// Path of the optimiser state.
    pub fn optimizer_path(&self) -> PathBuf {
        self.dir.join(OPTIMIZER_FILE)
    }
}

/// Reads one checkpoint folder and verifies the tensor files `verify` against its manifest.
fn load_dir<S: DeserializeOwned>(dir: &Path, verify: &[&str]) -> std::result::Result<S, String> {
    let state_path = dir.join(STATE_FILE);
    let text = fs::read(&state_path).map_err(|e| format!("{}: {e}", state_path.display()))?;
    let manifest: Manifest<S> = serde_json::from_slice(&text)
        .map_err(|e| format!("{}: malformed: {e}", state_path.display()))?;
    if manifest.format != MANIFEST_FORMAT {
        return Err(format!(
            "{}: format {} (this build reads {MANIFEST_FORMAT})",
            state_path.display(),
            manifest.format
        ));
    }
    for &name in verify {
        let want = manifest
            .files
            .iter()
            .find(|f| f.name == name)
            .ok_or_else(|| format!("{}: no digest for {name}", state_path.display()))?;
        let path = dir.join(name);
        let got = digest_file(&path, name).map_err(|e| e.to_string())?;
        if &got != want {
            return Err(format!(
                "{}: {} bytes, hash {} but state.json records {} bytes, hash {} (incomplete write?)",
                path.display(),
                got.bytes,
                got.fnv1a64,
                want.bytes,
                want.fnv1a64
            ));
        }
    }
    Ok(manifest.state)
}

/// True when `run_dir` holds a checkpoint folder (verified or not).
pub fn has_checkpoint(run_dir: &Path) -> bool {
    run_dir.join(CHECKPOINT_DIR).is_dir() || run_dir.join(OLD_CHECKPOINT_DIR).is_dir()
}

/// Finds the newest complete checkpoint of `run_dir`: `checkpoint/`, else `checkpoint.old/`
/// (left by a run killed mid-swap); the temporary folder is never read.
pub fn load_checkpoint<S: DeserializeOwned>(run_dir: &Path) -> Result<LoadedCheckpoint<S>> {
    find_checkpoint(run_dir, &[MODEL_FILE, OPTIMIZER_FILE])
}

/// [`load_checkpoint`] for a reader of the weights only (inference, evaluation, export): the
/// newest checkpoint folder whose state and model file are intact. The optimiser state, three
/// times the model's size, is neither read nor hashed (hashing it took ~0.5 s of every
/// `vo infer` or `vo eval-*` on the paper's networks).
pub fn load_checkpoint_weights<S: DeserializeOwned>(run_dir: &Path) -> Result<LoadedCheckpoint<S>> {
    find_checkpoint(run_dir, &[MODEL_FILE])
}

/// The first of `checkpoint/`, `checkpoint.old/` whose files `verify` match its manifest.
fn find_checkpoint<S: DeserializeOwned>(
    run_dir: &Path,
    verify: &[&str],
) -> Result<LoadedCheckpoint<S>> {
    let mut reasons = Vec::new();
    for name in [CHECKPOINT_DIR, OLD_CHECKPOINT_DIR] {
        let dir = run_dir.join(name);
        if !dir.is_dir() {
            reasons.push(format!("{} does not exist", dir.display()));
            continue;
        }
        match load_dir::<S>(&dir, verify) {
            Ok(state) => return Ok(LoadedCheckpoint { dir, state }),
            Err(why) => reasons.push(why),
        }
    }
    Err(CheckpointError::NotFound {
        run_dir: run_dir.to_path_buf(),
        reasons: reasons.join("; "),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    struct St {
        step: u64,
    }

    fn save(run: &Path, step: u64) {
        let model = format!("model at step {step}");
        let opt = format!("optimizer at step {step}");
        save_checkpoint(
            run,
            &St { step },
            |p| fs::write(p, model.as_bytes()).map_err(|e| e.to_string()),
            |p| fs::write(p, opt.as_bytes()).map_err(|e| e.to_string()),
        )
        .unwrap();
    }

    #[test]
    fn save_then_load_round_trips_and_replaces() {
        let dir = tempfile::tempdir().unwrap();
        save(dir.path(), 3);
        save(dir.path(), 6);
        let ck: LoadedCheckpoint<St> = load_checkpoint(dir.path()).unwrap();
        assert_eq!(ck.state, St { step: 6 });
        assert_eq!(
            fs::read_to_string(ck.model_path()).unwrap(),
            "model at step 6"
        );
        assert_eq!(
            fs::read_to_string(ck.optimizer_path()).unwrap(),
            "optimizer at step 6"
        );
        assert!(!dir.path().join(OLD_CHECKPOINT_DIR).exists());
        assert!(!dir.path().join(TMP_CHECKPOINT_DIR).exists());
    }

    #[test]
    fn stale_temp_folder_is_ignored() {
        let dir = tempfile::tempdir().unwrap();
        save(dir.path(), 3);
        // A run killed while assembling the next checkpoint leaves a partial temp folder.
        let tmp = dir.path().join(TMP_CHECKPOINT_DIR);
        fs::create_dir_all(&tmp).unwrap();
        fs::write(tmp.join(MODEL_FILE), b"half").unwrap();
        fs::write(tmp.join(STATE_FILE), b"{\"format\":1,\"sta").unwrap();
        let ck: LoadedCheckpoint<St> = load_checkpoint(dir.path()).unwrap();
        assert_eq!(ck.state.step, 3);
        // The next save replaces the stale folder.
        save(dir.path(), 4);
        assert_eq!(load_checkpoint::<St>(dir.path()).unwrap().state.step, 4);
    }

    #[test]
    fn half_written_file_falls_back_to_previous_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        save(dir.path(), 3);
        // Killed between the two renames: only checkpoint.old is complete ...
        fs::rename(
            dir.path().join(CHECKPOINT_DIR),
            dir.path().join(OLD_CHECKPOINT_DIR),
        )
        .unwrap();
        let ck: LoadedCheckpoint<St> = load_checkpoint(dir.path()).unwrap();
        assert_eq!(ck.state.step, 3);
        assert!(ck.dir.ends_with(OLD_CHECKPOINT_DIR));
        // ... and a checkpoint/ whose model file was truncated is rejected in favour of it.
        let cur = dir.path().join(CHECKPOINT_DIR);
        fs::create_dir_all(&cur).unwrap();
        for f in [MODEL_FILE, OPTIMIZER_FILE, STATE_FILE] {
            fs::copy(dir.path().join(OLD_CHECKPOINT_DIR).join(f), cur.join(f)).unwrap();
        }
        fs::write(cur.join(MODEL_FILE), b"model at st").unwrap();
        let ck: LoadedCheckpoint<St> = load_checkpoint(dir.path()).unwrap();
        assert!(ck.dir.ends_with(OLD_CHECKPOINT_DIR));
    }

    #[test]
    fn weights_only_loads_verify_the_model_and_skip_the_optimizer() {
        let dir = tempfile::tempdir().unwrap();
        save(dir.path(), 3);
        save(dir.path(), 5);
        let cur = dir.path().join(CHECKPOINT_DIR);
        // A damaged optimiser state: training falls back to the previous checkpoint, a
        // reader of the weights takes the current one, whose model is intact.
        fs::write(cur.join(OPTIMIZER_FILE), b"optimizer at").unwrap();
        fs::create_dir_all(dir.path().join(OLD_CHECKPOINT_DIR)).unwrap();
        save_old_copy(dir.path(), 3);
        assert_eq!(load_checkpoint::<St>(dir.path()).unwrap().state.step, 3);
        let ck = load_checkpoint_weights::<St>(dir.path()).unwrap();
        assert_eq!(ck.state.step, 5);
        assert!(ck.dir.ends_with(CHECKPOINT_DIR));
        // A damaged model is refused by both.
        fs::write(cur.join(MODEL_FILE), b"model at st").unwrap();
        assert_eq!(load_checkpoint::<St>(dir.path()).unwrap().state.step, 3);
        let ck = load_checkpoint_weights::<St>(dir.path()).unwrap();
        assert_eq!(ck.state.step, 3);
        assert!(ck.dir.ends_with(OLD_CHECKPOINT_DIR));
        fs::remove_dir_all(dir.path().join(OLD_CHECKPOINT_DIR)).unwrap();
        let err = load_checkpoint_weights::<St>(dir.path())
            .unwrap_err()
            .to_string();
        assert!(err.contains("model.safetensors: 11 bytes"), "{err}");
    }

    /// Writes a complete checkpoint of `step` as `checkpoint.old/` (what a run killed between
    /// the swap's renames leaves), keeping `checkpoint/` as it is.
    fn save_old_copy(run: &Path, step: u64) {
        let scratch = tempfile::tempdir().unwrap();
        save(scratch.path(), step);
        let old = run.join(OLD_CHECKPOINT_DIR);
        for f in [MODEL_FILE, OPTIMIZER_FILE, STATE_FILE] {
            fs::copy(scratch.path().join(CHECKPOINT_DIR).join(f), old.join(f)).unwrap();
        }
    }

    #[test]
    fn corrupt_only_checkpoint_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        save(dir.path(), 3);
        let model = dir.path().join(CHECKPOINT_DIR).join(MODEL_FILE);
        fs::write(&model, b"model at st").unwrap();
        let err = load_checkpoint::<St>(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("no usable checkpoint")
                && err.contains("model.safetensors: 11 bytes")
                && err.contains("incomplete write"),
            "{err}"
        );
        fs::write(dir.path().join(CHECKPOINT_DIR).join(STATE_FILE), b"{").unwrap();
        let err = load_checkpoint::<St>(dir.path()).unwrap_err().to_string();
        assert!(err.contains("state.json: malformed"), "{err}");
        let empty = tempfile::tempdir().unwrap();
        let err = load_checkpoint::<St>(empty.path()).unwrap_err().to_string();
        assert!(err.contains("checkpoint does not exist"), "{err}");
    }

    #[test]
    fn write_atomic_replaces_whole_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("config.json");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(fs::read_to_string(&p).unwrap(), "two");
        assert!(!dir.path().join(".config.json.tmp").exists());
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["config.json"], "no temporary file is left");
    }
}
