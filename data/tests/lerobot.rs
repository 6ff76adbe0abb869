//! LeRobot v3.0 datasets: the fixture written by the real lerobot (scripts/gen_lerobot_dataset_fixture.py)
//! read exactly, round trips through `write_lerobot` and MCAP, and bad datasets rejected with errors that
//! name the fault.

use std::path::{Path, PathBuf};

use maq::{Feature, FeatureKind};
use maq_data::{
    compute_stats, read_lerobot, read_mcap, write_lerobot, write_mcap, Episode, EpisodeDataset, FrameValues, InMemoryDataset,
    LeRobotDataset, LeRobotOptions, ReadOptions,
};

type TestResult = Result<(), Box<dyn std::error::Error>>;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/lerobot_v3/dataset")
}

fn expected() -> serde_json::Value {
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/lerobot_v3/expected.json")).expect("expected.json");
    serde_json::from_str(&text).expect("expected.json parses")
}

fn values<'a>(ep: &'a Episode, name: &str) -> &'a FrameValues {
    &ep.values.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("no feature {name}")).1
}

fn flat_f32(v: &serde_json::Value) -> Vec<f32> {
    v.as_array().unwrap().iter().flat_map(|row| row.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32)).collect()
}

/// CHW frames of nested JSON arrays → flat u8.
fn flat_u8(v: &serde_json::Value) -> Vec<u8> {
    fn walk(v: &serde_json::Value, out: &mut Vec<u8>) {
        match v {
            serde_json::Value::Array(items) => items.iter().for_each(|i| walk(i, out)),
            x => out.push(x.as_u64().unwrap() as u8),
        }
    }
    let mut out = Vec::new();
    walk(v, &mut out);
    out
}

fn no_options() -> LeRobotOptions {
    LeRobotOptions::default()
}

#[test]
fn lerobot_fixture_reads_exactly() -> TestResult {
    let ds = read_lerobot(&fixture(), &no_options())?;
    let want = expected();
    assert_eq!(ds.fps(), 10.0);
    assert_eq!(
        ds.features(),
        &[
            Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![3] },
            Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![2] },
            Feature { name: "observation.images.cam".into(), kind: FeatureKind::Visual, shape: vec![3, 8, 10] },
        ]
    );
    let episodes = want["episodes"].as_array().unwrap();
    assert_eq!(ds.num_episodes(), episodes.len());
    for (e, want) in episodes.iter().enumerate() {
        let ep = ds.episode(e)?;
        assert_eq!(ep.frames as u64, want["frames"].as_u64().unwrap(), "episode {e} boundary");
        assert_eq!(ep.task.as_deref(), want["task"].as_str(), "episode {e} task");
        assert!(ep.stages.is_none());
        for name in ["observation.state", "action"] {
            assert_eq!(values(&ep, name), &FrameValues::F32(flat_f32(&want[name])), "episode {e} {name}");
        }
        assert_eq!(values(&ep, "observation.images.cam"), &FrameValues::U8(flat_u8(&want["observation.images.cam"])), "episode {e} image");
    }
    Ok(())
}

#[test]
fn lazy_dataset_matches_the_in_memory_read_and_filters_features() -> TestResult {
    let all = read_lerobot(&fixture(), &no_options())?;
    let lazy = LeRobotDataset::open(&fixture(), &no_options())?;
    // Out of order, and twice, so the cache is exercised.
    for e in [2, 0, 2, 1] {
        assert_eq!(lazy.episode(e)?.values, all.episode(e)?.values, "episode {e}");
    }
    assert!(lazy.episode(3).is_err());
    let only = LeRobotOptions { features: Some(vec!["action".into()]), ..Default::default() };
    let ds = LeRobotDataset::open(&fixture(), &only)?;
    assert_eq!(ds.features().iter().map(|f| f.name.as_str()).collect::<Vec<_>>(), ["action"]);
    assert_eq!(ds.episode(1)?.values.len(), 1);
    let err =
        LeRobotDataset::open(&fixture(), &LeRobotOptions { features: Some(vec!["observation.velocity".into()]), ..Default::default() })
            .err()
            .expect("unknown feature");
    assert!(err.to_string().contains("no feature 'observation.velocity'"), "{err}");
    Ok(())
}

