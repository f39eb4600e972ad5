//! A multi-process CPU group over TCP, `std::net` only (issue 23): rank 0 listens, the other
//! ranks connect to it. Each operation goes through rank 0: it reads every rank's contribution
//! in rank order, combines them ([`super::combine`]) and sends the result back. That is 2(N−1)
//! transfers of the whole gradient per step on rank 0's link — fine for a few CPU workers or a
//! few nodes; a ring all-reduce (NCCL) is what scales.
//!
//! Rendezvous: `HOST:PORT` (rank 0 binds it; the others connect to it — multi-node), or a FILE
//! (rank 0 binds 127.0.0.1 on a free port and writes `127.0.0.1:PORT` into FILE atomically; the
//! others wait for the file — one machine, the local launcher's way). Every blocking read, write,
//! accept and connect has a timeout, and a closed connection is an error naming the peer's rank.
//!
//! Wire format (little-endian): a hello `b"VODP" rank:u32 world:u32` from each rank > 0, then per
//! operation a frame `tag:u8 root:u32 len:u64` followed by `len` f32 values.

use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use candle_core::Tensor;

use super::{check_root, combine, from_host, to_host, Collective, CollectiveError, Op};

const MAGIC: &[u8; 4] = b"VODP";
/// How often a waiting rank re-reads the rendezvous file or retries its connect.
const POLL: Duration = Duration::from_millis(20);

/// Where the ranks meet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Rendezvous {
    /// Rank 0 binds this `HOST:PORT`; the others connect to it.
    Addr(String),
    /// Rank 0 writes its address into this file; the others read it.
    File(PathBuf),
}

impl Rendezvous {
    /// `HOST:PORT` when the text ends in `:` and a port number and holds no `/`; else a file.
    pub fn parse(text: &str) -> Self {
        match text.rsplit_once(':') {
            Some((host, port))
                if !host.is_empty() && !text.contains('/') && port.parse::<u16>().is_ok() =>
            {
                Rendezvous::Addr(text.to_string())
            }
            _ => Rendezvous::File(PathBuf::from(text)),
        }
    }

    /// The text that names it in messages.
    pub fn describe(&self) -> String {
        match self {
            Rendezvous::Addr(a) => a.clone(),
            Rendezvous::File(f) => f.display().to_string(),
        }
    }
}

/// One member of a TCP group.
#[derive(Debug)]
pub struct TcpGroup {
    rank: usize,
    world: usize,
    /// Rank 0: the stream of every rank > 0 (index rank − 1). Others: the stream to rank 0.
    peers: Vec<TcpStream>,
    timeout: Duration,
}

impl TcpGroup {
    /// Joins the group of `world` ranks as `rank`; returns once rank 0 has every peer (rank 0)
    /// or is connected to rank 0 (the others). Fails after `timeout` naming who is missing.
    pub fn connect(
        rank: usize,
        world: usize,
        at: &Rendezvous,
        timeout: Duration,
    ) -> Result<Self, CollectiveError> {
        if world == 0 || rank >= world {
            return Err(CollectiveError::Invalid(format!(
                "rank {rank} is not a rank of a group of {world}"
            )));
        }
        let peers = if rank == 0 {
            accept_peers(world, at, timeout)?
        } else {
            vec![connect_to_root(rank, world, at, timeout)?]
        };
        for s in &peers {
            let err = |e: std::io::Error| rendezvous_err(at, format!("socket options: {e}"));
            s.set_read_timeout(Some(timeout)).map_err(err)?;
            s.set_write_timeout(Some(timeout)).map_err(err)?;
            s.set_nodelay(true).map_err(err)?;
        }
        Ok(TcpGroup {
            rank,
            world,
            peers,
            timeout,
        })
    }

    /// The error of an I/O failure talking to `peer` during `op`.
    fn io_err(&self, peer: usize, op: Op, e: std::io::Error) -> CollectiveError {
        match e.kind() {
            ErrorKind::WouldBlock | ErrorKind::TimedOut => CollectiveError::Timeout {
                rank: peer,
                op: op.name(),
                secs: self.timeout.as_secs_f64(),
            },
            _ => CollectiveError::PeerGone {
                rank: peer,
                op: op.name(),
                detail: format!(": {e}"),
            },
        }
    }

