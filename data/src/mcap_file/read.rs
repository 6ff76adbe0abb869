//! Reading MCAP episode files: on demand ([`McapDataset`]) or into memory ([`read_mcap`]).
//!
//! Nothing in a file is trusted before it is checked against what the file holds: record lengths against
//! the file ([`super::records`]), the stored CRCs (chunks, data section, summary; a CRC of 0 means "not
//! computed") against the bytes, and the episode boundaries of the metadata against the messages present —
//! every frame of an episode must have a message of every feature at most [`max_message_age`] old, so
//! metadata cannot stretch an episode past its data by repeating the last message.

use std::collections::{BTreeMap, HashMap};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use maq::{Feature, FeatureKind};

use super::{file_error, records, TopicMap, COMPRESSED_IMAGE, IMAGE, JOINT_STATE};
use crate::cdr::{self, CompressedImage, JointState};
use crate::{feature_at, frames_error, no_episode, Episode, EpisodeDataset, FrameValues, InMemoryDataset, Result};

/// What a reader needs to know about files without `maq.dataset` metadata.
pub struct ReadOptions {
    /// The frame rate to align a foreign recording on. Files `maq` wrote carry their own, with their
    /// episodes counted in frames at it: for them this may only repeat it.
    pub fps: Option<f64>,
    /// The features to read (files `maq` wrote carry their own).
    pub features: Option<Vec<Feature>>,
}

/// The most values one frame of a feature may have (a 3×4096×4096 camera has 50 M).
const MAX_FRAME_VALUES: usize = 1 << 28;

struct Track {
    schema: String,
    encoding: String,
    messages: Vec<(u64, Vec<u8>)>,
}

/// What a file holds: its tracks by topic (messages sorted by log time) and its `maq.dataset` metadata.
struct Contents {
    tracks: HashMap<String, Track>,
    meta: Option<BTreeMap<String, String>>,
}

/// A frame may use a message this old at most (nanoseconds): two frame periods, or a second when that is
/// longer (a topic published slower than the frame rate is held, a topic that stopped is not).
fn max_message_age(period: f64) -> u64 {
    (2.0 * period).max(1e9) as u64
}

/// Reads every record of the file through the `mcap` crate's sans-io reader, with CRCs checked and every
/// parsed record's fields checked against its length first.
fn read_contents(path: &Path, bytes: &[u8]) -> Result<Contents> {
    use mcap::records::Record;
    use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
    let corrupt = |e: String| file_error(path, format!("corrupt MCAP: {e}"));
    let limit = records::prescan(bytes).map_err(corrupt)?;
    let options = LinearReaderOptions::default()
        .with_record_length_limit(limit)
        .with_validate_chunk_crcs(true)
        .with_validate_data_section_crc(true)
        .with_validate_summary_section_crc(true);
    let mut reader = LinearReader::new_with_options(options);
    let (mut schemas, mut channels) = (HashMap::<u16, String>::new(), HashMap::<u16, String>::new());
    let mut contents = Contents { tracks: HashMap::new(), meta: None };
    let mut pos = 0;
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| corrupt(e.to_string()))? {
            LinearReadEvent::ReadRequest(need) => {
                let n = need.min(bytes.len() - pos);
                if n == 0 {
                    return Err(corrupt("the file ends inside a record".into()));
                }
                reader.insert(n).copy_from_slice(&bytes[pos..pos + n]);
                reader.notify_read(n);
                pos += n;
            }
            LinearReadEvent::Record { data, opcode } => {
                records::check_fields(opcode, data).map_err(corrupt)?;
                if !matches!(opcode, 0x03 | 0x04 | 0x05 | 0x0C) {
                    continue; // not parsed: nothing in them is read
                }
                match mcap::parse_record(opcode, data).map_err(|e| corrupt(e.to_string()))? {
                    Record::Schema { header, .. } => {
                        schemas.insert(header.id, header.name);
                    }
                    Record::Channel(c) => {
                        let schema = schemas.get(&c.schema_id).cloned().unwrap_or_default();
                        contents.tracks.entry(c.topic.clone()).or_insert(Track {
                            schema,
                            encoding: c.message_encoding,
                            messages: Vec::new(),
                        });
                        channels.insert(c.id, c.topic);
                    }
                    Record::Message { header, data } => {
                        let track = channels.get(&header.channel_id).and_then(|topic| contents.tracks.get_mut(topic));
                        let track = track.ok_or_else(|| corrupt(format!("message on unknown channel {}", header.channel_id)))?;
                        track.messages.push((header.log_time, data.into_owned()));
                    }
                    Record::Metadata(m) if m.name == "maq.dataset" => contents.meta = Some(m.metadata),
                    _ => {}
                }
            }
        }
    }
    for track in contents.tracks.values_mut() {
        track.messages.sort_by_key(|(t, _)| *t);
    }
    Ok(contents)
}

