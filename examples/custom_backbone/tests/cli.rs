//! The out-of-tree backbone through the whole command, as a user runs it: demos from the built-in simulator,
//! training with its fixed query and with MAQ, evaluation in the simulator, one served request, inference
//! and an audit — all through `custom-maq`, the main.rs of a few lines.

use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::Duration;

use candle_core::{Device, Tensor};
use rmpv::Value;
use tungstenite::Message;

fn custom_maq(args: &[&str]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_custom-maq")).args(args).env("RAYON_NUM_THREADS", "1").output().expect("run custom-maq");
    assert!(out.status.success(), "custom-maq {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    out
}

/// The L1 loss of the first and last five steps of a run's metrics.csv.
fn loss_fell(run: &Path) -> (f64, f64) {
    let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let l1 = header.iter().position(|h| *h == "l1").expect("an l1 column");
    let values: Vec<f64> = csv.lines().skip(1).map(|l| l.split(',').nth(l1).unwrap().parse().unwrap()).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    (mean(&values[..5]), mean(&values[values.len() - 5..]))
}

fn get<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    v.as_map()?.iter().find(|(k, _)| k.as_str() == Some(key)).map(|(_, v)| v)
}

/// `maq serve` on a free port: the metadata, then one request answered with the chunk and its gates.
fn serve_one_request(checkpoint: &Path) -> (Value, Value) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_custom-maq"))
        .args(["serve", "--checkpoint", checkpoint.to_str().unwrap(), "--port", "0", "--quiet"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("run custom-maq serve");
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    stdout.read_line(&mut line).unwrap();
    let port: u16 = line
        .split("ws://127.0.0.1:")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("no address in {line:?}"));
    let stream = TcpStream::connect(("127.0.0.1", port)).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let (mut ws, _) = tungstenite::client(format!("ws://127.0.0.1:{port}"), stream).expect("websocket handshake");
    let read = |ws: &mut tungstenite::WebSocket<TcpStream>| match ws.read().unwrap() {
        Message::Binary(b) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
        other => panic!("expected a binary frame, got {other:?}"),
    };
    let metadata = read(&mut ws);
    let floats = |n: usize| Value::Array((0..n).map(|i| Value::from(0.1 * i as f64)).collect());
    let request = Value::Map(vec![("observation.state".into(), floats(8)), ("observation.environment_state".into(), floats(8))]);
    let mut frame = Vec::new();
    rmpv::encode::write_value(&mut frame, &request).unwrap();
    ws.send(Message::binary(frame)).unwrap();
    let reply = read(&mut ws);
    let _ = child.kill();
    let _ = child.wait();
    (metadata, reply)
}

#[test]
fn an_out_of_tree_backbone_gets_the_whole_command() {
    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("demos.mcap");
    custom_maq(&["data", "generate", "--env", "builtin:all", "--episodes", "3", "--image", "none", "--out", demos.to_str().unwrap()]);

    for queries in ["fixed", "maq"] {
        let run = dir.path().join(queries);
        let args =
            ["train", "--backbone", "tiny-mlp", "--queries", queries, "--dataset", demos.to_str().unwrap(), "--out", run.to_str().unwrap()];
        custom_maq(&[&args[..], &["--steps", "80", "--batch-size", "32", "--checkpoint-every", "40"]].concat());
        let (first, last) = loss_fell(&run);
        assert!(last < 0.8 * first, "{queries}: L1 fell only from {first} to {last}");
    }
    let maq_run = dir.path().join("maq");

    let eval = custom_maq(&[
        "eval",
        "--checkpoint",
        maq_run.to_str().unwrap(),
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
    assert!(eval["tasks"][0]["stage_agreement"]["nmi"].as_f64().is_some(), "the MAQ policy's gates are traced against the stages");

    let (metadata, reply) = serve_one_request(&maq_run);
    assert_eq!(get(&metadata, "policy").and_then(|p| p.as_str()), Some("tiny-mlp"));
    assert_eq!(get(&metadata, "num_queries").and_then(|n| n.as_u64()), Some(4));
    let gates: Vec<f64> = get(&reply, "gates").and_then(|g| g.as_array()).expect("gates").iter().map(|g| g.as_f64().unwrap()).collect();
    assert_eq!(gates.len(), 4);
    assert!((gates.iter().sum::<f64>() - 1.0).abs() < 1e-4);

    let observation = dir.path().join("obs.safetensors");
    let state = Tensor::ones((3, 8), candle_core::DType::F32, &Device::Cpu).unwrap();
    candle_core::safetensors::save(
        &[("observation.state", state.clone()), ("observation.environment_state", state)].into_iter().collect(),
        &observation,
    )
    .unwrap();
    let chunk = dir.path().join("chunk.safetensors");
    custom_maq(&[
        "infer",
        "--checkpoint",
        maq_run.to_str().unwrap(),
        "--observation",
        observation.to_str().unwrap(),
        "--out",
        chunk.to_str().unwrap(),
    ]);
    let out = candle_core::safetensors::load(&chunk, &Device::Cpu).unwrap();
    assert_eq!(out["action"].dims(), [3, 10, 8]);
    assert_eq!(out["gates"].dims(), [3, 4]);

    let audit = custom_maq(&["audit", "--backbone", "tiny-mlp", "--queries", "maq", "--json"]);
    let audit: serde_json::Value = serde_json::from_slice(&audit.stdout).unwrap();
    assert_eq!(audit["backbone"], "tiny-mlp");
    // N = 4 queries of (10, 32) and a token-preserving router Linear(32 → 4).
    assert_eq!(audit["query_params"], 4 * 10 * 32 + 32 * 4 + 4);
    assert_eq!(audit["router_params"], 32 * 4 + 4);
}
