//! Data-parallel training: a group of processes, each holding the whole policy, that split every step's
//! micro-batches between them and sum their gradients before the optimizer step, so all ranks apply the
//! same update and stay identical (see [`crate::trainer::Trainer::with_group`] for how batches are split).
//!
//! A group is one of
//! - [`TcpGroup`]: processes on one host summing over local TCP (rank 0 the hub). It runs anywhere, which is
//!   what lets the launcher, the batch split and rank 0's bookkeeping be tested on a CPU machine;
//! - `NcclGroup` (feature `nccl`): one process per GPU, NCCL's all-reduce on the GPUs' own streams.
//!
//! Processes find each other through a [`Rendezvous`] directory: rank 0 publishes what the others need (its
//! TCP address, NCCL's unique id) as a file there, written atomically, and the others wait for it.

use std::cell::RefCell;
use std::io::{BufReader, BufWriter, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};

use crate::{Error, Result};

/// The collective operations data-parallel training needs. Every rank calls the same operations in the same
/// order with tensors of the same shape (f32).
pub trait ProcessGroup {
    fn rank(&self) -> usize;
    fn world_size(&self) -> usize;
    /// The element-wise sum of `tensor` over all ranks, on every rank, on `tensor`'s device (a host tensor
    /// too, whatever device the group sums on).
    fn all_reduce_sum(&self, tensor: &Tensor) -> Result<Tensor>;
    /// Rank 0's `tensor`, on every rank, on `tensor`'s device.
    fn broadcast(&self, tensor: &Tensor) -> Result<Tensor>;
}

/// How long a rank waits for rank 0 to publish its rendezvous file, or for the others to connect.
pub const JOIN_TIMEOUT: Duration = Duration::from_secs(300);

/// Gradients travel in buckets of at most this many values (128 MB of f32): one collective per bucket
/// rather than per tensor, without a second copy of every gradient at once.
const BUCKET_VALUES: usize = 32 << 20;

/// A directory the ranks of one run share to find each other.
#[derive(Debug, Clone)]
pub struct Rendezvous {
    dir: PathBuf,
}

impl Rendezvous {
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self { dir: dir.into() }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Writes `name` (rank 0), whole or not at all.
    pub fn publish(&self, name: &str, bytes: &[u8]) -> Result<()> {
        std::fs::create_dir_all(&self.dir).map_err(|e| Error::io(&self.dir, e))?;
        crate::io::write_atomic(&self.dir.join(name), bytes)
    }

    /// Waits up to `timeout` for rank 0 to publish `name`, and reads it.
    pub fn wait_for(&self, name: &str, timeout: Duration) -> Result<Vec<u8>> {
        let path = self.dir.join(name);
        let started = Instant::now();
        loop {
            match std::fs::read(&path) {
                Ok(bytes) => return Ok(bytes),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound && started.elapsed() < timeout => {
                    std::thread::sleep(Duration::from_millis(50))
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                    return Err(Error::Group(format!(
                        "rank 0 did not publish {} within {} s (did it start, and do all ranks share this directory?)",
                        path.display(),
                        timeout.as_secs()
                    )))
                }
                Err(e) => return Err(Error::io(&path, e)),
            }
        }
    }
}

/// Checks a rank and world size before joining.
fn check_rank(rank: usize, world_size: usize) -> Result<()> {
    if world_size == 0 || rank >= world_size {
        return Err(Error::Group(format!("rank {rank} is not in a group of {world_size}")));
    }
    Ok(())
}

/// Processes on one host summing over local TCP: every rank sends its tensor to rank 0, which adds them in
/// rank order and sends the sum back. The order is fixed, so the sum is reproducible bit for bit, and
/// two ranks give exactly what one process accumulating both micro-batches gives.
pub struct TcpGroup {
    rank: usize,
    world_size: usize,
    /// Rank 0: a connection to each of ranks 1.. in rank order; the others: one connection to rank 0.
    /// In a cell because the group's operations take `&self`; a group is used by one thread.
    peers: RefCell<Vec<Connection>>,
}

