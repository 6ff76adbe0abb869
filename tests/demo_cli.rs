//! End-to-end tests of the simulator commands: `maq data generate`, `maq eval` and `maq demo --quick`.

use std::path::Path;
use std::process::{Command, Output};

#[path = "../adapters/act/tests/support/mod.rs"]
mod support;

fn maq(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_maq")).args(args).env("RAYON_NUM_THREADS", "1").output().expect("run maq")
}

fn ok(args: &[&str]) -> Output {
    let out = maq(args);
    assert!(out.status.success(), "maq {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    out
}

fn err(args: &[&str]) -> String {
    let out = maq(args);
    assert!(!out.status.success(), "maq {args:?} should fail");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn generated_demos_carry_stages_tasks_and_images() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("demos.mcap");
    let f = file.to_str().unwrap();
    ok(&["data", "generate", "--env", "builtin:insertion", "--episodes", "3", "--image", "24x30", "--out", f]);
    let ds = maq_data::read_mcap(&file, &maq_data::ReadOptions { fps: None, features: None }).unwrap();
    use maq_data::EpisodeDataset;
    assert_eq!(ds.num_episodes(), 3);
    let names: Vec<&str> = ds.features().iter().map(|f| f.name.as_str()).collect();
    assert_eq!(names, ["observation.state", "observation.environment_state", "observation.images.top", "action"]);
    assert_eq!(ds.features()[2].shape, [3, 24, 30]);
    let ep = ds.episode(0).unwrap();
    assert!(ep.task.as_deref().unwrap().contains("peg"));
    let stages = ep.stages.as_ref().expect("stage labels survive the file");
    for s in ["approach", "grasp", "lift", "align", "insert"] {
        assert!(stages.iter().any(|x| x == s), "stage {s} in {stages:?}");
    }
    let info = ok(&["data", "info", f, "--json"]);
    let info: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    assert_eq!(info["episodes"], 3);

    assert!(err(&["data", "generate", "--env", "builtin:stack", "--out", f]).contains("transfer-cube"));
    assert!(err(&["data", "generate", "--env", "aloha:insertion", "--out", f]).contains("not built in"));
    assert!(err(&["data", "generate", "--image", "12", "--out", f]).contains("HxW"));
    assert!(err(&["data", "generate", "--out", dir.path().join("x.csv").to_str().unwrap()]).contains(".mcap"));
}

fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

/// The short demo end to end: every file is there and holds real numbers.
#[test]
fn quick_demo_writes_a_report_with_real_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let stdout = ok(&["demo", "--quick", "--out", out.to_str().unwrap()]).stdout;
    let stdout = String::from_utf8_lossy(&stdout);
    assert!(stdout.contains("| maq-act | transfer-cube |"), "{stdout}");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for needle in ["## Success", "| act | transfer-cube |", "| maq-act | insertion |", "## Settings", "## Timings", "temporal ensembling"] {
        assert!(report.contains(needle), "report.md lacks {needle:?}:\n{report}");
    }
    for name in ["act", "maq-act"] {
        let eval = read_json(&out.join(name).join("eval").join("eval.json"));
        let tasks = eval["tasks"].as_array().unwrap();
        assert_eq!(tasks.len(), 2);
        for t in tasks {
            let rate = t["success_rate"].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&rate));
            assert_eq!(t["episodes"], 10);
            let counts: u64 = t["max_reward_counts"].as_array().unwrap().iter().map(|c| c.as_u64().unwrap()).sum();
            assert_eq!(counts, 10, "every episode has a max reward");
            assert_eq!(t["stage_agreement"].is_null(), name == "act", "{name}: stage agreement only for the routed policy");
        }
        assert!(out.join(name).join("metrics.csv").is_file());
    }
    // MAQ-ACT's gates: rows of 8 gates summing to one, one per chunk (temporal ensembling: every step).
    let csv = std::fs::read_to_string(out.join("maq-act").join("eval").join("routing.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(rows.len(), 2 * 10 * 180);
    let labelled = std::fs::read_to_string(out.join("maq-act").join("eval").join("routing_stages.csv")).unwrap();
    assert!(labelled.contains("grasp"));
    // A checkpoint `maq infer` and `maq eval` take as is.
    let eval = ok(&[
        "eval",
        "--checkpoint",
        out.join("maq-act").to_str().unwrap(),
        "--env",
        "builtin:transfer-cube",
        "--episodes",
        "2",
        "--stage-episodes",
        "1",
        "--json",
    ]);
    let eval: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    assert_eq!(eval["tasks"][0]["episodes"], 2);
    assert!(eval["tasks"][0]["stage_agreement"]["nmi"].as_f64().is_some());
}

#[test]
fn eval_rejects_what_it_cannot_run() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nothing");
    assert!(err(&["eval", "--checkpoint", missing.to_str().unwrap()]).contains("nothing"));
    assert!(err(&["eval", "--checkpoint", missing.to_str().unwrap(), "--env", "builtin:stack"]).contains("unknown built-in task"));
    // A LeRobot policy for another robot: its 4-d state is not the simulator's 8-d one.
    let policy = dir.path().join("other-robot");
    std::fs::create_dir_all(&policy).unwrap();
    support::policy_dir(&support::fixtures_root().join("two_cameras_prenorm_gelu"), &policy, support::Layout::Processors).unwrap();
    let e = err(&["eval", "--checkpoint", policy.to_str().unwrap(), "--episodes", "1"]);
    assert!(e.contains("'observation.state' of shape [4]") && e.contains("[8]"), "{e}");
    // gym-aloha: an unknown task, and a missing harness venv, each say what to do.
    let p = policy.to_str().unwrap();
    assert!(err(&["eval", "--checkpoint", p, "--env", "aloha:stack"]).contains("aloha:transfer-cube or aloha:insertion"));
    let no_venv = dir.path().join("no-venv/bin/python");
    let e = err(&["eval", "--checkpoint", p, "--env", "aloha:insertion", "--aloha-python", no_venv.to_str().unwrap()]);
    assert!(e.contains("no-venv") && e.contains("pip install gym-aloha"), "{e}");
}
