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

use std::collections::{HashMap, VecDeque};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use indexmap::IndexMap;
use maq::{Feature, FeatureKind};
use parquet::basic::{Compression, LogicalType, Repetition, Type as Physical};
use parquet::data_type::{ByteArray, ByteArrayType, FloatType, Int64Type};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::file::statistics::Statistics;
use parquet::file::writer::SerializedFileWriter;
use parquet::record::{Field, Row};
use parquet::schema::types::Type;
use serde::{Deserialize, Serialize};

use crate::{compute_stats, frame_png, Episode, EpisodeDataset, Error, FrameValues, InMemoryDataset, Result};

const INFO: &str = "meta/info.json";
const TASKS: &str = "meta/tasks.parquet";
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
}

/// What a LeRobot dataset is read for.
#[derive(Debug, Clone, Default)]
pub struct LeRobotOptions {
    /// The features to read, by name (e.g. to leave out video cameras); `None` reads every feature maq maps.
    pub features: Option<Vec<String>>,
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

/// How a feature's values sit in the data files.
#[derive(Debug, Clone)]
enum Storage {
    /// `list<float>` of the feature's length, or a plain number for shape `[1]`.
    Vector,
    /// png/jpeg in a `{bytes, path}` struct.
    Image,
    /// Frames of an mp4 under `videos/`.
    Video,
}

#[derive(Debug, Clone)]
struct EpisodeMeta {
    length: usize,
    data_file: PathBuf,
    /// Per video feature: the file and the time the episode starts at in it.
    #[cfg_attr(not(feature = "video"), allow(dead_code))]
    videos: HashMap<String, (PathBuf, f64)>,
}

/// A LeRobot v3.0 dataset directory, read episode by episode on demand (a few recent episodes are cached),
/// so datasets larger than memory can be trained on.
pub struct LeRobotDataset {
    root: PathBuf,
    features: Vec<Feature>,
    storage: Vec<Storage>,
    fps: f64,
    /// Task strings by `task_index`.
    tasks: HashMap<i64, String>,
    episodes: Vec<EpisodeMeta>,
    cache: Mutex<VecDeque<(usize, Arc<Episode>)>>,
}

/// Episodes kept decoded: enough for a sampler's batch to hit the cache often, few enough for big cameras.
const CACHE_EPISODES: usize = 8;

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

fn open_parquet(path: &Path) -> Result<SerializedFileReader<File>> {
    let file = File::open(path).map_err(|e| invalid(format!("{}: cannot open: {e}", path.display())))?;
    SerializedFileReader::new(file).map_err(|e| invalid(format!("{}: not a readable parquet file: {e}", path.display())))
}

/// The file's top-level columns named in `names` (in that order), as a projection; errors name a missing one.
fn projection(path: &Path, reader: &SerializedFileReader<File>, names: &[&str]) -> Result<Type> {
    let root = reader.metadata().file_metadata().schema();
    let mut fields = Vec::new();
    for name in names {
        let field = root.get_fields().iter().find(|f| f.name() == *name).ok_or_else(|| {
            let have: Vec<&str> = root.get_fields().iter().map(|f| f.name()).collect();
            invalid(format!("{}: no column '{name}' (columns: {have:?})", path.display()))
        })?;
        fields.push(field.clone());
    }
    Type::group_type_builder(root.name()).with_fields(fields).build().map_err(|e| invalid(format!("{}: {e}", path.display())))
}

/// Every row of a parquet file, reading only the named columns, as fields in the order of `names`.
fn read_rows(path: &Path, names: &[&str]) -> Result<Vec<Vec<Field>>> {
    let reader = open_parquet(path)?;
    let schema = projection(path, &reader, names)?;
    let rows = reader.get_row_iter(Some(schema)).map_err(|e| invalid(format!("{}: {e}", path.display())))?;
    rows.map(|row| row.map(row_fields).map_err(|e| invalid(format!("{}: corrupt rows: {e}", path.display())))).collect()
}

fn row_fields(row: Row) -> Vec<Field> {
    row.into_columns().into_iter().map(|(_, f)| f).collect()
}

fn as_i64(f: &Field) -> Option<i64> {
    match *f {
        Field::Byte(v) => Some(v as i64),
        Field::Short(v) => Some(v as i64),
        Field::Int(v) => Some(v as i64),
        Field::Long(v) => Some(v),
        Field::UByte(v) => Some(v as i64),
        Field::UShort(v) => Some(v as i64),
        Field::UInt(v) => Some(v as i64),
        Field::ULong(v) => i64::try_from(v).ok(),
        _ => None,
    }
}

fn as_f64(f: &Field) -> Option<f64> {
    match *f {
        Field::Float(v) => Some(v as f64),
        Field::Double(v) => Some(v),
        Field::Bool(v) => Some(v as u8 as f64),
        _ => as_i64(f).map(|v| v as f64),
    }
}

/// A number or a list of numbers (LeRobot stores shape-`[1]` features as plain numbers).
fn push_vector(f: &Field, out: &mut Vec<f32>) -> Option<usize> {
    match f {
        Field::ListInternal(list) => {
            for e in list.elements() {
                out.push(as_f64(e)? as f32);
            }
            Some(list.elements().len())
        }
        other => {
            out.push(as_f64(other)? as f32);
            Some(1)
        }
    }
}

/// Decodes an image struct `{bytes, path}` into CHW u8 of the feature's shape; `path` alone (no bytes) names
/// a file relative to the dataset root.
fn decode_image(root: &Path, f: &Field, shape: &[usize], at: &dyn Fn() -> String) -> Result<Vec<u8>> {
    let Field::Group(row) = f else {
        return Err(invalid(format!("{}: expected an image struct {{bytes, path}}, found {f}", at())));
    };
    let mut bytes = None;
    let mut path = None;
    for (name, v) in row.get_column_iter() {
        match (name.as_str(), v) {
            ("bytes", Field::Bytes(b)) => bytes = Some(b.data().to_vec()),
            ("path", Field::Str(p)) => path = Some(p.clone()),
            _ => {}
        }
    }
    let data = match (bytes, path) {
        (Some(b), _) => b,
        (None, Some(p)) => std::fs::read(root.join(&p)).map_err(|e| invalid(format!("{}: cannot read image file {p}: {e}", at())))?,
        (None, None) => return Err(invalid(format!("{}: image has neither bytes nor a path", at()))),
    };
    let img = image::load_from_memory(&data).map_err(|e| invalid(format!("{}: cannot decode the image: {e}", at())))?.to_rgb8();
    let (c, h, w) = (shape[0], shape[1], shape[2]);
    if c != 3 || img.height() as usize != h || img.width() as usize != w {
        return Err(invalid(format!("{}: image is 3×{}×{}, info.json says {c}×{h}×{w}", at(), img.height(), img.width())));
    }
    Ok(hwc_to_chw(img.as_raw(), h, w))
}

fn hwc_to_chw(rgb: &[u8], h: usize, w: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(rgb.len());
    for c in 0..3 {
        out.extend((0..h * w).map(|p| rgb[p * 3 + c]));
    }
    out
}

/// maq's channels-first shape of a LeRobot image feature: `names` say the axis order; LeRobot's own
/// convention (and the default) is height × width × channels.
fn chw_shape(name: &str, f: &InfoFeature) -> Result<Vec<usize>> {
    if f.shape.len() != 3 {
        return Err(invalid(format!("{INFO}: feature '{name}' ({}) has shape {:?}, images need 3 axes", f.dtype, f.shape)));
    }
    let first = f.names.as_ref().and_then(|n| n.get(0)).and_then(|n| n.as_str()).unwrap_or("");
    Ok(if first.starts_with("channel") { f.shape.clone() } else { vec![f.shape[2], f.shape[0], f.shape[1]] })
}

impl LeRobotDataset {
    /// Opens the dataset at `root`, reading its metadata (the frames are read when an episode is asked for).
    pub fn open(root: &Path, options: &LeRobotOptions) -> Result<Self> {
        let text = std::fs::read_to_string(root.join(INFO)).map_err(|e| invalid(format!("{}: cannot read: {e}", root.join(INFO).display())))?;
        let info: Info = serde_json::from_str(&text).map_err(|e| invalid(format!("{}: not a LeRobot info.json: {e}", root.join(INFO).display())))?;
        if info.codebase_version != "v3.0" {
            return Err(invalid(format!(
                "{}: codebase_version is '{}'; maq reads LeRobot v3.0 datasets (convert older ones with LeRobot's convert_dataset_v21_to_v30)",
                root.join(INFO).display(),
                info.codebase_version
            )));
        }
        if !(info.fps > 0.0) {
            return Err(invalid(format!("{}: fps must be positive, got {}", root.join(INFO).display(), info.fps)));
        }
        if let Some(wanted) = &options.features {
            if let Some(missing) = wanted.iter().find(|w| !info.features.contains_key(*w)) {
                return Err(invalid(format!("{}: no feature '{missing}' (features: {:?})", root.join(INFO).display(), info.features.keys().collect::<Vec<_>>())));
            }
        }
        let mut features = Vec::new();
        let mut storage = Vec::new();
        for (name, f) in &info.features {
            if !matches!(f.dtype.as_str(), "float32" | "float64" | "int64" | "int32" | "int16" | "int8" | "uint8" | "bool" | "string" | "image" | "video") {
                return Err(invalid(format!("{INFO}: feature '{name}' has unknown dtype '{}'", f.dtype)));
            }
            if FRAME_COLUMNS.contains(&name.as_str()) || options.features.as_ref().is_some_and(|w| !w.contains(name)) {
                continue;
            }
            let Some(kind) = lerobot_kind(name, &f.dtype) else { continue };
            let (shape, store) = match f.dtype.as_str() {
                "image" => (chw_shape(name, f)?, Storage::Image),
                "video" => (chw_shape(name, f)?, Storage::Video),
                "string" => return Err(invalid(format!("{INFO}: feature '{name}' is a string; maq reads numbers and images"))),
                _ if kind == FeatureKind::Visual => return Err(invalid(format!("{INFO}: camera '{name}' has dtype {}, expected image or video", f.dtype))),
                _ => (f.shape.clone(), Storage::Vector),
            };
            if matches!(store, Storage::Video) && !cfg!(feature = "video") {
                return Err(invalid(format!(
                    "{}: feature '{name}' is stored as video; build maq with `--features video` (decodes with the ffmpeg command) or read only the other features",
                    root.display()
                )));
            }
            features.push(Feature { name: name.clone(), kind, shape });
            storage.push(store);
        }
        if !features.iter().any(|f| f.kind == FeatureKind::Action) {
            return Err(invalid(format!("{}: no 'action' feature to read", root.join(INFO).display())));
        }

        let tasks_path = root.join(TASKS);
        let tasks = read_tasks(&tasks_path)?;
        let video_keys: Vec<String> = features.iter().zip(&storage).filter(|(_, s)| matches!(s, Storage::Video)).map(|(f, _)| f.name.clone()).collect();
        let episodes = read_episodes(root, &info, &video_keys)?;
        Ok(Self { root: root.to_path_buf(), features, storage, fps: info.fps, tasks, episodes, cache: Mutex::new(VecDeque::new()) })
    }

