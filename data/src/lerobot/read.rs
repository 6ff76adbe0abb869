//! Reading a LeRobot v3.0 dataset in place: its metadata when opened, an episode's frames (parquet rows,
//! images, videos) when asked for.

use std::collections::{HashMap, VecDeque};
use std::fs::File;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use maq::{Feature, FeatureKind};
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::file::statistics::Statistics;
use parquet::record::{Field, Row};
use parquet::schema::types::Type;

use super::{fill_template, invalid, lerobot_kind, Info, InfoFeature, FRAME_COLUMNS, INFO, STATS, TASKS};
use crate::{
    feature_at, frames_error, no_episode, Episode, EpisodeDataset, FrameValues, InMemoryDataset, Result, SampleRead, SampleValues,
};

/// What a LeRobot dataset is read for.
#[derive(Debug, Clone, Default)]
pub struct LeRobotOptions {
    /// The features to read, by name (e.g. to leave out video cameras); `None` reads every feature maq maps.
    pub features: Option<Vec<String>>,
    /// The most memory read episodes are kept in (bytes; the last one read is kept even when larger); `None`
    /// keeps 1 GiB.
    pub cache_bytes: Option<usize>,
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

/// A LeRobot v3.0 dataset directory, read on demand, so datasets larger than memory can be trained on: an
/// episode's rows are read when it is first asked for (recent ones are kept, 1 GiB by default) and a camera
/// frame is decoded when it is taken, so a training batch decodes its samples' frames, not their episodes.
pub struct LeRobotDataset {
    root: PathBuf,
    features: Vec<Feature>,
    storage: Vec<Storage>,
    fps: f64,
    /// Task strings by `task_index`.
    tasks: HashMap<i64, String>,
    episodes: Vec<EpisodeMeta>,
    /// Per feature, the range of its values `meta/stats.json` records (vectors it has min and max for).
    recorded: Vec<Option<RecordedRange>>,
    /// The cache's budget in bytes ([`LeRobotOptions::cache_bytes`]).
    cache_bytes: usize,
    /// Whether every episode's rows with its video frames decoded fit in the cache together: then an
    /// episode's videos are decoded whole when it is read, once for the run; otherwise frame by frame as
    /// they are taken ([`EpisodeDataset::read_samples`]: one ffmpeg process for a read's frames).
    decode_whole_videos: bool,
    /// Recently read episodes, the most recent last.
    cache: Mutex<VecDeque<(usize, Arc<Rows>)>>,
}

/// The per-dimension range of a vector feature's values that the dataset's `meta/stats.json` records. No
/// LeRobot data file carries a checksum of its values, so a damaged value that still decodes (a flipped bit
/// in a float) would be read as it is; one outside this range is caught.
#[derive(Debug, Clone)]
struct RecordedRange {
    min: Vec<f64>,
    max: Vec<f64>,
}

impl RecordedRange {
    /// The range `stats.json` records for `feature` of `len` values: `None` when it has no min and max of
    /// that length (LeRobot writes them for every feature; other writers may not).
    fn of(stats: &serde_json::Value, feature: &str, len: usize) -> Option<Self> {
        let values = |key: &str| -> Option<Vec<f64>> {
            let mut out = Vec::new();
            flatten_numbers(stats.get(feature)?.get(key)?, &mut out)?;
            (out.len() == len).then_some(out)
        };
        Some(Self { min: values("min")?, max: values("max")? })
    }

