//! The NCCL collective (issue 23; docs/protocols.md §5 "Several workers"): one process per GPU,
//! behind the `nccl` feature. Rank 0 makes the `ncclUniqueId` and hands it to the others through
//! the rendezvous — a FILE it writes atomically (`vo_geometry::io::write_atomic`), or HOST:PORT
//! where it serves the id to each rank that connects — and every rank then joins the
//! communicator with `Comm::from_rank` on its device's stream. The tensors never leave the GPU:
//! the all-reduce and the broadcast run on candle's stream, ordered with the step's kernels.
//!
//! Unlike `combine`'s rank-order sum, NCCL picks its own summation order (ring or tree), so its
//! sums can differ from the threads/TCP groups' in the last bits; every rank still receives the
//! same buffer from the final gather of the ring.
//!
//! Verified here: the rendezvous (file and TCP, its timeouts and its errors), on the CPU; it
//! compiles and links against NCCL. Not verified here: the NCCL calls themselves, which need a
//! GPU (scripts/gpu-check.sh runs a single-rank group).

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

use candle_core::cuda::cudarc::driver::CudaSlice;
use candle_core::cuda::cudarc::nccl::{Comm, Id, ReduceOp};
use candle_core::{CpuStorage, CudaStorage, CustomOp1, DType, Device, Layout, Shape, Tensor};

use super::{Collective, CollectiveError};

/// Bytes of an `ncclUniqueId`.
pub const ID_LEN: usize = 128;

/// The first line of a rendezvous file, so a stray file is not taken for an id.
const FILE_MAGIC: &str = "vo-nccl-id v1";

/// A rendezvous file older than this when a rank starts waiting is a previous run's, not ours.
const STALE_AFTER: Duration = Duration::from_secs(30);

/// How often a waiting rank looks again.
const POLL: Duration = Duration::from_millis(50);

/// Errors of the NCCL group (converted into [`CollectiveError`] at the trait).
#[derive(Debug, thiserror::Error)]
pub enum NcclError {
    /// The rendezvous could not be written, read or reached.
    #[error("rendezvous {at}: {msg}")]
    Rendezvous {
        /// The file or HOST:PORT.
        at: String,
        /// What went wrong.
        msg: String,
    },
    /// Rank 0's id did not come within the timeout.
    #[error("rendezvous {at}: no NCCL id from rank 0 within {secs} s")]
    Timeout {
        /// The file or HOST:PORT.
        at: String,
        /// The timeout in seconds.
        secs: f64,
    },
    /// The group or a tensor is not what NCCL takes (CPU device, dtype, rank out of range).
    #[error("nccl: {0}")]
    Invalid(String),
    /// An NCCL call failed.
    #[error("nccl: {op} failed: {code}")]
    Call {
        /// The call.
        op: &'static str,
        /// NCCL's result code.
        code: String,
    },
    /// A tensor could not be read or made.
    #[error("nccl tensor: {0}")]
    Tensor(#[from] candle_core::Error),
}

impl From<NcclError> for CollectiveError {
    fn from(e: NcclError) -> Self {
        match e {
            NcclError::Rendezvous { at, msg } => CollectiveError::Rendezvous { at, msg },
            NcclError::Timeout { at, secs } => CollectiveError::Rendezvous {
                at,
                msg: format!("no NCCL id from rank 0 within {secs} s"),
            },
            NcclError::Tensor(t) => CollectiveError::Tensor(t),
            other => CollectiveError::Invalid(other.to_string()),
        }
    }
}

/// Where the ranks meet: a file path, or `HOST:PORT` (anything that parses as a socket address
/// or has a `:PORT` suffix with a numeric port and no `/`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NcclRendezvous {
    /// A file every rank can read (a shared file system across nodes).
    File(PathBuf),
    /// Rank 0 listens here; the others connect.
    Tcp(String),
}

