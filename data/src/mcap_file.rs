//! Episode files in MCAP with ROS 2 message schemas (schema encoding `ros2msg`, message encoding `cdr`), so
//! they open in Foxglove and a ROS 2 bag recorded on a robot can be trained on.
//!
//! Topics (see [`TopicMap`]): vector features as `sensor_msgs/msg/JointState` (`position`), cameras as
//! `sensor_msgs/msg/CompressedImage` (png/jpeg; written as png) or `sensor_msgs/msg/Image` (rgb8), the task as
//! `std_msgs/msg/String`. Files `maq` writes carry a `maq.dataset` metadata record (fps, features, episode
//! boundaries); for other files the caller names the fps and the whole file is one episode. Frames are
//! aligned on log time at the fps: each feature takes its latest message at or before the frame's time.

use std::collections::{BTreeMap, HashMap};
use std::io::Cursor;
use std::path::Path;
use std::sync::Arc;

use maq::{Feature, FeatureKind};

use crate::cdr::{self, CompressedImage, Header, JointState};
use crate::{Episode, EpisodeDataset, Error, FrameValues, InMemoryDataset, Result};

/// Feature name ↔ topic.
#[derive(Debug, Clone)]
pub struct TopicMap {
    pub topics: BTreeMap<String, String>,
    pub task: String,
    /// Per-frame stage labels (`std_msgs/msg/String`, published when the stage changes).
    pub stage: String,
}

impl TopicMap {
    /// `observation.state` → `/observation/state`, `action` → `/action`, `observation.images.top` →
    /// `/observation/images/top`: dots become slashes. The task is on `/task`, stage labels on `/stage`.
    pub fn defaults(features: &[Feature]) -> Self {
        let topics = features.iter().map(|f| (f.name.clone(), format!("/{}", f.name.replace('.', "/")))).collect();
        Self { topics, task: "/task".into(), stage: "/stage".into() }
    }
}

const JOINT_STATE: &str = "sensor_msgs/msg/JointState";
const COMPRESSED_IMAGE: &str = "sensor_msgs/msg/CompressedImage";
const IMAGE: &str = "sensor_msgs/msg/Image";
const STRING: &str = "std_msgs/msg/String";
const SEP: &str = "================================================================================\n";
const HEADER_DEF: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";
const TIME_DEF: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";

fn schema_text(name: &str) -> String {
    let body = match name {
        JOINT_STATE => "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
        COMPRESSED_IMAGE => "std_msgs/Header header\nstring format\nuint8[] data\n",
        _ => return "string data\n".into(),
    };
    format!("{body}{SEP}{HEADER_DEF}{SEP}{TIME_DEF}")
}

fn file_error(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Invalid(format!("{}: {msg}", path.display()))
}