    /// The first of `values` (frames × `len`, as an episode's column holds them) outside the range: its
    /// frame, dimension and value. The slack covers f32 rounding of integer columns.
    fn first_outside(&self, values: &[f32]) -> Option<(usize, usize, f32)> {
        let len = self.min.len();
        values.iter().enumerate().find_map(|(i, &v)| {
            let (lo, hi) = (self.min[i % len], self.max[i % len]);
            let slack = 1e-6 * lo.abs().max(hi.abs()).max(1.0);
            let inside = f64::from(v) >= lo - slack && f64::from(v) <= hi + slack;
            (!inside).then_some((i / len, i % len, v))
        })
    }
}

/// Appends the numbers of a (nested) JSON array to `out`; `None` if anything else is in it.
fn flatten_numbers(v: &serde_json::Value, out: &mut Vec<f64>) -> Option<()> {
    match v {
        serde_json::Value::Number(n) => out.push(n.as_f64()?),
        serde_json::Value::Array(items) => items.iter().try_for_each(|item| flatten_numbers(item, out))?,
        _ => return None,
    }
    Some(())
}

/// How much memory read episodes (vectors, encoded images, small datasets' decoded videos) are kept in by
/// default: as many recent episodes as fit, at least the last one read.
const CACHE_BYTES: usize = 1 << 30;

/// An episode as its data file holds it: the vectors decoded, the images still encoded; videos stay in
/// their files unless the dataset's are small enough to keep decoded.
struct Rows {
    frames: usize,
    task: Option<String>,
    /// Per feature, in feature order.
    columns: Vec<RowColumn>,
}

enum RowColumn {
    /// `frames × prod(shape)` values.
    Vector(Vec<f32>),
    /// Each frame's png/jpeg.
    Image(Vec<Vec<u8>>),
    /// A video's frames, decoded (CHW u8, one after another).
    DecodedVideo(Vec<u8>),
    /// A video left in its file.
    Video,
}

impl Rows {
    fn bytes(&self) -> usize {
        let column = |c: &RowColumn| match c {
            RowColumn::Vector(v) => 4 * v.len(),
            RowColumn::Image(frames) => frames.iter().map(|f| f.len()).sum(),
            RowColumn::DecodedVideo(v) => v.len(),
            RowColumn::Video => 0,
        };
        self.columns.iter().map(column).sum()
    }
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

/// The encoded image (png/jpeg) of an image struct `{bytes, path}`; `path` alone (no bytes) names a file
/// relative to the dataset root.
fn image_bytes(root: &Path, f: &Field, at: &dyn Fn() -> String) -> Result<Vec<u8>> {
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
    match (bytes, path) {
        (Some(b), _) => Ok(b),
        (None, Some(p)) => std::fs::read(root.join(&p)).map_err(|e| invalid(format!("{}: cannot read image file {p}: {e}", at()))),
        (None, None) => Err(invalid(format!("{}: image has neither bytes nor a path", at()))),
    }
}

/// Decodes an encoded image into CHW u8 of the feature's shape.
fn decode_image(data: &[u8], shape: &[usize], at: &dyn Fn() -> String) -> Result<Vec<u8>> {
    let img = image::load_from_memory(data).map_err(|e| invalid(format!("{}: cannot decode the image: {e}", at())))?.to_rgb8();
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
        let text =
            std::fs::read_to_string(root.join(INFO)).map_err(|e| invalid(format!("{}: cannot read: {e}", root.join(INFO).display())))?;
        let info: Info =
            serde_json::from_str(&text).map_err(|e| invalid(format!("{}: not a LeRobot info.json: {e}", root.join(INFO).display())))?;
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
                return Err(invalid(format!(
                    "{}: no feature '{missing}' (features: {:?})",
                    root.join(INFO).display(),
                    info.features.keys().collect::<Vec<_>>()
                )));
            }
        }
        let mut features = Vec::new();
        let mut storage = Vec::new();
        for (name, f) in &info.features {
            if !matches!(
                f.dtype.as_str(),
                "float32" | "float64" | "int64" | "int32" | "int16" | "int8" | "uint8" | "bool" | "string" | "image" | "video"
            ) {
                return Err(invalid(format!("{INFO}: feature '{name}' has unknown dtype '{}'", f.dtype)));
            }
            if FRAME_COLUMNS.contains(&name.as_str()) || options.features.as_ref().is_some_and(|w| !w.contains(name)) {
                continue;
            }
            let Some(kind) = lerobot_kind(name, &f.dtype) else { continue };
            let (shape, store) = match f.dtype.as_str() {
                "image" | "video" => {
                    let shape = chw_shape(name, f)?;
                    if shape[0] != 3 {
                        return Err(invalid(format!(
                            "{INFO}: camera '{name}' has {} channels (shape {:?}); maq reads RGB cameras",
                            shape[0], f.shape
                        )));
                    }
                    (shape, if f.dtype == "image" { Storage::Image } else { Storage::Video })
                }
                "string" => return Err(invalid(format!("{INFO}: feature '{name}' is a string; maq reads numbers and images"))),
                _ if kind == FeatureKind::Visual => {
                    return Err(invalid(format!("{INFO}: camera '{name}' has dtype {}, expected image or video", f.dtype)))
                }
                _ => (f.shape.clone(), Storage::Vector),
            };
            if matches!(store, Storage::Video) && !cfg!(feature = "video") {
                return Err(invalid(format!(
                    "{}: feature '{name}' is stored as video; build maq with `--features video` (decodes with the ffmpeg command), or leave it out: `maq data convert --feature NAME` copies the named features only",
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
        let video_keys: Vec<String> =
            features.iter().zip(&storage).filter(|(_, s)| matches!(s, Storage::Video)).map(|(f, _)| f.name.clone()).collect();
        let episodes = read_episodes(root, &info, &video_keys)?;
        let recorded = recorded_ranges(root, &features, &storage)?;
        // Every episode's rows with its videos decoded (bytes a frame: u8 video pixels, f32 vectors); encoded
        // images have no size known before reading, so with them videos are read frame by frame.
        let frame_bytes = |f: &Feature, s: &Storage| match s {
            Storage::Video => f.shape.iter().product::<usize>(),
            Storage::Vector => 4 * f.shape.iter().product::<usize>(),
            Storage::Image => usize::MAX,
        };
        let per_frame = features.iter().zip(&storage).fold(0usize, |n, (f, s)| n.saturating_add(frame_bytes(f, s)));
        let all_frames = episodes.iter().fold(0usize, |n, m| n.saturating_add(m.length));
        let cache_bytes = options.cache_bytes.unwrap_or(CACHE_BYTES);
        Ok(Self {
            root: root.to_path_buf(),
            features,
            storage,
            fps: info.fps,
            tasks,
            episodes,
            recorded,
            cache_bytes,
            decode_whole_videos: all_frames.saturating_mul(per_frame) <= cache_bytes,
            cache: Mutex::new(VecDeque::new()),
        })
    }

    /// Reads the rows of episode `e` from its data file.
    fn load_rows(&self, e: usize) -> Result<Rows> {
        let meta = &self.episodes[e];
        let path = &meta.data_file;
        let reader = open_parquet(path)?;
        let mut names: Vec<&str> = vec!["episode_index", "frame_index", "task_index"];
        let stored: Vec<usize> = (0..self.features.len()).filter(|i| !matches!(self.storage[*i], Storage::Video)).collect();
        names.extend(stored.iter().map(|i| self.features[*i].name.as_str()));
        let schema = projection(path, &reader, &names)?;
        let ep_col = reader.metadata().file_metadata().schema_descr().columns().iter().position(|c| c.path().string() == "episode_index");
        let mut values: Vec<Vec<f32>> = vec![Vec::new(); self.features.len()];
        let mut images: Vec<Vec<Vec<u8>>> = vec![Vec::new(); self.features.len()];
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
                    return Err(invalid(format!(
                        "{}: frame_index is {}, expected {frames} (frames out of order or missing)",
                        at("frame_index"),
                        row[1]
                    )));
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
                            let n = push_vector(field, &mut values[i])
                                .ok_or_else(|| invalid(format!("{}: not numbers: {field}", at(&f.name))))?;
                            if n != want {
                                return Err(invalid(format!("{}: {n} values, info.json shape {:?} says {want}", at(&f.name), f.shape)));
                            }
                        }
                        Storage::Image => images[i].push(image_bytes(&self.root, field, &|| at(&f.name))?),
                        Storage::Video => unreachable!("video features are not among the parquet columns"),
                    }
                }
                frames += 1;
            }
        }
        if frames != meta.length {
            return Err(invalid(format!("{}: episode {e} has {frames} frames, meta/episodes says {}", path.display(), meta.length)));
        }
        for (i, range) in self.recorded.iter().enumerate() {
            let Some((frame, dim, value)) = range.as_ref().and_then(|r| r.first_outside(&values[i])) else { continue };
            let r = range.as_ref().expect("a value outside a range has one");
            return Err(invalid(format!(
                "{}: episode {e}, frame {frame}, column '{}' [{dim}] is {value}, outside the range [{}, {}] {} records for it \
                 (a damaged data file, or a stats.json written for other data)",
                path.display(),
                self.features[i].name,
                r.min[dim],
                r.max[dim],
                self.root.join(STATS).display()
            )));
        }
        let columns = (0..self.features.len())
            .map(|i| {
                Ok(match self.storage[i] {
                    Storage::Vector => RowColumn::Vector(std::mem::take(&mut values[i])),
                    Storage::Image => RowColumn::Image(std::mem::take(&mut images[i])),
                    Storage::Video if self.decode_whole_videos => RowColumn::DecodedVideo(self.load_video(e, i, 0..frames)?),
                    Storage::Video => RowColumn::Video,
                })
            })
            .collect::<Result<_>>()?;
        let task_index = task_index.expect("an episode with frames has a first frame");
        let task = self
            .tasks
            .get(&task_index)
            .ok_or_else(|| invalid(format!("{}: episode {e}: task_index {task_index} is not in {TASKS}", path.display())))?;
        // maq writes episodes without a task under the empty task string.
        let task = (!task.is_empty()).then(|| task.clone());
        Ok(Rows { frames, task, columns })
    }

    /// Episode `e`'s rows, from the cache or read (and cached).
    fn rows(&self, e: usize) -> Result<Arc<Rows>> {
        if e >= self.episodes.len() {
            return Err(no_episode(e, self.episodes.len()));
        }
        let mut cache = self.cache.lock().expect("cache lock");
        if let Some(at) = cache.iter().position(|(i, _)| *i == e) {
            let hit = cache.remove(at).expect("found");
            cache.push_back(hit.clone());
            return Ok(hit.1);
        }
        drop(cache);
        // Read outside the lock: the sampler's worker and the trainer may ask at once.
        let rows = Arc::new(self.load_rows(e)?);
        let mut cache = self.cache.lock().expect("cache lock");
        if let Some((_, other)) = cache.iter().find(|(i, _)| *i == e) {
            // Another thread read it meanwhile: one copy is kept.
            return Ok(other.clone());
        }
        cache.push_back((e, rows.clone()));
        while cache.len() > 1 && cache.iter().map(|(_, r)| r.bytes()).sum::<usize>() > self.cache_bytes {
            cache.pop_front();
        }
        Ok(rows)
    }

    /// Frames `frames` of feature `i` of episode `e`, decoded.
    fn frames_of(&self, e: usize, i: usize, rows: &Rows, frames: Range<usize>) -> Result<FrameValues> {
        let f = &self.features[i];
        if frames.start > frames.end || frames.end > rows.frames {
            return Err(frames_error(e, f, &frames, rows.frames));
        }
        let per_frame: usize = f.shape.iter().product();
        Ok(match &rows.columns[i] {
            RowColumn::Vector(v) => FrameValues::F32(v[frames.start * per_frame..frames.end * per_frame].to_vec()),
            RowColumn::Image(encoded) => {
                let mut out = Vec::with_capacity(frames.len() * per_frame);
                for k in frames {
                    let at = || format!("{}: episode {e}, frame {k}, column '{}'", self.episodes[e].data_file.display(), f.name);
                    out.extend(decode_image(&encoded[k], &f.shape, &at)?);
                }
                FrameValues::U8(out)
            }
            RowColumn::DecodedVideo(v) => FrameValues::U8(v[frames.start * per_frame..frames.end * per_frame].to_vec()),
            RowColumn::Video => FrameValues::U8(self.load_video(e, i, frames)?),
        })
    }

    /// Frames `frames` of episode `e`'s video feature `i`.
    fn load_video(&self, e: usize, i: usize, frames: Range<usize>) -> Result<Vec<u8>> {
        let mut decoded = self.load_videos(&[(e, i, frames)])?;
        Ok(decoded.pop().expect("one clip"))
    }

    /// The frames of each clip (episode, video feature, frames), all of one frame size, decoded by one ffmpeg
    /// process.
    #[cfg(feature = "video")]
    fn load_videos(&self, clips: &[(usize, usize, Range<usize>)]) -> Result<Vec<Vec<u8>>> {
        let Some(&(_, first, _)) = clips.first() else { return Ok(Vec::new()) };
        let clips: Vec<crate::video::Clip> = clips
            .iter()
            .map(|(e, i, frames)| {
                let camera = &self.features[*i].name;
                let (path, from) = &self.episodes[*e].videos[camera];
                crate::video::Clip { episode: *e, camera, path, from: from + frames.start as f64 / self.fps, frames: frames.len() }
            })
            .collect();
        let shape = &self.features[first].shape;
        crate::video::decode(&clips, self.fps, shape[1], shape[2]).map_err(invalid)
    }

    #[cfg(not(feature = "video"))]
    fn load_videos(&self, clips: &[(usize, usize, Range<usize>)]) -> Result<Vec<Vec<u8>>> {
        // `open` refuses video features without the feature; kept as an error rather than a panic.
        let name = clips.first().map_or("", |&(_, i, _)| self.features[i].name.as_str());
        Err(invalid(format!("feature '{name}' is a video: build with `--features video`")))
    }
}

