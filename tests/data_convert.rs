//! `maq data convert` and `maq data info` on LeRobot v3.0 datasets (the fixture written by lerobot 0.4.4).

use std::path::Path;
use std::process::{Command, Output};

fn maq(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_maq")).args(args).env("RAYON_NUM_THREADS", "1").output().expect("run maq")
}

fn ok(args: &[&str]) -> String {
    let out = maq(args);
    assert!(out.status.success(), "maq {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn fails(args: &[&str]) -> String {
    let out = maq(args);
    assert!(!out.status.success(), "maq {args:?} should fail");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn fixture() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/lerobot_v3/dataset").display().to_string()
}

#[test]
fn convert_lerobot_to_mcap_and_back() {
    let dir = tempfile::tempdir().unwrap();
    let mcap = dir.path().join("ds.mcap").display().to_string();
    let back = dir.path().join("back").display().to_string();
    assert!(ok(&["data", "convert", &fixture(), &mcap]).contains("3 episodes, 19 frames at 10 fps"));
    assert!(ok(&["data", "convert", &mcap, &back]).contains("3 episodes, 19 frames at 10 fps"));
    let info = |path: &str| -> serde_json::Value { serde_json::from_str(&ok(&["data", "info", path, "--json"])).expect("one JSON object") };
    let (a, b, c) = (info(&fixture()), info(&mcap), info(&back));
    assert_eq!(a["episode_frames"], serde_json::json!([5, 8, 6]));
    for key in ["fps", "episode_frames", "features"] {
        assert_eq!(a[key], b[key], "{key}: LeRobot fixture vs MCAP");
        assert_eq!(a[key], c[key], "{key}: LeRobot fixture vs LeRobot written by maq");
    }
}

#[test]
fn convert_refuses_what_it_cannot_do() {
    let dir = tempfile::tempdir().unwrap();
    let err = fails(&["data", "convert", &fixture(), &dir.path().join("out").display().to_string()]);
    assert!(err.contains("OUT is an MCAP file") && err.contains("must be a .mcap file"), "{err}");
    // An existing MCAP file is replaced only with --overwrite; an MCAP file converts to a directory, never
    // to another MCAP file.
    let mcap = dir.path().join("ds.MCAP").display().to_string();
    ok(&["data", "convert", &fixture(), &mcap]);
    let err = fails(&["data", "convert", &fixture(), &mcap]);
    assert!(err.contains("exists") && err.contains("--overwrite"), "{err}");
    ok(&["data", "convert", &fixture(), &mcap, "--overwrite"]);
    let err = fails(&["data", "convert", &mcap, &dir.path().join("again.mcap").display().to_string()]);
    assert!(err.contains("LeRobot dataset directory"), "{err}");
    assert!(!dir.path().join("again.mcap").exists(), "nothing written");
    // maq's own MCAP at another rate than its own: refused (its episodes are counted at 10 fps), not read
    // as one long episode.
    let err = fails(&["data", "info", &mcap, "--fps", "30"]);
    assert!(err.contains("recorded by maq at 10 fps"), "{err}");
    assert!(ok(&["data", "info", &mcap, "--fps", "10"]).contains("3 episodes"));
    let err = fails(&["data", "info", &fixture(), "--fps", "30"]);
    assert!(err.contains("LeRobot dataset at 10 fps"), "{err}");
    let err = fails(&["data", "info", &dir.path().display().to_string()]);
    assert!(err.contains("without meta/info.json"), "{err}");
    // Only the action: a feature filter that leaves the camera out.
    let out = ok(&["data", "info", &fixture(), "--feature", "action", "--json"]);
    let info: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(info["features"].as_array().unwrap().len(), 1);
}
