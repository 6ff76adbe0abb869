//! `maq train` end to end: an MCAP episode file → checkpoints and metrics → `--resume` → `maq infer`.

use std::process::Command;

use maq::{Feature, FeatureKind};
use maq_data::{write_mcap, Episode, FrameValues, InMemoryDataset};

fn maq(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_maq")).args(args).env("RAYON_NUM_THREADS", "1").output().expect("run maq")
}

fn dataset() -> InMemoryDataset {
    dataset_of(3)
}

/// `episodes` episodes of 12 frames (the first ones of [`dataset`]).
fn dataset_of(episodes: usize) -> InMemoryDataset {
    let features = vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![2] },
        Feature { name: "observation.images.top".into(), kind: FeatureKind::Visual, shape: vec![3, 32, 32] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![2] },
    ];
    let episodes = (0..episodes)
        .map(|e| {
            let n = 12;
            let state: Vec<f32> = (0..n * 2).map(|i| ((e * 31 + i) as f32 * 0.37).sin()).collect();
            let action: Vec<f32> = state.iter().map(|s| s * 0.5 + 0.1).collect();
            let image: Vec<u8> = (0..n * 3 * 32 * 32).map(|i| ((i * 13 + e * 7) % 251) as u8).collect();
            Episode {
                frames: n,
                task: Some("reach".into()),
                stages: None,
                values: vec![
                    ("observation.state".into(), FrameValues::F32(state)),
                    ("observation.images.top".into(), FrameValues::U8(image)),
                    ("action".into(), FrameValues::F32(action)),
                ],
            }
        })
        .collect();
    InMemoryDataset::new(features, 50.0, episodes).unwrap()
}

/// The per-channel mean and std a checkpoint's preprocessor normalizes the camera with (ACT's MEAN_STD).
fn camera_stats(checkpoint: &std::path::Path) -> [Vec<f32>; 2] {
    let file = checkpoint.join(maq_act::checkpoint::PREPROCESSOR_STATE);
    let state = candle_core::safetensors::load(&file, &candle_core::Device::Cpu).unwrap();
    ["mean", "std"].map(|s| state[&format!("observation.images.top.{s}")].flatten_all().unwrap().to_vec1().unwrap())
}