fn assert_same(a: &dyn EpisodeDataset, b: &dyn EpisodeDataset) -> TestResult {
    assert_eq!(a.features(), b.features());
    assert_eq!(a.fps(), b.fps());
    assert_eq!(a.num_episodes(), b.num_episodes());
    for e in 0..a.num_episodes() {
        let (x, y) = (a.episode(e)?, b.episode(e)?);
        assert_eq!(x.frames, y.frames, "episode {e}");
        assert_eq!((a.episode_frames(e)?, b.episode_frames(e)?), (x.frames, y.frames), "episode {e}'s recorded length");
        assert_eq!(x.task, y.task, "episode {e}");
        assert_eq!(x.values, y.values, "episode {e}");
    }
    Ok(())
}

#[test]
fn fixture_round_trips_through_write_lerobot() -> TestResult {
    let ds = read_lerobot(&fixture(), &no_options())?;
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("copy");
    write_lerobot(&out, &ds)?;
    assert_same(&ds, &read_lerobot(&out, &no_options())?)?;
    // Nothing but the dataset is left beside it, and an existing target is not overwritten.
    assert_eq!(std::fs::read_dir(dir.path())?.count(), 1);
    let err = write_lerobot(&out, &ds).expect_err("target exists");
    assert!(err.to_string().contains("already exists"), "{err}");
    let stats: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("meta/stats.json"))?)?;
    assert_eq!(stats["observation.images.cam"]["mean"].as_array().unwrap().len(), 3, "per-channel image stats (3, 1, 1)");
    assert_eq!(stats["action"]["count"][0], 19);
    Ok(())
}

/// Mean, std, min and max as LeRobot computed them into the fixture's meta/stats.json: its definitions,
/// images included (the episodes are short enough that LeRobot's image sampling takes every frame). Its
/// q01 / q99 are averages of per-episode quantiles, so they are not compared (see maq_data's stats).
#[test]
fn statistics_match_lerobots_stats_json() -> TestResult {
    let ds = LeRobotDataset::open(&fixture(), &no_options())?;
    let ours = compute_stats(&ds, &mut || {})?;
    let mut theirs: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture().join("meta/stats.json"))?)?;
    // LeRobot 0.4.4, which wrote the fixture, squares uint8 pixels before it promotes them, so the image std it
    // records has overflowed (0.017 here for uniform noise; lerobot#3682, fixed by #3697): the camera's std is
    // compared with its pixels' std, computed here from the fixture's expected pixels.
    let pixels: Vec<u8> = expected()["episodes"].as_array().unwrap().iter().flat_map(|e| flat_u8(&e["observation.images.cam"])).collect();
    let plane = 8 * 10;
    let channel_std = |c: usize| -> f64 {
        let v: Vec<f64> =
            pixels.chunks(3 * plane).flat_map(|frame| &frame[c * plane..(c + 1) * plane]).map(|&p| p as f64 / 255.0).collect();
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
    };
    theirs["observation.images.cam"]["std"] = serde_json::json!([channel_std(0), channel_std(1), channel_std(2)]);
    for f in ds.features() {
        let s = &ours[&f.name];
        assert_eq!(theirs[&f.name]["count"][0], s.count, "{}", f.name);
        for (stat, values) in [("mean", &s.mean), ("std", &s.std), ("min", &s.min), ("max", &s.max)] {
            let want = numbers(&theirs[&f.name][stat]);
            assert_eq!(want.len(), values.len(), "{} {stat}", f.name);
            for (x, y) in values.iter().zip(&want) {
                assert!((x - y).abs() <= 1e-6 * (1.0 + y.abs()), "{} {stat}: {values:?} vs LeRobot's {want:?}", f.name);
            }
        }
    }
    Ok(())
}

/// The numbers of a nested JSON array, in order (images' statistics are nested (3, 1, 1)).
fn numbers(v: &serde_json::Value) -> Vec<f32> {
    match v {
        serde_json::Value::Array(items) => items.iter().flat_map(numbers).collect(),
        n => vec![n.as_f64().unwrap_or_else(|| panic!("{n} is not a number")) as f32],
    }
}

