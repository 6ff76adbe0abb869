//! The process groups `--world-size` training sums gradients through: TCP (any machine) and NCCL (one
//! process per GPU, in a build with `--features nccl`). Both run the same checks; the NCCL ones on the GPUs
//! the machine has, skipped with the reason printed where it has none.

use std::time::Duration;

use candle_core::{DType, Device, Tensor, Var};
use maq::parallel::{broadcast_vars, mean_scalars, sum_gradients, ProcessGroup, Rendezvous, TcpGroup};
use maq::Result;

/// Joins rank `rank` of a group in `rendezvous`; returns the group and the device its tensors live on.
type Join = fn(usize, usize, &Rendezvous) -> Result<(Box<dyn ProcessGroup>, Device)>;

fn join_tcp(rank: usize, world: usize, rendezvous: &Rendezvous) -> Result<(Box<dyn ProcessGroup>, Device)> {
    Ok((Box::new(TcpGroup::join(rank, world, rendezvous, Duration::from_secs(20))?), Device::Cpu))
}

/// Runs `check(group, device)` on `world` threads, each joined by `join` in a fresh rendezvous.
fn in_group(world: usize, join: Join, check: fn(&dyn ProcessGroup, &Device) -> Result<()>) {
    let dir = tempfile::tempdir().unwrap();
    let rendezvous = Rendezvous::new(dir.path());
    let handles: Vec<_> = (0..world)
        .map(|rank| {
            let rendezvous = rendezvous.clone();
            std::thread::spawn(move || -> Result<()> {
                let (group, device) = join(rank, world, &rendezvous)?;
                check(group.as_ref(), &device)
            })
        })
        .collect();
    for (rank, handle) in handles.into_iter().enumerate() {
        handle.join().unwrap().unwrap_or_else(|e| panic!("world {world}, rank {rank}: {e}"));
    }
}

/// Sums and broadcasts of tensors on the group's device, of host tensors (the loss scalars, the gradient
/// flags) and of bf16 ones, each coming back where and as it came.
fn sums_and_broadcasts(g: &dyn ProcessGroup, device: &Device) -> Result<()> {
    let (rank, world) = (g.rank() as f32, g.world_size() as f32);
    let ranks = world * (world - 1.0) / 2.0;
    let mine = Tensor::from_vec(vec![rank, 1.0, -2.5 * rank, 4.0], (2, 2), device)?;
    let sum = g.all_reduce_sum(&mine)?;
    assert!(sum.device().same_device(device));
    assert_eq!(sum.to_vec2::<f32>()?, [[ranks, world], [-2.5 * ranks, 4.0 * world]]);
    assert_eq!(g.broadcast(&(mine + 10.0)?)?.to_vec2::<f32>()?, [[10.0, 11.0], [10.0, 14.0]]);
    let host = g.all_reduce_sum(&Tensor::new(&[1f32, rank], &Device::Cpu)?)?;
    assert!(host.device().is_cpu());
    assert_eq!(host.to_vec1::<f32>()?, [world, ranks]);
    assert_eq!(mean_scalars(g, &[rank + 1.0])?, [(world + 1.0) / 2.0]);
    let half = g.all_reduce_sum(&Tensor::new(&[0.5f32, rank], device)?.to_dtype(DType::BF16)?)?;
    assert_eq!(half.dtype(), DType::BF16);
    assert_eq!(half.to_dtype(DType::F32)?.to_vec1::<f32>()?, [0.5 * world, ranks]);
    Ok(())
}

