//! End-to-end tests of the `maq` command.

use std::process::Command;

#[path = "../adapters/act/tests/support/mod.rs"]
mod support;

fn maq(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_maq")).args(args).env("RAYON_NUM_THREADS", "1").output().expect("run maq")
}

fn json(args: &[&str]) -> serde_json::Value {
    let out = maq(args);
    assert!(out.status.success(), "maq {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("audit --json prints one JSON object")
}

#[test]
fn audit_act_matches_lerobot_parameter_count() {
    // LeRobot 0.4.4, ACTPolicy at its defaults with 14-d state/action and one 480×640 camera:
    // sum(p.numel() for p in policy.parameters()) = 51,613,582.
    let a = json(&["audit", "--backbone", "act", "--json"]);
    assert_eq!(a["total_params"], 51_613_582);
    assert_eq!(a["queries"], "fixed");
    assert_eq!(a["query_params"], 100 * 512);
    assert_eq!(a["router_params"], 0);
    assert_eq!(a["overhead_percent"], 0.0);
    let rows = a["components"].as_array().unwrap();
    let row = |name: &str| rows.iter().find(|r| r["name"] == name).unwrap_or_else(|| panic!("no row {name}"))["params"].as_u64().unwrap();
    assert_eq!(row("vision backbone (ResNet18)"), 11_166_912);
    assert_eq!(row("transformer encoder"), 17_332_736);
    assert_eq!(row("transformer decoder"), 5_385_856);
    let sum: u64 = rows.iter().map(|r| r["params"].as_u64().unwrap()).sum();
    assert_eq!(sum, 51_613_582, "components add up to the total");
}

#[test]
fn audit_maq_act_reports_queries_router_and_overhead() {
    let a = json(&["audit", "--backbone", "act", "--queries", "maq", "--num-queries", "4", "--json"]);
    let queries = 4 * 100 * 512;
    let router = a["router_params"].as_u64().unwrap();
    assert!(router > 0);
    assert_eq!(a["query_params"].as_u64().unwrap(), queries + router);
    let total = a["total_params"].as_u64().unwrap();
    assert_eq!(total, 51_613_582 - 51_200 + queries + router, "MAQ replaces decoder_pos_embed, nothing else");
    let expect = (queries + router - 51_200) as f64 / total as f64 * 100.0;
    assert!((a["overhead_percent"].as_f64().unwrap() - expect).abs() < 1e-9);

    let mean = json(&["audit", "--backbone", "act", "--queries", "maq", "--router", "mean", "--json"]);
    // Mean pooling over the encoder memory: one linear 512 → 8.
    assert_eq!(mean["router_params"], 512 * 8 + 8);

    let table = maq(&["audit", "--backbone", "act", "--queries", "maq"]);
    assert!(table.status.success());
    let text = String::from_utf8(table.stdout).unwrap();
    assert!(text.contains("router") && text.contains("overhead"), "{text}");
}

#[test]
fn audit_rejects_bad_requests_clearly() {
    let out = maq(&["audit", "--backbone", "act", "--queries", "placeholder"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("act takes --queries fixed or maq"));
    let out = maq(&["audit", "--backbone", "act", "--num-queries", "4"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--queries maq"));
    let out = maq(&["audit", "--backbone", "act", "--queries", "maq", "--num-queries", "0"]);
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("--num-queries") && e.contains("at least 1"), "{e}");
    let out = maq(&["audit", "--backbone", "act", "--config", "/nonexistent/config.json"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/config.json"));
}

#[test]
fn audit_reads_a_lerobot_config_file() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = r#"{
        "type": "act",
        "input_features": {
            "observation.state": {"type": "STATE", "shape": [6]},
            "observation.environment_state": {"type": "ENV", "shape": [4]}
        },
        "output_features": {"action": {"type": "ACTION", "shape": [6]}},
        "chunk_size": 20, "n_action_steps": 20, "dim_model": 64, "n_heads": 4, "dim_feedforward": 128,
        "n_encoder_layers": 1, "n_decoder_layers": 1, "n_vae_encoder_layers": 1, "latent_dim": 8,
        "normalization_mapping": {"STATE": "MEAN_STD"}
    }"#;
    std::fs::write(dir.path().join("config.json"), cfg).unwrap();
    let a = json(&["audit", "--backbone", "act", "--config", dir.path().to_str().unwrap(), "--json"]);
    let rows = a["components"].as_array().unwrap();
    assert!(rows.iter().all(|r| r["name"] != "vision backbone (ResNet18)"), "a state-only policy has no backbone");
    assert_eq!(a["query_params"], 20 * 64);
}

#[test]
fn infer_reproduces_lerobot_chunks_and_rejects_bad_input() {
    let fixture = support::fixtures_root().join("env_state_camera");
    let (inputs, expected) = support::e2e(&fixture).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let policy = dir.path().join("policy");
    std::fs::create_dir(&policy).unwrap();
    support::policy_dir(&fixture, &policy, support::Layout::Processors).unwrap();
    let obs = dir.path().join("obs.safetensors");
    candle_core::safetensors::save(&inputs, &obs).unwrap();
    let out = dir.path().join("out.safetensors");
    let args = |o: &std::path::Path| -> Vec<String> {
        ["infer", "--checkpoint", policy.to_str().unwrap(), "--observation", o.to_str().unwrap(), "--out", out.to_str().unwrap()]
            .iter()
            .map(|s| s.to_string())
            .collect()
    };
    let run = |o: &std::path::Path| maq(&args(o).iter().map(|s| s.as_str()).collect::<Vec<_>>());
    let res = run(&obs);
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let got = candle_core::safetensors::load(&out, &candle_core::Device::Cpu).unwrap();
    let d = (&got["action"] - &expected).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(d <= 1e-4, "maq infer differs from LeRobot by {d}");
    assert!(!got.contains_key("gates"), "ACT with its fixed query has no gates");

    let mut bad = inputs.clone();
    bad.insert("observation.state".into(), candle_core::Tensor::zeros((2, 9), candle_core::DType::F32, &candle_core::Device::Cpu).unwrap());
    let bad_obs = dir.path().join("bad.safetensors");
    candle_core::safetensors::save(&bad, &bad_obs).unwrap();
    let res = run(&bad_obs);
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("observation.state") && err.contains("[2, 9]"), "{err}");
    let res = run(&dir.path().join("missing.safetensors"));
    assert!(!res.status.success() && String::from_utf8_lossy(&res.stderr).contains("missing.safetensors"));

    // Finite but extreme observations: the policy's NaN actions are an error, never an output.
    let mut extreme = inputs.clone();
    let state = &inputs["observation.state"];
    extreme.insert("observation.state".into(), candle_core::Tensor::full(3e38f32, state.dims(), &candle_core::Device::Cpu).unwrap());
    let extreme_obs = dir.path().join("extreme.safetensors");
    candle_core::safetensors::save(&extreme, &extreme_obs).unwrap();
    let res = run(&extreme_obs);
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(!res.status.success() && err.contains("NaN or infinite actions"), "{err}");
    // Samples that disagree between keys are named.
    let mut short = inputs.clone();
    short.insert("observation.state".into(), state.narrow(0, 0, 1).unwrap());
    let short_obs = dir.path().join("short.safetensors");
    candle_core::safetensors::save(&short, &short_obs).unwrap();
    let err = String::from_utf8_lossy(&run(&short_obs).stderr).into_owned();
    assert!(err.contains("observation.state") && err.contains("same batch size"), "{err}");
    // Float pixels in 0-255 (not scaled to [0, 1]) are named, not run.
    let mut unscaled = inputs.clone();
    let camera = inputs.keys().find(|k| k.starts_with("observation.images.")).expect("a camera").clone();
    unscaled.insert(camera.clone(), (&inputs[&camera] * 255.0).unwrap());
    let unscaled_obs = dir.path().join("unscaled.safetensors");
    candle_core::safetensors::save(&unscaled, &unscaled_obs).unwrap();
    let err = String::from_utf8_lossy(&run(&unscaled_obs).stderr).into_owned();
    assert!(err.contains(&camera) && err.contains("must lie in [0, 1]"), "{err}");
    // The output must be a .safetensors file: never a dataset's file, checked before any work.
    let res = maq(&["infer", "--checkpoint", "/nonexistent", "--observation", "x.safetensors", "--out", "demos.mcap"]);
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(!res.status.success() && err.contains("demos.mcap") && err.contains(".safetensors file"), "{err}");
}

/// Bad values get an error that names the option (a negative number too, which clap would read as a flag),
/// before any work; an OS error is said once.
#[test]
fn bad_values_are_named_before_any_work() {
    let fails = |args: &[&str]| -> String {
        let out = maq(args);
        assert!(!out.status.success(), "maq {args:?} should fail");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let train = |extra: &[&str]| fails(&[&["train", "--dataset", "/nonexistent/d.mcap", "--out", "/nonexistent/out"][..], extra].concat());
    for (flag, value, says) in [
        ("--lr", "-1", "above 0"),
        ("--lr", "0", "above 0"),
        ("--lr", "inf", "above 0"),
        ("--weight-decay", "-0.5", "0 or more"),
        ("--grad-clip", "0", "above 0"),
        ("--checkpoint-every", "0", "at least 1"),
        ("--steps", "0", "at least 1"),
        ("--chunk-size", "0", "at least 1"),
        ("--num-queries", "0", "at least 1"),
    ] {
        let e = train(&[flag, value]);
        assert!(e.contains(flag) && e.contains(says), "{flag} {value}: {e}");
    }
    // Checked before the dataset is opened (here it would fail) and its statistics computed.
    let e = train(&["--preset", "huge"]);
    assert!(e.contains("--preset huge") && e.contains("presets: aloha, sim"), "{e}");
    let e = train(&["--queries", "placeholder"]);
    assert!(e.contains("act takes --queries fixed or maq"), "{e}");
    let e = train(&["--backbone", "clip-rt", "--lora", "--lora-rank", "0"]);
    assert!(e.contains("--lora-rank") && e.contains("at least 1"), "{e}");
    let e =
        fails(&["finetune", "--backbone", "clip-rt", "--lora", "--merge", "--dataset", "/nonexistent/d.mcap", "--out", "/nonexistent/o"]);
    assert!(e.contains("--merge: clip-rt cannot fold"), "refused before training: {e}");
    let e = fails(&["audit", "--backbone", "act", "--config", "/nonexistent/config.json"]);
    assert_eq!(e.matches("os error 2").count(), 1, "{e}");
    let e = fails(&["eval", "--checkpoint", "/nonexistent", "--parallel", "0"]);
    assert!(e.contains("--parallel"), "{e}");
    let e = fails(&["serve", "--checkpoint", "/nonexistent", "--handshake-timeout", "0"]);
    assert!(e.contains("--handshake-timeout") && e.contains("cannot be turned off"), "{e}");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let e = fails(&["demo", "--preset", "huge", "--out", out.to_str().unwrap()]);
    assert!(e.contains("--preset huge") && e.contains("sim"), "{e}");
    assert!(!out.join("demos.mcap").exists(), "no demonstrations generated");
    let e = fails(&["data", "generate", "--env", "builtin:nothing", "--out", dir.path().join("x.mcap").to_str().unwrap()]);
    assert!(e.contains("unknown built-in task 'nothing'"), "{e}");
    let e = fails(&["data", "generate", "--episodes", "100000000", "--out", dir.path().join("x.mcap").to_str().unwrap()]);
    assert!(e.contains("--episodes") && e.contains("from 1 to 100000") && !e.contains("0/"), "no progress started: {e}");
    for sub in ["eval", "serve"] {
        let e = fails(&[sub, "--checkpoint", "/nonexistent", "--temporal-ensemble", "nan"]);
        assert!(e.contains("--temporal-ensemble") && e.contains("not a finite number"), "{sub}: {e}");
    }
    // A run that stopped before its first checkpoint is named as such, not as an unknown layout.
    let run = dir.path().join("run");
    std::fs::create_dir(&run).unwrap();
    std::fs::write(run.join("metrics.csv"), "step,loss\n0,1.5\n").unwrap();
    let e = fails(&["eval", "--checkpoint", run.to_str().unwrap()]);
    assert!(e.contains("has saved no checkpoint yet"), "{e}");
}

#[test]
fn audit_validates_a_config_before_sizing_a_router() {
    // A camera without a size: an error, not an index out of bounds (the token router counts camera tokens).
    let dir = tempfile::tempdir().unwrap();
    let cfg = r#"{"input_features": {"observation.images.top": {"type": "VISUAL", "shape": []}},
                  "output_features": {"action": {"type": "ACTION", "shape": [2]}}}"#;
    let file = dir.path().join("bad.json");
    std::fs::write(&file, cfg).unwrap();
    let out = maq(&["audit", "--backbone", "act", "--config", file.to_str().unwrap(), "--queries", "maq", "--router", "token"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("observation.images.top") && err.contains("cannot read"), "{err}");
}
