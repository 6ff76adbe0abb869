//! Writing datasets as MCAP episode files.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;

use maq::{Feature, FeatureKind};

use super::{file_error, schema_text, TopicMap, COMPRESSED_IMAGE, JOINT_STATE, STRING};
use crate::cdr::{self, CompressedImage, Header, JointState};
use crate::{Episode, EpisodeDataset, Error, FrameValues, Result};

/// The episode's values of every feature, checked to hold `frames × prod(shape)` values, and its stage
/// labels one per frame: a dataset implementation that is not [`crate::InMemoryDataset`] may not have
/// checked them, and the writer indexes by frame.
fn checked_values<'a>(path: &Path, index: usize, ep: &'a Episode, features: &[Feature]) -> Result<Vec<&'a FrameValues>> {
    if ep.stages.as_ref().is_some_and(|s| s.len() != ep.frames) {
        return Err(file_error(path, format!("episode {index}: stage labels do not match its {} frames", ep.frames)));
    }
    let mut out = Vec::with_capacity(features.len());
    for f in features {
        let per_frame: usize = f.shape.iter().product();
        match ep.values_of(&f.name) {
            Ok(v) if v.len() == ep.frames * per_frame => out.push(v),
            _ => return Err(file_error(path, format!("episode {index}: feature '{}' lacks values for its {} frames", f.name, ep.frames))),
        }
    }
    Ok(out)
}

/// One frame of a feature as a CDR message at time `t`.
fn encode_frame(path: &Path, f: &Feature, values: &FrameValues, k: usize, t: u64) -> Result<Vec<u8>> {
    if f.kind == FeatureKind::Visual {
        let png = crate::frame_png(values, k, &f.shape).map_err(|e| file_error(path, e))?;
        return Ok(CompressedImage { header: Header::at_nanos(t), format: "png".into(), data: png }.encode());
    }
    let d: usize = f.shape.iter().product();
    let position = match values {
        FrameValues::F32(v) => v[k * d..(k + 1) * d].iter().map(|x| *x as f64).collect(),
        FrameValues::U8(v) => v[k * d..(k + 1) * d].iter().map(|x| *x as f64).collect(),
    };
    Ok(JointState { header: Header::at_nanos(t), position, ..Default::default() }.encode())
}

/// Writes every episode of `dataset` into one MCAP file, atomically.
pub fn write_mcap(path: &Path, dataset: &dyn EpisodeDataset) -> Result<()> {
    let features = dataset.features().to_vec();
    let topics = TopicMap::defaults(&features);
    let period = (1e9 / dataset.fps()).round() as u64;
    let mut writer = mcap::Writer::new(Cursor::new(Vec::new())).map_err(|e| file_error(path, e))?;
    let mut channels = Vec::with_capacity(features.len());
    for f in &features {
        let schema = if f.kind == FeatureKind::Visual { COMPRESSED_IMAGE } else { JOINT_STATE };
        let sid = writer.add_schema(schema, "ros2msg", schema_text(schema).as_bytes()).map_err(|e| file_error(path, e))?;
        channels.push(writer.add_channel(sid, &topics.topics[&f.name], "cdr", &BTreeMap::new()).map_err(|e| file_error(path, e))?);
    }
    let sid = writer.add_schema(STRING, "ros2msg", schema_text(STRING).as_bytes()).map_err(|e| file_error(path, e))?;
    let task_channel = writer.add_channel(sid, &topics.task, "cdr", &BTreeMap::new()).map_err(|e| file_error(path, e))?;
    let stage_channel = writer.add_channel(sid, &topics.stage, "cdr", &BTreeMap::new()).map_err(|e| file_error(path, e))?;

    let mut boundaries = Vec::new();
    let mut t0 = 0u64;
    let mut sequence = 0u32;
    for e in 0..dataset.num_episodes() {
        let ep = dataset.episode(e)?;
        let values = checked_values(path, e, &ep, &features)?;
        boundaries.push((t0, ep.frames));
        let mut write = |channel: u16, t: u64, data: &[u8]| -> Result<()> {
            sequence = sequence.wrapping_add(1);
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
            for ((f, v), channel) in features.iter().zip(&values).zip(&channels) {
                write(*channel, t, &encode_frame(path, f, v, k, t)?)?;
            }
        }
        // One period of silence between episodes keeps their frames apart in time.
        t0 += (ep.frames as u64 + 1) * period;
    }
    let mut meta = BTreeMap::new();
    meta.insert("fps".to_string(), dataset.fps().to_string());
    meta.insert("features".to_string(), serde_json::to_string(&features).map_err(|e| file_error(path, e))?);
    meta.insert("episodes".to_string(), serde_json::to_string(&boundaries).map_err(|e| file_error(path, e))?);
    writer.write_metadata(&mcap::records::Metadata { name: "maq.dataset".into(), metadata: meta }).map_err(|e| file_error(path, e))?;
    writer.finish().map_err(|e| file_error(path, e))?;
    let bytes = writer.into_inner().into_inner();
    maq::io::write_atomic(path, &bytes).map_err(|e| Error::Invalid(e.to_string()))
}