/// Every feature's shape can be read: cameras `[3, H, W]`, vectors with at least one value, and no frame
/// larger than [`MAX_FRAME_VALUES`].
fn check_features(path: &Path, features: &[Feature]) -> Result<()> {
    for f in features {
        let values = f.shape.iter().try_fold(1usize, |acc, d| acc.checked_mul(*d)).filter(|n| (1..=MAX_FRAME_VALUES).contains(n));
        let camera_ok = f.kind != FeatureKind::Visual || (f.shape.len() == 3 && f.shape[0] == 3);
        if values.is_none() || !camera_ok {
            return Err(file_error(
                path,
                format!("feature '{}' ({:?}) has shape {:?}, which cannot be read from MCAP messages", f.name, f.kind, f.shape),
            ));
        }
    }
    if !features.iter().any(|f| f.kind == FeatureKind::Action) {
        return Err(file_error(path, "no ACTION feature"));
    }
    Ok(())
}

/// The fps and features: the caller's, else the file's `maq.dataset` metadata.
fn layout(path: &Path, options: &ReadOptions, meta: Option<&BTreeMap<String, String>>) -> Result<(f64, Vec<Feature>)> {
    let meta_value = |k: &str| meta.and_then(|m| m.get(k));
    let own_fps = meta_value("fps")
        .map(|f| f.parse::<f64>().map_err(|_| file_error(path, format!("maq.dataset fps '{f}' is not a number"))))
        .transpose()?;
    let fps = match (options.fps, own_fps) {
        // The metadata's episodes are frame counts at the file's own rate: aligned on another one, they
        // would no longer end where the episodes do.
        (Some(f), Some(own)) if f != own && meta_value("episodes").is_some() => {
            return Err(file_error(
                path,
                format!(
                    "recorded by maq at {own} fps, its episodes counted in frames at that rate; an fps of {f} is for foreign recordings"
                ),
            ))
        }
        (Some(f), _) | (None, Some(f)) => f,
        (None, None) => return Err(file_error(path, "no maq.dataset metadata: give the fps to align frames on")),
    };
    if !(fps > 0.0 && fps.is_finite()) {
        return Err(file_error(path, format!("fps must be positive, got {fps}")));
    }
    let features: Vec<Feature> = match (&options.features, meta_value("features")) {
        (Some(f), _) => f.clone(),
        (None, Some(text)) => serde_json::from_str(text).map_err(|e| file_error(path, format!("maq.dataset features: {e}")))?,
        (None, None) => return Err(file_error(path, "no maq.dataset metadata: name the features to read")),
    };
    check_features(path, &features)?;
    Ok((fps, features))
}

