//! Episode files in MCAP with ROS 2 message schemas (schema encoding `ros2msg`, message encoding `cdr`), so
//! they open in Foxglove and a ROS 2 bag recorded on a robot can be trained on.
//!
//! Topics (see [`TopicMap`]): vector features as `sensor_msgs/msg/JointState` (`position`), cameras as
//! `sensor_msgs/msg/CompressedImage` (png/jpeg; written as png) or `sensor_msgs/msg/Image` (rgb8), the task as
//! `std_msgs/msg/String`. Files `maq` writes carry a `maq.dataset` metadata record (fps, features, episode
//! boundaries); for other files the caller names the fps and the whole file is one episode. Frames are
//! aligned on log time at the fps: each feature takes its latest message at or before the frame's time.
//!
//! The writer is [`write`], the reader [`read`]; [`records`] checks a file's record structure against its
//! length before the `mcap` crate parses anything (the crate trusts length fields and would allocate them).

mod read;
mod records;
mod write;

use std::collections::BTreeMap;
use std::path::Path;

use maq::Feature;

pub use read::{open_mcap, read_mcap, read_mcap_bytes, McapDataset, ReadOptions};
pub use write::write_mcap;

use crate::Error;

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