    /// Reads the frames of episode `e` from its data file (and videos).
    fn load(&self, e: usize) -> Result<Episode> {
        let meta = &self.episodes[e];
        let path = &meta.data_file;
        let reader = open_parquet(path)?;
        let mut names: Vec<&str> = vec!["episode_index", "frame_index", "task_index"];
        let stored: Vec<usize> = (0..self.features.len()).filter(|i| !matches!(self.storage[*i], Storage::Video)).collect();
        names.extend(stored.iter().map(|i| self.features[*i].name.as_str()));
        let schema = projection(path, &reader, &names)?;
        let ep_col = reader.metadata().file_metadata().schema_descr().columns().iter().position(|c| c.path().string() == "episode_index");
        let mut values: Vec<Vec<f32>> = vec![Vec::new(); self.features.len()];
        let mut images: Vec<Vec<u8>> = vec![Vec::new(); self.features.len()];
        let mut task_index = None;
        let mut frames = 0usize;
        for g in 0..reader.num_row_groups() {
            // Row groups whose episode_index statistics exclude this episode are skipped unread.
            let stats = ep_col.and_then(|c| reader.metadata().row_group(g).column(c).statistics().cloned());
            if let Some(Statistics::Int64(s)) = stats {
                if let (Some(lo), Some(hi)) = (s.min_opt(), s.max_opt()) {
                    if (e as i64) < *lo || (e as i64) > *hi {
                        continue;
                    }
                }
            }
            let group = reader.get_row_group(g).map_err(|err| invalid(format!("{}: row group {g}: {err}", path.display())))?;
            let rows = group.get_row_iter(Some(schema.clone())).map_err(|err| invalid(format!("{}: {err}", path.display())))?;
            for row in rows {
                let row = row_fields(row.map_err(|err| invalid(format!("{}: corrupt rows: {err}", path.display())))?);
                if as_i64(&row[0]) != Some(e as i64) {
                    continue;
                }
                let at = |col: &str| format!("{}: episode {e}, frame {frames}, column '{col}'", path.display());
                if as_i64(&row[1]) != Some(frames as i64) {
                    return Err(invalid(format!("{}: frame_index is {}, expected {frames} (frames out of order or missing)", at("frame_index"), row[1])));
                }
                if frames == 0 {
                    task_index = Some(as_i64(&row[2]).ok_or_else(|| invalid(format!("{}: not an integer: {}", at("task_index"), row[2])))?);
                }
                for (k, &i) in stored.iter().enumerate() {
                    let f = &self.features[i];
                    let field = &row[3 + k];
                    match self.storage[i] {
                        Storage::Vector => {
                            let want: usize = f.shape.iter().product();
                            let n = push_vector(field, &mut values[i]).ok_or_else(|| invalid(format!("{}: not numbers: {field}", at(&f.name))))?;
                            if n != want {
                                return Err(invalid(format!("{}: {n} values, info.json shape {:?} says {want}", at(&f.name), f.shape)));
                            }
                        }
                        Storage::Image => images[i].extend(decode_image(&self.root, field, &f.shape, &|| at(&f.name))?),
                        Storage::Video => unreachable!("video features are not among the parquet columns"),
                    }
                }
                frames += 1;
            }
        }
        if frames != meta.length {
            return Err(invalid(format!("{}: episode {e} has {frames} frames, meta/episodes says {}", path.display(), meta.length)));
        }
        let mut out = Vec::new();
        for (i, f) in self.features.iter().enumerate() {
            let v = match self.storage[i] {
                Storage::Vector => FrameValues::F32(std::mem::take(&mut values[i])),
                Storage::Image => FrameValues::U8(std::mem::take(&mut images[i])),
                Storage::Video => FrameValues::U8(self.load_video(e, f)?),
            };
            out.push((f.name.clone(), v));
        }
        let task_index = task_index.expect("an episode with frames has a first frame");
        let task = self.tasks.get(&task_index).ok_or_else(|| invalid(format!("{}: episode {e}: task_index {task_index} is not in {TASKS}", path.display())))?;
        // maq writes episodes without a task under the empty task string.
        let task = (!task.is_empty()).then(|| task.clone());
        Ok(Episode { frames, task, stages: None, values: out })
    }