/// Every feature's topic is in the file, in CDR, with at least one message.
fn check_topics(path: &Path, contents: &Contents, topics: &TopicMap) -> Result<()> {
    for (name, topic) in &topics.topics {
        let Some(track) = contents.tracks.get(topic) else {
            let mut have: Vec<&String> = contents.tracks.keys().collect();
            have.sort();
            return Err(file_error(path, format!("feature '{name}' needs topic {topic}, which the file lacks (topics: {have:?})")));
        };
        if track.messages.is_empty() {
            return Err(file_error(path, format!("topic {topic} (feature '{name}') has no messages")));
        }
    }
    for topic in topics.topics.values().chain([&topics.task, &topics.stage]) {
        if let Some(track) = contents.tracks.get(topic).filter(|t| t.encoding != "cdr") {
            return Err(file_error(path, format!("topic {topic}: message encoding '{}' is not cdr", track.encoding)));
        }
    }
    Ok(())
}

/// Time of frame `k` of an episode starting at `t0`, `None` past the end of time.
fn frame_time(t0: u64, k: usize, period: f64) -> Option<u64> {
    t0.checked_add((k as f64 * period).round() as u64)
}

/// Episodes `(start time, frames)`: the metadata's (at the file's own fps, [`layout`]), in time order and
/// apart; else one spanning the time every feature topic has spoken.
fn boundaries(path: &Path, contents: &Contents, topics: &TopicMap, period: f64) -> Result<Vec<(u64, usize)>> {
    let Some(text) = contents.meta.as_ref().and_then(|m| m.get("episodes")) else {
        // check_topics made sure every feature track has messages.
        let first = |t: &String| contents.tracks[t].messages.first().map_or(0, |m| m.0);
        let last = |t: &String| contents.tracks[t].messages.last().map_or(0, |m| m.0);
        let start = topics.topics.values().map(first).max().unwrap_or(0);
        let end = topics.topics.values().map(last).min().unwrap_or(0);
        if end < start {
            return Err(file_error(path, "the topics do not overlap in time"));
        }
        return Ok(vec![(start, ((end - start) as f64 / period).floor() as usize + 1)]);
    };
    let episodes: Vec<(u64, usize)> = serde_json::from_str(text).map_err(|e| file_error(path, format!("maq.dataset episodes: {e}")))?;
    let mut earliest = 0u64;
    for (i, &(t0, frames)) in episodes.iter().enumerate() {
        let last = frames.checked_sub(1).and_then(|k| frame_time(t0, k, period));
        match last {
            Some(last) if t0 >= earliest => earliest = last.saturating_add(1),
            _ => {
                return Err(file_error(
                    path,
                    format!("maq.dataset episode {i} ({frames} frames from {t0} ns) is empty, out of order or overlaps the previous one"),
                ))
            }
        }
    }
    Ok(episodes)
}

/// The message each frame of an episode takes from `track`: its latest at or before the frame's time, and
/// at most [`max_message_age`] old.
fn frame_messages(path: &Path, topic: &str, track: &Track, (t0, frames): (u64, usize), period: f64, episode: usize) -> Result<Vec<usize>> {
    let max_age = max_message_age(period);
    let mut cursor = track.messages.partition_point(|(t, _)| *t <= t0).saturating_sub(1);
    // Not sized by `frames`: the metadata's count is what this checks.
    let mut out = Vec::new();
    for k in 0..frames {
        let t =
            frame_time(t0, k, period).ok_or_else(|| file_error(path, format!("episode {episode}: frame {k} lies past the end of time")))?;
        while cursor + 1 < track.messages.len() && track.messages[cursor + 1].0 <= t {
            cursor += 1;
        }
        let at = track.messages[cursor].0;
        if at > t {
            return Err(file_error(path, format!("topic {topic}: no message at or before frame {k} of episode {episode}")));
        }
        if t - at > max_age {
            return Err(file_error(
                path,
                format!(
                    "episode {episode} has {frames} frames, but topic {topic} has no message in the {:.2} s before frame {k} (its latest is {:.3} s older): the episode runs past the recorded data",
                    max_age as f64 / 1e9,
                    (t - at) as f64 / 1e9
                ),
            ));
        }
        out.push(cursor);
    }
    Ok(out)
}

