//! MCAP episode files: round trips, alignment of a foreign ROS 2 recording, bad files.

use std::collections::BTreeMap;
use std::io::Cursor;

use maq::{Feature, FeatureKind};
use maq_data::cdr::{Header, JointState};
use maq_data::{read_mcap, write_mcap, Episode, EpisodeDataset, FrameValues, InMemoryDataset, ReadOptions};

fn features() -> Vec<Feature> {
    vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![3] },
        Feature { name: "observation.images.top".into(), kind: FeatureKind::Visual, shape: vec![3, 4, 5] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![3] },
    ]
}

fn episode(e: usize, n: usize) -> Episode {
    let state: Vec<f32> = (0..n * 3).map(|i| (e * 1000 + i) as f32 * 0.25).collect();
    let action: Vec<f32> = state.iter().map(|s| -s).collect();
    let image: Vec<u8> = (0..n * 60).map(|i| ((i * 7 + e) % 256) as u8).collect();
    Episode {
        frames: n,
        task: Some(format!("task {e}")),
        stages: (e == 0).then(|| (0..n).map(|k| if k < n / 2 { "approach".to_string() } else { "grasp".to_string() }).collect()),
        values: vec![
            ("observation.state".into(), FrameValues::F32(state)),
            ("observation.images.top".into(), FrameValues::U8(image)),
            ("action".into(), FrameValues::F32(action)),
        ],
    }
}

fn no_options() -> ReadOptions {
    ReadOptions { fps: None, features: None }
}

#[test]
fn episodes_round_trip_through_mcap() -> Result<(), Box<dyn std::error::Error>> {
    let ds = InMemoryDataset::new(features(), 50.0, vec![episode(0, 4), episode(1, 6)])?;
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("demo.mcap");
    write_mcap(&path, &ds)?;
    let back = read_mcap(&path, &no_options())?;
    assert_eq!(back.num_episodes(), 2);
    assert_eq!(back.fps(), 50.0);
    assert_eq!(back.features(), ds.features());
    for e in 0..2 {
        let (a, b) = (ds.episode(e)?, back.episode(e)?);
        assert_eq!(a.frames, b.frames);
        assert_eq!(a.task, b.task);
        assert_eq!(a.stages, b.stages, "episode {e}: stage labels survive (episode 1 has none)");
        assert_eq!(a.values, b.values, "episode {e}: values survive (png is lossless)");
    }
    // Its own fps given again keeps its episodes; another one is refused (the episodes are frame counts at
    // the file's rate), rather than reading the file as one recording.
    let same = read_mcap(&path, &ReadOptions { fps: Some(50.0), features: None })?;
    assert_eq!((same.num_episodes(), same.episode(1)?.frames), (2, 6));
    let e = read_mcap(&path, &ReadOptions { fps: Some(30.0), features: None }).unwrap_err().to_string();
    assert!(e.contains("demo.mcap") && e.contains("50 fps") && e.contains("30"), "{e}");
    // The file is a real MCAP with ROS 2 schemas.
    let bytes = std::fs::read(&path)?;
    let summary = mcap::Summary::read(&bytes)?.expect("summary");
    let schemas: Vec<String> = summary.schemas.values().map(|s| format!("{} {}", s.name, s.encoding)).collect();
    assert!(schemas.iter().any(|s| s == "sensor_msgs/msg/JointState ros2msg"), "{schemas:?}");
    assert!(schemas.iter().any(|s| s == "sensor_msgs/msg/CompressedImage ros2msg"));
    let topics: Vec<&str> = summary.channels.values().map(|c| c.topic.as_str()).collect();
    for t in ["/observation/state", "/observation/images/top", "/action", "/task"] {
        assert!(topics.contains(&t), "{topics:?}");
    }
    Ok(())
}