impl NcclRendezvous {
    /// Parses `--rendezvous FILE|HOST:PORT`.
    pub fn parse(s: &str) -> NcclRendezvous {
        let tcp = !s.contains('/')
            && s.rsplit_once(':')
                .is_some_and(|(h, p)| !h.is_empty() && p.parse::<u16>().is_ok());
        if tcp {
            NcclRendezvous::Tcp(s.to_string())
        } else {
            NcclRendezvous::File(PathBuf::from(s))
        }
    }

    fn at(&self) -> String {
        match self {
            NcclRendezvous::File(p) => p.display().to_string(),
            NcclRendezvous::Tcp(a) => a.clone(),
        }
    }

    /// Rank 0: makes `id` known to `world_size − 1` ranks (the TCP form returns once each of
    /// them has fetched it, or fails after `timeout`).
    pub fn publish(
        &self,
        id: &[u8; ID_LEN],
        world_size: usize,
        timeout: Duration,
    ) -> Result<(), NcclError> {
        match self {
            NcclRendezvous::File(p) => {
                let body = format!("{FILE_MAGIC}\n{}\n", hex(id));
                vo_geometry::io::write_atomic(p, body.as_bytes()).map_err(|e| {
                    NcclError::Rendezvous {
                        at: self.at(),
                        msg: e.to_string(),
                    }
                })
            }
            NcclRendezvous::Tcp(addr) => serve_id(addr, id, world_size - 1, timeout),
        }
    }

    /// Ranks 1…: waits up to `timeout` for rank 0's id.
    pub fn fetch(&self, timeout: Duration) -> Result<[u8; ID_LEN], NcclError> {
        let start = Instant::now();
        let not_before = SystemTime::now() - STALE_AFTER;
        loop {
            if let Some(id) = self.try_fetch(not_before)? {
                return Ok(id);
            }
            if start.elapsed() >= timeout {
                return Err(NcclError::Timeout {
                    at: self.at(),
                    secs: timeout.as_secs_f64(),
                });
            }
            std::thread::sleep(POLL);
        }
    }

    /// One look: `Ok(None)` while rank 0 is not there yet.
    fn try_fetch(&self, not_before: SystemTime) -> Result<Option<[u8; ID_LEN]>, NcclError> {
        match self {
            NcclRendezvous::File(p) => read_id_file(p, not_before),
            NcclRendezvous::Tcp(addr) => {
                let Ok(mut s) = TcpStream::connect(addr) else {
                    return Ok(None);
                };
                let mut id = [0u8; ID_LEN];
                s.read_exact(&mut id).map_err(|e| NcclError::Rendezvous {
                    at: addr.clone(),
                    msg: format!("reading the id from rank 0: {e}"),
                })?;
                Ok(Some(id))
            }
        }
    }
}

/// Lower-case hex of `bytes`.
fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The id in a rendezvous file; `None` while it is missing or older than `not_before`.
fn read_id_file(p: &Path, not_before: SystemTime) -> Result<Option<[u8; ID_LEN]>, NcclError> {
    let bad = |msg: String| NcclError::Rendezvous {
        at: p.display().to_string(),
        msg,
    };
    let Ok(meta) = std::fs::metadata(p) else {
        return Ok(None);
    };
    if meta.modified().is_ok_and(|m| m < not_before) {
        return Ok(None);
    }
    let text = std::fs::read_to_string(p).map_err(|e| bad(e.to_string()))?;
    let mut lines = text.lines();
    if lines.next() != Some(FILE_MAGIC) {
        return Err(bad(format!(
            "not a vo NCCL id file (no `{FILE_MAGIC}` line)"
        )));
    }
    let h = lines.next().unwrap_or("").trim();
    if h.len() != 2 * ID_LEN || !h.bytes().all(|c| c.is_ascii_hexdigit()) {
        return Err(bad(format!("the id is not {} hex digits", 2 * ID_LEN)));
    }
    let mut id = [0u8; ID_LEN];
    for (i, b) in id.iter_mut().enumerate() {
        *b = u8::from_str_radix(&h[2 * i..2 * i + 2], 16).map_err(|e| bad(e.to_string()))?;
    }
    Ok(Some(id))
}