type Connection = (BufReader<TcpStream>, BufWriter<TcpStream>);

/// What a message carries, so that ranks calling different operations fail instead of mixing data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Op {
    AllReduce = 1,
    Broadcast = 2,
}

const ADDRESS_FILE: &str = "tcp-address";

impl TcpGroup {
    /// Joins the group of `world_size` processes meeting at `rendezvous`: rank 0 listens on an ephemeral
    /// port of 127.0.0.1 and publishes it; the others connect and say their rank.
    pub fn join(rank: usize, world_size: usize, rendezvous: &Rendezvous, timeout: Duration) -> Result<Self> {
        check_rank(rank, world_size)?;
        let net = |what: &str, e: std::io::Error| Error::Group(format!("rank {rank}: {what}: {e}"));
        let mut peers = Vec::new();
        if rank == 0 {
            let listener = TcpListener::bind("127.0.0.1:0").map_err(|e| net("cannot listen on 127.0.0.1", e))?;
            let address = listener.local_addr().map_err(|e| net("no local address", e))?;
            rendezvous.publish(ADDRESS_FILE, address.to_string().as_bytes())?;
            listener.set_nonblocking(true).map_err(|e| net("listener", e))?;
            let started = Instant::now();
            let mut by_rank: Vec<Option<TcpStream>> = (0..world_size).map(|_| None).collect();
            while by_rank[1..].iter().any(Option::is_none) {
                match listener.accept() {
                    Ok((mut stream, _)) => {
                        stream.set_nonblocking(false).map_err(|e| net("connection", e))?;
                        let mut word = [0u8; 8];
                        stream.read_exact(&mut word).map_err(|e| net("reading a peer's rank", e))?;
                        let peer = u64::from_le_bytes(word) as usize;
                        if peer == 0 || peer >= world_size || by_rank[peer].is_some() {
                            return Err(Error::Group(format!("rank 0: a peer says it is rank {peer} (group of {world_size})")));
                        }
                        by_rank[peer] = Some(stream);
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock && started.elapsed() < timeout => {
                        std::thread::sleep(Duration::from_millis(20))
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        let missing: Vec<usize> = (1..world_size).filter(|r| by_rank[*r].is_none()).collect();
                        return Err(Error::Group(format!("rank 0: ranks {missing:?} did not join within {} s", timeout.as_secs())));
                    }
                    Err(e) => return Err(net("accepting a peer", e)),
                }
            }
            for stream in by_rank.into_iter().flatten() {
                peers.push(Self::split(stream).map_err(|e| net("connection", e))?);
            }
        } else {
            let address = String::from_utf8_lossy(&rendezvous.wait_for(ADDRESS_FILE, timeout)?).trim().to_string();
            let mut stream = TcpStream::connect(&address).map_err(|e| net(&format!("cannot reach rank 0 at {address}"), e))?;
            stream.write_all(&(rank as u64).to_le_bytes()).map_err(|e| net("saying its rank", e))?;
            peers.push(Self::split(stream).map_err(|e| net("connection", e))?);
        }
        Ok(Self { rank, world_size, peers: RefCell::new(peers) })
    }

    fn split(stream: TcpStream) -> std::io::Result<Connection> {
        stream.set_nodelay(true)?;
        let reader = BufReader::with_capacity(1 << 20, stream.try_clone()?);
        Ok((reader, BufWriter::with_capacity(1 << 20, stream)))
    }

    /// The rank at the other end of connection `i`.
    fn peer_rank(&self, i: usize) -> usize {
        if self.rank == 0 {
            i + 1
        } else {
            0
        }
    }

    fn send(&self, peers: &mut [Connection], i: usize, op: Op, values: &[f32]) -> Result<()> {
        let (rank, peer) = (self.rank, self.peer_rank(i));
        let writer = &mut peers[i].1;
        let mut write = || -> std::io::Result<()> {
            writer.write_all(&[op as u8])?;
            writer.write_all(&(values.len() as u64).to_le_bytes())?;
            for v in values {
                writer.write_all(&v.to_le_bytes())?;
            }
            writer.flush()
        };
        write().map_err(|e| Error::Group(format!("rank {rank}: sending to rank {peer}: {e} (did it stop?)")))
    }

    fn receive(&self, peers: &mut [Connection], i: usize, op: Op, len: usize) -> Result<Vec<f32>> {
        let (rank, peer) = (self.rank, self.peer_rank(i));
        let reader = &mut peers[i].0;
        let lost = |e: std::io::Error| Error::Group(format!("rank {rank}: receiving from rank {peer}: {e} (did it stop?)"));
        let mut head = [0u8; 9];
        reader.read_exact(&mut head).map_err(lost)?;
        let got_len = u64::from_le_bytes(head[1..].try_into().expect("8 bytes")) as usize;
        if head[0] != op as u8 || got_len != len {
            return Err(Error::Group(format!(
                "rank {rank}: rank {peer} sent operation {} with {got_len} values where {op:?} of {len} was due (the ranks run different steps?)",
                head[0]
            )));
        }
        let mut bytes = vec![0u8; len * 4];
        reader.read_exact(&mut bytes).map_err(lost)?;
        Ok(bytes.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))).collect())
    }

    /// The collective behind both operations: rank 0 gathers (adding for a sum), then sends the result out.
    fn collective(&self, tensor: &Tensor, op: Op) -> Result<Tensor> {
        let mut peers = self.peers.borrow_mut();
        let mut values = tensor.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let len = values.len();
        if self.rank == 0 {
            for i in 0..peers.len() {
                let theirs = self.receive(&mut peers, i, op, len)?;
                if op == Op::AllReduce {
                    values.iter_mut().zip(&theirs).for_each(|(v, t)| *v += t);
                }
            }
            for i in 0..peers.len() {
                self.send(&mut peers, i, op, &values)?;
            }
        } else {
            self.send(&mut peers, 0, op, &values)?;
            values = self.receive(&mut peers, 0, op, len)?;
        }
        Ok(Tensor::from_vec(values, tensor.shape(), tensor.device())?.to_dtype(tensor.dtype())?)
    }
}