    #[cfg(feature = "video")]
    fn load_video(&self, e: usize, f: &Feature) -> Result<Vec<u8>> {
        let (path, from) = &self.episodes[e].videos[&f.name];
        crate::video::decode(path, *from, self.episodes[e].length, self.fps, f.shape[1], f.shape[2]).map_err(|m| invalid(format!("episode {e}, feature '{}': {m}", f.name)))
    }

    #[cfg(not(feature = "video"))]
    fn load_video(&self, _e: usize, f: &Feature) -> Result<Vec<u8>> {
        // `open` refuses video features without the feature; kept as an error rather than a panic.
        Err(invalid(format!("feature '{}' is a video: build with `--features video`", f.name)))
    }
}

/// `task_index` → task. pandas writes the task strings as the frame's index (column `__index_level_0__`,
/// or `task` when the index was named).
fn read_tasks(path: &Path) -> Result<HashMap<i64, String>> {
    let reader = open_parquet(path)?;
    let root = reader.metadata().file_metadata().schema();
    let task_col = ["task", "__index_level_0__"].into_iter().find(|n| root.get_fields().iter().any(|f| f.name() == *n)).unwrap_or("task");
    let mut tasks = HashMap::new();
    for (r, row) in read_rows(path, &["task_index", task_col])?.into_iter().enumerate() {
        let (Some(index), Field::Str(task)) = (as_i64(&row[0]), &row[1]) else {
            return Err(invalid(format!("{}: row {r}: expected an integer task_index and a string {task_col}", path.display())));
        };
        tasks.insert(index, task.clone());
    }
    Ok(tasks)
}

/// Episodes from `meta/episodes/chunk-*/file-*.parquet`, checked to be numbered 0, 1, 2, ... without gaps.
fn read_episodes(root: &Path, info: &Info, video_keys: &[String]) -> Result<Vec<EpisodeMeta>> {
    let dir = root.join("meta/episodes");
    let mut files = Vec::new();
    let chunks = std::fs::read_dir(&dir).map_err(|e| invalid(format!("{}: cannot list: {e}", dir.display())))?;
    for chunk in chunks.flatten() {
        if let Ok(entries) = std::fs::read_dir(chunk.path()) {
            files.extend(entries.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|x| x == "parquet")));
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(invalid(format!("{}: no episode files (chunk-*/file-*.parquet)", dir.display())));
    }
    let mut names: Vec<String> = ["episode_index", "length", "data/chunk_index", "data/file_index"].map(String::from).to_vec();
    for key in video_keys {
        names.extend([format!("videos/{key}/chunk_index"), format!("videos/{key}/file_index"), format!("videos/{key}/from_timestamp")]);
    }
    let names: Vec<&str> = names.iter().map(|s| s.as_str()).collect();
    let mut found: Vec<(i64, PathBuf, EpisodeMeta)> = Vec::new();
    for file in &files {
        for (r, row) in read_rows(file, &names)?.into_iter().enumerate() {
            let int = |c: usize| as_i64(&row[c]).ok_or_else(|| invalid(format!("{}: row {r}, column '{}': not an integer: {}", file.display(), names[c], row[c])));
            let (index, length) = (int(0)?, int(1)?);
            if length <= 0 {
                return Err(invalid(format!("{}: episode {index} has length {length}", file.display())));
            }
            let data_file = root.join(fill_template(&info.data_path, &[("chunk_index", int(2)?), ("file_index", int(3)?), ("episode_index", index)], &[])?);
            let mut videos = HashMap::new();
            for (k, key) in video_keys.iter().enumerate() {
                let c = 4 + 3 * k;
                let template = info.video_path.as_deref().ok_or_else(|| invalid(format!("{INFO}: video feature '{key}' but no video_path")))?;
                let path = root.join(fill_template(template, &[("chunk_index", int(c)?), ("file_index", int(c + 1)?), ("episode_index", index)], &[("video_key", key)])?);
                let from = as_f64(&row[c + 2]).ok_or_else(|| invalid(format!("{}: row {r}, column '{}': not a number", file.display(), names[c + 2])))?;
                videos.insert(key.clone(), (path, from));
            }
            found.push((index, file.clone(), EpisodeMeta { length: length as usize, data_file, videos }));
        }
    }
    found.sort_by_key(|(i, _, _)| *i);
    for (expected, (index, file, _)) in found.iter().enumerate() {
        if *index != expected as i64 {
            let what = if *index < expected as i64 { "appears twice" } else { "follows a gap" };
            return Err(invalid(format!("{}: episode index {index} {what}: expected episode {expected} (episodes must be numbered 0..{})", file.display(), found.len())));
        }
    }
    Ok(found.into_iter().map(|(_, _, m)| m).collect())
}

