//! Faulty MCAP files from the fault campaign of issue 14: channels without messages, episode metadata that
//! disagrees with the messages present, changed bytes under a stored CRC, and length fields claiming
//! gigabytes. Each is an error naming the file — never a panic, a huge allocation or silently wrong data.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;
use std::time::{Duration, Instant};

use maq::fuzzing::{largest_allocation, CountingAllocator};
use maq::{Feature, FeatureKind};
use maq_data::{read_mcap, write_mcap, Episode, EpisodeDataset, FrameValues, InMemoryDataset, ReadOptions};

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn vector_features() -> Vec<Feature> {
    vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![2] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![2] },
    ]
}

fn episode(e: usize, n: usize) -> Episode {
    let state: Vec<f32> = (0..n * 2).map(|i| (e * 1000 + i) as f32).collect();
    let action = state.iter().map(|s| -s).collect();
    Episode {
        frames: n,
        task: Some(format!("task {e}")),
        stages: None,
        values: vec![("observation.state".into(), FrameValues::F32(state)), ("action".into(), FrameValues::F32(action))],
    }
}

fn no_options() -> ReadOptions {
    ReadOptions { fps: None, features: None }
}

/// Two 180-frame episodes at 50 fps, as `maq data generate` writes them (the second starts at 3.62 s).
fn two_episodes(dir: &Path) -> Result<std::path::PathBuf> {
    let path = dir.join("demos.mcap");
    write_mcap(&path, &InMemoryDataset::new(vector_features(), 50.0, vec![episode(0, 180), episode(1, 180)])?)?;
    Ok(path)
}

/// `path`'s messages rewritten into a new file with `options`, its `maq.dataset` metadata edited by `edit`.
fn rewrite(path: &Path, options: mcap::WriteOptions, edit: impl FnOnce(&mut BTreeMap<String, String>)) -> Result<Vec<u8>> {
    let bytes = std::fs::read(path)?;
    let mut meta = BTreeMap::new();
    for record in mcap::read::LinearReader::new(&bytes)? {
        if let mcap::records::Record::Metadata(m) = record? {
            meta = m.metadata;
        }
    }
    edit(&mut meta);
    let mut w = options.create(Cursor::new(Vec::new()))?;
    for message in mcap::MessageStream::new(&bytes)? {
        w.write(&message?)?;
    }
    w.write_metadata(&mcap::records::Metadata { name: "maq.dataset".into(), metadata: meta })?;
    w.finish()?;
    Ok(w.into_inner().into_inner())
}

/// Reads `bytes` as `dir/name`, and returns the error, which must come quickly and without allocating
/// more than a few times the file.
fn read_error(dir: &Path, name: &str, bytes: &[u8]) -> String {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    let started = Instant::now();
    let (result, largest) = largest_allocation(|| read_mcap(&path, &no_options()));
    let e = match result {
        Ok(ds) => panic!("{name} was read: {} episodes", ds.num_episodes()),
        Err(e) => e.to_string(),
    };
    assert!(started.elapsed() < Duration::from_secs(5), "{name}: took {:?}", started.elapsed());
    assert!(largest <= 16 * bytes.len() + (1 << 20), "{name}: one allocation of {largest} bytes for a {}-byte file: {e}", bytes.len());
    assert!(e.contains(name), "the error names the file: {e}");
    e
}

#[test]
fn channels_without_messages_are_errors_not_panics() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let mut w = mcap::Writer::new(Cursor::new(Vec::new()))?;
    let schema = w.add_schema("sensor_msgs/msg/JointState", "ros2msg", b"float64[] position\n")?;
    for topic in ["/observation/state", "/action"] {
        w.add_channel(schema, topic, "cdr", &BTreeMap::new())?;
    }
    let mut meta = BTreeMap::new();
    meta.insert("fps".to_string(), "50".to_string());
    meta.insert("features".to_string(), serde_json::to_string(&vector_features())?);
    meta.insert("episodes".to_string(), "[[0,3]]".to_string());
    w.write_metadata(&mcap::records::Metadata { name: "maq.dataset".into(), metadata: meta })?;
    w.finish()?;
    let bytes = w.into_inner().into_inner();
    // With the file's episodes (messages[cursor]) and as one episode over the whole file (messages[0]).
    let e = read_error(dir.path(), "empty.mcap", &bytes);
    assert!(e.contains("has no messages"), "{e}");
    let path = dir.path().join("empty.mcap");
    let e = read_mcap(&path, &ReadOptions { fps: Some(50.0), features: Some(vector_features()) }).unwrap_err().to_string();
    assert!(e.contains("topic /action") && e.contains("has no messages"), "{e}");
    Ok(())
}