impl ProcessGroup for TcpGroup {
    fn rank(&self) -> usize {
        self.rank
    }

    fn world_size(&self) -> usize {
        self.world_size
    }

    fn all_reduce_sum(&self, tensor: &Tensor) -> Result<Tensor> {
        self.collective(tensor, Op::AllReduce)
    }

    fn broadcast(&self, tensor: &Tensor) -> Result<Tensor> {
        self.collective(tensor, Op::Broadcast)
    }
}

/// Sums the gradients of `vars` over the group, in place. A variable without a gradient on some rank counts
/// as zero there; one without a gradient on every rank stays without one (as in a single process).
pub fn sum_gradients(group: &dyn ProcessGroup, grads: &mut GradStore, vars: &[Var]) -> Result<()> {
    let Some(first) = vars.first() else { return Ok(()) };
    let device = first.device();
    let present: Vec<f32> = vars.iter().map(|v| if grads.get(v.as_tensor()).is_some() { 1.0 } else { 0.0 }).collect();
    let present = group.all_reduce_sum(&Tensor::from_vec(present, vars.len(), &candle_core::Device::Cpu)?)?.to_vec1::<f32>()?;
    let mut bucket: Vec<(usize, Tensor)> = Vec::new();
    let mut bucket_values = 0;
    let flush = |bucket: &mut Vec<(usize, Tensor)>, grads: &mut GradStore| -> Result<()> {
        if bucket.is_empty() {
            return Ok(());
        }
        let flat: Vec<Tensor> = bucket.iter().map(|(_, g)| g.to_dtype(DType::F32)?.flatten_all()).collect::<candle_core::Result<_>>()?;
        let summed = group.all_reduce_sum(&Tensor::cat(&flat, 0)?)?;
        let mut offset = 0;
        for (i, g) in bucket.drain(..) {
            let n = g.elem_count();
            let sum = summed.narrow(0, offset, n)?.reshape(g.shape())?.to_dtype(g.dtype())?;
            grads.insert(vars[i].as_tensor(), sum);
            offset += n;
        }
        Ok(())
    };
    for (i, var) in vars.iter().enumerate() {
        if present[i] == 0.0 {
            continue;
        }
        let grad = match grads.get(var.as_tensor()) {
            Some(g) => g.clone(),
            None => var.as_tensor().zeros_like()?,
        };
        bucket_values += grad.elem_count();
        bucket.push((i, grad.to_device(device)?));
        if bucket_values >= BUCKET_VALUES {
            flush(&mut bucket, grads)?;
            bucket_values = 0;
        }
    }
    flush(&mut bucket, grads)
}

