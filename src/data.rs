//! `maq data`: dataset tools.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use maq_data::{compute_stats, EpisodeDataset, FeatureStats, InMemoryDataset, LeRobotDataset, LeRobotOptions, ReadOptions};
use maq_eval::demos::{generate_demos, DemoConfig};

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
    #[command(
        long_about = "Convert between an MCAP episode file and a LeRobot v3.0 dataset directory; the direction \
        follows the input. A directory with meta/info.json becomes an MCAP file (OUT ends in .mcap): action, \
        observation.state, observation.environment_state and the observation.images.* cameras, with each episode's task. \
        An .mcap file becomes a LeRobot dataset directory at OUT (which must not exist), cameras stored as png images \
        in the parquet files, with meta/stats.json; it loads in LeRobot as LeRobotDataset(repo_id, root=OUT). Cameras \
        stored as mp4 video need a maq built with `--features video` and the ffmpeg command, or --feature to \
        leave them out.",
        after_help = "Examples:\n  maq data convert ~/.cache/huggingface/lerobot/lerobot/aloha_sim_insertion_human demos.mcap\n  \
        maq data convert demos.mcap datasets/aloha_insertion\n  maq data convert robot_bag.mcap datasets/robot --fps 30"
    )]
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
        /// Replace an existing .mcap OUT (a LeRobot dataset directory is never replaced)
        #[arg(long)]
        overwrite: bool,
    },
    /// Generate expert demonstrations in the built-in simulator
    #[command(long_about = "Run the scripted experts of the built-in simulator and write their successful \
        episodes to an MCAP file: per step the arms' state, the object state, the expert's action and stage label \
        (approach, grasp, lift, ...), the top camera image (unless --image none) and the task instruction.")]
    Generate {
        /// Tasks: builtin:transfer-cube, builtin:insertion, builtin:all or a comma-separated list
        #[arg(long, default_value = "builtin:all")]
        env: String,
        /// Successful episodes per task
        #[arg(long, default_value_t = 50, value_parser = crate::args::episodes_per_task)]
        episodes: usize,
        /// Output MCAP file
        #[arg(long)]
        out: PathBuf,
        /// Seed of the initial states: a held-out set (`maq train --val-dataset`) needs another one than the
        /// training set's, or it holds the same episodes
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Top camera size HxW (e.g. 64x80; 8 to 2048 per side), or `none` for state-only episodes
        #[arg(long, default_value = "64x80", value_parser = parse_image_size)]
        image: ImageSize,
        /// Replace --out if it exists (otherwise an existing file is an error)
        #[arg(long)]
        overwrite: bool,
    },
}

fn fmt(v: &[f32]) -> String {
    let items: Vec<String> = v.iter().take(8).map(|x| format!("{x:.4}")).collect();
    format!("[{}{}]", items.join(", "), if v.len() > 8 { ", …" } else { "" })
}

/// Opens an MCAP file or a LeRobot v3.0 directory, whichever `path` is (both decode frames as they are
/// asked for); `features` selects LeRobot features.
pub fn open_dataset(path: &Path, fps: Option<f64>, features: &[String]) -> anyhow::Result<Arc<dyn EpisodeDataset>> {
    if maq_data::is_lerobot_dir(path) {
        let ds = LeRobotDataset::open(
            path,
            &LeRobotOptions { features: (!features.is_empty()).then(|| features.to_vec()), ..Default::default() },
        )?;
        if let Some(fps) = fps.filter(|f| *f != ds.fps()) {
            bail!("--fps {fps}: {} is a LeRobot dataset at {} fps; --fps is for MCAP recordings", path.display(), ds.fps());
        }
        Ok(Arc::new(ds))
    } else if path.is_dir() {
        bail!("{} is a directory without meta/info.json, not a LeRobot v3.0 dataset", path.display())
    } else {
        if !features.is_empty() {
            bail!("--feature selects features of LeRobot datasets; {} is an MCAP file", path.display());
        }
        Ok(maq_data::open_mcap(path, &ReadOptions { fps, features: None })?)
    }
}

