//! `maq data`: dataset tools.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::bail;

use clap::{Args, Subcommand};
use maq_data::{compute_stats, EpisodeDataset, InMemoryDataset, ReadOptions};
use maq_eval::demos::{generate_demos, DemoConfig};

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
    /// Generate expert demonstrations in the built-in simulator
    #[command(long_about = "Run the scripted experts of the built-in simulator and write their successful \
        episodes to an MCAP file: per step the arms' state, the object state, the expert's action and stage label \
        (approach, grasp, lift, ...), the top camera image (unless --image none) and the task instruction.")]
    Generate {
        /// Tasks: builtin:transfer-cube, builtin:insertion, builtin:all or a comma-separated list
        #[arg(long, default_value = "builtin:all")]
        env: String,
        /// Successful episodes per task
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// Output MCAP file
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Top camera size HxW (e.g. 64x80), or `none` for state-only episodes
        #[arg(long, default_value = "64x80", value_parser = parse_image_size)]
        image: ImageSize,
    },
}

/// Opens a dataset by path: an MCAP episode file.
pub fn open_dataset(path: &Path, fps: Option<f64>) -> anyhow::Result<Arc<dyn EpisodeDataset>> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("mcap") => Ok(maq_data::open_mcap(path, &ReadOptions { fps, features: None })?),
        _ => bail!("{}: not a dataset maq reads (an .mcap episode file)", path.display()),
    }
}

/// A camera size, or none.
#[derive(Clone, Copy, Debug)]
pub struct ImageSize(pub Option<(usize, usize)>);

pub fn parse_image_size(text: &str) -> Result<ImageSize, String> {
    if text == "none" {
        return Ok(ImageSize(None));
    }
    let parsed = text.split_once('x').and_then(|(h, w)| Some((h.parse::<usize>().ok()?, w.parse::<usize>().ok()?)));
    match parsed {
        Some((h, w)) if h >= 8 && w >= 8 => Ok(ImageSize(Some((h, w)))),
        _ => Err(format!("'{text}' is not HxW (at least 8x8, e.g. 64x80) or none")),
    }
}

/// Generates expert demonstrations and writes them to `out` (MCAP); returns the dataset.
pub fn generate(cfg: &DemoConfig, out: &Path) -> anyhow::Result<Arc<InMemoryDataset>> {
    if out.extension().and_then(|e| e.to_str()) != Some("mcap") {
        bail!("{}: the output must be an .mcap file", out.display());
    }
    if cfg.episodes_per_task == 0 {
        bail!("--episodes must be at least 1");
    }
    let bar = indicatif::ProgressBar::new((cfg.tasks.len() * cfg.episodes_per_task) as u64).with_prefix("demos");
    bar.set_style(indicatif::ProgressStyle::with_template("{prefix} {bar:30} {pos}/{len} episodes  eta {eta}").expect("valid template"));
    let (dataset, summary) = generate_demos(cfg, &mut || bar.inc(1))?;
    bar.set_message("writing");
    maq_data::write_mcap(out, &dataset)?;
    bar.finish_and_clear();
    let frames: usize = (0..dataset.num_episodes()).map(|e| dataset.episode(e).map(|ep| ep.frames)).sum::<Result<_, _>>()?;
    for (task, kept, attempts) in &summary.per_task {
        eprintln!("{}: {kept} expert episodes ({} of {attempts} attempts failed and were dropped)", task.name(), attempts - kept);
    }
    eprintln!("wrote {} ({} episodes, {frames} frames at {} fps)", out.display(), dataset.num_episodes(), dataset.fps());
    Ok(Arc::new(dataset))
}

fn fmt(v: &[f32]) -> String {
    let items: Vec<String> = v.iter().take(8).map(|x| format!("{x:.4}")).collect();
    format!("[{}{}]", items.join(", "), if v.len() > 8 { ", …" } else { "" })
}

pub fn run(args: DataArgs) -> anyhow::Result<()> {
    match args.command {
        DataCommand::Info { path, fps, json } => {
            let ds = open_dataset(&path, fps)?;
            let frames: Vec<usize> = (0..ds.num_episodes()).map(|e| ds.episode(e).map(|ep| ep.frames)).collect::<Result<_, _>>()?;
            let stats = compute_stats(ds.as_ref())?;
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
        DataCommand::Generate { env, episodes, out, seed, image } => {
            let tasks = maq_eval::sim::Task::parse_env(&env).map_err(anyhow::Error::msg)?;
            let cfg = DemoConfig { tasks, episodes_per_task: episodes, seed, image_size: image.0 };
            generate(&cfg, &out)?;
            Ok(())
        }
    }
}
