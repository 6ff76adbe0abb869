//! maq's AVX-512 product and its dot products (`maq::nn::cpu::dot`, for few rows against a weight read
//! transposed) against gemm's kernels (AVX2 / FMA on x86), one thread, on ACT's product shapes and a sweep
//! over the row count: the figures behind `maq::nn::cpu::avx512::MIN_ROWS` and `dot::MAX_ROWS`. They
//! alternate seven times per shape; the table has each one's median. On a CPU without AVX-512F the AVX-512
//! column is empty, and the dot products run 8 wide. Each shape repeats one product, so a weight that fits
//! the caches stays there, which in a model it does not.
//!
//! `cargo run --release -p maq --example product_bench`

#[cfg(target_arch = "x86_64")]
fn main() {
    use maq::nn::cpu::{avx512, dot, StridedMat};
    use std::time::Instant;
    let with_avx512 = avx512::available();
    if !with_avx512 {
        println!("this CPU has no AVX-512F: maq's products all run gemm's kernels, timed alone");
    }
    // (what, m, n, k, rhs stored transposed): a linear layer's or convolution's weight is read transposed.
    let mut shapes = vec![
        ("Winograd point, small config layer1", 384, 64, 64, true),
        ("Winograd point, default config layer2", 1200, 128, 128, true),
        ("Winograd weight gradient (lhs transposed)", 64, 64, 384, false),
        ("im2col 1x1 stride-2, default config", 4800, 256, 128, true),
        ("linear, 600 tokens, 512 -> 512", 600, 512, 512, true),
    ];
    for m in [8, 24, 48, 96, 384] {
        shapes.push(("rows sweep", m, 512, 128, true));
    }
    shapes.extend([
        ("im2col layer4 3x3, small config, batch 1", 12, 512, 4608, true),
        ("Winograd point, default config layer4, batch 1", 20, 512, 512, true),
        ("Winograd point, small config layer3, batch 1", 12, 256, 256, true),
        ("linear, small config encoder, batch 1", 15, 3200, 128, true),
        ("linear, small config encoder, batch 1", 15, 128, 3200, true),
    ]);
    println!("| product | m × n × k | gemm GFLOP/s | maq AVX-512 GFLOP/s | time, AVX-512 / gemm | maq dot GFLOP/s | time, dot / gemm |");
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    for (what, m, n, k, rhs_t) in shapes {
        let lhs_t = what.contains("lhs transposed");
        let values = |len: usize| (0..len).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect::<Vec<f32>>();
        let (a, b) = (values(m * k), values(k * n));
        let (ars, acs) = if lhs_t { (1, m as isize) } else { (k as isize, 1) };
        let (brs, bcs) = if rhs_t { (1, k as isize) } else { (n as isize, 1) };
        let mut out = vec![0f32; m * n];
        let reps = (2e8 / (m * n * k) as f64).clamp(1.0, 10_000.0) as usize;
        let time = |f: &mut dyn FnMut()| {
            let start = Instant::now();
            for _ in 0..reps {
                f();
            }
            start.elapsed().as_secs_f64() / reps as f64
        };
        let (mut with_gemm, mut with_maq, mut with_dot) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..7 {
            // SAFETY: both read `a` (m × k) and `b` (k × n) through strides that stay inside them and write
            // the m × n values of `out`.
            with_gemm.push(time(&mut || unsafe {
                gemm::gemm(
                    m,
                    n,
                    k,
                    out.as_mut_ptr(),
                    1,
                    n as isize,
                    false,
                    a.as_ptr(),
                    acs,
                    ars,
                    b.as_ptr(),
                    bcs,
                    brs,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                )
            }));
            let (lhs, rhs) = (
                StridedMat { ptr: a.as_ptr(), row_stride: ars, col_stride: acs },
                StridedMat { ptr: b.as_ptr(), row_stride: brs, col_stride: bcs },
            );
            if with_avx512 {
                with_maq.push(time(&mut || unsafe { avx512::gemm((m, n, k), out.as_mut_ptr(), n, false, lhs, rhs, false) }));
            }
            if dot::applies((m, n, k), lhs, rhs) {
                with_dot.push(time(&mut || unsafe { dot::gemm((m, n, k), out.as_mut_ptr(), n, false, lhs, rhs, false) }));
            }
        }
        let median = |mut v: Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let gflops = |t: f64| 2.0 * (m * n * k) as f64 / t / 1e9;
        let g = median(with_gemm);
        let against_gemm = |times: Vec<f64>| {
            if times.is_empty() {
                return "– | –".to_string();
            }
            let t = median(times);
            format!("{:.1} | {:.2}", gflops(t), t / g)
        };
        println!("| {what} | {m} × {n} × {k} | {:.1} | {} | {} |", gflops(g), against_gemm(with_maq), against_gemm(with_dot));
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn main() {
    println!("maq's AVX-512 product exists on x86-64 only");
}