/// Interleaved RGB of a `sensor_msgs/Image` (rgb8) of `h × w`, rows `step` bytes apart.
fn image_rgb(data: &[u8], err: &dyn Fn(String) -> crate::Error, h: usize, w: usize) -> Result<Vec<u8>> {
    let img = cdr::Image::decode(data).map_err(|e| err(e.to_string()))?;
    let step = img.step as usize;
    let needed = step.checked_mul(h.saturating_sub(1)).and_then(|n| n.checked_add(3 * w));
    let fits = needed.is_some_and(|n| n <= img.data.len()) && step >= 3 * w;
    if img.encoding != "rgb8" || img.height as usize != h || img.width as usize != w || !fits {
        return Err(err(format!(
            "Image {}×{} {} (step {}, {} bytes) does not match the feature's 3×{h}×{w} rgb8",
            img.height,
            img.width,
            img.encoding,
            img.step,
            img.data.len()
        )));
    }
    Ok((0..h).flat_map(|y| img.data[y * step..y * step + 3 * w].iter().copied()).collect())
}

/// Interleaved RGB of a `sensor_msgs/CompressedImage`, its size checked from the image header before
/// decoding (a tiny png can claim a huge image).
fn compressed_rgb(data: &[u8], err: &dyn Fn(String) -> crate::Error, f: &Feature, h: usize, w: usize) -> Result<Vec<u8>> {
    let img = CompressedImage::decode(data).map_err(|e| err(e.to_string()))?;
    let reader = image::ImageReader::new(std::io::Cursor::new(&img.data)).with_guessed_format().map_err(|e| err(e.to_string()))?;
    let (width, height) = reader.into_dimensions().map_err(|e| err(format!("cannot read the {} image: {e}", img.format)))?;
    if height as usize != h || width as usize != w {
        return Err(err(format!("image is {height}×{width}, the feature '{}' expects {h}×{w}", f.name)));
    }
    let decoded = image::load_from_memory(&img.data).map_err(|e| err(format!("cannot decode the {} image: {e}", img.format)))?.to_rgb8();
    if decoded.height() as usize != h || decoded.width() as usize != w {
        return Err(err(format!("image decodes to {}×{}, the feature '{}' expects {h}×{w}", decoded.height(), decoded.width(), f.name)));
    }
    Ok(decoded.into_raw())
}

/// Decodes message `data` of `topic` into `out`; `at` names the frame in errors ("episode 2, frame 17").
fn decode_frame(
    path: &Path,
    at: &dyn Fn() -> String,
    f: &Feature,
    topic: &str,
    schema: &str,
    data: &[u8],
    out: &mut FrameValues,
) -> Result<()> {
    let err = |m: String| file_error(path, format!("{}, topic {topic}: {m}", at()));
    let per_frame: usize = f.shape.iter().product();
    match (schema, out) {
        (JOINT_STATE, FrameValues::F32(v)) => {
            let js = JointState::decode(data).map_err(|e| err(e.to_string()))?;
            if js.position.len() != per_frame {
                return Err(err(format!("JointState has {} positions, the feature '{}' has {per_frame}", js.position.len(), f.name)));
            }
            v.extend(js.position.iter().map(|x| *x as f32));
        }
        (COMPRESSED_IMAGE | IMAGE, FrameValues::U8(v)) => {
            // check_features: cameras are [3, h, w].
            let (h, w) = (f.shape[1], f.shape[2]);
            let rgb = if schema == IMAGE { image_rgb(data, &err, h, w)? } else { compressed_rgb(data, &err, f, h, w)? };
            // Interleaved RGB → channels-first.
            for c in 0..3 {
                v.extend((0..h * w).map(|p| rgb[p * 3 + c]));
            }
        }
        (other, _) => return Err(err(format!("schema '{other}' cannot feed feature '{}' ({:?})", f.name, f.kind))),
    }
    Ok(())
}

