//! Times ResNet18's stride-1 3×3 convolutions (ACT's backbone) with each algorithm of
//! `maq_act::im2col::ConvAlgorithm`, on the layer shapes of a 480×640 and a 96×128 camera, and prints a
//! table of medians: forward with a constant weight (inference: the Winograd kernels transformed once),
//! forward with a trained weight (transformed every pass), and forward + backward. It is where the
//! thresholds of `ConvAlgorithm::choose` come from.
//!
//! `RAYON_NUM_THREADS=2 cargo run --release --example conv_bench [iterations]`

use std::time::Instant;

use candle_core::{Device, Var};
use maq_act::im2col::{Conv2dNhwc, ConvAlgorithm, Im2Col};
use maq_act::winograd::{F2X2_3X3, F4X4_3X3};

fn median_ms(iters: usize, mut f: impl FnMut() -> candle_core::Result<()>) -> candle_core::Result<f64> {
    f()?;
    let mut times = Vec::with_capacity(iters);
    for _ in 0..iters {
        let t0 = Instant::now();
        f()?;
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}

fn main() -> candle_core::Result<()> {
    // The same process settings (allocator, thread pools) as the `maq` binary.
    maq_cli::configure_process();
    let iters: usize = std::env::args().nth(1).map_or(Ok(7), |s| s.parse()).expect("iterations: a number");
    let dev = Device::Cpu;
    let geometry = Im2Col { k: 3, stride: 1, padding: 1 };
    let algorithms = [ConvAlgorithm::Im2Col, ConvAlgorithm::Winograd(&F2X2_3X3), ConvAlgorithm::Winograd(&F4X4_3X3)];
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all cores".into());
    println!("threads: {threads}, {iters} iterations, median ms");
    println!("✓: the algorithm `ConvAlgorithm::choose` picks for a constant (inference) or a trained weight");
    println!("| map (b, h, w, c) | algorithm | forward, constant weight | forward, trained weight | forward + backward |");
    println!("| --- | --- | --- | --- | --- |");
    let shapes = [
        (1, 120, 160, 64),
        (1, 60, 80, 128),
        (1, 30, 40, 256),
        (1, 15, 20, 512),
        (1, 24, 32, 64),
        (1, 12, 16, 128),
        (1, 6, 8, 256),
        (1, 3, 4, 512),
        (8, 24, 32, 64),
        (8, 12, 16, 128),
        (8, 6, 8, 256),
        (8, 3, 4, 512),
    ];
    for (b, h, w, c) in shapes {
        let x = Var::randn(0f32, 1.0, (b, h, w, c), &dev)?;
        let weight = Var::randn(0f32, 0.05, (c, c, 3, 3), &dev)?;
        for algorithm in algorithms {
            let constant = match algorithm {
                ConvAlgorithm::Winograd(wg) => {
                    Some(std::sync::Arc::new(wg.transform_weight(&weight.flatten_all()?.to_vec1::<f32>()?, c, c, false)))
                }
                ConvAlgorithm::Im2Col => None,
            };
            let op = |transformed_weight| Conv2dNhwc::new(geometry, algorithm, transformed_weight);
            let fwd_const = median_ms(iters, || x.as_tensor().apply_op2_no_bwd(weight.as_tensor(), &op(constant.clone())).map(drop))?;
            let fwd = median_ms(iters, || x.as_tensor().apply_op2_no_bwd(weight.as_tensor(), &op(None)).map(drop))?;
            let fwd_bwd = median_ms(iters, || x.as_tensor().apply_op2(weight.as_tensor(), op(None))?.sum_all()?.backward().map(drop))?;
            let mark =
                |trained| if ConvAlgorithm::choose(geometry, (c, c), (b, h, w), trained).name() == algorithm.name() { "✓" } else { "" };
            println!(
                "| ({b}, {h}, {w}, {c}) | {} | {fwd_const:.2} {} | {fwd:.2} {} | {fwd_bwd:.2} {} |",
                algorithm.name(),
                mark(false),
                mark(true),
                mark(true)
            );
        }
    }
    Ok(())
}