/// Serves `id` to `clients` connections on `addr`, failing after `timeout`.
fn serve_id(
    addr: &str,
    id: &[u8; ID_LEN],
    clients: usize,
    timeout: Duration,
) -> Result<(), NcclError> {
    let err = |msg: String| NcclError::Rendezvous {
        at: addr.to_string(),
        msg,
    };
    let listener = TcpListener::bind(addr).map_err(|e| err(format!("cannot listen: {e}")))?;
    listener
        .set_nonblocking(true)
        .map_err(|e| err(e.to_string()))?;
    let start = Instant::now();
    let mut served = 0;
    while served < clients {
        match listener.accept() {
            Ok((mut s, _)) => {
                s.set_nonblocking(false).map_err(|e| err(e.to_string()))?;
                s.write_all(id)
                    .map_err(|e| err(format!("sending the id: {e}")))?;
                served += 1;
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                if start.elapsed() >= timeout {
                    return Err(err(format!(
                        "{served} of {clients} ranks fetched the NCCL id within {} s",
                        timeout.as_secs_f64()
                    )));
                }
                std::thread::sleep(POLL);
            }
            Err(e) => return Err(err(e.to_string())),
        }
    }
    Ok(())
}

/// One rank of an NCCL group on one CUDA device.
pub struct NcclGroup {
    comm: Comm,
    device: Device,
    rank: usize,
    world_size: usize,
}

// SAFETY: an NCCL communicator may be used from any thread as long as calls on it do not
// overlap; every call goes through `&mut self` (the trait's methods), so they cannot.
unsafe impl Send for NcclGroup {}

impl NcclGroup {
    /// Joins the group: rank 0 makes the id and publishes it at `rendezvous`, the others fetch
    /// it (waiting up to `timeout`), then every rank initialises its communicator on `device`'s
    /// stream (NCCL blocks there until all `world_size` ranks have joined).
    pub fn join(
        device: &Device,
        rank: usize,
        world_size: usize,
        rendezvous: &NcclRendezvous,
        timeout: Duration,
    ) -> Result<NcclGroup, NcclError> {
        if world_size == 0 || rank >= world_size {
            return Err(NcclError::Invalid(format!(
                "rank {rank} is not in a group of {world_size}"
            )));
        }
        let Device::Cuda(cuda) = device else {
            return Err(NcclError::Invalid(format!(
                "the NCCL group needs a CUDA device, got {device:?}"
            )));
        };
        let call = |op| {
            move |e: candle_core::cuda::cudarc::nccl::result::NcclError| NcclError::Call {
                op,
                code: format!("{e:?}"),
            }
        };
        let id = if rank == 0 {
            let id = Id::new().map_err(call("ncclGetUniqueId"))?;
            let bytes: [u8; ID_LEN] = id.internal().map(|c| c as u8);
            rendezvous.publish(&bytes, world_size, timeout)?;
            id
        } else {
            let bytes = rendezvous.fetch(timeout)?;
            Id::uninit(bytes.map(|b| b as std::ffi::c_char))
        };
        let comm = Comm::from_rank(cuda.cuda_stream(), rank, world_size, id)
            .map_err(call("ncclCommInitRank"))?;
        Ok(NcclGroup {
            comm,
            device: device.clone(),
            rank,
            world_size,
        })
    }

    /// Checks that `flat` is a 1-D f32 tensor on this group's device.
    fn check(&self, flat: &Tensor, op: &str) -> Result<(), NcclError> {
        if flat.rank() != 1 || flat.dtype() != DType::F32 {
            return Err(NcclError::Invalid(format!(
                "{op} takes a 1-D f32 tensor, got {:?} {:?}",
                flat.dims(),
                flat.dtype()
            )));
        }
        if !flat.device().same_device(&self.device) {
            return Err(NcclError::Invalid(format!(
                "{op}: the tensor is on {:?}, the group on {:?}",
                flat.device(),
                self.device
            )));
        }
        Ok(())
    }

    fn run(&self, flat: &Tensor, what: NcclOp) -> Result<Tensor, NcclError> {
        let op = Collect {
            comm: &self.comm,
            what,
        };
        Ok(flat.contiguous()?.apply_op1_no_bwd(&op)?)
    }
}