/// The largest rendered camera side: a 2048×2048 episode of 400 frames is already 5 GB of pixels.
const MAX_IMAGE_SIDE: usize = 2048;

/// One dataset, or several trained on together (their episodes in order; same features and fps).
pub fn open_datasets(paths: &[PathBuf], fps: Option<f64>) -> anyhow::Result<Arc<dyn EpisodeDataset>> {
    match paths {
        [one] => open_dataset(one, fps, &[]),
        several => {
            for (i, p) in several.iter().enumerate() {
                if let Some((q, same)) = several[..i].iter().find_map(|q| Some((q, same_data(p, q)?))) {
                    match same {
                        SameData::Path => {
                            bail!("{}: given twice (dataset {} of {}); its episodes would count double", p.display(), i + 1, several.len())
                        }
                        SameData::Bytes => bail!(
                            "{}: the same bytes as {} (dataset {} of {}); its episodes would count double",
                            p.display(),
                            q.display(),
                            i + 1,
                            several.len()
                        ),
                    }
                }
            }
            let parts =
                several.iter().map(|p| Ok((p.display().to_string(), open_dataset(p, fps, &[])?))).collect::<anyhow::Result<Vec<_>>>()?;
            Ok(Arc::new(maq_data::ConcatDataset::new(parts)?))
        }
    }
}

/// How two dataset paths hold the same data.
pub enum SameData {
    /// One file or directory, named twice.
    Path,
    /// Two files with the same bytes: a copy, or `maq data generate` run twice with one seed.
    Bytes,
}

/// Whether `a` and `b` hold the same data, and how (`None`: they differ, or cannot be read to tell).
pub fn same_data(a: &Path, b: &Path) -> Option<SameData> {
    let (Ok(ca), Ok(cb)) = (a.canonicalize(), b.canonicalize()) else { return (a == b).then_some(SameData::Path) };
    if ca == cb {
        return Some(SameData::Path);
    }
    let (ma, mb) = (std::fs::metadata(&ca).ok()?, std::fs::metadata(&cb).ok()?);
    // Files of one size only are read (then in step, and up to the first difference).
    (ma.is_file() && mb.is_file() && ma.len() == mb.len() && same_bytes(&ca, &cb).unwrap_or(false)).then_some(SameData::Bytes)
}

fn same_bytes(a: &Path, b: &Path) -> std::io::Result<bool> {
    use std::io::Read;
    // Fills `buf` as far as the file goes: one `read` may return less.
    fn fill(file: &mut std::fs::File, buf: &mut [u8]) -> std::io::Result<usize> {
        let mut n = 0;
        while n < buf.len() {
            match file.read(&mut buf[n..])? {
                0 => break,
                k => n += k,
            }
        }
        Ok(n)
    }
    let (mut fa, mut fb) = (std::fs::File::open(a)?, std::fs::File::open(b)?);
    let (mut ba, mut bb) = (vec![0u8; 1 << 20], vec![0u8; 1 << 20]);
    loop {
        let (n, m) = (fill(&mut fa, &mut ba)?, fill(&mut fb, &mut bb)?);
        if ba[..n] != bb[..m] {
            return Ok(false);
        }
        if n == 0 {
            return Ok(true);
        }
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
        Some((h, w)) if (8..=MAX_IMAGE_SIDE).contains(&h) && (8..=MAX_IMAGE_SIDE).contains(&w) => Ok(ImageSize(Some((h, w)))),
        _ => Err(format!("'{text}' is not HxW (8 to {MAX_IMAGE_SIDE} per side, e.g. 64x80) or none")),
    }
}

