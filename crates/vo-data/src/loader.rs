//! The training loader (docs/protocols.md §5–6): N-frame snippets (target in the middle) from
//! odometry sequences or raw drives after static-frame removal, images resized to H×W with
//! intrinsics scaled, SfMLearner augmentation (random scale + crop, optional flip), and shuffled
//! batches in [−1, 1] decoded ahead by background threads.
//!
//! Batch `k` is a pure function of `(seed, k)`: the epoch order comes from a Pcg32 seeded with
//! `(seed, epoch)` and each snippet's augmentation from `(seed, k, slot)`, so a run resumed at
//! `start_batch = k` sees exactly the batches it would have seen.

use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use vo_geometry::rng::Pcg32;
use vo_geometry::PrincipalPoint;
use vo_geometry::{Intrinsics, Se3};

use crate::error::{DataError, Result};
use crate::image_io::load_rgb;
use crate::odometry::{odometry_frame_to_raw, OdometrySequence};
use crate::raw::RawDrive;
use crate::splits::StaticFrames;

/// How batches are made.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LoaderConfig {
    /// Output image height (128 in the paper).
    pub height: usize,
    /// Output image width (416 in the paper).
    pub width: usize,
    /// Frames per snippet (3 or 5); must match the dataset.
    pub num_frames: usize,
    /// Snippets per batch.
    pub batch_size: usize,
    /// Random scale U[1, 1.15) in x and y, then a random crop back to H×W.
    pub augment: bool,
    /// Random horizontal flip (probability 1/2, independent of `augment`).
    pub flip: bool,
    /// Batches decoded ahead in total (0 = decode in `next_batch`, no threads).
    pub prefetch: usize,
    /// Background decoding threads (0 = decode in `next_batch`, no threads).
    pub workers: usize,
    /// How `K`'s principal point follows the resize and the flip (docs/protocols.md §6: `scaled`).
    #[serde(default)]
    pub principal_point: PrincipalPoint,
}

impl Default for LoaderConfig {
    /// The paper's setting: 128×416, 3 frames, batch 4, augmentation with flips, 2 workers.
    fn default() -> Self {
        LoaderConfig {
            height: 128,
            width: 416,
            num_frames: 3,
            batch_size: 4,
            augment: true,
            flip: true,
            prefetch: 4,
            workers: 2,
            principal_point: PrincipalPoint::Scaled,
        }
    }
}

/// Which frames are dropped before snippets are formed.
#[derive(Debug, Clone, PartialEq)]
pub enum StaticRemoval {
    /// Keep every frame.
    None,
    /// SfMLearner's static-frame list (`DATE DRIVE FRAME` lines); odometry sequences 00–10 are
    /// matched to their raw drives, other sequences lose no frames.
    List(PathBuf),
    /// Keep a frame only when the camera moved at least this many metres (GT poses) since the
    /// last kept frame; needs GT poses.
    MotionThreshold(f64),
}

/// Which frames a snippet is made of.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct SnippetId {
    /// Sequence or drive name (`09`, `2011_09_26_drive_0001_sync`).
    pub sequence: String,
    /// Frame indices in temporal order; the target is the middle one.
    pub frames: Vec<usize>,
}

impl SnippetId {
    /// The target (middle) frame index.
    pub fn target(&self) -> usize {
        self.frames[self.frames.len() / 2]
    }
}

/// The frames of one sequence that snippets can be drawn from.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSequence {
    /// Sequence or drive name.
    pub name: String,
    /// Image path of every frame, in temporal order.
    pub image_paths: Vec<PathBuf>,
    /// Full-resolution intrinsics of those images.
    pub intrinsics: Intrinsics,
    /// GT poses `T_{world←cam}` per frame, if known.
    pub t_world_cam: Option<Vec<Se3>>,
    /// Raw-drive identity (drive without `_sync`, frame number) per frame, for static lists.
    pub raw_frames: Option<Vec<(String, u32)>>,
}

/// All snippets of a set of sequences.
#[derive(Debug, Clone)]
pub struct SnippetDataset {
    sequences: Vec<FrameSequence>,
    /// (sequence index, frame indices).
    snippets: Vec<(usize, Vec<usize>)>,
    num_frames: usize,
}

fn kept_frames(
    seq: &FrameSequence,
    removal: &StaticRemoval,
    list: Option<&StaticFrames>,
) -> Result<Vec<usize>> {
    let n = seq.image_paths.len();
    match removal {
        StaticRemoval::None => Ok((0..n).collect()),
        StaticRemoval::List(_) => {
            let list = list.expect("list read by the caller");
            Ok(match &seq.raw_frames {
                Some(raw) => (0..n)
                    .filter(|&i| !list.contains(&raw[i].0, raw[i].1))
                    .collect(),
                None => (0..n).collect(),
            })
        }
        StaticRemoval::MotionThreshold(thr) => {
            let poses = seq.t_world_cam.as_ref().ok_or_else(|| {
                DataError::Config(format!(
                    "sequence {}: static-frame removal by motion threshold needs GT poses",
                    seq.name
                ))
            })?;
            let pos = |i: usize| {
                let t = &poses[i].translation;
                [t.x, t.y, t.z]
            };
            let mut kept = Vec::new();
            for i in 0..n {
                let keep = match kept.last() {
                    None => true,
                    Some(&j) => {
                        let (a, b) = (pos(i), pos(j));
                        let d2: f64 = (0..3).map(|k| (a[k] - b[k]).powi(2)).sum();
                        d2.sqrt() >= *thr
                    }
                };
                if keep {
                    kept.push(i);
                }
            }
            Ok(kept)
        }
    }
}

