//! CLIP-RT+ through the command: `maq infer` and `maq serve` on the reference checkpoint (open_clip's layout,
//! the actions scripts/gen_clip_rt_fixtures.py recorded), `maq audit` of the LIBERO geometry, and a tiny
//! policy trained on built-in-simulator demos (placeholder and MAQ, full and LoRA), reloaded by `maq infer`
//! and evaluated in the simulator with its instruction.

use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

use candle_core::{Device, Tensor};
use rmpv::Value;
use tungstenite::Message;

fn maq(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_maq")).args(args).env("RAYON_NUM_THREADS", "1").output().expect("run maq")
}

fn ok(args: &[&str]) -> Output {
    let out = maq(args);
    assert!(out.status.success(), "maq {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    out
}

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/clip_rt").join(name)
}

/// The reference checkpoint as open_clip lays it out, its pickle unpacked (committed gzipped).
fn checkpoint_dir() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for f in ["open_clip_config.json", "tokenizer.json"] {
        std::fs::copy(fixture("checkpoint").join(f), dir.path().join(f)).unwrap();
    }
    let mut gz = flate2::read::GzDecoder::new(std::fs::File::open(fixture("checkpoint/open_clip_pytorch_model.bin.gz")).unwrap());
    std::io::copy(&mut gz, &mut std::fs::File::create(dir.path().join("open_clip_pytorch_model.bin")).unwrap()).unwrap();
    dir
}

/// The instructions of the recorded batch (prompts 0, 2 and 7 of the fixture).
fn instructions() -> Vec<String> {
    let ids: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture("token_ids.json")).unwrap()).unwrap();
    [0, 2, 7].iter().map(|&i| ids["instructions"][i].as_str().unwrap().to_string()).collect()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
}

#[test]
fn infer_on_the_reference_checkpoint_reproduces_open_clip() {
    let ckpt = checkpoint_dir();
    let expected = candle_core::safetensors::load(fixture("expected.safetensors"), &Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let obs = dir.path().join("obs.safetensors");
    // Any single camera name: CLIP-RT+ reads the batch's one camera.
    candle_core::safetensors::save(&[("observation.images.agentview", expected["images"].clone())].into_iter().collect(), &obs).unwrap();
    let out = dir.path().join("chunk.safetensors");
    let mut args: Vec<String> =
        ["infer", "--checkpoint", ckpt.path().to_str().unwrap(), "--observation", obs.to_str().unwrap(), "--out", out.to_str().unwrap()]
            .map(String::from)
            .to_vec();
    for i in instructions() {
        args.extend(["--instruction".to_string(), i]);
    }
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let chunk = candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
    let d = max_diff(&chunk["action"], &expected["actions"]);
    assert!(d <= 1e-4, "maq infer differs from open_clip's actions by {d}");
    assert!(!chunk.contains_key("gates"), "CLIP-RT+ itself does not route");

    // The same checkpoint behind `maq serve`: a uint8 image and the prompt, as openpi clients send them.
    let (metadata, reply) = serve_one(ckpt.path(), &expected["images"], &instructions()[0]);
    assert_eq!(get(&metadata, "policy").and_then(Value::as_str), Some("clip-rt"));
    let actions = get(&reply, "actions").expect("actions");
    let shape: Vec<u64> = get(actions, "shape").and_then(Value::as_array).unwrap().iter().map(|d| d.as_u64().unwrap()).collect();
    assert_eq!(shape, [8, 7]);
}

fn get<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    v.as_map()?.iter().find(|(k, _)| k.as_str() == Some(key) || k.as_slice() == Some(key.as_bytes())).map(|(_, v)| v)
}

/// `maq serve` on a free port: the metadata, and the reply to one observation (the first image of
/// `images` as uint8 HWC and `prompt`).
fn serve_one(checkpoint: &Path, images: &Tensor, prompt: &str) -> (Value, Value) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_maq"))
        .args(["serve", "--checkpoint", checkpoint.to_str().unwrap(), "--port", "0", "--quiet"])
        .env("RAYON_NUM_THREADS", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    stdout.read_line(&mut line).unwrap();
    let port: u16 = line
        .split("ws://127.0.0.1:")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("{line:?}"));
    let stream = TcpStream::connect(("127.0.0.1", port)).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let (mut ws, _) = tungstenite::client(format!("ws://127.0.0.1:{port}"), stream).unwrap();
    let read = |ws: &mut tungstenite::WebSocket<TcpStream>| match ws.read().unwrap() {
        Message::Binary(b) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
        other => panic!("expected a binary frame, got {other:?}"),
    };
    let metadata = read(&mut ws);
    let image = images.get(0).unwrap().permute((1, 2, 0)).unwrap(); // (H, W, 3)
    let dims = image.dims().to_vec();
    let bytes: Vec<u8> =
        image.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8).collect();
    let ndarray = Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(bytes)),
        (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
        (Value::Binary(b"shape".to_vec()), Value::Array(dims.iter().map(|d| Value::from(*d as u64)).collect())),
    ]);
    let request = Value::Map(vec![("observation.images.image".into(), ndarray), ("prompt".into(), prompt.into())]);
    let mut frame = Vec::new();
    rmpv::encode::write_value(&mut frame, &request).unwrap();
    ws.send(Message::binary(frame)).unwrap();
    let reply = read(&mut ws);
    let _ = child.kill();
    let _ = child.wait();
    (metadata, reply)
}

