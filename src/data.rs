//! `maq data`: dataset tools.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use maq_data::{compute_stats, EpisodeDataset, InMemoryDataset, LeRobotOptions, ReadOptions};

#[derive(Args)]
pub struct DataArgs {
    #[command(subcommand)]
    command: DataCommand,
}

#[derive(Subcommand)]
enum DataCommand {
    /// Episodes, frames, fps, features and statistics of an MCAP file or a LeRobot v3.0 dataset
    Info {
        /// MCAP episode file (.mcap) or LeRobot v3.0 dataset directory (with meta/info.json)
        path: PathBuf,
        /// Frame rate to align a foreign MCAP recording on (files written by maq and LeRobot datasets carry theirs)
        #[arg(long)]
        fps: Option<f64>,
        /// Read only these LeRobot features (repeatable), e.g. to leave out video cameras
        #[arg(long = "feature", value_name = "NAME")]
        features: Vec<String>,
        /// Print one JSON object instead of text
        #[arg(long)]
        json: bool,
    },
    /// Convert between MCAP episode files and LeRobot v3.0 datasets
    #[command(long_about = "Convert between an MCAP episode file and a LeRobot v3.0 dataset directory; the direction \
        follows the input. A directory with meta/info.json becomes an MCAP file (OUT ends in .mcap): action, \
        observation.state, observation.environment_state and the observation.images.* cameras, with each episode's task. \
        An .mcap file becomes a LeRobot dataset directory at OUT (which must not exist), cameras stored as png images \
        in the parquet files, with meta/stats.json; it loads in LeRobot as LeRobotDataset(repo_id, root=OUT). Cameras \
        stored as mp4 video need a maq built with `--features video` and the ffmpeg command, or --feature to \
        leave them out.",
        after_help = "Examples:\n  maq data convert ~/.cache/huggingface/lerobot/lerobot/aloha_sim_insertion_human demos.mcap\n  \
        maq data convert demos.mcap datasets/aloha_insertion\n  maq data convert robot_bag.mcap datasets/robot --fps 30")]
    Convert {
        /// LeRobot v3.0 dataset directory or .mcap file
        input: PathBuf,
        /// .mcap file (from a LeRobot dataset) or new dataset directory (from an MCAP file)
        output: PathBuf,
        /// Frame rate to align a foreign MCAP recording on (files written by maq carry theirs)
        #[arg(long)]
        fps: Option<f64>,
        /// Read only these LeRobot features (repeatable), e.g. to leave out video cameras
        #[arg(long = "feature", value_name = "NAME")]
        features: Vec<String>,
    },
    /// Generate expert demonstrations in the built-in simulator [not built yet]
    Generate(crate::Pending),
}

fn fmt(v: &[f32]) -> String {
    let items: Vec<String> = v.iter().take(8).map(|x| format!("{x:.4}")).collect();
    format!("[{}{}]", items.join(", "), if v.len() > 8 { ", …" } else { "" })
}

/// Reads an MCAP file or a LeRobot v3.0 directory, whichever `path` is.
pub fn read_dataset(path: &Path, fps: Option<f64>, features: &[String]) -> anyhow::Result<InMemoryDataset> {
    if maq_data::is_lerobot_dir(path) {
        let ds = maq_data::read_lerobot(path, &LeRobotOptions { features: (!features.is_empty()).then(|| features.to_vec()) })?;
        if let Some(fps) = fps.filter(|f| *f != ds.fps()) {
            bail!("--fps {fps}: {} is a LeRobot dataset at {} fps; --fps is for MCAP recordings", path.display(), ds.fps());
        }
        Ok(ds)
    } else if path.is_dir() {
        bail!("{} is a directory without meta/info.json, not a LeRobot v3.0 dataset", path.display())
    } else {
        if !features.is_empty() {
            bail!("--feature selects features of LeRobot datasets; {} is an MCAP file", path.display());
        }
        Ok(maq_data::read_mcap(path, &ReadOptions { fps, features: None })?)
    }
}

pub fn run(args: DataArgs) -> anyhow::Result<()> {
    match args.command {
        DataCommand::Info { path, fps, features, json } => {
            let ds = read_dataset(&path, fps, &features)?;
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
        DataCommand::Convert { input, output, fps, features } => {
            let ds = read_dataset(&input, fps, &features).with_context(|| format!("reading {}", input.display()))?;
            if maq_data::is_lerobot_dir(&input) {
                if output.extension().is_none_or(|e| e != "mcap") {
                    bail!("{} is a LeRobot dataset, so OUT is an MCAP file and must end in .mcap (got {})", input.display(), output.display());
                }
                maq_data::write_mcap(&output, &ds)?;
            } else {
                maq_data::write_lerobot(&output, &ds)?;
            }
            let frames: usize = (0..ds.num_episodes()).map(|e| ds.episode(e).map(|ep| ep.frames)).sum::<Result<_, _>>()?;
            println!("{} → {}: {} episodes, {frames} frames at {} fps", input.display(), output.display(), ds.num_episodes(), ds.fps());
            Ok(())
        }
        DataCommand::Generate(_) => crate::not_built("data generate", "the built-in simulator arrives with issue 4"),
    }
}