/// Gives every rank rank 0's values of `vars`, so that all start from the same weights.
pub fn broadcast_vars(group: &dyn ProcessGroup, vars: &[Var]) -> Result<()> {
    for var in vars {
        let value = group.broadcast(&var.as_tensor().to_dtype(DType::F32)?)?;
        var.set(&value.to_dtype(var.dtype())?)?;
    }
    Ok(())
}

/// The mean over the group of a few per-rank scalars (the loss and its terms).
pub fn mean_scalars(group: &dyn ProcessGroup, values: &[f32]) -> Result<Vec<f32>> {
    if values.is_empty() {
        return Ok(Vec::new());
    }
    let sum = group.all_reduce_sum(&Tensor::from_vec(values.to_vec(), values.len(), &candle_core::Device::Cpu)?)?;
    Ok(sum.to_vec1::<f32>()?.into_iter().map(|v| v / group.world_size() as f32).collect())
}

#[cfg(feature = "nccl")]
pub use nccl::NcclGroup;

#[cfg(feature = "nccl")]
mod nccl {
    use std::time::Duration;

    use candle_core::cuda_backend::cudarc::nccl::safe::{Comm, Id, ReduceOp};
    use candle_core::{CudaStorage, DType, Device, Layout, Shape, Tensor};

    use super::{check_rank, ProcessGroup, Rendezvous};
    use crate::{Error, Result};

    const ID_FILE: &str = "nccl-id";

    /// One process per GPU, summing through NCCL on the device's own stream (so a collective is ordered
    /// with candle's kernels, as on one GPU).
    pub struct NcclGroup {
        comm: Comm,
        /// This rank's GPU: tensors from elsewhere (the host's loss scalars and gradient flags) travel
        /// through it and come back where they came from.
        device: Device,
    }

    impl NcclGroup {
        /// Joins the group on `device` (this rank's GPU): rank 0 makes NCCL's unique id and publishes it.
        pub fn join(rank: usize, world_size: usize, device: &Device, rendezvous: &Rendezvous, timeout: Duration) -> Result<Self> {
            check_rank(rank, world_size)?;
            let Device::Cuda(cuda) = device else {
                return Err(Error::Group(format!("rank {rank}: NCCL needs a CUDA device, not {device:?}")));
            };
            let nccl = |what: &str, e: candle_core::cuda_backend::cudarc::nccl::result::NcclError| {
                Error::Group(format!("rank {rank}: {what}: {e:?}"))
            };
            let id =
                if rank == 0 {
                    let id = Id::new().map_err(|e| nccl("creating NCCL's unique id", e))?;
                    let bytes: Vec<u8> = id.internal().iter().map(|c| *c as u8).collect();
                    rendezvous.publish(ID_FILE, &bytes)?;
                    id
                } else {
                    let bytes = rendezvous.wait_for(ID_FILE, timeout)?;
                    let internal: [core::ffi::c_char; 128] =
                        bytes.iter().map(|b| *b as core::ffi::c_char).collect::<Vec<_>>().try_into().map_err(|_| {
                            Error::file(rendezvous.dir().join(ID_FILE), format!("holds {} bytes, not NCCL's 128", bytes.len()))
                        })?;
                    Id::uninit(internal)
                };
            let stream = cuda.cuda_stream();
            // NCCL joins on the calling thread's current device: make it this rank's GPU.
            stream.context().bind_to_thread().map_err(|e| Error::Group(format!("rank {rank}: binding {device:?}: {e}")))?;
            let comm = Comm::from_rank(stream, rank, world_size, id).map_err(|e| nccl("joining the NCCL group", e))?;
            Ok(Self { comm, device: device.clone() })
        }