    /// One operation through rank 0.
    fn exchange(&mut self, op: Op, values: Vec<f32>) -> Result<Vec<f32>, CollectiveError> {
        if self.rank != 0 {
            write_frame(&mut self.peers[0], op, &values).map_err(|e| self.io_err(0, op, e))?;
            let (got, v) = read_frame(&mut self.peers[0]).map_err(|e| self.io_err(0, op, e))?;
            if got != op {
                return Err(CollectiveError::Mismatch {
                    rank: 0,
                    msg: format!("it answered a {} to a {}", got.name(), op.name()),
                });
            }
            return Ok(v);
        }
        let mut all = Vec::with_capacity(self.world);
        all.push(values);
        for peer in 1..self.world {
            let (got, v) =
                read_frame(&mut self.peers[peer - 1]).map_err(|e| self.io_err(peer, op, e))?;
            if got != op {
                return Err(CollectiveError::Mismatch {
                    rank: peer,
                    msg: format!(
                        "it joined a {} while rank 0 runs a {}",
                        got.name(),
                        op.name()
                    ),
                });
            }
            all.push(v);
        }
        let out = combine(op, &all)?;
        for peer in 1..self.world {
            write_frame(&mut self.peers[peer - 1], op, &out)
                .map_err(|e| self.io_err(peer, op, e))?;
        }
        Ok(out)
    }
}

impl Collective for TcpGroup {
    fn rank(&self) -> usize {
        self.rank
    }

    fn world_size(&self) -> usize {
        self.world
    }

    fn all_reduce_sum(&mut self, flat: &Tensor) -> Result<Tensor, CollectiveError> {
        let v = self.exchange(Op::Sum, to_host(flat)?)?;
        from_host(v, flat.device())
    }

    fn broadcast(&mut self, flat: &Tensor, root: usize) -> Result<Tensor, CollectiveError> {
        check_root(root, self.world)?;
        let mine = to_host(flat)?;
        let sent = if self.rank == root { mine } else { Vec::new() };
        let v = self.exchange(Op::Broadcast(root), sent)?;
        from_host(v, flat.device())
    }

    fn barrier(&mut self) -> Result<(), CollectiveError> {
        self.exchange(Op::Barrier, Vec::new()).map(|_| ())
    }
}

fn rendezvous_err(at: &Rendezvous, msg: String) -> CollectiveError {
    CollectiveError::Rendezvous {
        at: at.describe(),
        msg,
    }
}

/// Rank 0: binds, publishes a file rendezvous, and accepts one hello from each rank > 0.
fn accept_peers(
    world: usize,
    at: &Rendezvous,
    timeout: Duration,
) -> Result<Vec<TcpStream>, CollectiveError> {
    let bind = match at {
        Rendezvous::Addr(a) => a.as_str(),
        Rendezvous::File(_) => "127.0.0.1:0",
    };
    let listener = TcpListener::bind(bind)
        .map_err(|e| rendezvous_err(at, format!("rank 0 cannot listen on {bind}: {e}")))?;
    if let Rendezvous::File(path) = at {
        let addr = listener
            .local_addr()
            .map_err(|e| rendezvous_err(at, e.to_string()))?;
        vo_geometry::io::write_atomic(path, format!("{addr}\n").as_bytes())
            .map_err(|e| rendezvous_err(at, e.to_string()))?;
    }
    listener
        .set_nonblocking(true)
        .map_err(|e| rendezvous_err(at, e.to_string()))?;
    let deadline = Instant::now() + timeout;
    let mut peers: Vec<Option<TcpStream>> = (1..world).map(|_| None).collect();
    while let Some(missing) = peers.iter().position(Option::is_none) {
        match listener.accept() {
            Ok((mut s, _)) => {
                s.set_nonblocking(false)
                    .and_then(|_| s.set_read_timeout(Some(timeout)))
                    .map_err(|e| rendezvous_err(at, e.to_string()))?;
                let r = read_hello(&mut s, world).map_err(|m| rendezvous_err(at, m))?;
                if peers[r - 1].is_some() {
                    return Err(rendezvous_err(at, format!("rank {r} joined twice")));
                }
                peers[r - 1] = Some(s);
            }
            Err(e) if e.kind() == ErrorKind::WouldBlock => {
                if Instant::now() >= deadline {
                    return Err(CollectiveError::Timeout {
                        rank: missing + 1,
                        op: "rendezvous",
                        secs: timeout.as_secs_f64(),
                    });
                }
                std::thread::sleep(POLL);
            }
            Err(e) => return Err(rendezvous_err(at, format!("accept: {e}"))),
        }
    }
    Ok(peers.into_iter().flatten().collect())
}