#[test]
fn episode_metadata_is_checked_against_the_messages() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = two_episodes(dir.path())?;
    let good = rewrite(&path, mcap::WriteOptions::new(), |_| {})?;
    std::fs::write(dir.path().join("good.mcap"), &good)?;
    let ds = read_mcap(&dir.path().join("good.mcap"), &no_options())?;
    assert_eq!((0..ds.num_episodes()).map(|e| ds.episode(e).unwrap().frames).sum::<usize>(), 360);

    // 10^9 frames from one message per frame for 3.6 s: was 4 GB of repeated last messages.
    let bytes = rewrite(&path, mcap::WriteOptions::new(), |m| {
        m.insert("episodes".into(), "[[0,1000000000]]".into());
    })?;
    let e = read_error(dir.path(), "long.mcap", &bytes);
    assert!(e.contains("episode 0 has 1000000000 frames") && e.contains("runs past the recorded data"), "{e}");
    // The second episode stretched to 5,000 frames: was 5,180 frames, the last message repeated to fill them.
    let bytes = rewrite(&path, mcap::WriteOptions::new(), |m| {
        m.insert("episodes".into(), "[[0,180],[3620000000,5000]]".into());
    })?;
    let e = read_error(dir.path(), "stretched.mcap", &bytes);
    assert!(e.contains("episode 1 has 5000 frames"), "{e}");
    // Overlapping or empty episodes.
    for episodes in ["[[0,180],[1000000000,180]]", "[[0,0]]", "[[18446744073709551615,2]]"] {
        let bytes = rewrite(&path, mcap::WriteOptions::new(), |m| {
            m.insert("episodes".into(), episodes.into());
        })?;
        let e = read_error(dir.path(), "overlap.mcap", &bytes);
        assert!(e.contains("maq.dataset episode"), "{episodes}: {e}");
    }
    // Feature shapes the reader cannot index.
    for features in [
        r#"[{"name":"action","kind":"ACTION","shape":[4294967296,4294967296]}]"#,
        r#"[{"name":"observation.images.top","kind":"VISUAL","shape":[3]},{"name":"action","kind":"ACTION","shape":[2]}]"#,
    ] {
        let bytes = rewrite(&path, mcap::WriteOptions::new(), |m| {
            m.insert("features".into(), features.into());
        })?;
        let e = read_error(dir.path(), "shapes.mcap", &bytes);
        assert!(e.contains("cannot be read from MCAP messages"), "{e}");
    }
    Ok(())
}

/// The byte offset of `needle` in `bytes`.
fn find(bytes: &[u8], needle: &[u8]) -> usize {
    bytes.windows(needle.len()).position(|w| w == needle).expect("pattern in file")
}

/// Top-level records `(opcode, body offset, body length)`.
fn records(bytes: &[u8]) -> Vec<(u8, usize, usize)> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() - 8 {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        out.push((bytes[pos], pos + 9, len));
        pos += 9 + len;
    }
    out
}

#[test]
fn changed_bytes_under_a_stored_crc_are_refused() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = two_episodes(dir.path())?;
    // A message value inside an uncompressed chunk: the chunk CRC no longer matches.
    let plain = rewrite(&path, mcap::WriteOptions::new().compression(None), |_| {})?;
    let value = 7.0f64.to_le_bytes(); // state value 7 (episode 0, frame 3)
    let mut bytes = plain.clone();
    bytes[find(&plain, &value) + 7] ^= 0x01;
    let e = read_error(dir.path(), "chunk.mcap", &bytes);
    assert!(e.contains("Chunk CRC failed"), "{e}");
    // The fps in the metadata (outside the chunks): the data-section CRC no longer matches.
    let mut bytes = std::fs::read(&path)?;
    let at = find(&bytes, b"\x03\x00\x00\x00fps\x02\x00\x00\x0050");
    bytes[at + 11] = b'6';
    let e = read_error(dir.path(), "data.mcap", &bytes);
    assert!(e.contains("Data section CRC failed"), "{e}");
    // A CRC of 0 means "not computed": the same change is then read (there is nothing to check it by).
    let mut bytes = plain.clone();
    for (opcode, body, _) in records(&plain) {
        match opcode {
            0x06 => bytes[body + 24..body + 28].fill(0), // chunk: uncompressed_crc
            0x0F => bytes[body..body + 4].fill(0),       // data end: data_section_crc
            _ => {}
        }
    }
    bytes[find(&plain, &value) + 7] ^= 0x01;
    std::fs::write(dir.path().join("nocrc.mcap"), &bytes)?;
    let ds = read_mcap(&dir.path().join("nocrc.mcap"), &no_options())?;
    let FrameValues::F32(state) = &ds.episode(0)?.values[0].1 else { panic!("f32 state") };
    assert_ne!(state[7], 7.0, "the changed value is read when no CRC was stored");
    Ok(())
}