impl SnippetDataset {
    /// Snippets of `num_frames` (odd, ≥ 3) consecutive remaining frames of each sequence.
    pub fn from_sequences(
        sequences: Vec<FrameSequence>,
        num_frames: usize,
        static_removal: &StaticRemoval,
    ) -> Result<Self> {
        if num_frames < 3 || num_frames & 1 == 0 {
            return Err(DataError::Config(format!(
                "snippets need an odd number of frames ≥ 3 (target in the middle), got {num_frames}"
            )));
        }
        if let StaticRemoval::MotionThreshold(t) = static_removal {
            if !(t.is_finite() && *t >= 0.0) {
                return Err(DataError::Config(format!(
                    "motion threshold must be ≥ 0 metres, got {t}"
                )));
            }
        }
        let list = match static_removal {
            StaticRemoval::List(p) => Some(StaticFrames::read(p)?),
            _ => None,
        };
        let mut snippets = Vec::new();
        for (si, seq) in sequences.iter().enumerate() {
            let kept = kept_frames(seq, static_removal, list.as_ref())?;
            if kept.len() >= num_frames {
                for w in kept.windows(num_frames) {
                    snippets.push((si, w.to_vec()));
                }
            }
        }
        Ok(SnippetDataset {
            sequences,
            snippets,
            num_frames,
        })
    }

    /// Snippets from KITTI odometry sequences `root/sequences/XX` (GT poses used when present).
    pub fn from_odometry(
        root: &Path,
        seqs: &[String],
        num_frames: usize,
        static_removal: &StaticRemoval,
    ) -> Result<Self> {
        let mut out = Vec::with_capacity(seqs.len());
        for name in seqs {
            let s = OdometrySequence::open(root, name)?;
            let poses = s.gt_poses();
            if matches!(static_removal, StaticRemoval::MotionThreshold(_)) && poses.is_none() {
                return Err(DataError::invalid(
                    s.poses_path(),
                    "static-frame removal by motion threshold needs GT poses, and this file is missing",
                ));
            }
            let raw_frames: Option<Vec<(String, u32)>> = (0..s.len())
                .map(|i| odometry_frame_to_raw(name, i).map(|(d, f)| (d.to_string(), f)))
                .collect();
            out.push(FrameSequence {
                name: name.clone(),
                image_paths: (0..s.len()).map(|i| s.image_path(i)).collect(),
                intrinsics: s.intrinsics(),
                t_world_cam: poses,
                raw_frames,
            });
        }
        Self::from_sequences(out, num_frames, static_removal)
    }

    /// Snippets from KITTI raw drives named `DATE_drive_DDDD[_sync]` under `root` (camera 2).
    pub fn from_raw(
        root: &Path,
        drives: &[String],
        num_frames: usize,
        static_removal: &StaticRemoval,
    ) -> Result<Self> {
        let mut out = Vec::with_capacity(drives.len());
        for name in drives {
            let d = RawDrive::open_named(root, name)?;
            out.push(FrameSequence {
                name: d.drive().to_string(),
                image_paths: (0..d.len()).map(|i| d.image_path(i)).collect(),
                intrinsics: d.intrinsics(),
                t_world_cam: None,
                raw_frames: Some(
                    (0..d.len())
                        .map(|i| (d.scene().to_string(), i as u32))
                        .collect(),
                ),
            });
        }
        Self::from_sequences(out, num_frames, static_removal)
    }

    /// Number of snippets.
    pub fn len(&self) -> usize {
        self.snippets.len()
    }

    /// Whether there are no snippets.
    pub fn is_empty(&self) -> bool {
        self.snippets.is_empty()
    }

    /// Frames per snippet.
    pub fn num_frames(&self) -> usize {
        self.num_frames
    }

    /// The sequences snippets are drawn from.
    pub fn sequences(&self) -> &[FrameSequence] {
        &self.sequences
    }

    /// Which frames snippet `i` is made of.
    pub fn snippet(&self, i: usize) -> SnippetId {
        let (s, f) = &self.snippets[i];
        SnippetId {
            sequence: self.sequences[*s].name.clone(),
            frames: f.clone(),
        }
    }