/// Which NCCL collective [`Collect`] runs.
#[derive(Clone, Copy)]
enum NcclOp {
    Sum,
    Broadcast(i32),
}

/// An NCCL collective as a candle op, so that it reads and writes device storage directly.
struct Collect<'a> {
    comm: &'a Comm,
    what: NcclOp,
}

impl CustomOp1 for Collect<'_> {
    fn name(&self) -> &'static str {
        match self.what {
            NcclOp::Sum => "nccl-all-reduce",
            NcclOp::Broadcast(_) => "nccl-broadcast",
        }
    }

    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        candle_core::bail!("{}: the tensor is on the CPU", self.name())
    }

    fn cuda_fwd(&self, s: &CudaStorage, l: &Layout) -> candle_core::Result<(CudaStorage, Shape)> {
        let Some((a, b)) = l.contiguous_offsets() else {
            candle_core::bail!("{}: the tensor must be contiguous", self.name());
        };
        let src = s.as_cuda_slice::<f32>()?.slice(a..b);
        let dev = s.device.clone();
        let mut dst: CudaSlice<f32> = dev.alloc_zeros::<f32>(b - a)?;
        let r = match self.what {
            NcclOp::Sum => self.comm.all_reduce(&src, &mut dst, &ReduceOp::Sum),
            NcclOp::Broadcast(root) => self.comm.broadcast(Some(&src), &mut dst, root),
        };
        r.map_err(|e| candle_core::Error::Msg(format!("{}: {e:?}", self.name())))?;
        Ok((CudaStorage::wrap_cuda_slice(dst, dev), l.shape().clone()))
    }
}

impl Collective for NcclGroup {
    fn rank(&self) -> usize {
        self.rank
    }

    fn world_size(&self) -> usize {
        self.world_size
    }

    fn all_reduce_sum(&mut self, flat: &Tensor) -> Result<Tensor, CollectiveError> {
        self.check(flat, "all-reduce")?;
        Ok(self.run(flat, NcclOp::Sum)?)
    }

    fn broadcast(&mut self, flat: &Tensor, root: usize) -> Result<Tensor, CollectiveError> {
        self.check(flat, "broadcast")?;
        if root >= self.world_size {
            return Err(NcclError::Invalid(format!("broadcast root {root} is not a rank")).into());
        }
        Ok(self.run(flat, NcclOp::Broadcast(root as i32))?)
    }

    fn barrier(&mut self) -> Result<(), CollectiveError> {
        // A one-element all-reduce that every rank must join, then wait for it on the host.
        let one = Tensor::ones(1, DType::F32, &self.device)?;
        let done = self.run(&one, NcclOp::Sum)?;
        self.device.synchronize()?;
        drop(done);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id_of(seed: u8) -> [u8; ID_LEN] {
        std::array::from_fn(|i| (i as u8).wrapping_mul(37).wrapping_add(seed))
    }

    #[test]
    fn rendezvous_parses_files_and_host_port() {
        assert_eq!(
            NcclRendezvous::parse("node0:29500"),
            NcclRendezvous::Tcp("node0:29500".into())
        );
        assert_eq!(
            NcclRendezvous::parse("127.0.0.1:9"),
            NcclRendezvous::Tcp("127.0.0.1:9".into())
        );
        for f in ["/tmp/run/id", "id.txt", "./a:b", "host:notaport"] {
            assert_eq!(
                NcclRendezvous::parse(f),
                NcclRendezvous::File(f.into()),
                "{f}"
            );
        }
    }

    #[test]
    fn the_file_rendezvous_hands_rank_0s_id_over() {
        let dir = tempfile::tempdir().unwrap();
        let r = NcclRendezvous::File(dir.path().join("nccl-id"));
        let id = id_of(5);
        let reader = {
            let r = r.clone();
            std::thread::spawn(move || r.fetch(Duration::from_secs(20)))
        };
        std::thread::sleep(Duration::from_millis(120));
        r.publish(&id, 2, Duration::from_secs(1)).unwrap();
        assert_eq!(reader.join().unwrap().unwrap(), id);
    }

    #[test]
    fn the_tcp_rendezvous_serves_every_rank() {
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let r = NcclRendezvous::Tcp(format!("127.0.0.1:{port}"));
        let id = id_of(9);
        let readers: Vec<_> = (0..2)
            .map(|_| {
                let r = r.clone();
                std::thread::spawn(move || r.fetch(Duration::from_secs(20)))
            })
            .collect();
        r.publish(&id, 3, Duration::from_secs(20)).unwrap();
        for t in readers {
            assert_eq!(t.join().unwrap().unwrap(), id);
        }
    }

    #[test]
    fn a_missing_rank_0_times_out_naming_the_rendezvous() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("never");
        let e = NcclRendezvous::File(p.clone())
            .fetch(Duration::from_millis(100))
            .unwrap_err();
        assert!(matches!(e, NcclError::Timeout { .. }), "{e:?}");
        let c: CollectiveError = e.into();
        let msg = c.to_string();
        assert!(
            msg.contains(&p.display().to_string()) && msg.contains("no NCCL id"),
            "{msg}"
        );
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let e = NcclRendezvous::Tcp(format!("127.0.0.1:{port}"))
            .publish(&id_of(1), 2, Duration::from_millis(100))
            .unwrap_err()
            .to_string();
        assert!(e.contains("0 of 1 ranks fetched the NCCL id"), "{e}");
    }