        /// `op` over the group on this rank's GPU; the result has `tensor`'s device, dtype and shape.
        fn apply(&self, tensor: &Tensor, op: Collective) -> Result<Tensor> {
            let on_gpu = tensor.to_device(&self.device)?.to_dtype(DType::F32)?.contiguous()?;
            let result = on_gpu.apply_op1_no_bwd(&NcclOp { comm: &self.comm, op })?;
            Ok(result.to_dtype(tensor.dtype())?.to_device(tensor.device())?)
        }
    }

    impl ProcessGroup for NcclGroup {
        fn rank(&self) -> usize {
            self.comm.rank()
        }

        fn world_size(&self) -> usize {
            self.comm.world_size()
        }

        fn all_reduce_sum(&self, tensor: &Tensor) -> Result<Tensor> {
            self.apply(tensor, Collective::Sum)
        }

        fn broadcast(&self, tensor: &Tensor) -> Result<Tensor> {
            self.apply(tensor, Collective::Broadcast)
        }
    }

    #[derive(Clone, Copy)]
    enum Collective {
        Sum,
        Broadcast,
    }

    /// A collective as a candle op, which is how a new device tensor is made from a CUDA buffer.
    struct NcclOp<'a> {
        comm: &'a Comm,
        op: Collective,
    }

    // SAFETY: candle requires custom ops to be Send + Sync; this one lives for one `apply_op1_no_bwd` call on
    // the thread that owns the communicator and is never shared.
    unsafe impl Send for NcclOp<'_> {}
    unsafe impl Sync for NcclOp<'_> {}

    impl candle_core::CustomOp1 for NcclOp<'_> {
        fn name(&self) -> &'static str {
            "nccl-collective"
        }

        fn cpu_fwd(&self, _: &candle_core::CpuStorage, _: &Layout) -> candle_core::Result<(candle_core::CpuStorage, Shape)> {
            candle_core::bail!("NCCL collectives run on CUDA tensors only")
        }

        fn cuda_fwd(&self, storage: &CudaStorage, layout: &Layout) -> candle_core::Result<(CudaStorage, Shape)> {
            let n = layout.shape().elem_count();
            let src = storage.as_cuda_slice::<f32>()?;
            let src = match layout.contiguous_offsets() {
                Some((start, end)) if end - start == n => src.slice(start..end),
                _ => candle_core::bail!("NCCL collectives need a contiguous tensor"),
            };
            let device = storage.device.clone();
            // SAFETY: every element is written by the collective before the buffer is read.
            let mut dst = unsafe { device.alloc::<f32>(n) }?;
            let status = match self.op {
                Collective::Sum => self.comm.all_reduce(&src, &mut dst, &ReduceOp::Sum),
                Collective::Broadcast => self.comm.broadcast(Some(&src), &mut dst, 0),
            };
            status.map_err(|e| candle_core::Error::Msg(format!("NCCL: {e:?}")))?;
            Ok((CudaStorage::wrap_cuda_slice(dst, device), layout.shape().clone()))
        }
    }
}