/// Writes every episode of `dataset` into one MCAP file, atomically.
pub fn write_mcap(path: &Path, dataset: &dyn EpisodeDataset) -> Result<()> {
    let features = dataset.features().to_vec();
    let topics = TopicMap::defaults(&features);
    let period = (1e9 / dataset.fps()).round() as u64;
    let mut writer = mcap::Writer::new(Cursor::new(Vec::new())).map_err(|e| file_error(path, e))?;
    let mut channels = HashMap::new();
    for f in &features {
        let schema = if f.kind == FeatureKind::Visual { COMPRESSED_IMAGE } else { JOINT_STATE };
        let sid = writer.add_schema(schema, "ros2msg", schema_text(schema).as_bytes()).map_err(|e| file_error(path, e))?;
        let cid = writer.add_channel(sid, &topics.topics[&f.name], "cdr", &BTreeMap::new()).map_err(|e| file_error(path, e))?;
        channels.insert(f.name.clone(), cid);
    }
    let sid = writer.add_schema(STRING, "ros2msg", schema_text(STRING).as_bytes()).map_err(|e| file_error(path, e))?;
    let task_channel = writer.add_channel(sid, &topics.task, "cdr", &BTreeMap::new()).map_err(|e| file_error(path, e))?;
    let stage_channel = writer.add_channel(sid, &topics.stage, "cdr", &BTreeMap::new()).map_err(|e| file_error(path, e))?;

    let mut boundaries = Vec::new();
    let mut t0 = 0u64;
    let mut sequence = 0u32;
    for e in 0..dataset.num_episodes() {
        let ep = dataset.episode(e)?;
        boundaries.push((t0, ep.frames));
        let mut write = |channel: u16, t: u64, data: &[u8]| -> Result<()> {
            sequence += 1;
            let header = mcap::records::MessageHeader { channel_id: channel, sequence, log_time: t, publish_time: t };
            writer.write_to_known_channel(&header, data).map_err(|e| file_error(path, e))
        };
        if let Some(task) = &ep.task {
            write(task_channel, t0, &cdr::encode_string(task))?;
        }
        for k in 0..ep.frames {
            let t = t0 + k as u64 * period;
            if let Some(stages) = &ep.stages {
                if k == 0 || stages[k] != stages[k - 1] {
                    write(stage_channel, t, &cdr::encode_string(&stages[k]))?;
                }
            }
            for f in &features {
                let values = &ep.values.iter().find(|(n, _)| *n == f.name).expect("validated feature").1;
                let data = if f.kind == FeatureKind::Visual {
                    let png = crate::frame_png(values, k, &f.shape).map_err(|e| file_error(path, e))?;
                    CompressedImage { header: Header::at_nanos(t), format: "png".into(), data: png }.encode()
                } else {
                    let d: usize = f.shape.iter().product();
                    let position = match values {
                        FrameValues::F32(v) => v[k * d..(k + 1) * d].iter().map(|x| *x as f64).collect(),
                        FrameValues::U8(v) => v[k * d..(k + 1) * d].iter().map(|x| *x as f64).collect(),
                    };
                    JointState { header: Header::at_nanos(t), position, ..Default::default() }.encode()
                };
                write(channels[&f.name], t, &data)?;
            }
        }
        // One period of silence between episodes keeps their frames apart in time.
        t0 += (ep.frames as u64 + 1) * period;
    }
    let mut meta = BTreeMap::new();
    meta.insert("fps".to_string(), dataset.fps().to_string());
    meta.insert("features".to_string(), serde_json::to_string(&features).expect("features serialize"));
    meta.insert("episodes".to_string(), serde_json::to_string(&boundaries).expect("boundaries serialize"));
    writer.write_metadata(&mcap::records::Metadata { name: "maq.dataset".into(), metadata: meta }).map_err(|e| file_error(path, e))?;
    writer.finish().map_err(|e| file_error(path, e))?;
    let bytes = writer.into_inner().into_inner();
    maq::io::write_atomic(path, &bytes).map_err(|e| Error::Invalid(e.to_string()))
}

/// What a reader needs to know about files without `maq.dataset` metadata.
pub struct ReadOptions {
    /// The frame rate to align on (files `maq` wrote carry their own).
    pub fps: Option<f64>,
    /// The features to read (files `maq` wrote carry their own).
    pub features: Option<Vec<Feature>>,
}

/// The largest uncompressed chunk accepted (writers default to a few MB).
const MAX_CHUNK_BYTES: u64 = 1 << 30;

struct Track {
    schema: String,
    messages: Vec<(u64, Vec<u8>)>,
}

fn decode_frame(path: &Path, f: &Feature, topic: &str, schema: &str, data: &[u8], out: &mut FrameValues) -> Result<()> {
    let err = |m: String| file_error(path, format!("topic {topic}: {m}"));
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
            let (h, w) = (f.shape[1], f.shape[2]);
            let rgb: Vec<u8> = if schema == IMAGE {
                let img = cdr::Image::decode(data).map_err(|e| err(e.to_string()))?;
                if img.encoding != "rgb8" || img.height as usize != h || img.width as usize != w || img.data.len() < 3 * h * w {
                    return Err(err(format!("Image {}×{} {} does not match the feature's 3×{h}×{w} rgb8", img.height, img.width, img.encoding)));
                }
                let step = img.step as usize;
                (0..h).flat_map(|y| img.data[y * step..y * step + 3 * w].to_vec()).collect()
            } else {
                let img = CompressedImage::decode(data).map_err(|e| err(e.to_string()))?;
                let decoded = image::load_from_memory(&img.data).map_err(|e| err(format!("cannot decode the {} image: {e}", img.format)))?.to_rgb8();
                if decoded.height() as usize != h || decoded.width() as usize != w {
                    return Err(err(format!("image is {}×{}, the feature '{}' expects {h}×{w}", decoded.height(), decoded.width(), f.name)));
                }
                decoded.into_raw()
            };
            // Interleaved RGB → channels-first.
            for c in 0..3 {
                v.extend((0..h * w).map(|p| rgb[p * 3 + c]));
            }
        }
        (other, _) => return Err(err(format!("schema '{other}' cannot feed feature '{}' ({:?})", f.name, f.kind))),
    }
    Ok(())
}