    /// Decodes snippet `i` with the given geometric transform: frames in [−1, 1] and the
    /// intrinsics.
    fn load(
        &self,
        i: usize,
        cfg: &LoaderConfig,
        aug: &Augmentation,
    ) -> Result<(Vec<Vec<f32>>, Intrinsics)> {
        let (s, frames) = &self.snippets[i];
        let seq = &self.sequences[*s];
        let (h, w) = (cfg.height, cfg.width);
        let (out_h, out_w) = (aug.scaled_h, aug.scaled_w);
        let mut out = Vec::with_capacity(frames.len());
        let mut k = None;
        for (slot, &f) in frames.iter().enumerate() {
            let path = &seq.image_paths[f];
            let img = load_rgb(path)?;
            if slot == frames.len() / 2 {
                k = Some(
                    seq.intrinsics
                        .resized(
                            out_w as f64 / img.width as f64,
                            out_h as f64 / img.height as f64,
                            cfg.principal_point,
                        )
                        .cropped(aug.offset_x as f64, aug.offset_y as f64),
                );
            }
            let img = img.resized(out_h, out_w);
            let img = img
                .cropped(aug.offset_x, aug.offset_y, w, h)
                .ok_or_else(|| {
                    DataError::Config("augmentation crop outside the scaled image".into())
                })?;
            let img = if aug.flip {
                img.flipped_horizontally()
            } else {
                img
            };
            out.push(img.data.into_iter().map(|v| 2.0 * v - 1.0).collect());
        }
        let mut k = k.expect("snippets have a middle frame");
        if aug.flip {
            k = k.flipped_with(w as f64, cfg.principal_point);
        }
        Ok((out, k))
    }
}

/// The random geometric transform applied to every frame of one snippet.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Augmentation {
    scaled_h: usize,
    scaled_w: usize,
    offset_x: usize,
    offset_y: usize,
    flip: bool,
}

impl Augmentation {
    fn sample(cfg: &LoaderConfig, rng: &mut Pcg32) -> Self {
        let (mut a, (h, w)) = (
            Augmentation {
                scaled_h: cfg.height,
                scaled_w: cfg.width,
                offset_x: 0,
                offset_y: 0,
                flip: false,
            },
            (cfg.height, cfg.width),
        );
        if cfg.augment {
            let sx = rng.range(1.0, 1.15);
            let sy = rng.range(1.0, 1.15);
            // SfMLearner truncates the scaled size.
            a.scaled_w = ((w as f64 * sx) as usize).max(w);
            a.scaled_h = ((h as f64 * sy) as usize).max(h);
            a.offset_y = rng.below((a.scaled_h - h + 1) as u64) as usize;
            a.offset_x = rng.below((a.scaled_w - w + 1) as u64) as usize;
        }
        if cfg.flip {
            a.flip = rng.uniform() < 0.5;
        }
        a
    }
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

const STREAM_ORDER: u64 = 0x0bde;
const STREAM_AUG: u64 = 0xa06;

/// The snippet order of `epoch`: a Pcg32 permutation seeded with `(seed, epoch)`.
pub fn epoch_order(len: usize, seed: u64, epoch: u64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..len).collect();
    Pcg32::new(splitmix(seed ^ splitmix(epoch)), STREAM_ORDER).shuffle(&mut order);
    order
}

/// One batch on the CPU, before it becomes tensors.
struct HostBatch {
    target: Vec<f32>,
    sources: Vec<Vec<f32>>,
    intrinsics: Vec<f32>,
    snippets: Vec<SnippetId>,
}

/// Which share of every batch a loader yields (data-parallel training, issue 23): of a batch of
/// B snippets, shard `index` of `count` takes slots `[index·B/count, (index+1)·B/count)`. Each
/// slot's augmentation is seeded by `(seed, k, slot)` with its slot in the whole batch, so the
/// shards together are exactly the batch one loader yields.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// This shard, `0..count`.
    pub index: usize,
    /// The number of shards; must divide the batch size.
    pub count: usize,
}

impl Shard {
    /// The whole batch.
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    /// The batch slots of this shard.
    pub fn slots(&self, batch_size: usize) -> std::ops::Range<usize> {
        let per = batch_size / self.count;
        self.index * per..(self.index + 1) * per
    }

    fn check(&self, batch_size: usize) -> Result<()> {
        if self.count == 0 || self.index >= self.count || !batch_size.is_multiple_of(self.count) {
            return Err(DataError::Config(format!(
                "shard {} of {} does not split a batch of {batch_size} evenly",
                self.index, self.count
            )));
        }
        Ok(())
    }
}

/// Batch `k` (its `slots`) as host data; `order_cache` holds the last epoch's order.
fn host_batch(
    ds: &SnippetDataset,
    cfg: &LoaderConfig,
    seed: u64,
    k: u64,
    slots: std::ops::Range<usize>,
    order_cache: &mut Option<(u64, Vec<usize>)>,
) -> Result<HostBatch> {
    let bpe = (ds.len() / cfg.batch_size) as u64;
    let (epoch, pos) = (k / bpe, (k % bpe) as usize);
    if order_cache.as_ref().map(|(e, _)| *e) != Some(epoch) {
        *order_cache = Some((epoch, epoch_order(ds.len(), seed, epoch)));
    }
    let order = &order_cache.as_ref().expect("just filled").1;
    let (b, n, plane) = (cfg.batch_size, cfg.num_frames, 3 * cfg.height * cfg.width);
    let taken = slots.len();
    let mut hb = HostBatch {
        target: Vec::with_capacity(taken * plane),
        sources: vec![Vec::with_capacity(taken * plane); n - 1],
        intrinsics: Vec::with_capacity(taken * 9),
        snippets: Vec::with_capacity(taken),
    };
    for slot in slots {
        let idx = order[pos * b + slot];
        let mut rng = Pcg32::new(
            splitmix(seed ^ splitmix(k ^ splitmix(slot as u64))),
            STREAM_AUG,
        );
        let aug = Augmentation::sample(cfg, &mut rng);
        let (frames, intr) = ds.load(idx, cfg, &aug)?;
        for (j, f) in frames.into_iter().enumerate() {
            match j.cmp(&(n / 2)) {
                std::cmp::Ordering::Equal => hb.target.extend_from_slice(&f),
                std::cmp::Ordering::Less => hb.sources[j].extend_from_slice(&f),
                std::cmp::Ordering::Greater => hb.sources[j - 1].extend_from_slice(&f),
            }
        }
        let m = intr.matrix();
        hb.intrinsics
            .extend((0..3).flat_map(|r| (0..3).map(move |c| m[(r, c)] as f32)));
        hb.snippets.push(ds.snippet(idx));
    }
    Ok(hb)
}