#[test]
fn train_resume_and_infer() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demos.mcap");
    write_mcap(&data, &dataset()).unwrap();
    let config = dir.path().join("act.json");
    std::fs::write(
        &config,
        r#"{"dim_model": 32, "n_heads": 4, "dim_feedforward": 64, "n_encoder_layers": 1, "n_decoder_layers": 1,
            "n_vae_encoder_layers": 1, "latent_dim": 4, "chunk_size": 4, "n_action_steps": 4, "optimizer_lr": 0.001}"#,
    )
    .unwrap();
    let out = dir.path().join("run");
    let base = |steps: &str| -> Vec<String> {
        [
            "train",
            "--queries",
            "maq",
            "--num-queries",
            "3",
            "--dataset",
            data.to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--steps",
            steps,
            "--batch-size",
            "4",
            "--checkpoint-every",
            "3",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let run = |args: Vec<String>| maq(&args.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    let res = run(base("6"));
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    assert_eq!(std::fs::read_to_string(out.join("checkpoints/LATEST")).unwrap(), "step_00000006");
    // As LeRobot trains: the camera is normalized with ImageNet's mean and std.
    let [mean, std] = camera_stats(&out.join("checkpoints/step_00000006"));
    assert_eq!((mean, std), (maq_data::IMAGENET_MEAN.to_vec(), maq_data::IMAGENET_STD.to_vec()));
    let mut resume = base("9");
    resume.push("--resume".into());
    let res = run(resume);
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let csv = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 10, "header + 9 steps: {csv}");
    assert!(csv.lines().next().unwrap().contains("load_balance"));

    // The checkpoint serves `maq infer`, with MAQ gates.
    let obs = dir.path().join("obs.safetensors");
    let mut t = std::collections::HashMap::new();
    t.insert(
        "observation.state".to_string(),
        candle_core::Tensor::zeros((1, 2), candle_core::DType::F32, &candle_core::Device::Cpu).unwrap(),
    );
    t.insert("observation.images.top".to_string(), candle_core::Tensor::full(0.5f32, (1, 3, 32, 32), &candle_core::Device::Cpu).unwrap());
    candle_core::safetensors::save(&t, &obs).unwrap();
    let chunk = dir.path().join("chunk.safetensors");
    let ckpt = out.join("checkpoints/step_00000009");
    let res =
        maq(&["infer", "--checkpoint", ckpt.to_str().unwrap(), "--observation", obs.to_str().unwrap(), "--out", chunk.to_str().unwrap()]);
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let got = candle_core::safetensors::load(&chunk, &candle_core::Device::Cpu).unwrap();
    assert_eq!(got["action"].dims(), [1, 4, 2]);
    assert_eq!(got["gates"].dims(), [1, 3]);
    // One rule for camera images everywhere: uint8 is scaled by 1/255 (here 128 ↔ 128/255).
    let infer = |image: candle_core::Tensor| {
        let mut t = t.clone();
        t.insert("observation.images.top".to_string(), image);
        candle_core::safetensors::save(&t, &obs).unwrap();
        let res = maq(&[
            "infer",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--observation",
            obs.to_str().unwrap(),
            "--out",
            chunk.to_str().unwrap(),
        ]);
        assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
        candle_core::safetensors::load(&chunk, &candle_core::Device::Cpu).unwrap()["action"].clone()
    };
    let bytes = candle_core::Tensor::full(128u8, (1, 3, 32, 32), &candle_core::Device::Cpu).unwrap();
    let (a, b) = (infer(bytes.clone()), infer((bytes.to_dtype(candle_core::DType::F32).unwrap() / 255.0).unwrap()));
    assert_eq!(
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap(),
        0.0,
        "uint8 and [0, 1] images give the same chunk"
    );

    // `maq data info` describes the file.
    let info = maq(&["data", "info", data.to_str().unwrap(), "--json"]);
    assert!(info.status.success(), "{}", String::from_utf8_lossy(&info.stderr));
    let v: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    assert_eq!((v["episodes"].as_u64(), v["frames"].as_u64(), v["fps"].as_f64()), (Some(3), Some(36), Some(50.0)));
    assert_eq!(v["features"][1]["shape"], serde_json::json!([3, 32, 32]));
    let text = maq(&["data", "info", data.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&text.stdout).contains("3 episodes, 36 frames at 50 fps"));
    // A dataset that does not exist is named.
    let res = maq(&["data", "convert", "missing.mcap", out.join("x").to_str().unwrap()]);
    assert!(!res.status.success() && String::from_utf8_lossy(&res.stderr).contains("missing.mcap"));

    // Not an MCAP file: a clear error.
    let res = maq(&["train", "--dataset", config.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(!res.status.success() && String::from_utf8_lossy(&res.stderr).contains("MCAP"));
}

/// A run is never silently overwritten, `--resume` keeps the run's settings, and `--checkpoint` starts
/// MAQ-ACT from a trained ACT: every tensor but the new queries and router is the checkpoint's.
#[test]
fn runs_are_kept_and_fine_tuning_starts_from_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demos.mcap");
    write_mcap(&data, &dataset()).unwrap();
    let config = dir.path().join("act.json");
    std::fs::write(
        &config,
        r#"{"dim_model": 32, "n_heads": 4, "dim_feedforward": 64, "n_encoder_layers": 1, "n_decoder_layers": 1,
        "n_vae_encoder_layers": 1, "latent_dim": 4, "chunk_size": 4, "n_action_steps": 4}"#,
    )
    .unwrap();
    let run1 = dir.path().join("run1");
    let train = |out: &std::path::Path, extra: &[&str]| {
        let base = ["train", "--dataset", data.to_str().unwrap(), "--config", config.to_str().unwrap(), "--out", out.to_str().unwrap()];
        let defaults: Vec<&str> =
            [("--steps", "3"), ("--batch-size", "4")].iter().filter(|(f, _)| !extra.contains(f)).flat_map(|(f, v)| [*f, *v]).collect();
        maq(&[&base[..], &defaults, extra].concat())
    };
    let ok = |res: std::process::Output| assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let err = |res: std::process::Output| -> String {
        assert!(!res.status.success());
        String::from_utf8_lossy(&res.stderr).into_owned()
    };
    ok(train(&run1, &[]));
    let metrics = std::fs::read_to_string(run1.join("metrics.csv")).unwrap();
    assert!(err(train(&run1, &[])).contains("already holds a training run"));
    assert_eq!(std::fs::read_to_string(run1.join("metrics.csv")).unwrap(), metrics, "the refused run changed nothing");
    let e = err(train(&run1, &["--resume", "--steps", "4", "--batch-size", "2"]));
    assert!(e.contains("batch_size was 4, now 2"), "{e}");
    let e = err(train(&run1, &["--resume", "--steps", "4", "--queries", "maq"]));
    assert!(e.contains("fixed queries"), "{e}");
    let e = err(train(&run1, &["--resume", "--steps", "4", "--backbone", "openvla-oft"]));
    assert!(e.contains("holds a run of backbone act, not openvla-oft"), "{e}");
    // ... its data and optimizer too, and the checkpoint's chunk size.
    let e = err(train(&run1, &["--resume", "--steps", "4", "--lr", "0.1"]));
    assert!(e.contains("lr was") && e.contains("now 0.1"), "{e}");
    let e = err(train(&run1, &["--resume", "--steps", "4", "--lr-decay-every", "2"]));
    assert!(e.contains("lr_schedule was constant, now ×0.1 every 2 steps"), "{e}");
    let more = dir.path().join("more.mcap");
    write_mcap(&more, &dataset_of(2)).unwrap();
    let e = err(train(&run1, &["--resume", "--steps", "4", "--dataset", more.to_str().unwrap()]));
    assert!(e.contains("dataset was 3 episodes") && e.contains("now 5 episodes"), "{e}");
    let e = err(train(&run1, &["--resume", "--steps", "4", "--chunk-size", "2"]));
    assert!(e.contains("chunks of 4 actions"), "{e}");
    let e = err(train(&run1, &["--resume", "--steps", "4", "--dataset", data.to_str().unwrap()]));
    assert!(e.contains("given twice"), "{e}");
    let e = err(train(&run1, &["--resume", "--steps", "4", "--dataset-image-stats"]));
    assert!(e.contains("camera_stats was imagenet, now dataset"), "{e}");
    // LoRA's settings without --lora are an error, not ignored.
    let e = err(train(&dir.path().join("run3"), &["--lora-rank", "4"]));
    assert!(e.contains("--lora"), "{e}");
    // --dataset-image-stats: the camera's own statistics.
    let run4 = dir.path().join("run4");
    ok(train(&run4, &["--dataset-image-stats", "--steps", "1"]));
    let mean = &camera_stats(&run4.join("checkpoints/step_00000001"))[0];
    assert!(mean.iter().all(|m| (0.3..0.7).contains(m)) && mean != &maq_data::IMAGENET_MEAN.to_vec(), "{mean:?}");

    // Fine-tuning into MAQ-ACT with a learning rate too small to move a weight: the start is the checkpoint,
    // here named by its run's directory (whose newest checkpoint it is).
    let run2 = dir.path().join("run2");
    let ckpt = run1.join("checkpoints/step_00000003");
    let tiny = [
        "--checkpoint",
        run1.to_str().unwrap(),
        "--queries",
        "maq",
        "--num-queries",
        "3",
        "--lr",
        "1e-30",
        "--lr-backbone",
        "1e-30",
        "--weight-decay",
        "0",
    ];
    let res = train(&run2, &tiny);
    let stderr = String::from_utf8_lossy(&res.stderr).into_owned();
    ok(res);
    // ACT's own query embedding has no place in MAQ-ACT: said, with the mixture's fresh tensors.
    assert!(stderr.contains("1 query tensor(s) (decoder_pos_embed.weight) are not used") && stderr.contains("start fresh"), "{stderr}");
    let load = |d: &std::path::Path| candle_core::safetensors::load(d.join("model.safetensors"), &candle_core::Device::Cpu).unwrap();
    let (before, after) = (load(&ckpt), load(&run2.join("checkpoints/step_00000003")));
    let mut shared = 0;
    for (name, t) in &after {
        match before.get(name) {
            Some(b) => {
                let d = (t - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert_eq!(d, 0.0, "{name} does not start from the checkpoint");
                shared += 1;
            }
            None => assert!(name.contains("maq") || name.contains("queries"), "{name} is neither the checkpoint's nor MAQ's"),
        }
    }
    assert!(shared > 20 && after.len() > shared, "{shared} shared of {}", after.len());
    let e = err(train(&run2, &["--resume", "--steps", "4", "--router", "token"]));
    assert!(e.contains("maq queries (N = 3, router latent)"), "{e}");
    // And back: fixed-query ACT from MAQ-ACT drops the mixture and starts its own query, saying so.
    let res = train(&dir.path().join("run5"), &["--checkpoint", run2.to_str().unwrap(), "--queries", "fixed", "--steps", "1"]);
    let stderr = String::from_utf8_lossy(&res.stderr).into_owned();
    ok(res);
    assert!(stderr.contains("maq.") && stderr.contains("this model's 1 (decoder_pos_embed.weight) start fresh"), "{stderr}");
    // A checkpoint of another backbone is named as such, before its files are read as this one's.
    let e = err(train(&dir.path().join("run6"), &["--backbone", "clip-rt", "--checkpoint", run2.to_str().unwrap()]));
    assert!(e.contains("a checkpoint of act, not of clip-rt: pass --backbone act"), "{e}");
    // `maq audit` reads a run's directory as its newest checkpoint, and names another backbone's too.
    let res = maq(&["audit", "--backbone", "act", "--config", run2.to_str().unwrap()]);
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    assert!(String::from_utf8_lossy(&res.stdout).contains("maq queries"), "{}", String::from_utf8_lossy(&res.stdout));
    let e = err(maq(&["audit", "--backbone", "openvla-oft", "--config", run2.to_str().unwrap()]));
    assert!(e.contains("--config") && e.contains("a checkpoint of act, not of openvla-oft"), "{e}");

    // The model and the starting weights are the checkpoint's: a resume that names others is told so.
    let res = train(&run1, &["--resume", "--steps", "4", "--preset", "sim", "--checkpoint", run2.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(res.status.success(), "{stderr}");
    assert!(
        stderr.contains("note: --resume continues the model and weights of") && stderr.contains("--preset, --checkpoint not read"),
        "{stderr}"
    );
    let resumed: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run1.join("checkpoints/step_00000004/config.json")).unwrap()).unwrap();
    assert_eq!(resumed["dim_model"], 32, "the run's model, not the sim preset's");
    let metrics = std::fs::read_to_string(run1.join("metrics.csv")).unwrap();

    // --overwrite moves the old run aside.
    ok(train(&run1, &["--overwrite"]));
    let aside: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("run1.replaced-"))
        .collect();
    assert_eq!(aside.len(), 1);
    assert_eq!(std::fs::read_to_string(aside[0].path().join("metrics.csv")).unwrap(), metrics);

    // `maq data generate` does not overwrite a file either.
    let e = err(maq(&["data", "generate", "--episodes", "1", "--image", "none", "--out", data.to_str().unwrap()]));
    assert!(e.contains("--overwrite"), "{e}");
}

/// State + object-state episodes `first..first + n` (20 frames): the action is a smooth function of the
/// observation, so a policy trained on some episodes predicts held-out ones better as it trains.
fn state_dataset(first: usize, n: usize) -> InMemoryDataset {
    let features = vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![2] },
        Feature { name: "observation.environment_state".into(), kind: FeatureKind::Env, shape: vec![2] },
        Feature { name: "action".into(), kind: FeatureKind::Action, shape: vec![2] },
    ];
    let episodes = (first..first + n)
        .map(|e| {
            let frames = 20;
            let goal = [(e as f32 * 0.9).sin(), (e as f32 * 1.3).cos()];
            let state: Vec<f32> = (0..frames).flat_map(|t| [goal[0] * t as f32 / 20.0, goal[1] * t as f32 / 20.0]).collect();
            let env: Vec<f32> = (0..frames).flat_map(|_| goal).collect();
            let action: Vec<f32> = state.chunks(2).flat_map(|s| [s[0] + 0.1 * goal[0], s[1] + 0.1 * goal[1]]).collect();
            Episode {
                frames,
                task: None,
                stages: None,
                values: vec![
                    ("observation.state".into(), FrameValues::F32(state)),
                    ("observation.environment_state".into(), FrameValues::F32(env)),
                    ("action".into(), FrameValues::F32(action)),
                ],
            }
        })
        .collect();
    InMemoryDataset::new(features, 50.0, episodes).unwrap()
}