/// A maq dataset with what LeRobot stores differently: a shape-[1] feature (a plain number column), float
/// images, and, when `untasked`, an episode without a task.
fn synthetic(untasked: bool) -> InMemoryDataset {
    let features = vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![2] },
        Feature { name: "observation.environment_state".into(), kind: FeatureKind::Env, shape: vec![1] },
        Feature { name: "observation.images.top".into(), kind: FeatureKind::Visual, shape: vec![3, 4, 6] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![3] },
    ];
    let episode = |e: usize, n: usize| Episode {
        frames: n,
        task: (!untasked || e != 1).then(|| format!("task {}", e % 2)),
        stages: None,
        values: vec![
            ("observation.state".into(), FrameValues::F32((0..n * 2).map(|i| (e * 100 + i) as f32 * 0.37 - 3.0).collect())),
            ("observation.environment_state".into(), FrameValues::F32((0..n).map(|i| i as f32 * -1.5).collect())),
            ("observation.images.top".into(), FrameValues::U8((0..n * 72).map(|i| ((i * 31 + e * 7) % 256) as u8).collect())),
            ("action".into(), FrameValues::F32((0..n * 3).map(|i| (i as f32).sin()).collect())),
        ],
    };
    InMemoryDataset::new(features, 30.0, vec![episode(0, 4), episode(1, 3), episode(2, 5)]).expect("valid dataset")
}

#[test]
fn synthetic_dataset_round_trips_through_write_lerobot() -> TestResult {
    let ds = synthetic(true);
    let dir = tempfile::tempdir()?;
    write_lerobot(&dir.path().join("ds"), &ds)?;
    assert_same(&ds, &read_lerobot(&dir.path().join("ds"), &no_options())?)
}

#[test]
fn mcap_to_lerobot_to_mcap_is_lossless() -> TestResult {
    // Every episode has a task: an MCAP episode without one takes the file's first task.
    let ds = synthetic(false);
    let dir = tempfile::tempdir()?;
    let mcap_in = dir.path().join("in.mcap");
    write_mcap(&mcap_in, &ds)?;
    let from_mcap = read_mcap(&mcap_in, &ReadOptions { fps: None, features: None })?;
    let lerobot = dir.path().join("lerobot");
    write_lerobot(&lerobot, &from_mcap)?;
    let from_lerobot = read_lerobot(&lerobot, &no_options())?;
    assert_same(&ds, &from_lerobot)?;
    let mcap_out = dir.path().join("out.mcap");
    write_mcap(&mcap_out, &from_lerobot)?;
    assert_same(&ds, &read_mcap(&mcap_out, &ReadOptions { fps: None, features: None })?)
}

#[test]
fn features_lerobot_would_misread_are_refused() -> TestResult {
    let ep = Episode {
        frames: 1,
        task: None,
        stages: None,
        values: vec![("joints".into(), FrameValues::F32(vec![1.0])), ("action".into(), FrameValues::F32(vec![0.0]))],
    };
    let features = vec![
        Feature { name: "joints".into(), kind: FeatureKind::State, shape: vec![1] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![1] },
    ];
    let ds = InMemoryDataset::new(features, 10.0, vec![ep])?;
    let dir = tempfile::tempdir()?;
    let err = write_lerobot(&dir.path().join("out"), &ds).expect_err("misnamed feature");
    assert!(err.to_string().contains("'joints'") && err.to_string().contains("observation.state"), "{err}");
    assert_eq!(std::fs::read_dir(dir.path())?.count(), 0, "a failed write leaves nothing behind");
    Ok(())
}

/// A copy of the fixture to break.
fn copy_fixture() -> Result<(tempfile::TempDir, PathBuf), Box<dyn std::error::Error>> {
    fn copy(from: &Path, to: &Path) -> std::io::Result<()> {
        std::fs::create_dir_all(to)?;
        for entry in std::fs::read_dir(from)? {
            let entry = entry?;
            if entry.file_type()?.is_dir() {
                copy(&entry.path(), &to.join(entry.file_name()))?;
            } else {
                std::fs::copy(entry.path(), to.join(entry.file_name()))?;
            }
        }
        Ok(())
    }
    let dir = tempfile::tempdir()?;
    let root = dir.path().join("ds");
    copy(&fixture(), &root)?;
    Ok((dir, root))
}