impl EpisodeDataset for LeRobotDataset {
    fn features(&self) -> &[Feature] {
        &self.features
    }
    fn fps(&self) -> f64 {
        self.fps
    }
    fn num_episodes(&self) -> usize {
        self.episodes.len()
    }
    fn episode(&self, index: usize) -> Result<Arc<Episode>> {
        if index >= self.episodes.len() {
            return Err(invalid(format!("no episode {index} (have {})", self.episodes.len())));
        }
        if let Some((_, ep)) = self.cache.lock().expect("cache lock").iter().find(|(i, _)| *i == index) {
            return Ok(ep.clone());
        }
        let ep = Arc::new(self.load(index)?);
        let mut cache = self.cache.lock().expect("cache lock");
        if cache.len() == CACHE_EPISODES {
            cache.pop_front();
        }
        cache.push_back((index, ep.clone()));
        Ok(ep)
    }
}

/// Reads every episode of a LeRobot v3.0 dataset into memory (checked as [`InMemoryDataset::new`] checks).
pub fn read_lerobot(root: &Path, options: &LeRobotOptions) -> Result<InMemoryDataset> {
    let ds = LeRobotDataset::open(root, options)?;
    let episodes = (0..ds.num_episodes()).map(|e| ds.episode(e).map(|ep| (*ep).clone())).collect::<Result<Vec<_>>>()?;
    InMemoryDataset::new(ds.features.clone(), ds.fps, episodes).map_err(|e| invalid(format!("{}: {e}", root.display())))
}

