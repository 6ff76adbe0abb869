//! `maq inspect routing`: a trace file in, PNG plots out, their paths printed.

use std::path::{Path, PathBuf};
use std::process::Command;

use maq_eval::{RoutingTrace, TraceRow};

fn maq(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_maq")).args(args).env("RAYON_NUM_THREADS", "1").output().expect("run maq")
}

/// Two tasks × two episodes, N = 4, three stages; query `stage + 1` dominates each stage.
fn trace() -> RoutingTrace {
    let mut t = RoutingTrace::default();
    for (episode, task) in [(0, "insertion"), (1, "insertion"), (2, "transfer"), (3, "transfer")] {
        for step in 0..30 {
            let stage = step / 10;
            let mut gates = vec![0.1f32; 4];
            gates[stage + 1] = 0.7;
            t.push(TraceRow { episode, step, task: task.into(), stage: Some(["reach", "grasp", "lift"][stage].into()), gates });
        }
    }
    t
}

fn png_size(path: &Path) -> (u32, u32) {
    image::image_dimensions(path).unwrap_or_else(|e| panic!("{}: not a PNG: {e}", path.display()))
}

#[test]
fn inspect_routing_writes_the_plots_and_prints_their_paths() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("trace.csv");
    trace().write_csv(&csv).unwrap();
    let names = dir.path().join("names.txt");
    std::fs::write(&names, "idle\nreach\ngrasp\nlift\n").unwrap();
    let out = dir.path().join("plots");
    let run =
        maq(&["inspect", "routing", "--trace", csv.to_str().unwrap(), "--out", out.to_str().unwrap(), "--names", names.to_str().unwrap()]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let printed: Vec<PathBuf> = String::from_utf8(run.stdout).unwrap().lines().map(PathBuf::from).collect();
    let expected: Vec<PathBuf> =
        ["query_usage.png", "gates_insertion_ep0.png", "gates_transfer_ep2.png"].iter().map(|f| out.join(f)).collect();
    assert_eq!(printed, expected);
    assert_eq!(png_size(&expected[0]), (900, 420));
    assert_eq!(png_size(&expected[1]), (900, 420));
    // Each stage has its own dominant query: a perfect agreement, reported per task.
    let stderr = String::from_utf8(run.stderr).unwrap();
    assert!(stderr.contains("insertion: dominant query vs stage over 60 chunks: NMI 1.000, purity 1.000"), "{stderr}");

    // JSON traces too; --episodes 2 plots both episodes of each task.
    let json = dir.path().join("trace.json");
    trace().write_json(&json).unwrap();
    let out2 = dir.path().join("plots2");
    let run = maq(&["inspect", "routing", "--trace", json.to_str().unwrap(), "--out", out2.to_str().unwrap(), "--episodes", "2"]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    assert_eq!(String::from_utf8(run.stdout).unwrap().lines().count(), 5);
    assert!(out2.join("gates_transfer_ep3.png").is_file());
}

#[test]
fn inspect_routing_fails_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("plots");
    let fail = |args: &[&str]| {
        let run = maq(args);
        assert!(!run.status.success(), "maq {args:?} succeeded");
        String::from_utf8(run.stderr).unwrap()
    };
    let missing = dir.path().join("missing.csv");
    let err = fail(&["inspect", "routing", "--trace", missing.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(err.starts_with("error: ") && err.contains("missing.csv"), "{err}");

    let txt = dir.path().join("trace.txt");
    std::fs::write(&txt, "x").unwrap();
    let err = fail(&["inspect", "routing", "--trace", txt.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(err.contains("trace.txt: a routing trace is a .csv or .json file"), "{err}");

    let csv = dir.path().join("trace.csv");
    trace().write_csv(&csv).unwrap();
    let names = dir.path().join("names.txt");
    std::fs::write(&names, "a\nb\n").unwrap();
    let err =
        fail(&["inspect", "routing", "--trace", csv.to_str().unwrap(), "--out", out.to_str().unwrap(), "--names", names.to_str().unwrap()]);
    assert!(err.contains("2 query names given for 4 queries"), "{err}");
    assert!(!out.exists(), "nothing is written for a rejected request");

    let help = maq(&["inspect", "routing", "--help"]);
    let help = String::from_utf8(help.stdout).unwrap();
    assert!(help.contains("--trace") && help.contains("--names") && help.contains("query_usage.png"), "{help}");
}
