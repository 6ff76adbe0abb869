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

/// A metrics.csv as the trainer writes it: `steps` rows, the L1 falling, val_l1 every 10 steps (if `val`).
fn metrics_csv(path: &Path, steps: usize, val: bool) {
    let mut text = String::from(if val {
        "step,loss,l1,kl,lr_factor,grad_norm,seconds,val_l1\n"
    } else {
        "step,loss,l1,kl,lr_factor,grad_norm,seconds\n"
    });
    for s in 0..steps {
        let l1 = 1.0 / (1.0 + s as f64 / 10.0);
        text += &format!("{s},{},{l1},0.01,1,1,0.05", l1 + 0.01);
        if val {
            text += &if s % 10 == 9 { format!(",{}", 0.2 + 0.5 / (1.0 + s as f64)) } else { ",".into() };
        }
        text += "\n";
    }
    std::fs::write(path, text).unwrap();
}

#[test]
fn inspect_metrics_overlays_runs_and_reports_when_validation_is_flat() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.csv"), dir.path().join("b.csv"));
    metrics_csv(&a, 100, true);
    metrics_csv(&b, 60, false);
    let out = dir.path().join("curves");
    let run = maq(&[
        "inspect",
        "metrics",
        "--metrics",
        a.to_str().unwrap(),
        "--label",
        "seed 0",
        "--metrics",
        b.to_str().unwrap(),
        "--label",
        "seed 1",
        "--out",
        out.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8(run.stderr).unwrap();
    assert!(run.status.success(), "{stderr}");
    assert_eq!(String::from_utf8(run.stdout).unwrap().trim(), out.join("loss_curves.png").display().to_string());
    assert_eq!(png_size(&out.join("loss_curves.png")), (900, 460));
    // val_l1 = 0.2 + 0.5 / step: best 0.205 at 100; within 5 % (≤ 0.21525) from step 40 (0.2125), not 30 (0.2167).
    assert!(stderr.contains("seed 0: 100 steps, training l1 "), "{stderr}");
    assert!(
        stderr.contains("validation L1 best 0.2050 at step 100, final 0.2050 at step 100, flat (within 5 % of best) from step 40"),
        "{stderr}"
    );
    assert!(stderr.contains("seed 1: 60 steps") && stderr.contains("no validation L1 (train with --val-dataset)"), "{stderr}");
    let run = maq(&["inspect", "metrics", "--metrics", a.to_str().unwrap(), "--out", out.to_str().unwrap(), "--flat-tolerance", "0.2"]);
    assert!(String::from_utf8(run.stderr).unwrap().contains("flat (within 20 % of best) from step 20"));
}

#[test]
fn inspect_metrics_fails_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("curves");
    let fail = |args: &[&str]| {
        let run = maq(args);
        assert!(!run.status.success(), "maq {args:?} succeeded");
        String::from_utf8(run.stderr).unwrap()
    };
    let a = dir.path().join("a.csv");
    metrics_csv(&a, 20, true);
    let err =
        fail(&["inspect", "metrics", "--metrics", a.to_str().unwrap(), "--label", "x", "--label", "y", "--out", out.to_str().unwrap()]);
    assert!(err.contains("2 --label for 1 --metrics"), "{err}");
    let missing = dir.path().join("missing");
    let err = fail(&["inspect", "metrics", "--metrics", missing.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(err.contains("missing") && err.contains("cannot read"), "{err}");
    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, "step,loss\n0,1\n1,oops\n").unwrap();
    let err = fail(&["inspect", "metrics", "--metrics", bad.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(err.contains("bad.csv: line 3: column loss is 'oops', not a number"), "{err}");
}
