//! `--world-size N`: data-parallel training in N processes on this host. The command starts itself again
//! as ranks 0 … N−1 (hidden `--rank`/`--rendezvous` flags), each rank joins the group
//! ([`maq::parallel`]) and trains; the first rank to fail stops the others, so a run never hangs on a rank
//! that is gone.

use std::ffi::OsString;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context};
use maq::parallel::{ProcessGroup, Rendezvous, TcpGroup, JOIN_TIMEOUT};

/// This process's place in a data-parallel run.
#[derive(Debug, Clone)]
pub struct Rank {
    pub rank: usize,
    pub world_size: usize,
    pub rendezvous: PathBuf,
}

/// Whether the device a run names is a GPU (one rank per GPU, NCCL) or the CPU (TCP).
fn is_cuda(device: &str) -> bool {
    device.trim().starts_with("cuda")
}

/// Refuses a data-parallel run this build cannot make, before any process starts.
pub fn check_build(device: &str) -> anyhow::Result<()> {
    if is_cuda(device) && !cfg!(feature = "nccl") {
        bail!("--world-size with --device {device} sums gradients through NCCL: rebuild with `--features nccl` (it links libnccl)");
    }
    Ok(())
}

/// The device of `rank`: the rank-th GPU from the one `device` names (cuda → cuda:rank, cuda:2 → cuda:2+rank);
/// every rank of a CPU run is on the CPU.
pub fn rank_device(device: &str, rank: usize) -> anyhow::Result<String> {
    let device = device.trim();
    if !is_cuda(device) {
        return Ok(device.to_string());
    }
    let first = match device.strip_prefix("cuda:") {
        None if device == "cuda" => 0,
        Some(n) => n.parse::<usize>().with_context(|| format!("--device {device}: not cuda or cuda:N"))?,
        None => bail!("--device {device}: not cuda or cuda:N"),
    };
    Ok(format!("cuda:{}", first + rank))
}

/// Joins the group of `rank` on `device`.
pub fn join(rank: &Rank, device: &candle_core::Device) -> anyhow::Result<Box<dyn ProcessGroup>> {
    let rendezvous = Rendezvous::new(&rank.rendezvous);
    let group: Box<dyn ProcessGroup> = match device {
        candle_core::Device::Cpu => Box::new(TcpGroup::join(rank.rank, rank.world_size, &rendezvous, JOIN_TIMEOUT)?),
        #[cfg(feature = "nccl")]
        device => Box::new(maq::parallel::NcclGroup::join(rank.rank, rank.world_size, device, &rendezvous, JOIN_TIMEOUT)?),
        #[cfg(not(feature = "nccl"))]
        device => bail!("rank {}: a data-parallel run on {device:?} needs a build with `--features nccl`", rank.rank),
    };
    Ok(group)
}

/// Runs this command as `world_size` ranks and waits for them. CPU ranks share the cores: each gets
/// `RAYON_NUM_THREADS` = cores / ranks unless it is set.
pub fn launch(world_size: usize, device: &str) -> anyhow::Result<()> {
    check_build(device)?;
    let exe = std::env::current_exe().context("finding this command's executable to start the ranks")?;
    let args: Vec<OsString> = std::env::args_os().skip(1).collect();
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
    let rendezvous = std::env::temp_dir().join(format!("maq-rendezvous-{}-{nanos}", std::process::id()));
    std::fs::create_dir_all(&rendezvous).with_context(|| format!("creating {}", rendezvous.display()))?;
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let threads = (!is_cuda(device) && std::env::var_os("RAYON_NUM_THREADS").is_none()).then(|| (cores / world_size).max(1));
    if !is_cuda(device) && world_size > cores {
        eprintln!(
            "warning: {world_size} CPU ranks share {cores} cores, each holding its own model: one process with \
             {world_size}× the --grad-accum trains the same steps in less memory"
        );
    }
    eprintln!(
        "data parallel: {world_size} ranks on {}{}; rank 0 reports and writes the run",
        if is_cuda(device) {
            format!("{} … {}", rank_device(device, 0)?, rank_device(device, world_size - 1)?)
        } else {
            "the CPU".into()
        },
        threads.map(|t| format!(", {t} thread{} each", if t == 1 { "" } else { "s" })).unwrap_or_default()
    );
    let mut children = Vec::new();
    for rank in 0..world_size {
        let mut command = Command::new(&exe);
        command.args(&args).arg("--rank").arg(rank.to_string()).arg("--rendezvous").arg(&rendezvous).stdin(Stdio::null());
        if let Some(t) = threads {
            command.env("RAYON_NUM_THREADS", t.to_string());
        }
        match command.spawn() {
            Ok(child) => children.push(child),
            Err(e) => {
                stop(&mut children);
                let _ = std::fs::remove_dir_all(&rendezvous);
                return Err(e).with_context(|| format!("starting rank {rank} ({})", exe.display()));
            }
        }
    }
    let outcome = wait_all(&mut children);
    let _ = std::fs::remove_dir_all(&rendezvous);
    outcome
}

/// Waits for every rank; when one fails, stops the rest and names it.
fn wait_all(children: &mut [Child]) -> anyhow::Result<()> {
    let mut done = vec![false; children.len()];
    while done.iter().any(|d| !d) {
        for (rank, child) in children.iter_mut().enumerate() {
            if done[rank] {
                continue;
            }
            if let Some(status) = child.try_wait().with_context(|| format!("waiting for rank {rank}"))? {
                done[rank] = true;
                if !status.success() {
                    stop(children);
                    bail!("rank {rank} of {} failed ({status}); the other ranks were stopped", children.len());
                }
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Ok(())
}

fn stop(children: &mut [Child]) {
    for child in children.iter_mut() {
        if let Ok(None) = child.try_wait() {
            let _ = child.kill();
        }
        let _ = child.wait();
    }
}