fn edit_info(root: &Path, edit: impl FnOnce(&mut serde_json::Value)) -> TestResult {
    let path = root.join("meta/info.json");
    let mut info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path)?)?;
    edit(&mut info);
    std::fs::write(&path, serde_json::to_string(&info)?)?;
    Ok(())
}

fn open_err(root: &Path) -> String {
    match read_lerobot(root, &no_options()) {
        Ok(_) => panic!("{} read without error", root.display()),
        Err(e) => e.to_string(),
    }
}

/// A value outside the range meta/stats.json records is refused, naming where it is: parquet files carry no
/// checksum of its values, so a damaged float that still decodes (an action read as 4555 after 8 bytes of
/// a data file were flipped, where stats.json records −0.10 to 0.15) would otherwise be trained on.
#[test]
fn values_outside_the_recorded_range_are_refused() -> TestResult {
    let (_dir, root) = copy_fixture()?;
    read_lerobot(&root, &no_options())?;
    let path = root.join("meta/stats.json");
    let mut stats: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path)?)?;
    // The recorded maximum of the action's first dimension, lowered below the data's (its minimum, say).
    let lowest = stats["action"]["min"][0].clone();
    stats["action"]["max"][0] = lowest;
    std::fs::write(&path, serde_json::to_string(&stats)?)?;
    let err = open_err(&root);
    assert!(
        err.contains("file-000.parquet")
            && err.contains("column 'action' [0]")
            && err.contains("outside the range")
            && err.contains("meta/stats.json"),
        "{err}"
    );
    // Without a stats.json there is nothing to check against, and the data read as before.
    std::fs::remove_file(&path)?;
    read_lerobot(&root, &no_options())?;
    Ok(())
}

#[test]
fn corrupt_info_json_is_named() -> TestResult {
    let (_dir, root) = copy_fixture()?;
    let text = std::fs::read_to_string(root.join("meta/info.json"))?;
    std::fs::write(root.join("meta/info.json"), &text[..text.len() / 2])?;
    let err = open_err(&root);
    assert!(err.contains("meta/info.json") && err.contains("not a LeRobot info.json"), "{err}");
    Ok(())
}

#[test]
fn older_codebase_versions_are_refused() -> TestResult {
    let (_dir, root) = copy_fixture()?;
    edit_info(&root, |i| i["codebase_version"] = "v2.1".into())?;
    let err = open_err(&root);
    assert!(err.contains("'v2.1'") && err.contains("v3.0"), "{err}");
    Ok(())
}

#[test]
fn wrong_shape_names_feature_episode_and_file() -> TestResult {
    let (_dir, root) = copy_fixture()?;
    edit_info(&root, |i| i["features"]["observation.state"]["shape"] = serde_json::json!([4]))?;
    let err = open_err(&root);
    assert!(
        err.contains("file-000.parquet")
            && err.contains("episode 0, frame 0, column 'observation.state'")
            && err.contains("3 values")
            && err.contains("[4]"),
        "{err}"
    );
    Ok(())
}

#[test]
fn wrong_image_size_is_named() -> TestResult {
    let (_dir, root) = copy_fixture()?;
    edit_info(&root, |i| i["features"]["observation.images.cam"]["shape"] = serde_json::json!([10, 8, 3]))?;
    let err = open_err(&root);
    assert!(err.contains("column 'observation.images.cam'") && err.contains("3×8×10") && err.contains("3×10×8"), "{err}");
    Ok(())
}

/// Cameras are RGB: another channel count is refused when the dataset opens (a video decodes to RGB only).
#[test]
fn cameras_that_are_not_rgb_are_refused() -> TestResult {
    let (_dir, root) = copy_fixture()?;
    edit_info(&root, |i| i["features"]["observation.images.cam"]["shape"] = serde_json::json!([8, 10, 4]))?;
    let err = LeRobotDataset::open(&root, &no_options()).err().expect("4 channels").to_string();
    assert!(err.contains("camera 'observation.images.cam' has 4 channels"), "{err}");
    Ok(())
}