#[test]
fn audit_of_the_libero_geometry() {
    let json = |args: &[&str]| -> serde_json::Value { serde_json::from_slice(&ok(args).stdout).unwrap() };
    let a = json(&["audit", "--backbone", "clip-rt", "--preset", "libero", "--json"]);
    assert_eq!(a["total_params"], 1_350_195_976u64);
    let m = json(&["audit", "--backbone", "clip-rt", "--preset", "libero", "--queries", "maq", "--num-queries", "16", "--json"]);
    assert_eq!(m["query_params"], 950_288);
    assert_eq!(m["router_params"], 32_784);
    let out = maq(&["audit", "--backbone", "clip-rt", "--queries", "fixed"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("placeholder or maq"));
}

/// The L1 loss of the first and last five steps of a run.
fn l1_first_last(run: &Path) -> (f64, f64) {
    let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let l1 = header.iter().position(|h| *h == "l1").unwrap();
    let v: Vec<f64> = csv.lines().skip(1).map(|l| l.split(',').nth(l1).unwrap().parse().unwrap()).collect();
    (v[..5].iter().sum::<f64>() / 5.0, v[v.len() - 5..].iter().sum::<f64>() / 5.0)
}

#[test]
fn a_tiny_policy_trains_reloads_and_runs_in_the_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("demos.mcap");
    let d = demos.to_str().unwrap();
    ok(&["data", "generate", "--env", "builtin:all", "--episodes", "2", "--image", "32x32", "--out", d]);
    let train = |extra: &[&str], out: &Path| {
        let common = [
            "--backbone",
            "clip-rt",
            "--preset",
            "tiny",
            "--dataset",
            d,
            "--out",
            out.to_str().unwrap(),
            "--steps",
            "40",
            "--batch-size",
            "4",
            "--lr",
            "1e-3",
        ];
        ok(&[extra, &common[..]].concat());
    };
    let placeholder = dir.path().join("placeholder");
    train(&["train"], &placeholder);
    let mixture = dir.path().join("maq");
    train(&["train", "--queries", "maq", "--num-queries", "16"], &mixture);
    let lora = dir.path().join("lora");
    train(&["finetune", "--lora", "--lora-rank", "4", "--queries", "maq"], &lora);
    for run in [&placeholder, &mixture, &lora] {
        let (first, last) = l1_first_last(run);
        assert!(last < 0.9 * first, "{}: L1 fell only from {first} to {last}", run.display());
    }
    let (_, latest) = maq::trainer::latest_checkpoint(&lora).unwrap().unwrap();
    assert!(latest.join("lora_adapter/adapter_model.safetensors").is_file(), "a PEFT adapter");

    // `maq infer` reloads a trained run, the instruction given once for the batch.
    let obs = dir.path().join("obs.safetensors");
    let image = Tensor::rand(0f32, 1.0, (2, 3, 32, 32), &Device::Cpu).unwrap();
    candle_core::safetensors::save(&[("observation.images.top", image)].into_iter().collect(), &obs).unwrap();
    let out = dir.path().join("chunk.safetensors");
    ok(&[
        "infer",
        "--checkpoint",
        mixture.to_str().unwrap(),
        "--observation",
        obs.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--instruction",
        "transfer the cube",
    ]);
    let chunk = candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
    assert_eq!(chunk["action"].dims(), [2, 8, 8]);
    assert_eq!(chunk["gates"].dims(), [2, 16]);

    let eval = ok(&[
        "eval",
        "--checkpoint",
        mixture.to_str().unwrap(),
        "--env",
        "builtin:transfer-cube",
        "--episodes",
        "1",
        "--stage-episodes",
        "1",
        "--json",
    ]);
    let eval: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    assert_eq!(eval["tasks"][0]["episodes"], 1);
    assert!(eval["tasks"][0]["stage_agreement"]["nmi"].as_f64().is_some(), "gates traced against the expert's stages");
}