/// Every message of the file by topic, sorted by log time, with each record's length bounded by `limit`.
fn read_tracks(path: &Path, bytes: &[u8], limit: usize, topics: &TopicMap) -> Result<HashMap<String, Track>> {
    use mcap::records::Record;
    use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
    let corrupt = |e: mcap::McapError| file_error(path, format!("corrupt MCAP: {e}"));
    let mut reader = LinearReader::new_with_options(LinearReaderOptions::default().with_record_length_limit(limit));
    let mut schemas: HashMap<u16, String> = HashMap::new();
    let mut channels: HashMap<u16, String> = HashMap::new();
    let mut tracks: HashMap<String, Track> = HashMap::new();
    let mut pos = 0;
    while let Some(event) = reader.next_event() {
        match event.map_err(corrupt)? {
            LinearReadEvent::ReadRequest(need) => {
                let n = need.min(bytes.len() - pos);
                if n == 0 {
                    return Err(file_error(path, "corrupt MCAP: the file ends inside a record"));
                }
                reader.insert(n).copy_from_slice(&bytes[pos..pos + n]);
                reader.notify_read(n);
                pos += n;
            }
            LinearReadEvent::Record { data, opcode } => match mcap::parse_record(opcode, data).map_err(corrupt)? {
                Record::Schema { header, .. } => {
                    schemas.insert(header.id, header.name);
                }
                Record::Channel(c) => {
                    let mapped = topics.topics.values().any(|t| *t == c.topic) || c.topic == topics.task || c.topic == topics.stage;
                    if mapped && c.message_encoding != "cdr" {
                        return Err(file_error(path, format!("topic {}: message encoding '{}' is not cdr", c.topic, c.message_encoding)));
                    }
                    let schema = schemas.get(&c.schema_id).cloned().unwrap_or_default();
                    tracks.entry(c.topic.clone()).or_insert(Track { schema, messages: Vec::new() });
                    channels.insert(c.id, c.topic);
                }
                Record::Message { header, data } => {
                    let topic = channels.get(&header.channel_id).ok_or_else(|| file_error(path, format!("corrupt MCAP: message on unknown channel {}", header.channel_id)))?;
                    tracks.get_mut(topic).expect("channel has a track").messages.push((header.log_time, data.into_owned()));
                }
                _ => {}
            },
        }
    }
    for track in tracks.values_mut() {
        track.messages.sort_by_key(|(t, _)| *t);
    }
    Ok(tracks)
}

/// The latest stage label at or before each frame of the episode starting at `t0`; `None` when the
/// episode's first frame has no label (an unlabelled episode).
fn stage_labels(path: &Path, track: &Track, t0: u64, frames: usize, period: f64, topic: &str, episode: usize) -> Result<Option<Vec<String>>> {
    let mut labels = Vec::with_capacity(frames);
    let mut current: Option<String> = None;
    let mut cursor = track.messages.partition_point(|(t, _)| *t < t0);
    if track.messages.get(cursor).is_none_or(|(t, _)| *t != t0) {
        return Ok(None);
    }
    for k in 0..frames {
        let t = t0 + (k as f64 * period).round() as u64;
        while cursor < track.messages.len() && track.messages[cursor].0 <= t {
            current = Some(cdr::decode_string(&track.messages[cursor].1).map_err(|e| file_error(path, format!("topic {topic}: {e}")))?);
            cursor += 1;
        }
        labels.push(current.clone().ok_or_else(|| file_error(path, format!("topic {topic}: no stage label at frame {k} of episode {episode}")))?);
    }
    Ok(Some(labels))
}