#[test]
fn missing_column_is_named() -> TestResult {
    let (_dir, root) = copy_fixture()?;
    // info.json promises a feature the data files do not hold.
    edit_info(&root, |i| {
        i["features"]["observation.environment_state"] = serde_json::json!({"dtype": "float32", "shape": [2], "names": null})
    })?;
    let err = open_err(&root);
    assert!(err.contains("data/chunk-000/file-000.parquet") && err.contains("no column 'observation.environment_state'"), "{err}");
    Ok(())
}

#[test]
fn unknown_dtype_is_named() -> TestResult {
    let (_dir, root) = copy_fixture()?;
    edit_info(&root, |i| i["features"]["action"]["dtype"] = "complex64".into())?;
    let err = open_err(&root);
    assert!(err.contains("'action'") && err.contains("unknown dtype 'complex64'"), "{err}");
    Ok(())
}

#[test]
fn duplicated_episodes_are_refused() -> TestResult {
    let (_dir, root) = copy_fixture()?;
    let episodes = root.join("meta/episodes/chunk-000");
    std::fs::copy(episodes.join("file-000.parquet"), episodes.join("file-001.parquet"))?;
    let err = open_err(&root);
    assert!(err.contains("episode index 0 appears twice"), "{err}");
    Ok(())
}

/// Replaces the fixture's episodes file by one listing `episodes` as (episode_index, length), all in data file 0.
fn write_episodes(root: &Path, episodes: &[(i64, i64)]) -> TestResult {
    use parquet::data_type::Int64Type;
    use parquet::file::writer::SerializedFileWriter;
    let schema = "message schema { required int64 episode_index; required int64 length; required int64 data/chunk_index; required int64 data/file_index; }";
    let schema = std::sync::Arc::new(parquet::schema::parser::parse_message_type(schema)?);
    let file = std::fs::File::create(root.join("meta/episodes/chunk-000/file-000.parquet"))?;
    let mut writer = SerializedFileWriter::new(file, schema, Default::default())?;
    let mut group = writer.next_row_group()?;
    let columns: [Vec<i64>; 4] =
        [episodes.iter().map(|e| e.0).collect(), episodes.iter().map(|e| e.1).collect(), vec![0; episodes.len()], vec![0; episodes.len()]];
    for values in columns {
        let mut column = group.next_column()?.expect("four columns");
        column.typed::<Int64Type>().write_batch(&values, None, None)?;
        column.close()?;
    }
    group.close()?;
    writer.close()?;
    Ok(())
}

#[test]
fn episode_index_gaps_are_refused() -> TestResult {
    let (_dir, root) = copy_fixture()?;
    write_episodes(&root, &[(0, 5), (2, 6)])?;
    let err = open_err(&root);
    assert!(
        err.contains("meta/episodes/chunk-000/file-000.parquet") && err.contains("episode index 2 follows a gap: expected episode 1"),
        "{err}"
    );
    // Episodes that are numbered right but disagree with the data rows are caught when read.
    write_episodes(&root, &[(0, 5), (1, 7), (2, 6)])?;
    let err = open_err(&root);
    assert!(err.contains("episode 1 has 8 frames, meta/episodes says 7"), "{err}");
    Ok(())
}

#[test]
fn episodes_missing_from_the_metadata_are_named() -> TestResult {
    let (_dir, root) = copy_fixture()?;
    write_episodes(&root, &[(0, 5), (1, 8)])?;
    let err = open_err(&root);
    assert!(err.contains("meta/info.json: total_episodes is 3") && err.contains("meta/episodes lists 2"), "{err}");
    Ok(())
}

#[test]
fn truncated_parquet_is_an_error_not_a_panic() -> TestResult {
    for file in ["meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet", "data/chunk-000/file-000.parquet"] {
        let (_dir, root) = copy_fixture()?;
        let path = root.join(file);
        let bytes = std::fs::read(&path)?;
        for cut in [0, 8, bytes.len() / 2, bytes.len() - 9] {
            std::fs::write(&path, &bytes[..cut])?;
            let err = open_err(&root);
            assert!(err.contains(file), "{file} cut at {cut}: {err}");
        }
    }
    Ok(())
}