/// The rank a hello announces, checked against the world size.
fn read_hello(s: &mut TcpStream, world: usize) -> Result<usize, String> {
    let mut b = [0u8; 12];
    s.read_exact(&mut b)
        .map_err(|e| format!("a peer sent no hello: {e}"))?;
    if &b[..4] != MAGIC {
        return Err("a connection that is not a vo rank (bad hello)".into());
    }
    let rank = u32::from_le_bytes([b[4], b[5], b[6], b[7]]) as usize;
    let theirs = u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize;
    if theirs != world || rank == 0 || rank >= world {
        return Err(format!(
            "a peer joined as rank {rank} of {theirs}, but this group has {world} ranks"
        ));
    }
    Ok(rank)
}

/// Ranks > 0: finds rank 0's address, connects (retrying until it listens) and says hello.
fn connect_to_root(
    rank: usize,
    world: usize,
    at: &Rendezvous,
    timeout: Duration,
) -> Result<TcpStream, CollectiveError> {
    let deadline = Instant::now() + timeout;
    loop {
        // Why this attempt failed, for the error once the deadline passes.
        let last = match resolve(at) {
            Ok(addr) => match TcpStream::connect_timeout(&addr, POLL.max(Duration::from_secs(1))) {
                Ok(mut s) => {
                    let mut hello = MAGIC.to_vec();
                    hello.extend_from_slice(&(rank as u32).to_le_bytes());
                    hello.extend_from_slice(&(world as u32).to_le_bytes());
                    s.set_write_timeout(Some(timeout))
                        .and_then(|_| s.write_all(&hello))
                        .map_err(|e| rendezvous_err(at, format!("hello to rank 0: {e}")))?;
                    return Ok(s);
                }
                Err(e) => format!("connecting to rank 0 at {addr}: {e}"),
            },
            Err(m) => m,
        };
        if Instant::now() >= deadline {
            return Err(CollectiveError::Rendezvous {
                at: at.describe(),
                msg: format!(
                    "rank 0 did not answer within {} s ({last})",
                    timeout.as_secs_f64()
                ),
            });
        }
        std::thread::sleep(POLL);
    }
}

/// Rank 0's address: the `HOST:PORT` itself, or what the rendezvous file holds.
fn resolve(at: &Rendezvous) -> Result<SocketAddr, String> {
    let text = match at {
        Rendezvous::Addr(a) => a.clone(),
        Rendezvous::File(f) => std::fs::read_to_string(f)
            .map_err(|e| format!("waiting for rank 0 to write the file: {e}"))?
            .trim()
            .to_string(),
    };
    text.to_socket_addrs()
        .map_err(|e| format!("'{text}' is not an address: {e}"))?
        .next()
        .ok_or_else(|| format!("'{text}' resolves to no address"))
}

fn op_tag(op: Op) -> (u8, u32) {
    match op {
        Op::Sum => (1, 0),
        Op::Broadcast(r) => (2, r as u32),
        Op::Barrier => (3, 0),
    }
}

fn write_frame(s: &mut TcpStream, op: Op, values: &[f32]) -> std::io::Result<()> {
    let (tag, root) = op_tag(op);
    let mut buf = Vec::with_capacity(13 + 4 * values.len());
    buf.push(tag);
    buf.extend_from_slice(&root.to_le_bytes());
    buf.extend_from_slice(&(values.len() as u64).to_le_bytes());
    for v in values {
        buf.extend_from_slice(&v.to_le_bytes());
    }
    s.write_all(&buf)?;
    s.flush()
}

/// Largest frame accepted (f32 values): a corrupt length is an error, not a huge allocation.
const MAX_VALUES: u64 = 1 << 31;