/// Rank 0 differentiates `a` and `b`, the others only `a`: `b`'s gradient is rank 0's alone; `unused` is
/// never differentiated and ends with rank 0's value.
fn gradient_sums(g: &dyn ProcessGroup, device: &Device) -> Result<()> {
    let a = Var::from_vec(vec![1f32, 2.0, 3.0], 3, device)?;
    let b = Var::from_vec(vec![1f32; 4], (2, 2), device)?;
    let unused = Var::from_vec(vec![g.rank() as f32 + 5.0], 1, device)?;
    let x = (g.rank() + 1) as f64;
    let loss = if g.rank() == 0 {
        ((a.as_tensor() * x)?.sum_all()? + b.as_tensor().sqr()?.sum_all()?)?
    } else {
        (a.as_tensor() * x)?.sum_all()?
    };
    let mut grads = loss.backward()?;
    let vars = [a.clone(), b.clone(), unused.clone()];
    sum_gradients(g, &mut grads, &vars)?;
    broadcast_vars(g, &vars)?;
    let world = g.world_size() as f32;
    let ranks_plus_one = world * (world + 1.0) / 2.0;
    assert_eq!(grads.get(a.as_tensor()).unwrap().to_vec1::<f32>()?, [ranks_plus_one; 3]);
    assert_eq!(grads.get(b.as_tensor()).unwrap().to_vec2::<f32>()?, [[2.0, 2.0], [2.0, 2.0]]);
    assert!(grads.get(unused.as_tensor()).is_none());
    assert_eq!(unused.as_tensor().to_vec1::<f32>()?, [5.0]);
    Ok(())
}

#[test]
fn sums_and_broadcasts_over_tcp() {
    for world in [1, 3] {
        in_group(world, join_tcp, sums_and_broadcasts);
    }
}

#[test]
fn gradients_are_summed_in_buckets_and_missing_ones_count_as_zero() {
    in_group(2, join_tcp, gradient_sums);
}

/// The same through NCCL: a group of one on GPU 0 (NCCL refuses two ranks on one GPU), and two ranks on
/// GPUs 0 and 1 where the machine has two. Skipped, with the reason printed, without a GPU.
#[cfg(feature = "nccl")]
#[test]
fn sums_and_broadcasts_over_nccl() {
    let gpus = match candle_core::cuda_backend::cudarc::driver::CudaContext::device_count() {
        Ok(n) if n > 0 => n as usize,
        other => {
            eprintln!("skipped: no CUDA device ({other:?})");
            return;
        }
    };
    fn join_nccl(rank: usize, world: usize, rendezvous: &Rendezvous) -> Result<(Box<dyn ProcessGroup>, Device)> {
        let device = Device::new_cuda(rank)?;
        let group = maq::parallel::NcclGroup::join(rank, world, &device, rendezvous, Duration::from_secs(60))?;
        Ok((Box::new(group), device))
    }
    for world in 1..=gpus.min(2) {
        in_group(world, join_nccl, sums_and_broadcasts);
        in_group(world, join_nccl, gradient_sums);
        eprintln!("NCCL: a group of {world} summed and broadcast on {world} GPU(s)");
    }
}

#[test]
fn ranks_that_disagree_fail_instead_of_mixing() {
    let dir = tempfile::tempdir().unwrap();
    let rendezvous = Rendezvous::new(dir.path());
    let r = rendezvous.clone();
    let other = std::thread::spawn(move || -> Result<()> {
        let g = TcpGroup::join(1, 2, &r, Duration::from_secs(20))?;
        g.all_reduce_sum(&Tensor::zeros(5, DType::F32, &Device::Cpu)?).map(|_| ())
    });
    let g = TcpGroup::join(0, 2, &rendezvous, Duration::from_secs(20)).unwrap();
    let err = g.all_reduce_sum(&Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap()).unwrap_err().to_string();
    assert!(err.contains("rank 1 sent operation 1 with 5 values where AllReduce of 4"), "{err}");
    drop(g);
    let err = other.join().unwrap().unwrap_err().to_string();
    assert!(err.contains("receiving from rank 0"), "{err}");
    // A rank that waits for a rank 0 that never comes names the file it waited for.
    let lonely = Rendezvous::new(dir.path().join("nobody"));
    let err = TcpGroup::join(1, 2, &lonely, Duration::from_millis(200)).err().unwrap().to_string();
    assert!(err.contains("did not publish") && err.contains("tcp-address"), "{err}");
}