/// `task_index` → task. pandas writes the task strings as the frame's index (column `__index_level_0__`,
/// or `task` when the index was named).
/// Per feature, the range `meta/stats.json` records for a vector feature's values (none without the file).
fn recorded_ranges(root: &Path, features: &[Feature], storage: &[Storage]) -> Result<Vec<Option<RecordedRange>>> {
    let path = root.join(STATS);
    if !path.is_file() {
        return Ok(vec![None; features.len()]);
    }
    let text = std::fs::read_to_string(&path).map_err(|e| invalid(format!("{}: cannot read: {e}", path.display())))?;
    let stats: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| invalid(format!("{}: not a LeRobot stats.json: {e}", path.display())))?;
    Ok(features
        .iter()
        .zip(storage)
        .map(|(f, s)| matches!(s, Storage::Vector).then(|| RecordedRange::of(&stats, &f.name, f.shape.iter().product())).flatten())
        .collect())
}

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
            let int = |c: usize| {
                as_i64(&row[c])
                    .ok_or_else(|| invalid(format!("{}: row {r}, column '{}': not an integer: {}", file.display(), names[c], row[c])))
            };
            let (index, length) = (int(0)?, int(1)?);
            if length <= 0 {
                return Err(invalid(format!("{}: episode {index} has length {length}", file.display())));
            }
            let data_file = root.join(fill_template(
                &info.data_path,
                &[("chunk_index", int(2)?), ("file_index", int(3)?), ("episode_index", index)],
                &[],
            )?);
            let mut videos = HashMap::new();
            for (k, key) in video_keys.iter().enumerate() {
                let c = 4 + 3 * k;
                let template =
                    info.video_path.as_deref().ok_or_else(|| invalid(format!("{INFO}: video feature '{key}' but no video_path")))?;
                let path = root.join(fill_template(
                    template,
                    &[("chunk_index", int(c)?), ("file_index", int(c + 1)?), ("episode_index", index)],
                    &[("video_key", key)],
                )?);
                let from = as_f64(&row[c + 2])
                    .ok_or_else(|| invalid(format!("{}: row {r}, column '{}': not a number", file.display(), names[c + 2])))?;
                videos.insert(key.clone(), (path, from));
            }
            found.push((index, file.clone(), EpisodeMeta { length: length as usize, data_file, videos }));
        }
    }
    found.sort_by_key(|(i, _, _)| *i);
    for (expected, (index, file, _)) in found.iter().enumerate() {
        if *index != expected as i64 {
            let what = if *index < expected as i64 { "appears twice" } else { "follows a gap" };
            return Err(invalid(format!(
                "{}: episode index {index} {what}: expected episode {expected} (episodes must be numbered 0..{})",
                file.display(),
                found.len()
            )));
        }
    }
    if let Some(total) = info.total_episodes.filter(|t| *t != found.len()) {
        return Err(invalid(format!(
            "{}: total_episodes is {total}, but {} lists {}: they must agree (a partly copied or edited dataset?)",
            root.join(INFO).display(),
            dir.display(),
            found.len()
        )));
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
        let rows = self.rows(index)?;
        let values = (0..self.features.len())
            .map(|i| Ok((self.features[i].name.clone(), self.frames_of(index, i, &rows, 0..rows.frames)?)))
            .collect::<Result<_>>()?;
        Ok(Arc::new(Episode { frames: rows.frames, task: rows.task.clone(), stages: None, values }))
    }
    fn episode_frames(&self, index: usize) -> Result<usize> {
        // meta/episodes' length, which reading the episode checks its rows against.
        self.episodes.get(index).map(|m| m.length).ok_or_else(|| no_episode(index, self.episodes.len()))
    }
    fn episode_task(&self, index: usize) -> Result<Option<String>> {
        Ok(self.rows(index)?.task.clone())
    }
    fn feature_frames(&self, index: usize, feature: usize, frames: Range<usize>) -> Result<FrameValues> {
        feature_at(&self.features, feature)?;
        let rows = self.rows(index)?;
        self.frames_of(index, feature, &rows, frames)
    }
    fn read_samples(&self, samples: &[SampleRead]) -> Result<Vec<SampleValues>> {
        // A sample's rows once for all its features. The frames of cameras decoded frame by frame are set aside
        // and decoded together: starting an ffmpeg process costs more than decoding a frame.
        let mut read = Vec::with_capacity(samples.len());
        let mut deferred: Vec<(usize, usize)> = Vec::new(); // (sample, feature)
        for (k, s) in samples.iter().enumerate() {
            if s.frames.len() != self.features.len() {
                return Err(invalid(format!("a sample read asks for {} features' frames, not {}", s.frames.len(), self.features.len())));
            }
            let rows = self.rows(s.episode)?;
            let mut values = Vec::with_capacity(s.frames.len());
            for (i, frames) in s.frames.iter().enumerate() {
                if matches!(rows.columns[i], RowColumn::Video) && frames.start <= frames.end && frames.end <= rows.frames {
                    deferred.push((k, i));
                    values.push(FrameValues::U8(Vec::new()));
                } else {
                    values.push(self.frames_of(s.episode, i, &rows, frames.clone())?);
                }
            }
            read.push(SampleValues { values, task: rows.task.clone() });
        }
        // One process for all set-aside frames of a size (cameras of one size share it).
        deferred.sort_by_key(|&(_, i)| self.features[i].shape.clone());
        for group in deferred.chunk_by(|a, b| self.features[a.1].shape == self.features[b.1].shape) {
            let clips: Vec<(usize, usize, Range<usize>)> =
                group.iter().map(|&(k, i)| (samples[k].episode, i, samples[k].frames[i].clone())).collect();
            for (&(k, i), frames) in group.iter().zip(self.load_videos(&clips)?) {
                read[k].values[i] = FrameValues::U8(frames);
            }
        }
        Ok(read)
    }
}