/// The latest stage label at or before each frame of the episode starting at `t0`; `None` when the
/// episode's first frame has no label (an unlabelled episode).
fn stage_labels(
    path: &Path,
    track: &Track,
    (t0, frames): (u64, usize),
    period: f64,
    topic: &str,
    episode: usize,
) -> Result<Option<Vec<String>>> {
    let mut labels = Vec::new();
    let mut current: Option<String> = None;
    let mut cursor = track.messages.partition_point(|(t, _)| *t < t0);
    if track.messages.get(cursor).is_none_or(|(t, _)| *t != t0) {
        return Ok(None);
    }
    for k in 0..frames {
        let t = frame_time(t0, k, period).unwrap_or(u64::MAX);
        while cursor < track.messages.len() && track.messages[cursor].0 <= t {
            current = Some(cdr::decode_string(&track.messages[cursor].1).map_err(|e| file_error(path, format!("topic {topic}: {e}")))?);
            cursor += 1;
        }
        labels.push(
            current.clone().ok_or_else(|| file_error(path, format!("topic {topic}: no stage label at frame {k} of episode {episode}")))?,
        );
    }
    Ok(Some(labels))
}

/// What opening found of episode `i` spanning `(t0, frames)`: its task, its stage labels and, per
/// feature, the message of each frame.
fn index_episode(
    path: &Path,
    contents: &Contents,
    features: &[Feature],
    topics: &TopicMap,
    span: (u64, usize),
    period: f64,
    i: usize,
) -> Result<EpisodeIndex> {
    let (t0, frames) = span;
    let messages = features
        .iter()
        .map(|f| {
            let topic = &topics.topics[&f.name];
            frame_messages(path, topic, &contents.tracks[topic], span, period, i)
        })
        .collect::<Result<_>>()?;
    let end = t0.saturating_add((frames as f64 * period) as u64);
    let task = contents
        .tracks
        .get(&topics.task)
        .and_then(|tr| tr.messages.iter().rev().find(|(t, _)| *t <= end && *t >= t0).or_else(|| tr.messages.first()))
        .map(|(_, d)| cdr::decode_string(d))
        .transpose()
        .map_err(|e| file_error(path, format!("topic {}: {e}", topics.task)))?;
    let stages = match contents.tracks.get(&topics.stage) {
        Some(track) => stage_labels(path, track, span, period, &topics.stage, i)?,
        None => None,
    };
    Ok(EpisodeIndex { frames, task, stages, messages })
}

struct EpisodeIndex {
    frames: usize,
    task: Option<String>,
    stages: Option<Vec<String>>,
    /// Per feature, per frame: the index of the message in the feature's track.
    messages: Vec<Vec<usize>>,
}

/// An MCAP episode file, its messages held as recorded (compressed images stay compressed) and decoded when
/// asked for, so a recording whose decoded frames exceed memory can be trained on, a batch decoding only its
/// samples' frames. Opening checks the records, the layout and, for every frame, that each feature has a
/// recent enough message; a message itself (an image, a `JointState`) is decoded when its frame is read, so a
/// message that does not decode is an error of that read (naming the episode, frame and topic), not of opening.
pub struct McapDataset {
    path: PathBuf,
    features: Vec<Feature>,
    fps: f64,
    /// Per feature: its topic.
    topics: Vec<String>,
    /// The features' tracks by topic (the task's and the stages' are read when opening).
    tracks: HashMap<String, Track>,
    episodes: Vec<EpisodeIndex>,
}