/// One training batch.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Target frames, `[B, 3, H, W]` f32 in [−1, 1].
    pub target: Tensor,
    /// Source frames in temporal order, N−1 tensors of `[B, 3, H, W]`.
    pub sources: Vec<Tensor>,
    /// `K` after resize/augmentation, `[B, 3, 3]` f32.
    pub intrinsics: Tensor,
    /// Which snippet each batch item is.
    pub snippets: Vec<SnippetId>,
}

fn to_batch(hb: HostBatch, cfg: &LoaderConfig, device: &Device) -> Result<Batch> {
    let b = hb.snippets.len();
    let shape = (b, 3, cfg.height, cfg.width);
    Ok(Batch {
        target: Tensor::from_vec(hb.target, shape, device)?,
        sources: hb
            .sources
            .into_iter()
            .map(|s| Tensor::from_vec(s, shape, device))
            .collect::<candle_core::Result<Vec<_>>>()?,
        intrinsics: Tensor::from_vec(hb.intrinsics, (b, 3, 3), device)?,
        snippets: hb.snippets,
    })
}

fn check_config(ds: &SnippetDataset, cfg: &LoaderConfig) -> Result<()> {
    if cfg.height == 0 || cfg.width == 0 || cfg.batch_size == 0 {
        return Err(DataError::Config(format!(
            "loader needs height, width and batch size > 0, got {}×{} batch {}",
            cfg.height, cfg.width, cfg.batch_size
        )));
    }
    if cfg.num_frames != ds.num_frames() {
        return Err(DataError::Config(format!(
            "loader asks for {}-frame snippets but the dataset has {}-frame snippets",
            cfg.num_frames,
            ds.num_frames()
        )));
    }
    if ds.len() < cfg.batch_size {
        return Err(DataError::Config(format!(
            "dataset has {} snippets, fewer than one batch of {}",
            ds.len(),
            cfg.batch_size
        )));
    }
    Ok(())
}

/// Batch `k` computed directly, without threads (the loader yields exactly this).
pub fn batch_at(
    ds: &SnippetDataset,
    cfg: &LoaderConfig,
    seed: u64,
    k: u64,
    device: &Device,
) -> Result<Batch> {
    batch_shard_at(ds, cfg, seed, k, Shard::WHOLE, device)
}

/// `shard`'s share of batch `k`, computed directly (a sharded loader yields exactly this).
pub fn batch_shard_at(
    ds: &SnippetDataset,
    cfg: &LoaderConfig,
    seed: u64,
    k: u64,
    shard: Shard,
    device: &Device,
) -> Result<Batch> {
    check_config(ds, cfg)?;
    shard.check(cfg.batch_size)?;
    let slots = shard.slots(cfg.batch_size);
    to_batch(host_batch(ds, cfg, seed, k, slots, &mut None)?, cfg, device)
}

struct Worker {
    rx: Option<Receiver<Result<HostBatch>>>,
    handle: Option<JoinHandle<()>>,
}

/// Yields batches `start_batch, start_batch + 1, …` forever (epochs roll over), decoded ahead
/// by background threads when `workers` and `prefetch` are > 0.
pub struct Loader {
    dataset: Arc<SnippetDataset>,
    cfg: LoaderConfig,
    seed: u64,
    next: u64,
    start_batch: u64,
    shard: Shard,
    device: Device,
    workers: Vec<Worker>,
    stop: Arc<AtomicBool>,
    waited: f64,
    order_cache: Option<(u64, Vec<usize>)>,
}

impl Loader {
    /// Starts a loader at batch `start_batch` (0 for a fresh run, the saved counter on resume).
    pub fn new(
        dataset: Arc<SnippetDataset>,
        cfg: LoaderConfig,
        seed: u64,
        start_batch: u64,
        device: Device,
    ) -> Result<Self> {
        Self::new_shard(dataset, cfg, seed, start_batch, Shard::WHOLE, device)
    }