#[cfg(not(feature = "video"))]
#[test]
fn video_features_need_the_video_build() -> TestResult {
    let (_dir, root) = copy_fixture()?;
    edit_info(&root, |i| {
        i["features"]["observation.images.cam"]["dtype"] = "video".into();
        i["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4".into();
    })?;
    let err = open_err(&root);
    assert!(err.contains("'observation.images.cam' is stored as video") && err.contains("--features video"), "{err}");
    // Leaving the camera out reads the rest.
    let only = LeRobotOptions { features: Some(vec!["observation.state".into(), "action".into()]), ..Default::default() };
    assert_eq!(read_lerobot(&root, &only)?.num_episodes(), 3);
    Ok(())
}

/// The camera of fixtures/lerobot_v3/video is an AV1 mp4 as LeRobot records it (both episodes in one file);
/// maq's ffmpeg decoding must match LeRobot's own decoding frame for frame, up to YUV-to-RGB rounding.
#[cfg(feature = "video")]
#[test]
fn video_cameras_decode_as_lerobot_decodes_them() -> TestResult {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/lerobot_v3");
    let want = std::fs::read(root.join("video_frames.u8"))?;
    let ds = read_lerobot(&root.join("video"), &no_options())?;
    let cam = ds.features().iter().find(|f| f.name == "observation.images.cam").expect("camera");
    assert_eq!(cam.shape, [3, 32, 32]);
    let frame = 3 * 32 * 32;
    let mut offset = 0;
    for (e, (frames, task)) in [(4, "pick the cube"), (6, "push the cube left")].into_iter().enumerate() {
        let ep = ds.episode(e)?;
        assert_eq!((ep.frames, ep.task.as_deref()), (frames, Some(task)));
        let FrameValues::U8(got) = values(&ep, "observation.images.cam") else { panic!("u8 frames") };
        for k in 0..frames {
            let (a, b) = (&got[k * frame..(k + 1) * frame], &want[(offset + k) * frame..(offset + k + 1) * frame]);
            let max = a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).max().unwrap_or(0);
            // Debian's ffmpeg (libdav1d) gives exactly LeRobot's frames here; a frame from the wrong time differs by
            // about 60 on average (the gradients move fast).
            assert!(max <= 3, "episode {e} frame {k}: max |maq - LeRobot| = {max}");
        }
        offset += frames;
    }
    // As a sampler reads them from a dataset whose decoded videos do not fit in the cache (none does here):
    // each frame alone, decoded from its own time in the file.
    let lazy = LeRobotDataset::open(&root.join("video"), &LeRobotOptions { cache_bytes: Some(0), ..Default::default() })?;
    let cam = lazy.features().iter().position(|f| f.name == "observation.images.cam").expect("camera");
    let mut offset = 0;
    for e in 0..lazy.num_episodes() {
        for k in 0..lazy.episode_frames(e)? {
            let FrameValues::U8(got) = lazy.feature_frames(e, cam, k..k + 1)? else { panic!("u8 frames") };
            let b = &want[(offset + k) * frame..(offset + k + 1) * frame];
            let max = got.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).max().unwrap_or(0);
            assert!(got.len() == frame && max <= 3, "episode {e} frame {k} alone: max |maq - LeRobot| = {max}");
        }
        offset += lazy.episode_frames(e)?;
    }
    // As the sampler reads a batch: several samples' frames, out of order, decoded by one process.
    let first = [0, 4]; // each episode's first frame in the file
    let cam_frames = |e: usize, range: std::ops::Range<usize>| {
        let mut frames = vec![0..1; lazy.features().len()];
        frames[cam] = range;
        maq_data::SampleRead { episode: e, frames }
    };
    let reads = [cam_frames(1, 3..5), cam_frames(0, 0..1), cam_frames(1, 0..1), cam_frames(0, 2..4)];
    let samples = lazy.read_samples(&reads)?;
    assert_eq!(samples.len(), reads.len());
    for (read, sample) in reads.iter().zip(&samples) {
        let FrameValues::U8(got) = &sample.values[cam] else { panic!("u8 frames") };
        let range = &read.frames[cam];
        let b = &want[(first[read.episode] + range.start) * frame..(first[read.episode] + range.end) * frame];
        let max = got.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).max().unwrap_or(0);
        assert!(got.len() == b.len() && max <= 3, "episode {} frames {range:?} in a batch: max |maq - LeRobot| = {max}", read.episode);
        assert_eq!(sample.task, lazy.episode_task(read.episode)?);
    }
    Ok(())
}
