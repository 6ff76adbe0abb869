//! `maq data`: dataset tools.

use std::path::PathBuf;

use clap::{Args, Subcommand};
use maq_data::{compute_stats, EpisodeDataset, ReadOptions};

#[derive(Args)]
pub struct DataArgs {
    #[command(subcommand)]
    command: DataCommand,
}

#[derive(Subcommand)]
enum DataCommand {
    /// Episodes, frames, fps, features and statistics of an episode file
    Info {
        /// MCAP episode file
        path: PathBuf,
        /// Frame rate to align a foreign recording on (files written by maq carry theirs)
        #[arg(long)]
        fps: Option<f64>,
        /// Print one JSON object instead of text
        #[arg(long)]
        json: bool,
    },
    /// Convert between LeRobot v3 datasets and MCAP [not built yet]
    Convert(crate::Pending),
    /// Generate expert demonstrations in the built-in simulator [not built yet]
    Generate(crate::Pending),
}

fn fmt(v: &[f32]) -> String {
    let items: Vec<String> = v.iter().take(8).map(|x| format!("{x:.4}")).collect();
    format!("[{}{}]", items.join(", "), if v.len() > 8 { ", …" } else { "" })
}

pub fn run(args: DataArgs) -> anyhow::Result<()> {
    match args.command {
        DataCommand::Info { path, fps, json } => {
            let ds = maq_data::read_mcap(&path, &ReadOptions { fps, features: None })?;
            let frames: Vec<usize> = (0..ds.num_episodes()).map(|e| ds.episode(e).map(|ep| ep.frames)).collect::<Result<_, _>>()?;
            let stats = compute_stats(&ds)?;
            if json {
                let features: Vec<serde_json::Value> = ds
                    .features()
                    .iter()
                    .map(|f| {
                        let s = &stats[&f.name];
                        serde_json::json!({"name": f.name, "type": f.kind, "shape": f.shape,
                            "mean": s.mean, "std": s.std, "min": s.min, "max": s.max, "q01": s.q01, "q99": s.q99})
                    })
                    .collect();
                let out = serde_json::json!({"path": path, "fps": ds.fps(), "episodes": frames.len(),
                    "frames": frames.iter().sum::<usize>(), "episode_frames": frames, "features": features});
                println!("{}", serde_json::to_string_pretty(&out)?);
            } else {
                println!("{}: {} episodes, {} frames at {} fps", path.display(), frames.len(), frames.iter().sum::<usize>(), ds.fps());
                for f in ds.features() {
                    let s = &stats[&f.name];
                    println!("  {} ({:?} {:?})", f.name, f.kind, f.shape);
                    println!("    mean {}  std {}", fmt(&s.mean), fmt(&s.std));
                    println!("    min  {}  max {}", fmt(&s.min), fmt(&s.max));
                }
            }
            Ok(())
        }
        DataCommand::Convert(_) => crate::not_built("data convert", "LeRobot v3 datasets arrive with issue 4"),
        DataCommand::Generate(_) => crate::not_built("data generate", "the built-in simulator arrives with issue 4"),
    }
}