/// A recording made elsewhere: JointState at 100 Hz for state and action, no maq metadata.
#[test]
fn a_foreign_recording_is_aligned_at_the_requested_fps() -> Result<(), Box<dyn std::error::Error>> {
    let mut w = mcap::Writer::new(Cursor::new(Vec::new()))?;
    let schema = w.add_schema(
        "sensor_msgs/msg/JointState",
        "ros2msg",
        b"std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
    )?;
    let state = w.add_channel(schema, "/observation/state", "cdr", &BTreeMap::new())?;
    let action = w.add_channel(schema, "/action", "cdr", &BTreeMap::new())?;
    for i in 0..100u64 {
        let t = 5_000_000_000 + i * 10_000_000; // 100 Hz
        for (ch, v) in [(state, i as f64), (action, -(i as f64))] {
            let msg = JointState { header: Header::at_nanos(t), position: vec![v, 2.0 * v], ..Default::default() };
            w.write_to_known_channel(
                &mcap::records::MessageHeader { channel_id: ch, sequence: i as u32, log_time: t, publish_time: t },
                &msg.encode(),
            )?;
        }
    }
    w.finish()?;
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("bag.mcap");
    std::fs::write(&path, w.into_inner().into_inner())?;
    let features = vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![2] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![2] },
    ];
    let ds = read_mcap(&path, &ReadOptions { fps: Some(50.0), features: Some(features.clone()) })?;
    let ep = ds.episode(0)?;
    assert_eq!(ep.frames, 50, "0.99 s of data at 50 Hz");
    let FrameValues::F32(s) = &ep.values[0].1 else { panic!("state is f32") };
    assert_eq!(&s[..6], &[0.0, 0.0, 2.0, 4.0, 4.0, 8.0], "every other 100 Hz message");

    // Without the fps, or with a feature whose topic is absent, the error says what is missing.
    let e = read_mcap(&path, &ReadOptions { fps: None, features: Some(features.clone()) }).unwrap_err().to_string();
    assert!(e.contains("bag.mcap") && e.contains("fps"), "{e}");
    let mut more = features;
    more.push(Feature { name: "observation.images.top".into(), kind: FeatureKind::Visual, shape: vec![3, 2, 2] });
    let e = read_mcap(&path, &ReadOptions { fps: Some(50.0), features: Some(more) }).unwrap_err().to_string();
    assert!(e.contains("/observation/images/top"), "{e}");
    // A JointState whose length does not match the feature.
    let short = vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![3] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![2] },
    ];
    let e = read_mcap(&path, &ReadOptions { fps: Some(50.0), features: Some(short) }).unwrap_err().to_string();
    assert!(e.contains("/observation/state") && e.contains("2 positions"), "{e}");
    Ok(())
}

#[test]
fn corrupt_files_give_errors_not_panics() -> Result<(), Box<dyn std::error::Error>> {
    use rand::{Rng, SeedableRng};
    let ds = InMemoryDataset::new(features(), 50.0, vec![episode(0, 3)])?;
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("x.mcap");
    write_mcap(&path, &ds)?;
    let good = std::fs::read(&path)?;
    let bad = dir.path().join("bad.mcap");
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    for trial in 0..1000 {
        let mut bytes = good.clone();
        if trial % 2 == 0 {
            bytes.truncate(rng.random_range(0..good.len()));
        } else {
            for _ in 0..8 {
                let i = rng.random_range(0..bytes.len());
                bytes[i] = rng.random();
            }
        }
        std::fs::write(&bad, &bytes)?;
        if let Err(e) = read_mcap(&bad, &no_options()) {
            assert!(e.to_string().contains("bad.mcap"), "{e}");
        }
    }
    std::fs::write(&bad, b"not an mcap file at all")?;
    assert!(read_mcap(&bad, &no_options()).unwrap_err().to_string().contains("bad.mcap"));
    assert!(read_mcap(&dir.path().join("missing.mcap"), &no_options()).unwrap_err().to_string().contains("missing.mcap"));
    Ok(())
}