/// Reads an MCAP episode file into memory.
pub fn read_mcap(path: &Path, options: &ReadOptions) -> Result<InMemoryDataset> {
    let bytes = std::fs::read(path).map_err(|e| file_error(path, format!("cannot read: {e}")))?;
    // First pass over the top-level records: the maq metadata, and the largest chunk, which bounds every
    // record inside a chunk. (mcap's MessageStream sets no such bound and reserves whatever a corrupt
    // length says, aborting the process; its sans-io reader takes one.)
    let mut meta: Option<BTreeMap<String, String>> = None;
    let mut largest_chunk = 0u64;
    for record in mcap::read::LinearReader::new(&bytes).map_err(|e| file_error(path, format!("not a valid MCAP file: {e}")))? {
        match record.map_err(|e| file_error(path, format!("corrupt MCAP: {e}")))? {
            mcap::records::Record::Metadata(m) if m.name == "maq.dataset" => meta = Some(m.metadata),
            mcap::records::Record::Chunk { header, data } => {
                let plausible = if header.compression.is_empty() {
                    header.uncompressed_size == data.len() as u64
                } else {
                    header.uncompressed_size <= MAX_CHUNK_BYTES
                };
                if !plausible {
                    return Err(file_error(path, format!("corrupt MCAP: a chunk claims {} bytes uncompressed", header.uncompressed_size)));
                }
                largest_chunk = largest_chunk.max(header.uncompressed_size);
            }
            _ => {}
        }
    }
    let meta_value = |k: &str| meta.as_ref().and_then(|m| m.get(k));
    let fps = match (options.fps, meta_value("fps")) {
        (Some(f), _) => f,
        (None, Some(f)) => f.parse().map_err(|_| file_error(path, format!("maq.dataset fps '{f}' is not a number")))?,
        (None, None) => return Err(file_error(path, "no maq.dataset metadata: give the fps to align frames on")),
    };
    if !(fps > 0.0) {
        return Err(file_error(path, format!("fps must be positive, got {fps}")));
    }
    let features: Vec<Feature> = match (&options.features, meta_value("features")) {
        (Some(f), _) => f.clone(),
        (None, Some(text)) => serde_json::from_str(text).map_err(|e| file_error(path, format!("maq.dataset features: {e}")))?,
        (None, None) => return Err(file_error(path, "no maq.dataset metadata: name the features to read")),
    };
    let topics = TopicMap::defaults(&features);
    let tracks = read_tracks(path, &bytes, (largest_chunk as usize).max(bytes.len()), &topics)?;
    for (name, topic) in &topics.topics {
        if !tracks.contains_key(topic) {
            let mut have: Vec<&String> = tracks.keys().collect();
            have.sort();
            return Err(file_error(path, format!("feature '{name}' needs topic {topic}, which the file lacks (topics: {have:?})")));
        }
    }
    let period = 1e9 / fps;
    // Episodes: from the metadata, else one spanning from the first time every topic has spoken.
    let boundaries: Vec<(u64, usize)> = match meta_value("episodes") {
        Some(text) if options.fps.is_none() => serde_json::from_str(text).map_err(|e| file_error(path, format!("maq.dataset episodes: {e}")))?,
        _ => {
            let start = topics.topics.values().map(|t| tracks[t].messages[0].0).max().unwrap_or(0);
            let end = topics.topics.values().map(|t| tracks[t].messages.last().expect("non-empty track").0).min().unwrap_or(0);
            if end < start {
                return Err(file_error(path, "the topics do not overlap in time"));
            }
            vec![(start, ((end - start) as f64 / period).floor() as usize + 1)]
        }
    };
    let task_track = tracks.get(&topics.task);
    let stage_track = tracks.get(&topics.stage);
    let mut episodes = Vec::new();
    for (i, (t0, frames)) in boundaries.into_iter().enumerate() {
        let mut values = Vec::new();
        for f in &features {
            let topic = &topics.topics[&f.name];
            let track = &tracks[topic];
            let mut out = if f.kind == FeatureKind::Visual { FrameValues::U8(Vec::new()) } else { FrameValues::F32(Vec::new()) };
            let mut cursor = 0;
            for k in 0..frames {
                let t = t0 + (k as f64 * period).round() as u64;
                while cursor + 1 < track.messages.len() && track.messages[cursor + 1].0 <= t {
                    cursor += 1;
                }
                if track.messages[cursor].0 > t {
                    return Err(file_error(path, format!("topic {topic}: no message at or before frame {k} of episode {i}")));
                }
                decode_frame(path, f, topic, &track.schema, &track.messages[cursor].1, &mut out)?;
            }
            values.push((f.name.clone(), out));
        }
        let task = task_track
            .and_then(|tr| tr.messages.iter().rev().find(|(t, _)| *t <= t0 + (frames as f64 * period) as u64 && *t >= t0).or_else(|| tr.messages.first()))
            .map(|(_, d)| cdr::decode_string(d))
            .transpose()
            .map_err(|e| file_error(path, format!("topic {}: {e}", topics.task)))?;
        let stages = match stage_track {
            Some(track) => stage_labels(path, track, t0, frames, period, &topics.stage, i)?,
            None => None,
        };
        episodes.push(Episode { frames, task, stages, values });
    }
    InMemoryDataset::new(features, fps, episodes).map_err(|e| file_error(path, e))
}

/// An MCAP file as an [`EpisodeDataset`].
pub fn open_mcap(path: &Path, options: &ReadOptions) -> Result<Arc<dyn EpisodeDataset>> {
    Ok(Arc::new(read_mcap(path, options)?))
}