    /// A loader of `shard`'s share of every batch (one worker of a data-parallel run).
    pub fn new_shard(
        dataset: Arc<SnippetDataset>,
        cfg: LoaderConfig,
        seed: u64,
        start_batch: u64,
        shard: Shard,
        device: Device,
    ) -> Result<Self> {
        check_config(&dataset, &cfg)?;
        shard.check(cfg.batch_size)?;
        let stop = Arc::new(AtomicBool::new(false));
        let mut workers = Vec::new();
        if cfg.workers > 0 && cfg.prefetch > 0 {
            let n = cfg.workers;
            let cap = cfg.prefetch.div_ceil(n).max(1);
            for w in 0..n {
                let (tx, rx) = sync_channel(cap);
                let (ds, cfg, stop) = (dataset.clone(), cfg.clone(), stop.clone());
                let handle = std::thread::Builder::new()
                    .name(format!("vo-loader-{w}"))
                    .spawn(move || {
                        let mut cache = None;
                        let mut k = start_batch + w as u64;
                        while !stop.load(Ordering::Relaxed) {
                            let r = std::panic::catch_unwind(AssertUnwindSafe(|| {
                                let slots = shard.slots(cfg.batch_size);
                                host_batch(&ds, &cfg, seed, k, slots, &mut cache)
                            }))
                            .unwrap_or_else(|_| Err(DataError::WorkerGone(w)));
                            let failed = r.is_err();
                            // A send fails only when the loader is gone: stop quietly.
                            if tx.send(r).is_err() || failed {
                                return;
                            }
                            k += n as u64;
                        }
                    })
                    .map_err(|e| DataError::Config(format!("cannot start loader thread: {e}")))?;
                workers.push(Worker {
                    rx: Some(rx),
                    handle: Some(handle),
                });
            }
        }
        Ok(Loader {
            dataset,
            cfg,
            seed,
            next: start_batch,
            start_batch,
            shard,
            device,
            workers,
            stop,
            waited: 0.0,
            order_cache: None,
        })
    }

    /// The next batch; a data error (unreadable image, …) is returned here, and the loader keeps
    /// returning errors afterwards instead of skipping the batch.
    pub fn next_batch(&mut self) -> Result<Batch> {
        let t0 = Instant::now();
        let hb = if self.workers.is_empty() {
            host_batch(
                &self.dataset,
                &self.cfg,
                self.seed,
                self.next,
                self.shard.slots(self.cfg.batch_size),
                &mut self.order_cache,
            )
        } else {
            let w = ((self.next - self.start_batch) % self.workers.len() as u64) as usize;
            match self.workers[w].rx.as_ref().map(|rx| rx.recv()) {
                Some(Ok(r)) => r,
                _ => Err(DataError::WorkerGone(w)),
            }
        };
        let out = hb.and_then(|hb| to_batch(hb, &self.cfg, &self.device));
        self.waited += t0.elapsed().as_secs_f64();
        if out.is_ok() {
            self.next += 1;
        }
        out
    }

    /// Total seconds spent inside `next_batch` (decoding or waiting for the workers).
    pub fn wait_seconds(&self) -> f64 {
        self.waited
    }

    /// Batches in one epoch (`len / batch_size`; the incomplete last batch is dropped).
    pub fn batches_per_epoch(&self) -> u64 {
        (self.dataset.len() / self.cfg.batch_size) as u64
    }

    /// The index of the batch the next `next_batch` returns (save it to resume).
    pub fn next_index(&self) -> u64 {
        self.next
    }

