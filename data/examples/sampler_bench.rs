//! Time to open a dataset and to sample training batches from it, and the process's peak memory.
//!
//! ```text
//! maq data generate --episodes 20 --image 240x320 --out /tmp/img.mcap      # 40 episodes, 7200 frames
//! maq data convert /tmp/img.mcap /tmp/img_lerobot                          # the same as a LeRobot dataset
//! .venv-ref/bin/python scripts/gen_video_bench_dataset.py /tmp/video 20 250   # lerobot records a 480×640 video camera
//! cargo run --release -p maq-data --features video --example sampler_bench -- /tmp/img.mcap /tmp/img_lerobot /tmp/video
//! ```
//! Each dataset is measured in its own process (the peak memory is the process's).

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use maq_data::{is_lerobot_dir, open_mcap, ChunkSampler, EpisodeDataset, LeRobotDataset, LeRobotOptions, ReadOptions};

const BATCH: usize = 8;
const CHUNK: usize = 100;
const BATCHES: usize = 20;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let paths: Vec<String> = std::env::args().skip(1).collect();
    if paths.is_empty() {
        return Err("usage: sampler_bench DATASET... (MCAP files or LeRobot dataset directories)".into());
    }
    if let [path] = paths.as_slice() {
        return measure(Path::new(path));
    }
    println!("| dataset | open (s) | batch of {BATCH} (ms, median of {BATCHES}) | peak RSS (MB) |\n| --- | --- | --- | --- |");
    for path in &paths {
        let out = std::process::Command::new(std::env::current_exe()?).arg(path).output()?;
        if !out.status.success() {
            return Err(format!("{path}: {}", String::from_utf8_lossy(&out.stderr)).into());
        }
        print!("{}", String::from_utf8_lossy(&out.stdout));
    }
    Ok(())
}

fn measure(path: &Path) -> Result<(), Box<dyn std::error::Error>> {
    let started = Instant::now();
    let dataset: Arc<dyn EpisodeDataset> = if is_lerobot_dir(path) {
        Arc::new(LeRobotDataset::open(path, &LeRobotOptions::default())?)
    } else {
        open_mcap(path, &ReadOptions { fps: None, features: None })?
    };
    let open = started.elapsed().as_secs_f64();
    let sampler = ChunkSampler::new(dataset, CHUNK, BATCH, 0)?;
    let mut times: Vec<f64> = (0..BATCHES)
        .map(|step| {
            let t = Instant::now();
            sampler.sample(step).map(|_| t.elapsed().as_secs_f64() * 1e3)
        })
        .collect::<Result<_, _>>()?;
    times.sort_by(f64::total_cmp);
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let peak_kb = status.lines().find_map(|l| l.strip_prefix("VmHWM:")).and_then(|v| v.trim().trim_end_matches(" kB").parse::<f64>().ok());
    let peak = peak_kb.map_or("–".to_string(), |kb| format!("{:.0}", kb / 1024.0));
    println!("| {} | {open:.2} | {:.1} | {peak} |", path.display(), times[BATCHES / 2]);
    Ok(())
}
