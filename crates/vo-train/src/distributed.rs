//! Data-parallel training (docs/protocols.md §5 "Several workers"; issue 23): N workers, one
//! per process (or thread), each computing the loss and gradients of its shard of the same
//! global batch a single worker would draw, then one all-reduce per step.
//!
//! - Batches: rank r of N takes slots `[r·B/N, (r+1)·B/N)` of global batch k
//!   ([`vo_data::loader::Shard`]); augmentation is seeded per slot, so the shards are exactly
//!   the single worker's batch.
//! - Gradients: every trainable gradient flattened into one tensor (name order), with a short
//!   tail (non-finite flag, stop request, loss terms, which variables had a gradient), summed
//!   once, then scaled by 1/N: each rank's loss is its shard's mean, so the mean of the N shard
//!   gradients is the gradient of the global batch's mean.
//! - Every rank applies the same AMSGrad step to the same weights, and skips it together: the
//!   finiteness decision is the summed flag plus a finiteness check of the summed gradient.
//! - Weights (BatchNorm statistics included) are broadcast from rank 0 at the start; BatchNorm
//!   running statistics are broadcast from rank 0 after every step, as PyTorch DDP does with its
//!   buffers (each rank's statistics follow its own shard; rank 0's are the ones checkpointed).
//! - Rank 0 alone writes the run directory (`run.rs`).

use candle_core::{DType, Tensor};
use vo_kernels::finite::all_finite;
use vo_models::init::{is_running_stat, named_vars};
use vo_models::trainable_vars;

use crate::collective::Collective;
use crate::losses::LossValues;
use crate::trainer::{Result, StepOutcome, Trainer};

/// Relative tolerance between the losses of N workers and of one worker on the same batch:
/// the shards' convolutions and means round differently from the whole batch's (f32). Measured
/// 1.1e-7 (2 workers against 1, tiny preset, 3 steps; 2026-12-24), so 1e-6 leaves ~10×.
pub const LOSS_TOL: f64 = 1e-6;
/// Tolerance of the weights after a few steps, relative to the largest weight: AMSGrad divides
/// by √v̂, so a gradient element near zero whose f32 rounding differs moves its weight by up to
/// lr·(rounding / ε). Measured max |Δw| = 1.5e-7 of max |w| = 4.0, i.e. 3.6e-8 relative (same
/// run), so 1e-6 leaves ~25× for other CPUs' kernel paths.
pub const WEIGHT_TOL: f32 = 1e-6;

/// Replaces the values of `vars` by rank 0's, in one broadcast (nothing when `vars` is empty).
fn broadcast_vars(vars: &[(String, candle_core::Var)], comm: &mut dyn Collective) -> Result<()> {
    if vars.is_empty() {
        return Ok(());
    }
    let flat = Tensor::cat(
        &vars
            .iter()
            .map(|(_, v)| v.as_tensor().flatten_all())
            .collect::<candle_core::Result<Vec<_>>>()?,
        0,
    )?;
    let got = comm.broadcast(&flat, 0)?;
    let mut off = 0;
    for (_, v) in vars {
        let n = v.elem_count();
        v.set(&got.narrow(0, off, n)?.reshape(v.dims())?)?;
        off += n;
    }
    Ok(())
}

/// Every variable (weights and BatchNorm statistics) takes rank 0's value: the start of a run,
/// so that `--init`, a resume or a seed difference can never leave the ranks apart.
pub fn broadcast_weights(trainer: &Trainer, comm: &mut dyn Collective) -> Result<()> {
    broadcast_vars(&named_vars(trainer.varmap()), comm)
}

/// BatchNorm running statistics take rank 0's values (after every step).
fn sync_running_stats(trainer: &Trainer, comm: &mut dyn Collective) -> Result<()> {
    let stats: Vec<_> = named_vars(trainer.varmap())
        .into_iter()
        .filter(|(n, _)| is_running_stat(n))
        .collect();
    broadcast_vars(&stats, comm)
}

/// Tail slots after the gradients: non-finite flag, stop request, then the five loss terms as
/// (f32 high part, f32 remainder) pairs so their f64 mean survives the f32 all-reduce.
const TAIL_FLAGS: usize = 2;
const TAIL_LOSS: usize = 10;

fn split_f64(x: f64) -> [f32; 2] {
    let hi = x as f32;
    [hi, (x - hi as f64) as f32]
}

fn loss_terms(l: &LossValues) -> [f64; 5] {
    [l.total, l.photometric, l.ssim, l.smoothness, l.mask]
}