/// Whether `path` looks like a LeRobot dataset directory (it has `meta/info.json`).
pub fn is_lerobot_dir(path: &Path) -> bool {
    path.join(INFO).is_file()
}

// ---------------------------------------------------------------------------------------------------
// Writing

/// One column of a row group, in the types LeRobot's files use.
enum Column {
    /// Fixed-length `list<float>` (state, action).
    F32List(Vec<f32>, usize),
    F32(Vec<f32>),
    I64(Vec<i64>),
    /// png files in `{bytes, path}` structs, as Hugging Face `datasets.Image()` stores them.
    Image(Vec<Vec<u8>>),
    Str(Vec<String>),
    StrList(Vec<Vec<String>>),
}

fn leaf(name: &str, physical: Physical, logical: Option<LogicalType>) -> Arc<Type> {
    Arc::new(Type::primitive_type_builder(name, physical).with_repetition(Repetition::OPTIONAL).with_logical_type(logical).build().expect("valid leaf"))
}

/// The three-level LIST layout pyarrow writes: `optional group name (LIST) { repeated group list { element } }`.
fn list(name: &str, element: Arc<Type>) -> Arc<Type> {
    let items = Type::group_type_builder("list").with_repetition(Repetition::REPEATED).with_fields(vec![element]).build().expect("valid list");
    Arc::new(Type::group_type_builder(name).with_repetition(Repetition::OPTIONAL).with_logical_type(Some(LogicalType::List)).with_fields(vec![Arc::new(items)]).build().expect("valid list"))
}

impl Column {
    fn schema(&self, name: &str) -> Arc<Type> {
        match self {
            Column::F32List(..) => list(name, leaf("element", Physical::FLOAT, None)),
            Column::F32(_) => leaf(name, Physical::FLOAT, None),
            Column::I64(_) => leaf(name, Physical::INT64, None),
            Column::Image(_) => Arc::new(
                Type::group_type_builder(name)
                    .with_repetition(Repetition::OPTIONAL)
                    .with_fields(vec![leaf("bytes", Physical::BYTE_ARRAY, None), leaf("path", Physical::BYTE_ARRAY, Some(LogicalType::String))])
                    .build()
                    .expect("valid struct"),
            ),
            Column::Str(_) => leaf(name, Physical::BYTE_ARRAY, Some(LogicalType::String)),
            Column::StrList(_) => list(name, leaf("element", Physical::BYTE_ARRAY, Some(LogicalType::String))),
        }
    }
}

fn parquet_err(path: &Path) -> impl Fn(parquet::errors::ParquetError) -> Error + '_ {
    move |e| invalid(format!("{}: cannot write parquet: {e}", path.display()))
}