/// Reads every episode of a LeRobot v3.0 dataset into memory (checked as [`InMemoryDataset::new`] checks).
pub fn read_lerobot(root: &Path, options: &LeRobotOptions) -> Result<InMemoryDataset> {
    let ds = LeRobotDataset::open(root, options)?;
    let episodes = (0..ds.num_episodes()).map(|e| ds.episode(e).map(|ep| (*ep).clone())).collect::<Result<Vec<_>>>()?;
    InMemoryDataset::new(ds.features.clone(), ds.fps, episodes).map_err(|e| invalid(format!("{}: {e}", root.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_shapes_follow_the_axis_names() {
        let f = |shape: Vec<usize>, names: serde_json::Value| InfoFeature { dtype: "video".into(), shape, names: Some(names) };
        assert_eq!(chw_shape("cam", &f(vec![480, 640, 3], serde_json::json!(["height", "width", "channels"]))).unwrap(), [3, 480, 640]);
        assert_eq!(chw_shape("cam", &f(vec![3, 480, 640], serde_json::json!(["channels", "height", "width"]))).unwrap(), [3, 480, 640]);
        assert_eq!(chw_shape("cam", &f(vec![480, 640, 3], serde_json::Value::Null)).unwrap(), [3, 480, 640]);
        assert!(chw_shape("cam", &f(vec![480, 640], serde_json::Value::Null)).is_err());
    }
}