/// One data-parallel step on this rank's `shard` of the global batch: local gradients, one
/// all-reduce, the shared AMSGrad update, BatchNorm statistics from rank 0. `stop` is this
/// rank's stop request; the second value says whether any rank asked to stop (every rank then
/// stops after this step). The outcome's loss is the global batch's (the mean over ranks).
pub fn data_parallel_step(
    trainer: &mut Trainer,
    shard: &vo_data::loader::Batch,
    comm: &mut dyn Collective,
    stop: bool,
) -> Result<(StepOutcome, bool)> {
    let local = trainer.local_gradients(shard)?;
    let vars = trainable_vars(trainer.varmap());
    let device = trainer.device().clone();
    let mine = local.grads.as_ref().filter(|_| local.finite);
    let mut parts = Vec::with_capacity(vars.len() + 1);
    let mut present = Vec::with_capacity(vars.len());
    for (_, v) in &vars {
        match mine.and_then(|g| g.get(v)) {
            Some(g) => {
                parts.push(g.flatten_all()?.to_dtype(DType::F32)?);
                present.push(1.0_f32);
            }
            // No gradient here: zeros keep the layout; the presence count tells the others.
            None => {
                parts.push(Tensor::zeros(v.elem_count(), DType::F32, &device)?);
                present.push(0.0);
            }
        }
    }
    let mut tail = vec![f32::from(!local.finite), f32::from(stop)];
    for x in loss_terms(&local.loss) {
        tail.extend(split_f64(x));
    }
    tail.extend(present);
    let grad_len: usize = vars.iter().map(|(_, v)| v.elem_count()).sum();
    parts.push(Tensor::new(tail.as_slice(), &device)?);
    let summed = comm.all_reduce_sum(&Tensor::cat(&parts, 0)?)?;
    let tail: Vec<f32> = summed
        .narrow(0, grad_len, summed.dim(0)? - grad_len)?
        .to_vec1()?;
    let n = comm.world_size() as f64;
    let mean = |i: usize| {
        let j = TAIL_FLAGS + 2 * i;
        (tail[j] as f64 + tail[j + 1] as f64) / n
    };
    let loss = LossValues {
        total: mean(0),
        photometric: mean(1),
        ssim: mean(2),
        smoothness: mean(3),
        mask: mean(4),
    };
    let stop_all = tail[1] > 0.0;
    let grad_sum = summed.narrow(0, 0, grad_len)?;
    // Every rank sees the same sum, so every rank takes the same decision.
    let finite = tail[0] == 0.0 && loss.is_finite() && all_finite(&grad_sum)?;
    let grads = match (finite, local.grads) {
        (true, Some(mut store)) => {
            let scaled = grad_sum.affine(1.0 / n, 0.0)?;
            let had = &tail[TAIL_FLAGS + TAIL_LOSS..];
            let mut off = 0;
            for ((_, v), &count) in vars.iter().zip(had) {
                let k = v.elem_count();
                if count > 0.0 {
                    let g = scaled.narrow(0, off, k)?.reshape(v.dims())?;
                    store.insert(v.as_tensor(), g.to_dtype(v.dtype())?);
                }
                off += k;
            }
            Some(store)
        }
        _ => None,
    };
    let outcome = trainer.apply_update(loss, grads.as_ref(), finite)?;
    sync_running_stats(trainer, comm)?;
    Ok((outcome, stop_all))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::load_checkpoint;
    use crate::collective::ThreadGroup;
    use crate::run::tests::tiny_config;
    use crate::rundir::{read_metrics, METRICS_FILE};
    use crate::{train_run, train_run_group, RunOptions, RunStart, RunSummary, TrainState};
    use candle_core::Device;
    use std::path::Path;
    use std::sync::atomic::AtomicBool;
    use std::time::Duration;

    fn opts(dir: &Path, start: RunStart) -> RunOptions {
        RunOptions {
            run_dir: dir.to_path_buf(),
            start,
            progress: false,
            device: Device::Cpu,
        }
    }

    /// A run of `world` workers, one thread each, over an in-process group.
    fn run_group(dir: &Path, start: RunStart, world: usize) -> Vec<RunSummary> {
        let handles: Vec<_> = ThreadGroup::with_timeout(world, Duration::from_secs(120))
            .into_iter()
            .map(|mut member| {
                let o = opts(dir, start.clone());
                std::thread::spawn(move || {
                    train_run_group(o, &AtomicBool::new(false), &mut member).unwrap()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    }

    fn two_workers(steps: u64) -> RunStart {
        let mut c = tiny_config(steps);
        c.world_size = 2;
        RunStart::New(Box::new(c))
    }

    /// The checkpoint's trainable weights, in name order.
    fn saved_weights(dir: &Path) -> Vec<f32> {
        let ck = load_checkpoint::<TrainState>(dir).unwrap();
        let t = Trainer::from_checkpoint(&ck, Device::Cpu).unwrap();
        trainable_vars(t.varmap())
            .iter()
            .flat_map(|(_, v)| v.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect()
    }

    #[test]
    fn a_loss_survives_the_f32_all_reduce_as_two_parts() {
        let x = 0.123_456_789_012_345_f64;
        let [hi, lo] = split_f64(x);
        assert!((hi as f64 + lo as f64 - x).abs() < 1e-14);
        assert!((hi as f64 - x).abs() > 1e-10, "one f32 alone would not do");
    }

    #[test]
    fn two_workers_with_half_batches_take_the_single_workers_steps() {
        let tmp = tempfile::tempdir().unwrap();
        let (one, two) = (tmp.path().join("one"), tmp.path().join("two"));
        train_run(opts(&one, RunStart::New(Box::new(tiny_config(3))))).unwrap();
        let s = run_group(&two, two_workers(3), 2);
        assert_eq!(s[0].end_step, 3);
        assert_eq!(s[1].end_step, 3);
        // Rank 1 wrote nothing of its own; config.json names the world size.
        let cfg = std::fs::read_to_string(two.join(crate::rundir::CONFIG_FILE)).unwrap();
        assert!(cfg.contains("\"world_size\": 2"), "{cfg}");
        let (ra, rb) = (
            read_metrics(&one.join(METRICS_FILE)).unwrap(),
            read_metrics(&two.join(METRICS_FILE)).unwrap(),
        );
        assert_eq!(ra.len(), 3);
        assert_eq!(rb.len(), 3);
        let mut worst_rel = 0f64;
        for (a, b) in ra.iter().zip(&rb) {
            let rel = (a.loss.total - b.loss.total).abs() / a.loss.total;
            assert!(
                rel < LOSS_TOL,
                "step {}: {} vs {}",
                a.step,
                a.loss.total,
                b.loss.total
            );
            worst_rel = worst_rel.max(rel);
        }
        eprintln!("loss relative difference: {worst_rel:e}");
        let (wa, wb) = (saved_weights(&one), saved_weights(&two));
        let scale = wa.iter().fold(0f32, |m, x| m.max(x.abs()));
        let worst = wa
            .iter()
            .zip(&wb)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        eprintln!("max |Δw| = {worst:e} of max |w| = {scale}");
        assert!(
            worst <= WEIGHT_TOL * scale,
            "max |Δw| = {worst:e}, max |w| = {scale}"
        );
        let init = Trainer::new(tiny_config(3), Device::Cpu).unwrap();
        let w0: Vec<f32> = trainable_vars(init.varmap())
            .iter()
            .flat_map(|(_, v)| v.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect();
        let moved = w0
            .iter()
            .zip(&wa)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(
            moved > 100.0 * worst.max(1e-9),
            "the steps moved the weights by {moved:e}"
        );
    }

    #[test]
    fn a_resumed_two_worker_run_continues_like_an_uninterrupted_one() {
        let tmp = tempfile::tempdir().unwrap();
        let (straight, split) = (tmp.path().join("straight"), tmp.path().join("split"));
        run_group(&straight, two_workers(4), 2);
        run_group(&split, two_workers(2), 2);
        let r = run_group(&split, RunStart::Resume { steps: Some(4) }, 2);
        assert_eq!((r[0].start_step, r[0].end_step), (2, 4));
        assert_eq!((r[1].start_step, r[1].end_step), (2, 4));
        let (ra, rb) = (
            read_metrics(&straight.join(METRICS_FILE)).unwrap(),
            read_metrics(&split.join(METRICS_FILE)).unwrap(),
        );
        assert_eq!(ra.len(), 4);
        for (a, b) in ra.iter().zip(&rb) {
            assert_eq!((a.step, a.loss), (b.step, b.loss));
        }
        assert!(saved_weights(&straight) == saved_weights(&split));
        // A group of another size cannot continue it.
        let members = ThreadGroup::with_timeout(1, Duration::from_secs(5));
        let mut m = members.into_iter().next().unwrap();
        let err = train_run_group(
            opts(&split, RunStart::Resume { steps: Some(5) }),
            &AtomicBool::new(false),
            &mut m,
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("trains with 2 worker(s) (--world-size 2), this group has 1"),
            "{err}"
        );
    }

    #[test]
    fn a_stop_on_one_rank_stops_every_rank_after_the_same_step() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("r");
        let handles: Vec<_> = ThreadGroup::with_timeout(2, Duration::from_secs(120))
            .into_iter()
            .map(|mut member| {
                let o = opts(&dir, two_workers(5));
                std::thread::spawn(move || {
                    // Rank 1 alone was asked to stop.
                    let stop = AtomicBool::new(member.rank() == 1);
                    train_run_group(o, &stop, &mut member).unwrap()
                })
            })
            .collect();
        let s: Vec<RunSummary> = handles.into_iter().map(|h| h.join().unwrap()).collect();
        assert!(s.iter().all(|s| s.interrupted && s.end_step == 1));
        assert_eq!(load_checkpoint::<TrainState>(&dir).unwrap().state.step, 1);
    }
}