/// Writes a parquet file, one row group per item of `groups` (all with the columns of `names`).
fn write_parquet(path: &Path, names: &[String], groups: impl Iterator<Item = Result<Vec<Column>>>, metadata: Vec<KeyValue>) -> Result<()> {
    let err = parquet_err(path);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| invalid(format!("{}: {e}", parent.display())))?;
    }
    let file = File::create(path).map_err(|e| invalid(format!("{}: cannot create: {e}", path.display())))?;
    let props = Arc::new(WriterProperties::builder().set_compression(Compression::SNAPPY).set_key_value_metadata(Some(metadata)).build());
    let mut writer: Option<SerializedFileWriter<File>> = None;
    let mut file = Some(file);
    for columns in groups {
        let columns = columns?;
        if writer.is_none() {
            let fields = names.iter().zip(&columns).map(|(n, c)| c.schema(n)).collect();
            let schema = Type::group_type_builder("schema").with_fields(fields).build().map_err(&err)?;
            writer = Some(SerializedFileWriter::new(file.take().expect("file taken once"), Arc::new(schema), props.clone()).map_err(&err)?);
        }
        let mut group = writer.as_mut().expect("writer").next_row_group().map_err(&err)?;
        for column in &columns {
            // Definition levels: 1 = value present in a flat optional column; 3 = element present in a LIST
            // (list, repeated group, element all defined); 2 = struct field present. Repetition level 0 starts a row.
            match column {
                Column::F32List(values, n) => {
                    let rows = values.len() / n;
                    let rep: Vec<i16> = (0..rows).flat_map(|_| (0..*n).map(|k| (k > 0) as i16)).collect();
                    write_leaf::<FloatType>(&mut group, values, &vec![3; values.len()], Some(&rep), &err)?;
                }
                Column::F32(values) => write_leaf::<FloatType>(&mut group, values, &vec![1; values.len()], None, &err)?,
                Column::I64(values) => write_leaf::<Int64Type>(&mut group, values, &vec![1; values.len()], None, &err)?,
                Column::Image(pngs) => {
                    let bytes: Vec<ByteArray> = pngs.iter().map(|p| ByteArray::from(p.clone())).collect();
                    write_leaf::<ByteArrayType>(&mut group, &bytes, &vec![2; bytes.len()], None, &err)?;
                    // path: null in every row (the struct is present, the field is not).
                    write_leaf::<ByteArrayType>(&mut group, &[], &vec![1; bytes.len()], None, &err)?;
                }
                Column::Str(values) => {
                    let bytes: Vec<ByteArray> = values.iter().map(|s| ByteArray::from(s.as_str())).collect();
                    write_leaf::<ByteArrayType>(&mut group, &bytes, &vec![1; bytes.len()], None, &err)?;
                }
                Column::StrList(rows) => {
                    let (mut bytes, mut def, mut rep) = (Vec::new(), Vec::new(), Vec::new());
                    for row in rows {
                        if row.is_empty() {
                            // An empty (non-null) list: defined to the list level only.
                            def.push(1);
                            rep.push(0);
                        }
                        for (k, s) in row.iter().enumerate() {
                            bytes.push(ByteArray::from(s.as_str()));
                            def.push(3);
                            rep.push((k > 0) as i16);
                        }
                    }
                    write_leaf::<ByteArrayType>(&mut group, &bytes, &def, Some(&rep), &err)?;
                }
            }
        }
        group.close().map_err(&err)?;
    }
    writer.ok_or_else(|| invalid(format!("{}: nothing to write", path.display())))?.close().map_err(&err)?;
    Ok(())
}

fn write_leaf<T: parquet::data_type::DataType>(
    group: &mut parquet::file::writer::SerializedRowGroupWriter<'_, File>,
    values: &[T::T],
    def: &[i16],
    rep: Option<&[i16]>,
    err: &impl Fn(parquet::errors::ParquetError) -> Error,
) -> Result<()> {
    let mut column = group.next_column().map_err(err)?.ok_or_else(|| invalid("parquet schema has fewer columns than written"))?;
    column.typed::<T>().write_batch(values, Some(def), rep).map_err(err)?;
    column.close().map_err(err)
}

/// LeRobot's entry for a maq feature: images height × width × channels, vectors 1-D float32.
fn info_feature(f: &Feature) -> Result<InfoFeature> {
    if lerobot_kind(&f.name, if f.kind == FeatureKind::Visual { "image" } else { "float32" }) != Some(f.kind) {
        let hint = match f.kind {
            FeatureKind::Action => "action",
            FeatureKind::State => "observation.state",
            FeatureKind::Env => "observation.environment_state",
            _ => "observation.images.<camera>",
        };
        return Err(invalid(format!("feature '{}' ({:?}) would not read back as {:?}: LeRobot names it '{hint}'", f.name, f.kind, f.kind)));
    }
    if f.shape.contains(&0) {
        return Err(invalid(format!("feature '{}' has shape {:?}: LeRobot features hold at least one value", f.name, f.shape)));
    }
    match f.kind {
        FeatureKind::Visual if f.shape.len() == 3 && f.shape[0] == 3 => Ok(InfoFeature {
            dtype: "image".into(),
            shape: vec![f.shape[1], f.shape[2], 3],
            names: Some(serde_json::json!(["height", "width", "channels"])),
        }),
        FeatureKind::Visual => Err(invalid(format!("camera '{}' has shape {:?}; LeRobot images are RGB (3, H, W)", f.name, f.shape))),
        _ if f.shape.len() == 1 => Ok(InfoFeature { dtype: "float32".into(), shape: f.shape.clone(), names: None }),
        _ => Err(invalid(format!("feature '{}' has shape {:?}; LeRobot vectors are 1-D", f.name, f.shape))),
    }
}

fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value).expect("json serializes");
    std::fs::write(path, text).map_err(|e| invalid(format!("{}: cannot write: {e}", path.display())))
}

