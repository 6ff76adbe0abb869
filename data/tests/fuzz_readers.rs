//! Fuzzing the episode-file readers: MCAP files (zstd-compressed and uncompressed chunks, `maq` files and a
//! foreign recording) and the CDR messages inside them. Seeded mutations; no panic and no single
//! allocation beyond a bound proportional to the input (see `maq::fuzzing`).

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::Path;

use maq::fuzzing::{fuzz, CountingAllocator};
use maq::{Feature, FeatureKind};
use maq_data::cdr::{self, CompressedImage, Header, Image, JointState};
use maq_data::{read_mcap_bytes, write_mcap, Episode, FrameValues, InMemoryDataset, ReadOptions};

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

fn features() -> Vec<Feature> {
    vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![2] },
        Feature { name: "observation.images.top".into(), kind: FeatureKind::Visual, shape: vec![3, 4, 5] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![2] },
    ]
}

fn episode(e: usize, n: usize) -> Episode {
    let state: Vec<f32> = (0..n * 2).map(|i| (e * 100 + i) as f32).collect();
    Episode {
        frames: n,
        task: Some(format!("task {e}")),
        stages: Some((0..n).map(|k| if k < n / 2 { "reach" } else { "grasp" }.to_string()).collect()),
        values: vec![
            ("observation.state".into(), FrameValues::F32(state.clone())),
            ("observation.images.top".into(), FrameValues::U8((0..n * 60).map(|i| (i * 13 % 256) as u8).collect())),
            ("action".into(), FrameValues::F32(state.iter().map(|s| -s).collect())),
        ],
    }
}

/// `bytes`' messages and metadata rewritten into a file with uncompressed chunks.
fn uncompressed(bytes: &[u8]) -> Vec<u8> {
    let mut w = mcap::WriteOptions::new().compression(None).create(Cursor::new(Vec::new())).unwrap();
    for message in mcap::MessageStream::new(bytes).unwrap() {
        w.write(&message.unwrap()).unwrap();
    }
    for record in mcap::read::LinearReader::new(bytes).unwrap() {
        if let mcap::records::Record::Metadata(m) = record.unwrap() {
            w.write_metadata(&m).unwrap();
        }
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

/// `bytes` with every stored CRC set to 0 ("not computed"), so that mutations reach the record parsers
/// and decoders instead of all failing the CRC checks.
fn without_crcs(bytes: &[u8]) -> Vec<u8> {
    let mut out = bytes.to_vec();
    let mut pos = 8;
    while pos + 9 <= bytes.len() {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        let body = pos + 9;
        match bytes[pos] {
            0x06 => out[body + 24..body + 28].fill(0), // chunk: uncompressed CRC
            0x0F => out[body..body + 4].fill(0),       // data end: data-section CRC
            0x02 => {
                out[body + 16..body + 20].fill(0); // footer: summary CRC
                break;
            }
            _ => {}
        }
        pos = body + len;
    }
    out
}

/// A recording without maq metadata: JointState for state and action at 100 Hz.
fn foreign() -> Vec<u8> {
    let mut w = mcap::Writer::new(Cursor::new(Vec::new())).unwrap();
    let schema = w.add_schema("sensor_msgs/msg/JointState", "ros2msg", b"float64[] position\n").unwrap();
    let channels = [
        w.add_channel(schema, "/observation/state", "cdr", &BTreeMap::new()).unwrap(),
        w.add_channel(schema, "/action", "cdr", &BTreeMap::new()).unwrap(),
    ];
    for i in 0..20u64 {
        let t = i * 10_000_000;
        for ch in channels {
            let msg = JointState { header: Header::at_nanos(t), position: vec![i as f64, 1.0], ..Default::default() };
            let header = mcap::records::MessageHeader { channel_id: ch, sequence: i as u32, log_time: t, publish_time: t };
            w.write_to_known_channel(&header, &msg.encode()).unwrap();
        }
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

/// Reads a (mutated) file as a maq file, and failing that as a foreign recording at 50 fps.
fn read_mcap(bytes: &[u8]) -> bool {
    let path = Path::new("fuzz.mcap");
    let vectors = features().into_iter().filter(|f| f.kind != FeatureKind::Visual).collect();
    read_mcap_bytes(path, bytes, &ReadOptions { fps: None, features: None }).is_ok()
        || read_mcap_bytes(path, bytes, &ReadOptions { fps: Some(50.0), features: Some(vectors) }).is_ok()
}

#[test]
fn mcap_files_never_panic_or_allocate_beyond_a_bound() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seed.mcap");
    write_mcap(&path, &InMemoryDataset::new(features(), 50.0, vec![episode(0, 3), episode(1, 2)]).unwrap()).unwrap();
    let compressed = std::fs::read(&path).unwrap();
    let plain = uncompressed(&compressed);
    let seeds = vec![without_crcs(&plain), without_crcs(&compressed), without_crcs(&foreign()), plain, compressed];
    assert!(seeds.iter().all(|s| read_mcap(s)), "the seeds are valid files");
    // The reader trusts a compressed chunk with up to max(4 MiB, 1000x its size) (records.rs).
    let report = fuzz(&seeds, 100_000, 17, |n| 1024 * n + (8 << 20), read_mcap);
    eprintln!("MCAP fuzz: {report:?}");
    assert!(report.accepted > seeds.len(), "{report:?}");
}

#[test]
fn cdr_messages_never_panic_or_allocate_beyond_their_size() {
    let header = Header { sec: 3, nanosec: 7, frame_id: "base_link".into() };
    let seeds = vec![
        JointState {
            header: header.clone(),
            name: vec!["a".into(), "bb".into()],
            position: vec![0.5, -1.0],
            velocity: vec![1.0],
            effort: vec![],
        }
        .encode(),
        CompressedImage { header: header.clone(), format: "png".into(), data: vec![137, 80, 78, 71, 1, 2, 3] }.encode(),
        Image { header, height: 2, width: 1, encoding: "rgb8".into(), is_bigendian: 0, step: 3, data: (0..6).collect() }.encode(),
        cdr::encode_string("put the peg in the socket"),
    ];
    let read = |b: &[u8]| {
        let ok =
            [JointState::decode(b).is_ok(), CompressedImage::decode(b).is_ok(), Image::decode(b).is_ok(), cdr::decode_string(b).is_ok()];
        ok.iter().any(|x| *x)
    };
    let report = fuzz(&seeds, 200_000, 18, |n| 8 * n + 4096, read);
    eprintln!("CDR fuzz: {report:?}");
    assert!(report.accepted > seeds.len(), "{report:?}");
}