fn read_frame(s: &mut TcpStream) -> std::io::Result<(Op, Vec<f32>)> {
    let mut h = [0u8; 13];
    s.read_exact(&mut h)?;
    let root = u32::from_le_bytes([h[1], h[2], h[3], h[4]]) as usize;
    let op = match h[0] {
        1 => Op::Sum,
        2 => Op::Broadcast(root),
        3 => Op::Barrier,
        t => {
            return Err(std::io::Error::new(
                ErrorKind::InvalidData,
                format!("unknown frame tag {t}"),
            ))
        }
    };
    let mut len = [0u8; 8];
    len.copy_from_slice(&h[5..13]);
    let n = u64::from_le_bytes(len);
    if n > MAX_VALUES {
        return Err(std::io::Error::new(
            ErrorKind::InvalidData,
            format!("a frame of {n} values"),
        ));
    }
    let mut bytes = vec![0u8; 4 * n as usize];
    s.read_exact(&mut bytes)?;
    let values = bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok((op, values))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t(v: &[f32]) -> Tensor {
        Tensor::new(v, &Device::Cpu).unwrap()
    }

    #[test]
    fn rendezvous_text_is_an_address_or_a_file() {
        assert_eq!(
            Rendezvous::parse("node0:29500"),
            Rendezvous::Addr("node0:29500".into())
        );
        assert_eq!(
            Rendezvous::parse("10.0.0.1:1"),
            Rendezvous::Addr("10.0.0.1:1".into())
        );
        for f in ["run/rdv", "rdv", "a:b", "./x:1", ":80"] {
            assert_eq!(
                Rendezvous::parse(f),
                Rendezvous::File(PathBuf::from(f)),
                "{f}"
            );
        }
    }

    /// Runs `f` on every rank of a group joined through `at`, one thread each.
    fn on_ranks<T: Send + 'static>(
        world: usize,
        at: Rendezvous,
        timeout: Duration,
        f: fn(TcpGroup) -> T,
    ) -> Vec<T> {
        let hs: Vec<_> = (0..world)
            .map(|r| {
                let at = at.clone();
                std::thread::spawn(move || f(TcpGroup::connect(r, world, &at, timeout).unwrap()))
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    }

    #[test]
    fn a_file_rendezvous_group_sums_in_rank_order_on_every_rank() {
        let tmp = tempfile::tempdir().unwrap();
        let at = Rendezvous::File(tmp.path().join("rdv"));
        let outs = on_ranks(3, at, Duration::from_secs(20), |mut g| {
            let r = g.rank() as f32;
            let s = g.all_reduce_sum(&t(&[r, 1e8 * (1.0 - r)])).unwrap();
            g.barrier().unwrap();
            let b = g.broadcast(&t(&[r + 10.0]), 2).unwrap();
            (s.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap())
        });
        for o in &outs {
            assert_eq!(o, &(vec![3.0, 0.0], vec![12.0]));
        }
    }

    #[test]
    fn a_peer_that_dies_is_an_error_naming_its_rank_not_a_timeout() {
        let tmp = tempfile::tempdir().unwrap();
        let at = Rendezvous::File(tmp.path().join("rdv"));
        // A peer timeout far above the test's run: an error "left the group" (not "did not
        // answer") shows that the closed socket was noticed at once, without a timed assertion.
        let outs = on_ranks(2, at, Duration::from_secs(600), |mut g| {
            if g.rank() == 1 {
                // Rank 1 ends (its sockets close) without joining the all-reduce.
                return String::new();
            }
            g.all_reduce_sum(&t(&[1.0])).unwrap_err().to_string()
        });
        assert!(
            outs[0].contains("rank 1 left the group during all-reduce"),
            "{}",
            outs[0]
        );
        // Rank 0 gone: rank 1 names it.
        let at = Rendezvous::File(tmp.path().join("rdv2"));
        let outs = on_ranks(2, at, Duration::from_secs(600), |mut g| {
            if g.rank() == 0 {
                return String::new();
            }
            g.barrier().unwrap_err().to_string()
        });
        assert!(
            outs[1].contains("rank 0 left the group during barrier"),
            "{}",
            outs[1]
        );
    }

    #[test]
    fn a_missing_rank_fails_the_rendezvous_after_the_timeout() {
        let tmp = tempfile::tempdir().unwrap();
        let at = Rendezvous::File(tmp.path().join("rdv"));
        let err = TcpGroup::connect(0, 2, &at, Duration::from_millis(200))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("rank 1 did not answer within 0.2 s during rendezvous"),
            "{err}"
        );
        let err = TcpGroup::connect(
            1,
            2,
            &Rendezvous::File(tmp.path().join("none")),
            Duration::from_millis(100),
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("none") && err.contains("rank 0 did not answer within 0.1 s"),
            "{err}"
        );
        let err = TcpGroup::connect(2, 2, &at, Duration::from_millis(100))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("rank 2 is not a rank of a group of 2"),
            "{err}"
        );
    }
}