    /// The configuration in use.
    pub fn config(&self) -> &LoaderConfig {
        &self.cfg
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Dropping a receiver unblocks its worker's pending send, so every join returns.
        for w in &mut self.workers {
            w.rx.take();
        }
        for w in &mut self.workers {
            if let Some(h) = w.handle.take() {
                let _ = h.join();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image_io::RgbImage;
    use crate::odometry::tests::write_sequence;
    use crate::raw::tests::write_drive;

    fn cfg(batch: usize, augment: bool, flip: bool, workers: usize) -> LoaderConfig {
        LoaderConfig {
            height: 6,
            width: 18,
            num_frames: 3,
            batch_size: batch,
            augment,
            flip,
            prefetch: 2 * workers,
            workers,
            principal_point: PrincipalPoint::Scaled,
        }
    }

    fn odometry_fixture(n: usize) -> (tempfile::TempDir, Arc<SnippetDataset>) {
        let dir = tempfile::tempdir().unwrap();
        write_sequence(dir.path(), "00", n, 36, 12, Some(&|_| 1.0));
        write_sequence(dir.path(), "01", n, 36, 12, None);
        let ds = SnippetDataset::from_odometry(
            dir.path(),
            &["00".to_string(), "01".to_string()],
            3,
            &StaticRemoval::None,
        )
        .unwrap();
        (dir, Arc::new(ds))
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    fn same(a: &Batch, b: &Batch) -> bool {
        a.snippets == b.snippets
            && values(&a.target) == values(&b.target)
            && values(&a.intrinsics) == values(&b.intrinsics)
            && a.sources
                .iter()
                .zip(&b.sources)
                .all(|(x, y)| values(x) == values(y))
    }

    #[test]
    fn batch_shapes_ranges_and_temporal_order() {
        let (_dir, ds) = odometry_fixture(5);
        assert_eq!(ds.len(), 6);
        assert_eq!(
            ds.snippet(0),
            SnippetId {
                sequence: "00".into(),
                frames: vec![0, 1, 2]
            }
        );
        let mut l = Loader::new(ds.clone(), cfg(2, false, false, 0), 1, 0, Device::Cpu).unwrap();
        assert_eq!(l.batches_per_epoch(), 3);
        let b = l.next_batch().unwrap();
        assert_eq!(b.target.dims(), &[2, 3, 6, 18]);
        assert_eq!(b.sources.len(), 2);
        assert!(b.sources.iter().all(|s| s.dims() == [2, 3, 6, 18]));
        assert_eq!(b.intrinsics.dims(), &[2, 3, 3]);
        assert!(values(&b.target).iter().all(|v| (-1.0..=1.0).contains(v)));
        // Red = 10·frame + x; a 2:1 area shrink averages x = 0, 1 → 10·frame + 0.5.
        let plane = 3 * 6 * 18;
        for (item, id) in b.snippets.iter().enumerate() {
            let red = |t: &Tensor| values(t)[item * plane];
            let expect = |f: usize| 2.0 * (10.0 * f as f32 + 0.5) / 255.0 - 1.0;
            assert!((red(&b.target) - expect(id.target())).abs() < 1e-5);
            assert!((red(&b.sources[0]) - expect(id.frames[0])).abs() < 1e-5);
            assert!((red(&b.sources[1]) - expect(id.frames[2])).abs() < 1e-5);
        }
        // Intrinsics: P2 of the fixture scaled by 18/36 and 6/12.
        let k = values(&b.intrinsics);
        let expect = [
            718.856 * 0.5,
            0.0,
            607.1928 * 0.5,
            0.0,
            718.856 * 0.5,
            185.2157 * 0.5,
            0.0,
            0.0,
            1.0,
        ];
        for (a, e) in k[..9].iter().zip(expect) {
            assert!((*a as f64 - e).abs() < 1e-4, "{k:?}");
        }
        assert_eq!(l.next_index(), 1);
        assert!(l.wait_seconds() > 0.0);
    }

    #[test]
    fn augmented_intrinsics_and_pixels_match_a_hand_computation() {
        let (_dir, ds) = odometry_fixture(4);
        let c = cfg(2, true, true, 0);
        let (seed, k) = (5, 3);
        let b = batch_at(&ds, &c, seed, k, &Device::Cpu).unwrap();
        let kv = values(&b.intrinsics);
        let mut saw_flip = [false, false];
        let mut saw_scale = false;
        // Look at several batches so that both flip outcomes and a real crop are covered.
        for kk in 0..12u64 {
            for slot in 0..2 {
                let mut rng = Pcg32::new(
                    splitmix(seed ^ splitmix(kk ^ splitmix(slot as u64))),
                    STREAM_AUG,
                );
                let a = Augmentation::sample(&c, &mut rng);
                assert!(a.scaled_w >= 18 && a.scaled_w < 21 && a.scaled_h >= 6 && a.scaled_h < 7);
                saw_flip[a.flip as usize] = true;
                saw_scale |= a.scaled_w > 18;
            }
        }
        assert!(saw_flip[0] && saw_flip[1] && saw_scale);
        for slot in 0..2 {
            let mut rng = Pcg32::new(
                splitmix(seed ^ splitmix(k ^ splitmix(slot as u64))),
                STREAM_AUG,
            );
            let a = Augmentation::sample(&c, &mut rng);
            let (sx, sy) = (a.scaled_w as f64 / 36.0, a.scaled_h as f64 / 12.0);
            let mut cx = 607.1928 * sx - a.offset_x as f64;
            let cy = 185.2157 * sy - a.offset_y as f64;
            if a.flip {
                cx = 18.0 - cx;
            }
            let e = [718.856 * sx, 0.0, cx, 0.0, 718.856 * sy, cy, 0.0, 0.0, 1.0];
            for (g, e) in kv[9 * slot..9 * slot + 9].iter().zip(e) {
                assert!((*g as f64 - e).abs() < 1e-4, "slot {slot}: {kv:?} vs {e}");
            }
            // Pixels: resize to the scaled size, crop, flip, map to [−1, 1].
            let id = &b.snippets[slot];
            let seq = &ds.sequences()[if id.sequence == "00" { 0 } else { 1 }];
            let img: RgbImage = load_rgb(&seq.image_paths[id.target()]).unwrap();
            let mut img = img
                .resized(a.scaled_h, a.scaled_w)
                .cropped(a.offset_x, a.offset_y, 18, 6)
                .unwrap();
            if a.flip {
                img = img.flipped_horizontally();
            }
            let plane = 3 * 6 * 18;
            let got = &values(&b.target)[slot * plane..(slot + 1) * plane];
            for (g, e) in got.iter().zip(&img.data) {
                assert!((g - (2.0 * e - 1.0)).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn pixel_centre_intrinsics_by_hand() {
        let (_dir, ds) = odometry_fixture(4);
        let mut c = cfg(2, true, true, 0);
        c.principal_point = PrincipalPoint::PixelCentres;
        let (seed, k) = (5, 3);
        let b = batch_at(&ds, &c, seed, k, &Device::Cpu).unwrap();
        let kv = values(&b.intrinsics);
        let naive = values(
            &batch_at(&ds, &cfg(2, true, true, 0), seed, k, &Device::Cpu)
                .unwrap()
                .intrinsics,
        );
        for slot in 0..2 {
            let mut rng = Pcg32::new(
                splitmix(seed ^ splitmix(k ^ splitmix(slot as u64))),
                STREAM_AUG,
            );
            let a = Augmentation::sample(&c, &mut rng);
            let (sx, sy) = (a.scaled_w as f64 / 36.0, a.scaled_h as f64 / 12.0);
            let mut cx = (607.1928 + 0.5) * sx - 0.5 - a.offset_x as f64;
            let cy = (185.2157 + 0.5) * sy - 0.5 - a.offset_y as f64;
            if a.flip {
                cx = 17.0 - cx;
            }
            let e = [718.856 * sx, 0.0, cx, 0.0, 718.856 * sy, cy, 0.0, 0.0, 1.0];
            for (g, e) in kv[9 * slot..9 * slot + 9].iter().zip(e) {
                assert!((*g as f64 - e).abs() < 1e-4, "slot {slot}: {kv:?} vs {e}");
            }
            // Same focal lengths as the spec's rule; only the principal point moves.
            assert_eq!(kv[9 * slot], naive[9 * slot]);
            assert!((kv[9 * slot + 5] - naive[9 * slot + 5]).abs() > 0.1);
        }
        // The same pixels either way.
        assert_eq!(
            values(&b.target),
            values(
                &batch_at(&ds, &cfg(2, true, true, 0), seed, k, &Device::Cpu)
                    .unwrap()
                    .target
            )
        );
    }

    #[test]
    fn deterministic_per_seed_threaded_or_not_and_resumable() {
        let (_dir, ds) = odometry_fixture(6);
        let mut a = Loader::new(ds.clone(), cfg(3, true, true, 2), 9, 0, Device::Cpu).unwrap();
        let mut b = Loader::new(ds.clone(), cfg(3, true, true, 0), 9, 0, Device::Cpu).unwrap();
        let mut c = Loader::new(ds.clone(), cfg(3, true, true, 1), 10, 0, Device::Cpu).unwrap();
        assert_eq!(a.batches_per_epoch(), 2);
        let mut first = Vec::new();
        let mut differs = false;
        for _ in 0..5 {
            let (x, y, z) = (
                a.next_batch().unwrap(),
                b.next_batch().unwrap(),
                c.next_batch().unwrap(),
            );
            assert!(same(&x, &y));
            differs |= !same(&x, &z);
            first.push(x);
        }
        assert!(differs, "a different seed gives different batches");
        // Every snippet appears once per epoch.
        let mut epoch0: Vec<SnippetId> =
            first[..2].iter().flat_map(|b| b.snippets.clone()).collect();
        epoch0.sort_by_key(|s| (s.sequence.clone(), s.frames.clone()));
        epoch0.dedup();
        assert_eq!(epoch0.len(), 6);
        // Resume at batch 3 (second epoch).
        let mut r = Loader::new(ds.clone(), cfg(3, true, true, 2), 9, 3, Device::Cpu).unwrap();
        assert!(same(&r.next_batch().unwrap(), &first[3]));
        assert!(same(&r.next_batch().unwrap(), &first[4]));
        assert!(same(
            &batch_at(&ds, &cfg(3, true, true, 0), 9, 2, &Device::Cpu).unwrap(),
            &first[2]
        ));
    }

    #[test]
    fn shards_together_are_the_whole_batch_and_bad_shards_are_errors() {
        let (_dir, ds) = odometry_fixture(6);
        let c = cfg(4, true, true, 0);
        for k in [0, 3] {
            let whole = batch_at(&ds, &c, 9, k, &Device::Cpu).unwrap();
            let mut loaders: Vec<Loader> = (0..2)
                .map(|i| {
                    let shard = Shard { index: i, count: 2 };
                    Loader::new_shard(ds.clone(), cfg(4, true, true, 1), 9, k, shard, Device::Cpu)
                        .unwrap()
                })
                .collect();
            let parts: Vec<Batch> = loaders
                .iter_mut()
                .map(|l| l.next_batch().unwrap())
                .collect();
            for (i, p) in parts.iter().enumerate() {
                let direct =
                    batch_shard_at(&ds, &c, 9, k, Shard { index: i, count: 2 }, &Device::Cpu);
                assert!(same(p, &direct.unwrap()), "shard {i} of batch {k}");
                assert_eq!(p.target.dims()[0], 2);
            }
            let cat = |f: fn(&Batch) -> &Tensor| {
                values(&Tensor::cat(&[f(&parts[0]), f(&parts[1])], 0).unwrap())
            };
            assert_eq!(cat(|b| &b.target), values(&whole.target));
            assert_eq!(cat(|b| &b.sources[1]), values(&whole.sources[1]));
            assert_eq!(cat(|b| &b.intrinsics), values(&whole.intrinsics));
            let ids: Vec<SnippetId> = parts.iter().flat_map(|p| p.snippets.clone()).collect();
            assert_eq!(ids, whole.snippets);
        }
        let err = batch_shard_at(&ds, &c, 9, 0, Shard { index: 0, count: 3 }, &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("shard 0 of 3 does not split a batch of 4 evenly"),
            "{err}"
        );
    }

    #[test]
    fn static_frames_are_skipped() {
        let dir = tempfile::tempdir().unwrap();
        // Sequence 08 frame i is raw 2011_09_30_drive_0028 frame 1100 + i.
        write_sequence(
            dir.path(),
            "08",
            6,
            8,
            4,
            Some(&|i| if i == 2 || i == 3 { 0.0 } else { 1.0 }),
        );
        let list = dir.path().join("static_frames.txt");
        std::fs::write(&list, "2011_09_30 2011_09_30_drive_0028_sync 0000001102\n").unwrap();
        let seqs = ["08".to_string()];
        let ds =
            SnippetDataset::from_odometry(dir.path(), &seqs, 3, &StaticRemoval::List(list.clone()))
                .unwrap();
        let frames: Vec<Vec<usize>> = (0..ds.len()).map(|i| ds.snippet(i).frames).collect();
        assert_eq!(frames, vec![vec![0, 1, 3], vec![1, 3, 4], vec![3, 4, 5]]);
        // Motion threshold: frames 2 and 3 did not move from frame 1.
        let ds = SnippetDataset::from_odometry(
            dir.path(),
            &seqs,
            3,
            &StaticRemoval::MotionThreshold(0.5),
        )
        .unwrap();
        let frames: Vec<Vec<usize>> = (0..ds.len()).map(|i| ds.snippet(i).frames).collect();
        assert_eq!(frames, vec![vec![0, 1, 4], vec![1, 4, 5]]);
        let ds = SnippetDataset::from_odometry(dir.path(), &seqs, 5, &StaticRemoval::None).unwrap();
        assert_eq!(ds.len(), 2);
        assert_eq!(ds.snippet(1).target(), 3);
        // Raw drives use the list directly.
        write_drive(dir.path(), "2011_09_26_drive_0001_sync", 5, 8, 4);
        std::fs::write(&list, "2011_09_26 2011_09_26_drive_0001_sync 0000000001\n").unwrap();
        let ds = SnippetDataset::from_raw(
            dir.path(),
            &["2011_09_26_drive_0001_sync".to_string()],
            3,
            &StaticRemoval::List(list.clone()),
        )
        .unwrap();
        assert_eq!(ds.len(), 2);
        assert_eq!(
            ds.snippet(0),
            SnippetId {
                sequence: "2011_09_26_drive_0001_sync".into(),
                frames: vec![0, 2, 3]
            }
        );
        let msg = SnippetDataset::from_raw(
            dir.path(),
            &["2011_09_26_drive_0001".to_string()],
            3,
            &StaticRemoval::MotionThreshold(0.1),
        )
        .unwrap_err()
        .to_string();
        assert!(msg.contains("needs GT poses"), "{msg}");
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        let (dir, ds) = odometry_fixture(4);
        let msg = Loader::new(
            ds.clone(),
            LoaderConfig {
                num_frames: 5,
                ..cfg(2, false, false, 0)
            },
            0,
            0,
            Device::Cpu,
        )
        .err()
        .unwrap()
        .to_string();
        assert!(msg.contains("5-frame") && msg.contains("3-frame"), "{msg}");
        let msg = Loader::new(ds.clone(), cfg(5, false, false, 0), 0, 0, Device::Cpu)
            .err()
            .unwrap()
            .to_string();
        assert!(msg.contains("fewer than one batch"), "{msg}");
        let msg =
            SnippetDataset::from_odometry(dir.path(), &["00".into()], 4, &StaticRemoval::None)
                .unwrap_err()
                .to_string();
        assert!(msg.contains("odd number"), "{msg}");
        let msg = SnippetDataset::from_odometry(
            dir.path(),
            &["01".into()],
            3,
            &StaticRemoval::MotionThreshold(1.0),
        )
        .unwrap_err()
        .to_string();
        assert!(
            msg.contains("poses/01.txt") && msg.contains("motion threshold"),
            "{msg}"
        );
        let msg = SnippetDataset::from_odometry(
            dir.path(),
            &["00".into()],
            3,
            &StaticRemoval::List(dir.path().join("no_list.txt")),
        )
        .unwrap_err()
        .to_string();
        assert!(msg.contains("no_list.txt"), "{msg}");
        // A corrupt image surfaces from next_batch (threaded), again on the next call, and never
        // hangs.
        for f in 0..4 {
            std::fs::write(
                dir.path().join(format!("sequences/00/image_2/{f:06}.png")),
                b"not a png",
            )
            .unwrap();
            std::fs::write(
                dir.path().join(format!("sequences/01/image_2/{f:06}.png")),
                b"not a png",
            )
            .unwrap();
        }
        let mut l = Loader::new(ds.clone(), cfg(2, true, true, 2), 0, 0, Device::Cpu).unwrap();
        let msg = l.next_batch().unwrap_err().to_string();
        assert!(
            msg.contains(".png") && msg.contains("cannot decode"),
            "{msg}"
        );
        assert!(l.next_batch().is_err());
        assert!(l.next_batch().is_err());
        drop(l);
    }

    #[test]
    fn config_round_trips_through_json() {
        let c = LoaderConfig::default();
        assert_eq!(
            (c.height, c.width, c.num_frames, c.batch_size),
            (128, 416, 3, 4)
        );
        let s = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<LoaderConfig>(&s).unwrap(), c);
    }
}
