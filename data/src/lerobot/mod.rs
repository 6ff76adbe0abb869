//! LeRobot v3.0 datasets (huggingface/lerobot, `LeRobotDataset`), read in place and written.
//!
//! Layout: `meta/info.json` (fps, features, path templates), `meta/tasks.parquet` (task string ↔
//! `task_index`), `meta/episodes/chunk-*/file-*.parquet` (one row per episode: its length, the data file and
//! rows holding it, and per camera the video file and the time the episode starts at in it),
//! `data/chunk-*/file-*.parquet` (one row per frame: a column per feature plus `episode_index`, `frame_index`,
//! `index`, `task_index`, `timestamp`) and `videos/<key>/chunk-*/file-*.mp4`.
//!
//! Features map by name: `action` → ACTION, `observation.state` → STATE, `observation.environment_state` →
//! ENV, `observation.images.*` (dtype image or video) → VISUAL; other features (rewards, done flags) are not
//! read. LeRobot stores images height × width × channels; maq holds them channels-first.
//! Images in parquet are structs `{bytes, path}` holding png/jpeg files; videos are decoded by the `ffmpeg`
//! command when maq-data is built with the `video` feature.

mod read;
mod write;

use std::path::Path;

use indexmap::IndexMap;
use maq::FeatureKind;
use serde::{Deserialize, Serialize};

pub use self::read::{read_lerobot, LeRobotDataset, LeRobotOptions};
pub use self::write::write_lerobot;
use crate::{Error, Result};

const INFO: &str = "meta/info.json";
const TASKS: &str = "meta/tasks.parquet";
const STATS: &str = "meta/stats.json";
const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// Columns every LeRobot frame carries besides the features.
const FRAME_COLUMNS: [&str; 5] = ["timestamp", "frame_index", "episode_index", "index", "task_index"];

fn invalid(msg: impl std::fmt::Display) -> Error {
    Error::Invalid(msg.to_string())
}

/// One entry of `info.json`'s `features`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct InfoFeature {
    dtype: String,
    shape: Vec<usize>,
    #[serde(default)]
    names: Option<serde_json::Value>,
}

#[derive(Debug, Deserialize)]
struct Info {
    codebase_version: String,
    fps: f64,
    data_path: String,
    #[serde(default)]
    video_path: Option<String>,
    features: IndexMap<String, InfoFeature>,
    /// How many episodes meta/episodes must list: another count is a partly copied or edited dataset.
    #[serde(default)]
    total_episodes: Option<usize>,
}

/// The kind maq gives a LeRobot feature, by LeRobot's naming convention; `None` for features maq does not use.
pub fn lerobot_kind(name: &str, dtype: &str) -> Option<FeatureKind> {
    match name {
        "action" => Some(FeatureKind::Action),
        "observation.state" => Some(FeatureKind::State),
        "observation.environment_state" => Some(FeatureKind::Env),
        _ if name.starts_with("observation.images.") || dtype == "image" || dtype == "video" => Some(FeatureKind::Visual),
        _ => None,
    }
}

/// Fills a Python format template such as `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`
/// (the fields and the `:0Nd` padding are all LeRobot uses).
fn fill_template(template: &str, ints: &[(&str, i64)], strs: &[(&str, &str)]) -> Result<String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..].find('}').ok_or_else(|| invalid(format!("{INFO}: unclosed '{{' in path template '{template}'")))? + open;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        if let Some((_, s)) = strs.iter().find(|(n, _)| *n == name) {
            out.push_str(s);
        } else if let Some((_, v)) = ints.iter().find(|(n, _)| *n == name) {
            let width: usize = spec.trim_start_matches('0').trim_end_matches('d').parse().unwrap_or(0);
            out.push_str(&format!("{v:0width$}"));
        } else {
            return Err(invalid(format!("{INFO}: unknown field '{{{field}}}' in path template '{template}'")));
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// Whether `path` looks like a LeRobot dataset directory (it has `meta/info.json`).
pub fn is_lerobot_dir(path: &Path) -> bool {
    path.join(INFO).is_file()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_templates_fill_as_python_formats_them() {
        let path = fill_template(
            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            &[("chunk_index", 2), ("file_index", 17)],
            &[("video_key", "observation.images.top")],
        );
        assert_eq!(path.unwrap(), "videos/observation.images.top/chunk-002/file-017.mp4");
        assert_eq!(fill_template("data/{episode_index}.parquet", &[("episode_index", 1234)], &[]).unwrap(), "data/1234.parquet");
        let err = fill_template("data/{episode_chunk:03d}/x.parquet", &[("chunk_index", 0)], &[]).unwrap_err();
        assert!(err.to_string().contains("unknown field '{episode_chunk:03d}'"), "{err}");
        assert!(fill_template("data/{chunk_index", &[("chunk_index", 0)], &[]).is_err());
    }
}