#[test]
fn length_fields_claiming_gigabytes_allocate_nothing_of_that_size() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let path = two_episodes(dir.path())?;
    let good = std::fs::read(&path)?;
    // The metadata record's name length (11, "maq.dataset") set to ≈4 GB: mcap 0.26 reserved it.
    let mut bytes = good.clone();
    let at = find(&good, b"\x0b\x00\x00\x00maq.dataset");
    bytes[at..at + 4].copy_from_slice(&0xffff_fff0u32.to_le_bytes());
    let e = read_error(dir.path(), "name.mcap", &bytes);
    assert!(e.contains("name claims 4294967280 bytes"), "{e}");
    // A channel's topic length.
    let mut bytes = good.clone();
    let at = find(&good, b"\x12\x00\x00\x00/observation/state");
    bytes[at..at + 4].copy_from_slice(&0xffff_fff0u32.to_le_bytes());
    let e = read_error(dir.path(), "topic.mcap", &bytes);
    assert!(e.contains("claims"), "{e}");
    // A top-level record and a chunk claiming more than the file.
    let mut bytes = good.clone();
    let (_, body, _) = records(&good)[1];
    bytes[body - 8..body].copy_from_slice(&(1u64 << 40).to_le_bytes());
    let e = read_error(dir.path(), "record.mcap", &bytes);
    assert!(e.contains("claims 1099511627776 bytes"), "{e}");
    let mut bytes = good.clone();
    let (_, chunk, _) = records(&good).into_iter().find(|r| r.0 == 0x06).expect("a chunk");
    bytes[chunk + 16..chunk + 24].copy_from_slice(&(1u64 << 29).to_le_bytes());
    let e = read_error(dir.path(), "chunk_size.mcap", &bytes);
    assert!(e.contains("uncompressed"), "{e}");
    Ok(())
}

#[test]
fn raw_images_with_a_short_row_step_are_refused() -> Result<()> {
    use maq_data::cdr::{Header, Image};
    let dir = tempfile::tempdir()?;
    let mut w = mcap::Writer::new(Cursor::new(Vec::new()))?;
    let image_schema = w.add_schema("sensor_msgs/msg/Image", "ros2msg", b"")?;
    let joint_schema = w.add_schema("sensor_msgs/msg/JointState", "ros2msg", b"")?;
    let camera = w.add_channel(image_schema, "/observation/images/top", "cdr", &BTreeMap::new())?;
    let action = w.add_channel(joint_schema, "/action", "cdr", &BTreeMap::new())?;
    // 2×2 rgb8 whose rows claim 100 bytes each: the second row would start past the data.
    let img =
        Image { header: Header::at_nanos(0), height: 2, width: 2, encoding: "rgb8".into(), is_bigendian: 0, step: 100, data: vec![7; 104] };
    let header = |channel| mcap::records::MessageHeader { channel_id: channel, sequence: 0, log_time: 0, publish_time: 0 };
    w.write_to_known_channel(&header(camera), &img.encode())?;
    let js = maq_data::cdr::JointState { position: vec![1.0], ..Default::default() };
    w.write_to_known_channel(&header(action), &js.encode())?;
    w.finish()?;
    let path = dir.path().join("step.mcap");
    std::fs::write(&path, w.into_inner().into_inner())?;
    let features = vec![
        Feature { name: "observation.images.top".into(), kind: FeatureKind::Visual, shape: vec![3, 2, 2] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![1] },
    ];
    let e = read_mcap(&path, &ReadOptions { fps: Some(10.0), features: Some(features) }).unwrap_err().to_string();
    assert!(e.contains("step.mcap") && e.contains("step 100"), "{e}");
    Ok(())
}