/// `--val-dataset`: the held-out L1 lands in metrics.csv every --val-every steps and after the last, falls as
/// the policy learns, is printed, binds --resume, and `maq inspect metrics` plots and summarizes it.
#[test]
fn validation_l1_is_measured_resumed_alike_and_plotted() {
    let dir = tempfile::tempdir().unwrap();
    let (train_a, train_b, val) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"), dir.path().join("val.mcap"));
    write_mcap(&train_a, &state_dataset(0, 4)).unwrap();
    write_mcap(&train_b, &state_dataset(4, 4)).unwrap();
    write_mcap(&val, &state_dataset(8, 2)).unwrap();
    let config = dir.path().join("act.json");
    std::fs::write(
        &config,
        r#"{"dim_model": 32, "n_heads": 4, "dim_feedforward": 64, "n_encoder_layers": 1, "n_decoder_layers": 1,
        "n_vae_encoder_layers": 1, "latent_dim": 4, "chunk_size": 4, "n_action_steps": 4, "optimizer_lr": 0.001, "dropout": 0.0}"#,
    )
    .unwrap();
    let out = dir.path().join("run");
    let train = |steps: &str, extra: &[&str]| {
        let base = [
            "train",
            "--dataset",
            train_a.to_str().unwrap(),
            "--dataset",
            train_b.to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--steps",
            steps,
            "--batch-size",
            "8",
            "--checkpoint-every",
            "20",
        ];
        maq(&[&base[..], extra].concat())
    };
    let with_val = ["--val-dataset", val.to_str().unwrap(), "--val-every", "20", "--val-stride", "3"];
    let res = train("50", &with_val);
    let stderr = String::from_utf8_lossy(&res.stderr).into_owned();
    assert!(res.status.success(), "{stderr}");
    assert!(stderr.contains("train step 20: validation L1 "), "{stderr}");
    let csv = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    assert_eq!(header.last(), Some(&"val_l1"), "{header:?}");
    let val_rows: Vec<(usize, f64)> = csv
        .lines()
        .skip(1)
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (!f[header.len() - 1].is_empty()).then(|| (f[0].parse::<usize>().unwrap() + 1, f[header.len() - 1].parse::<f64>().unwrap()))
        })
        .collect();
    assert_eq!(val_rows.iter().map(|(s, _)| *s).collect::<Vec<_>>(), [20, 40, 50], "every 20 steps and after the last");
    assert!(val_rows.iter().all(|(_, v)| v.is_finite() && *v > 0.0), "{val_rows:?}");
    assert!(val_rows[2].1 < val_rows[0].1, "the held-out L1 did not fall: {val_rows:?}");

    // A resumed run must validate as it started; with the same flags it continues the curve.
    let e = String::from_utf8_lossy(&train("60", &["--resume"]).stderr).into_owned();
    assert!(e.contains("validation was") && e.contains("now none"), "{e}");
    let res = train("60", &[&with_val[..], &["--resume"]].concat());
    assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
    let csv = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 61);
    assert!(!csv.lines().last().unwrap().ends_with(','), "the last step is validated");

    // Held-out files must carry what the policy reads.
    let wrong = dir.path().join("wrong.mcap");
    write_mcap(&wrong, &dataset()).unwrap();
    let other = dir.path().join("other");
    let e = maq(&[
        "train",
        "--dataset",
        train_a.to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
        "--out",
        other.to_str().unwrap(),
        "--steps",
        "2",
        "--val-dataset",
        wrong.to_str().unwrap(),
    ]);
    let e = String::from_utf8_lossy(&e.stderr).into_owned();
    assert!(e.contains("wrong.mcap") && e.contains("observation.environment_state"), "{e}");
    let e = String::from_utf8_lossy(&maq(&["train", "--dataset", train_a.to_str().unwrap(), "--out", "x", "--val-every", "5"]).stderr)
        .into_owned();
    assert!(e.contains("--val-dataset"), "--val-every needs --val-dataset: {e}");
    // Held-out episodes that are the training ones: the path itself, or a copy of its bytes.
    let copy = dir.path().join("copy.mcap");
    std::fs::copy(&train_a, &copy).unwrap();
    for val in [&train_a, &copy] {
        let args = ["train", "--dataset", train_a.to_str().unwrap(), "--out", "x", "--val-dataset", val.to_str().unwrap()];
        let e = String::from_utf8_lossy(&maq(&args).stderr).into_owned();
        assert!(e.contains("holds the same data as the training --dataset") && e.contains("another --seed"), "{e}");
    }
    let e = String::from_utf8_lossy(
        &maq(&["train", "--dataset", train_a.to_str().unwrap(), "--dataset", copy.to_str().unwrap(), "--out", "x"]).stderr,
    )
    .into_owned();
    assert!(e.contains("the same bytes as") && e.contains("count double"), "{e}");

    // The curves: one PNG, and per run the validation summary.
    let plots = dir.path().join("plots");
    let res = maq(&["inspect", "metrics", "--metrics", out.to_str().unwrap(), "--out", plots.to_str().unwrap(), "--window", "10"]);
    let stderr = String::from_utf8_lossy(&res.stderr).into_owned();
    assert!(res.status.success(), "{stderr}");
    assert_eq!(String::from_utf8_lossy(&res.stdout).trim(), plots.join("loss_curves.png").display().to_string());
    assert_eq!(image::image_dimensions(plots.join("loss_curves.png")).unwrap(), (900, 460));
    assert!(
        stderr.starts_with("run: 60 steps, training l1 ")
            && stderr.contains("validation L1 best")
            && stderr.contains("flat (within 5 % of best) from step"),
        "{stderr}"
    );
}