/// Generates expert demonstrations and writes them to `out` (MCAP), replacing an existing file only when
/// `overwrite`; returns the dataset.
pub fn generate(cfg: &DemoConfig, out: &Path, overwrite: bool) -> anyhow::Result<Arc<InMemoryDataset>> {
    crate::args::check_output_file(out, "mcap", overwrite)?;
    let bar = crate::progress::Progress::new("demos", (cfg.tasks.len() * cfg.episodes_per_task) as u64, 0, "episodes");
    let (dataset, summary) = generate_demos(cfg, &mut || bar.inc(1))?;
    maq_data::write_mcap(out, &dataset)?;
    bar.finish();
    for (task, kept, attempts) in &summary.per_task {
        eprintln!("{}: {kept} expert episodes ({} of {attempts} attempts failed and were dropped)", task.name(), attempts - kept);
    }
    eprintln!("wrote {} ({} episodes, {} frames at {} fps)", out.display(), dataset.num_episodes(), total_frames(&dataset)?, dataset.fps());
    Ok(Arc::new(dataset))
}

pub fn total_frames(ds: &dyn EpisodeDataset) -> anyhow::Result<usize> {
    Ok(episode_frames(ds)?.iter().sum())
}

fn episode_frames(ds: &dyn EpisodeDataset) -> anyhow::Result<Vec<usize>> {
    Ok((0..ds.num_episodes()).map(|e| ds.episode_frames(e)).collect::<Result<_, _>>()?)
}

/// The dataset's statistics, with a progress bar when `show_progress` (one pass over every episode: minutes
/// for long camera recordings).
pub fn dataset_stats(ds: &dyn EpisodeDataset, show_progress: bool) -> anyhow::Result<HashMap<String, FeatureStats>> {
    let bar = show_progress.then(|| crate::progress::Progress::new("statistics", ds.num_episodes() as u64, 0, "episodes"));
    let stats = compute_stats(ds, &mut || bar.iter().for_each(|b| b.inc(1)))?;
    bar.iter().for_each(|b| b.finish());
    Ok(stats)
}

pub fn run(args: DataArgs) -> anyhow::Result<()> {
    match args.command {
        DataCommand::Info { path, fps, features, json } => {
            let ds = open_dataset(&path, fps, &features)?;
            let frames = episode_frames(ds.as_ref())?;
            let stats = dataset_stats(ds.as_ref(), true)?;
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
        DataCommand::Convert { input, output, fps, features, overwrite } => {
            // The output is checked before the input is read (which can take minutes).
            let to_mcap = maq_data::is_lerobot_dir(&input);
            if to_mcap {
                crate::args::check_output_file(&output, "mcap", overwrite)
                    .with_context(|| format!("{} is a LeRobot dataset, so OUT is an MCAP file", input.display()))?;
            } else if output.extension().is_some_and(|e| e.eq_ignore_ascii_case("mcap")) {
                bail!(
                    "{}: an MCAP file converts to a LeRobot dataset directory, so OUT names a new directory, not an .mcap file",
                    output.display()
                );
            } else if output.exists() {
                bail!("{} exists: OUT must be a new directory for the LeRobot dataset", output.display());
            } else {
                crate::args::check_no_file_above(&output)?;
            }
            let ds = open_dataset(&input, fps, &features).with_context(|| format!("reading {}", input.display()))?;
            if to_mcap {
                maq_data::write_mcap(&output, ds.as_ref())?;
            } else {
                maq_data::write_lerobot(&output, ds.as_ref())?;
            }
            let frames = total_frames(ds.as_ref())?;
            println!("{} → {}: {} episodes, {frames} frames at {} fps", input.display(), output.display(), ds.num_episodes(), ds.fps());
            Ok(())
        }
        DataCommand::Generate { env, episodes, out, seed, image, overwrite } => {
            let tasks = maq_eval::sim::Task::parse_env(&env).map_err(anyhow::Error::msg)?;
            let cfg = DemoConfig { tasks, episodes_per_task: episodes, seed, image_size: image.0 };
            generate(&cfg, &out, overwrite)?;
            Ok(())
        }
    }
}