/// Writes `dataset` as a LeRobot v3.0 dataset directory at `dir` (which must not exist): cameras as dtype
/// image (png in parquet), one data file with a row group per episode, `meta/stats.json` from
/// [`compute_stats`]. The directory is built beside `dir` and renamed into place, so a failure leaves nothing.
/// Language features are not written: the episode's task carries the instruction.
pub fn write_lerobot(dir: &Path, dataset: &dyn EpisodeDataset) -> Result<()> {
    if dir.exists() {
        return Err(invalid(format!("{}: already exists; remove it or choose another output", dir.display())));
    }
    let name = dir.file_name().ok_or_else(|| invalid(format!("{}: not a directory name", dir.display())))?;
    let tmp = dir.with_file_name(format!(".{}.tmp-{}", name.to_string_lossy(), std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let result = write_into(&tmp, dataset).and_then(|()| std::fs::rename(&tmp, dir).map_err(|e| invalid(format!("{}: cannot move into place: {e}", dir.display()))));
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

fn write_into(root: &Path, dataset: &dyn EpisodeDataset) -> Result<()> {
    std::fs::create_dir_all(root.join("meta")).map_err(|e| invalid(format!("{}: {e}", root.display())))?;
    let features: Vec<&Feature> = dataset.features().iter().filter(|f| f.kind != FeatureKind::Language).collect();
    let mut info_features = IndexMap::new();
    for f in &features {
        info_features.insert(f.name.clone(), info_feature(f)?);
    }
    let frame_column = |dtype: &str| InfoFeature { dtype: dtype.into(), shape: vec![1], names: None };
    info_features.insert("timestamp".into(), frame_column("float32"));
    for c in &FRAME_COLUMNS[1..] {
        info_features.insert(c.to_string(), frame_column("int64"));
    }

    // Tasks in order of first appearance; an episode without one gets the empty task.
    let mut tasks: IndexMap<String, i64> = IndexMap::new();
    let mut lengths = Vec::new();
    for e in 0..dataset.num_episodes() {
        let ep = dataset.episode(e)?;
        let next = tasks.len() as i64;
        tasks.entry(ep.task.clone().unwrap_or_default()).or_insert(next);
        lengths.push(ep.frames);
    }
    if lengths.is_empty() {
        return Err(invalid("the dataset has no episodes"));
    }
    let fps = dataset.fps();

    // Data: one file, a row group per episode.
    let mut names: Vec<String> = features.iter().map(|f| f.name.clone()).collect();
    names.extend(FRAME_COLUMNS.iter().map(|c| c.to_string()));
    let data_path = root.join(fill_template(DATA_PATH, &[("chunk_index", 0), ("file_index", 0)], &[])?);
    let mut first_index = 0i64;
    let groups = (0..dataset.num_episodes()).map(|e| -> Result<Vec<Column>> {
        let ep = dataset.episode(e)?;
        let n = ep.frames;
        let mut columns = Vec::new();
        for f in &features {
            let values = &ep.values.iter().find(|(name, _)| *name == f.name).ok_or_else(|| invalid(format!("episode {e} lacks feature '{}'", f.name)))?.1;
            columns.push(if f.kind == FeatureKind::Visual {
                Column::Image((0..n).map(|k| frame_png(values, k, &f.shape)).collect::<Result<_>>()?)
            } else {
                let v: Vec<f32> = match values {
                    FrameValues::F32(v) => v.clone(),
                    FrameValues::U8(v) => v.iter().map(|x| *x as f32).collect(),
                };
                // LeRobot stores shape-[1] features as plain numbers (datasets.Value), longer ones as lists.
                if f.shape == [1] { Column::F32(v) } else { Column::F32List(v, f.shape[0]) }
            });
        }
        let task = tasks[&ep.task.clone().unwrap_or_default()];
        columns.push(Column::F32((0..n).map(|k| (k as f64 / fps) as f32).collect()));
        columns.push(Column::I64((0..n as i64).collect()));
        columns.push(Column::I64(vec![e as i64; n]));
        columns.push(Column::I64((first_index..first_index + n as i64).collect()));
        columns.push(Column::I64(vec![task; n]));
        first_index += n as i64;
        Ok(columns)
    });
    write_parquet(&data_path, &names, groups, vec![])?;

    // Episodes.
    let mut from = 0i64;
    let (mut index, mut ep_tasks, mut length, mut from_index, mut to_index) = (vec![], vec![], vec![], vec![], vec![]);
    for (e, n) in lengths.iter().enumerate() {
        let ep = dataset.episode(e)?;
        index.push(e as i64);
        ep_tasks.push(vec![ep.task.clone().unwrap_or_default()]);
        length.push(*n as i64);
        from_index.push(from);
        from += *n as i64;
        to_index.push(from);
    }
    let count = lengths.len();
    let episode_names: Vec<String> = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index", "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index"]
        .map(String::from)
        .to_vec();
    let columns = vec![
        Column::I64(index),
        Column::StrList(ep_tasks),
        Column::I64(length),
        Column::I64(vec![0; count]),
        Column::I64(vec![0; count]),
        Column::I64(from_index),
        Column::I64(to_index),
        Column::I64(vec![0; count]),
        Column::I64(vec![0; count]),
    ];
    write_parquet(&root.join("meta/episodes/chunk-000/file-000.parquet"), &episode_names, std::iter::once(Ok(columns)), vec![])?;

    // Tasks: pandas reads the task strings back as the frame's index through the `pandas` metadata.
    let pandas = serde_json::json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "attributes": {}, "creator": {"library": "maq", "version": env!("CARGO_PKG_VERSION")}, "pandas_version": "2.2.3"
    });
    let task_columns = vec![Column::I64(tasks.values().copied().collect()), Column::Str(tasks.keys().cloned().collect())];
    write_parquet(
        &root.join(TASKS),
        &["task_index".to_string(), "__index_level_0__".to_string()],
        std::iter::once(Ok(task_columns)),
        vec![KeyValue::new("pandas".to_string(), pandas.to_string())],
    )?;

    // Statistics: per-channel image statistics are (C, 1, 1), nested as LeRobot writes them.
    let stats = compute_stats(dataset)?;
    let mut stats_json = serde_json::Map::new();
    let total: usize = lengths.iter().sum();
    for f in &features {
        let s = &stats[&f.name];
        let shaped = |v: &[f32]| -> serde_json::Value {
            if f.kind == FeatureKind::Visual {
                serde_json::json!(v.iter().map(|x| vec![vec![*x]]).collect::<Vec<_>>())
            } else {
                serde_json::json!(v)
            }
        };
        stats_json.insert(
            f.name.clone(),
            serde_json::json!({"mean": shaped(&s.mean), "std": shaped(&s.std), "min": shaped(&s.min), "max": shaped(&s.max),
                "q01": shaped(&s.q01), "q99": shaped(&s.q99), "count": [total]}),
        );
    }
    write_json(&root.join("meta/stats.json"), &serde_json::Value::Object(stats_json))?;

    // LeRobot's fps is an integer where it can be.
    let fps_json = if fps.fract() == 0.0 { serde_json::json!(fps as i64) } else { serde_json::json!(fps) };
    // Serialized from a struct rather than a json! value, whose map would sort the features by name: their
    // order is the dataset's feature order.
    #[derive(Serialize)]
    struct InfoOut<'a> {
        codebase_version: &'a str,
        robot_type: Option<String>,
        total_episodes: usize,
        total_frames: usize,
        total_tasks: usize,
        chunks_size: usize,
        data_files_size_in_mb: usize,
        video_files_size_in_mb: usize,
        fps: serde_json::Value,
        splits: serde_json::Value,
        data_path: &'a str,
        video_path: Option<String>,
        features: IndexMap<String, InfoFeature>,
    }
    let info = InfoOut {
        codebase_version: "v3.0",
        robot_type: None,
        total_episodes: count,
        total_frames: total,
        total_tasks: tasks.len(),
        chunks_size: 1000,
        data_files_size_in_mb: 100,
        video_files_size_in_mb: 200,
        fps: fps_json,
        splits: serde_json::json!({"train": format!("0:{count}")}),
        data_path: DATA_PATH,
        video_path: None,
        features: info_features,
    };
    let text = serde_json::to_string_pretty(&info).expect("json serializes");
    std::fs::write(root.join(INFO), text).map_err(|e| invalid(format!("{}: cannot write: {e}", root.join(INFO).display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_templates_fill_as_python_formats_them() {
        let path = fill_template("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4", &[("chunk_index", 2), ("file_index", 17)], &[("video_key", "observation.images.top")]);
        assert_eq!(path.unwrap(), "videos/observation.images.top/chunk-002/file-017.mp4");
        assert_eq!(fill_template("data/{episode_index}.parquet", &[("episode_index", 1234)], &[]).unwrap(), "data/1234.parquet");
        let err = fill_template("data/{episode_chunk:03d}/x.parquet", &[("chunk_index", 0)], &[]).unwrap_err();
        assert!(err.to_string().contains("unknown field '{episode_chunk:03d}'"), "{err}");
        assert!(fill_template("data/{chunk_index", &[("chunk_index", 0)], &[]).is_err());
    }

    #[test]
    fn image_shapes_follow_the_axis_names() {
        let f = |shape: Vec<usize>, names: serde_json::Value| InfoFeature { dtype: "video".into(), shape, names: Some(names) };
        assert_eq!(chw_shape("cam", &f(vec![480, 640, 3], serde_json::json!(["height", "width", "channels"]))).unwrap(), [3, 480, 640]);
        assert_eq!(chw_shape("cam", &f(vec![3, 480, 640], serde_json::json!(["channels", "height", "width"]))).unwrap(), [3, 480, 640]);
        assert_eq!(chw_shape("cam", &f(vec![480, 640, 3], serde_json::Value::Null)).unwrap(), [3, 480, 640]);
        assert!(chw_shape("cam", &f(vec![480, 640], serde_json::Value::Null)).is_err());
    }
}