    #[test]
    fn a_foreign_or_damaged_rendezvous_file_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("id");
        std::fs::write(&p, "hello\n").unwrap();
        let e = NcclRendezvous::File(p.clone())
            .fetch(Duration::from_secs(1))
            .unwrap_err();
        assert!(e.to_string().contains("not a vo NCCL id file"), "{e}");
        std::fs::write(&p, format!("{FILE_MAGIC}\nabc\n")).unwrap();
        let e = NcclRendezvous::File(p)
            .fetch(Duration::from_secs(1))
            .unwrap_err();
        assert!(
            e.to_string().contains("the id is not 256 hex digits"),
            "{e}"
        );
    }

    #[test]
    fn a_group_needs_a_cuda_device_and_a_rank_inside_it() {
        let r = NcclRendezvous::File("unused".into());
        let t = Duration::from_millis(10);
        let e = NcclGroup::join(&Device::Cpu, 0, 1, &r, t)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("the NCCL group needs a CUDA device"), "{e}");
        let e = NcclGroup::join(&Device::Cpu, 2, 2, &r, t)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("rank 2 is not in a group of 2"), "{e}");
    }

    /// A single-rank group on GPU 0 (skipped without one unless `VO_REQUIRE_GPU=1`): its
    /// all-reduce and broadcast return the input, its barrier returns.
    #[test]
    fn a_single_rank_group_reduces_on_the_gpu() {
        let dev = match Device::new_cuda(0) {
            Ok(d) => d,
            Err(e) => {
                let why = e.to_string().lines().next().unwrap_or("").to_string();
                if std::env::var("VO_REQUIRE_GPU").as_deref() == Ok("1") {
                    panic!("VO_REQUIRE_GPU=1 but no CUDA device ({why})");
                }
                eprintln!(
                    "a_single_rank_group_reduces_on_the_gpu: skipped: no CUDA device ({why})"
                );
                return;
            }
        };
        let dir = tempfile::tempdir().unwrap();
        let r = NcclRendezvous::File(dir.path().join("id"));
        let mut g = NcclGroup::join(&dev, 0, 1, &r, Duration::from_secs(30)).unwrap();
        let x = Tensor::arange(0f32, 1000f32, &dev).unwrap();
        let s = g.all_reduce_sum(&x).unwrap();
        assert_eq!(s.to_vec1::<f32>().unwrap(), x.to_vec1::<f32>().unwrap());
        let b = g.broadcast(&x, 0).unwrap();
        assert_eq!(b.to_vec1::<f32>().unwrap(), x.to_vec1::<f32>().unwrap());
        g.barrier().unwrap();
        assert!(g.broadcast(&x, 1).is_err());
    }
}