impl McapDataset {
    /// Opens the MCAP file at `path`.
    pub fn open(path: &Path, options: &ReadOptions) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| file_error(path, format!("cannot read: {e}")))?;
        Self::from_bytes(path, &bytes, options)
    }

    /// [`McapDataset::open`] over a file's bytes already in memory; `path` only names the file in errors.
    pub fn from_bytes(path: &Path, bytes: &[u8], options: &ReadOptions) -> Result<Self> {
        let mut contents = read_contents(path, bytes)?;
        let (fps, features) = layout(path, options, contents.meta.as_ref())?;
        let topics = TopicMap::defaults(&features);
        check_topics(path, &contents, &topics)?;
        let period = 1e9 / fps;
        let spans = boundaries(path, &contents, &topics, period)?;
        let episodes = spans
            .into_iter()
            .enumerate()
            .map(|(i, span)| index_episode(path, &contents, &features, &topics, span, period, i))
            .collect::<Result<Vec<_>>>()?;
        let feature_topics: Vec<String> = features.iter().map(|f| topics.topics[&f.name].clone()).collect();
        contents.tracks.retain(|topic, _| feature_topics.contains(topic));
        Ok(Self { path: path.to_path_buf(), features, fps, topics: feature_topics, tracks: contents.tracks, episodes })
    }

    fn index(&self, e: usize) -> Result<&EpisodeIndex> {
        self.episodes.get(e).ok_or_else(|| no_episode(e, self.episodes.len()))
    }

    /// Frames `frames` of feature `i` of episode `e`, decoded.
    fn frames_of(&self, e: usize, i: usize, frames: Range<usize>) -> Result<FrameValues> {
        let f = feature_at(&self.features, i)?;
        let episode = self.index(e)?;
        let messages = episode.messages[i].get(frames.clone()).ok_or_else(|| frames_error(e, f, &frames, episode.frames))?;
        let topic = &self.topics[i];
        let track = &self.tracks[topic];
        let mut out = if f.kind == FeatureKind::Visual { FrameValues::U8(Vec::new()) } else { FrameValues::F32(Vec::new()) };
        for (k, &m) in frames.zip(messages) {
            let at = || format!("episode {e}, frame {k}");
            decode_frame(&self.path, &at, f, topic, &track.schema, &track.messages[m].1, &mut out)?;
        }
        Ok(out)
    }
}

impl EpisodeDataset for McapDataset {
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
        let episode = self.index(index)?;
        let values = (0..self.features.len())
            .map(|i| Ok((self.features[i].name.clone(), self.frames_of(index, i, 0..episode.frames)?)))
            .collect::<Result<_>>()?;
        Ok(Arc::new(Episode { frames: episode.frames, task: episode.task.clone(), stages: episode.stages.clone(), values }))
    }
    fn episode_frames(&self, index: usize) -> Result<usize> {
        Ok(self.index(index)?.frames)
    }
    fn episode_task(&self, index: usize) -> Result<Option<String>> {
        Ok(self.index(index)?.task.clone())
    }
    fn feature_frames(&self, index: usize, feature: usize, frames: Range<usize>) -> Result<FrameValues> {
        self.frames_of(index, feature, frames)
    }
}

/// Reads an MCAP episode file into memory, every frame decoded.
pub fn read_mcap(path: &Path, options: &ReadOptions) -> Result<InMemoryDataset> {
    let bytes = std::fs::read(path).map_err(|e| file_error(path, format!("cannot read: {e}")))?;
    read_mcap_bytes(path, &bytes, options)
}

/// [`read_mcap`] over a file's bytes already in memory; `path` only names the file in errors.
pub fn read_mcap_bytes(path: &Path, bytes: &[u8], options: &ReadOptions) -> Result<InMemoryDataset> {
    let ds = McapDataset::from_bytes(path, bytes, options)?;
    let episodes = (0..ds.num_episodes())
        .map(|e| ds.episode(e).map(|ep| Arc::try_unwrap(ep).unwrap_or_else(|shared| (*shared).clone())))
        .collect::<Result<Vec<_>>>()?;
    InMemoryDataset::new(ds.features, ds.fps, episodes).map_err(|e| file_error(path, e))
}

/// An MCAP file as an [`EpisodeDataset`], read on demand ([`McapDataset`]: messages that do not decode are
/// errors of the reads that take them).
pub fn open_mcap(path: &Path, options: &ReadOptions) -> Result<Arc<dyn EpisodeDataset>> {
    Ok(Arc::new(McapDataset::open(path, options)?))
}