/// `--world-size 2` on the CPU: two processes, each with half of every step's micro-batches, their
/// gradients summed over TCP, train the policy one process trains accumulating all of them; rank 0 alone
/// writes the run, and either layout resumes the other.
#[test]
fn data_parallel_ranks_train_what_one_process_accumulating_trains() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demos.mcap");
    write_mcap(&data, &dataset()).unwrap();
    let config = dir.path().join("act.json");
    std::fs::write(
        &config,
        r#"{"dim_model": 32, "n_heads": 4, "dim_feedforward": 64, "n_encoder_layers": 1, "n_decoder_layers": 1,
            "n_vae_encoder_layers": 1, "latent_dim": 4, "chunk_size": 4, "n_action_steps": 4, "optimizer_lr": 0.001}"#,
    )
    .unwrap();
    let train = |out: &std::path::Path, steps: &str, extra: &[&str]| {
        let base = [
            "train",
            "--queries",
            "maq",
            "--num-queries",
            "3",
            "--dataset",
            data.to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--steps",
            steps,
            "--batch-size",
            "2",
        ];
        let res = maq(&[&base[..], extra].concat());
        assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
        String::from_utf8_lossy(&res.stderr).into_owned()
    };
    let (one, two) = (dir.path().join("one"), dir.path().join("two"));
    train(&one, "3", &["--grad-accum", "2"]);
    let log = train(&two, "3", &["--world-size", "2"]);
    assert!(log.contains("data parallel: 2 ranks on the CPU"), "{log}");
    assert_eq!(log.matches("train: 0/3 steps").count(), 1, "only rank 0 reports: {log}");
    let load = |d: &std::path::Path| candle_core::safetensors::load(d.join("model.safetensors"), &candle_core::Device::Cpu).unwrap();
    // Rank 0 adds rank 1's gradients to its own as one process adds its second micro-batch's: the same
    // floating-point sums, so the same weights bit for bit (AdamW would turn any rounding difference in a
    // gradient that is pure noise, as the attention key bias's, into a full-size step).
    let compare = |a: &std::path::Path, b: &std::path::Path| {
        let (a, b) = (load(a), load(b));
        assert_eq!(a.len(), b.len());
        for (name, t) in &a {
            let d = (t - &b[name]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert_eq!(d, 0.0, "{name}: the data-parallel weights differ");
        }
    };
    compare(&one.join("checkpoints/step_00000003"), &two.join("checkpoints/step_00000003"));
    let losses = |d: &std::path::Path| -> Vec<f64> {
        let csv = std::fs::read_to_string(d.join("metrics.csv")).unwrap();
        csv.lines().skip(1).map(|l| l.split(',').nth(1).unwrap().parse().unwrap()).collect()
    };
    assert_eq!(losses(&two).len(), 3, "one row per step, from rank 0 alone");
    assert_eq!(losses(&one), losses(&two));

    // One process resumes the two-rank run (and the other way round) to the same weights.
    train(&two, "5", &["--grad-accum", "2", "--resume"]);
    train(&one, "5", &["--world-size", "2", "--resume"]);
    compare(&one.join("checkpoints/step_00000005"), &two.join("checkpoints/step_00000005"));

    // With micro-batches of its own each rank takes every second one: the first step's loss (before any
    // update) is the one of a process accumulating all four.
    let (four, two_by_two) = (dir.path().join("four"), dir.path().join("two-by-two"));
    train(&four, "1", &["--grad-accum", "4"]);
    train(&two_by_two, "1", &["--grad-accum", "2", "--world-size", "2"]);
    let (a, b) = (losses(&four)[0], losses(&two_by_two)[0]);
    assert!((a - b).abs() < 1e-6 * a.abs(), "first losses {a} vs {b}");

    // A GPU run needs NCCL: a build without it says so before starting anything.
    if !cfg!(feature = "nccl") {
        let res = maq(&[
            "train",
            "--dataset",
            data.to_str().unwrap(),
            "--out",
            dir.path().join("gpu").to_str().unwrap(),
            "--world-size",
            "2",
            "--device",
            "cuda",
        ]);
        let e = String::from_utf8_lossy(&res.stderr);
        assert!(!res.status.success() && e.contains("--features nccl"), "{e}");
    }
}
