//! `maq serve` end to end: the real binary on a free port, a tungstenite client speaking openpi's protocol
//! (msgpack-numpy arrays with bin keys), checked against `maq infer` on the same observation.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use maq::{MixtureConfig, QueryConfig, RouterConfig};
use maq_act::{ActConfig, ActPolicy, CheckpointFormat};
use rmpv::Value;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::{Message, WebSocket};

#[path = "../adapters/act/tests/support/mod.rs"]
mod support;

const FIXTURE: &str = "env_state_camera"; // state (5), environment_state (3), observation.images.top (3, 32, 64)
const H: usize = 32;
const W: usize = 64;

/// A running `maq serve`, killed when dropped (a failed assertion must not leave it behind).
struct Server {
    child: Child,
    port: u16,
    stdout: BufReader<std::process::ChildStdout>,
    /// What it printed at start (address and metadata).
    banner: String,
}

impl Server {
    fn start(checkpoint: &Path, extra: &[&str]) -> Server {
        let mut child = Command::new(env!("CARGO_BIN_EXE_maq"))
            .args(["serve", "--checkpoint", checkpoint.to_str().unwrap(), "--port", "0"])
            .args(extra)
            .env("RAYON_NUM_THREADS", "1")
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("run maq serve");
        let mut stdout = BufReader::new(child.stdout.take().unwrap());
        let mut banner = String::new();
        let mut port = None;
        while port.is_none() {
            let mut line = String::new();
            assert!(stdout.read_line(&mut line).unwrap() > 0, "maq serve exited before listening: {banner}");
            port = line.split("ws://127.0.0.1:").nth(1).and_then(|r| r.split_whitespace().next()).and_then(|p| p.parse().ok());
            banner += &line;
        }
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        banner += &line;
        Server { child, port: port.unwrap(), stdout, banner }
    }

    fn connect(&self) -> (WebSocket<TcpStream>, Value) {
        let stream = TcpStream::connect(("127.0.0.1", self.port)).unwrap();
        stream.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
        let (mut ws, _) = tungstenite::client(format!("ws://127.0.0.1:{}", self.port), stream).expect("websocket handshake");
        let metadata = match ws.read().unwrap() {
            Message::Binary(b) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
            other => panic!("the first frame must be binary metadata, got {other:?}"),
        };
        (ws, metadata)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn get<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    v.as_map()?.iter().find(|(k, _)| k.as_str() == Some(key) || k.as_slice() == Some(key.as_bytes())).map(|(_, v)| v)
}

/// openpi_client.msgpack_numpy's array layout.
fn ndarray(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
        (Value::Binary(b"shape".to_vec()), Value::Array(shape.iter().map(|d| Value::from(*d as u64)).collect())),
    ])
}

fn f32_array(values: &[f32]) -> Value {
    ndarray("<f4", &[values.len()], values.iter().flat_map(|v| v.to_le_bytes()).collect())
}

fn read_f32_ndarray(v: &Value) -> (Vec<usize>, Vec<f32>) {
    assert_eq!(get(v, "dtype").and_then(|d| d.as_str()), Some("<f4"));
    let shape: Vec<usize> = get(v, "shape").unwrap().as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
    let data = get(v, "data").unwrap().as_slice().unwrap();
    (shape, data.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect())
}

fn entries(v: &mut Value) -> &mut Vec<(Value, Value)> {
    match v {
        Value::Map(m) => m,
        other => panic!("not a map: {other}"),
    }
}

fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).unwrap();
    out
}

/// One request → the reply map (panics on an error frame).
fn infer(ws: &mut WebSocket<TcpStream>, obs: &Value) -> Value {
    ws.send(Message::binary(pack(obs))).unwrap();
    match ws.read().unwrap() {
        Message::Binary(b) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
        other => panic!("expected a binary reply, got {other:?}"),
    }
}

/// The error text and close code a bad request gets.
fn expect_error(ws: &mut WebSocket<TcpStream>) -> (String, Option<CloseCode>) {
    let text = match ws.read().unwrap() {
        Message::Text(t) => t.to_string(),
        other => panic!("expected a text error frame, got {other:?}"),
    };
    let mut code = None;
    loop {
        match ws.read() {
            Ok(Message::Close(frame)) => code = frame.map(|f| f.code),
            Ok(_) => {}
            Err(_) => break,
        }
    }
    (text, code)
}

/// The test observation: the fixture's e2e state/env, and a uint8 image.
struct Obs {
    state: Vec<f32>,
    env: Vec<f32>,
    /// (H, W, 3) bytes.
    hwc: Vec<u8>,
}

impl Obs {
    fn new(fixture: &Path) -> Obs {
        let (inputs, _) = support::e2e(fixture).unwrap();
        let first = |k: &str| inputs[k].get(0).unwrap().to_vec1::<f32>().unwrap();
        Obs {
            state: first("observation.state"),
            env: first("observation.environment_state"),
            hwc: (0..H * W * 3).map(|i| ((i * 37) % 256) as u8).collect(),
        }
    }

    fn chw_f32(&self) -> Vec<f32> {
        (0..3).flat_map(|c| (0..H * W).map(move |p| (c, p))).map(|(c, p)| self.hwc[p * 3 + c] as f32 / 255.0).collect()
    }

    /// openpi's ALOHA layout: `state`, nested `images: {cam_high: uint8 HWC}` (+ the env state by alias).
    fn openpi(&self) -> Value {
        Value::Map(vec![
            ("state".into(), f32_array(&self.state)),
            ("env_state".into(), f32_array(&self.env)),
            ("images".into(), Value::Map(vec![("cam_high".into(), ndarray("|u1", &[H, W, 3], self.hwc.clone()))])),
        ])
    }

    /// LeRobot's feature names, the image as float32 CHW in [0, 1].
    fn lerobot(&self) -> Value {
        let chw = self.chw_f32();
        Value::Map(vec![
            ("observation.state".into(), f32_array(&self.state)),
            ("observation.environment_state".into(), f32_array(&self.env)),
            ("observation.images.top".into(), ndarray("<f4", &[3, H, W], chw.iter().flat_map(|v| v.to_le_bytes()).collect())),
        ])
    }

    /// `maq infer` on the same observation: the chunk (K, A) and the gates when routed.
    fn maq_infer(&self, checkpoint: &Path, dir: &Path) -> (Vec<Vec<f32>>, Option<Vec<f32>>) {
        let d = &Device::Cpu;
        let obs: HashMap<String, Tensor> = [
            ("observation.state".to_string(), Tensor::from_vec(self.state.clone(), (1, self.state.len()), d).unwrap()),
            ("observation.environment_state".to_string(), Tensor::from_vec(self.env.clone(), (1, self.env.len()), d).unwrap()),
            ("observation.images.top".to_string(), Tensor::from_vec(self.chw_f32(), (1, 3, H, W), d).unwrap()),
        ]
        .into();
        let (obs_path, out_path) = (dir.join("obs.safetensors"), dir.join("chunk.safetensors"));
        candle_core::safetensors::save(&obs, &obs_path).unwrap();
        let res = Command::new(env!("CARGO_BIN_EXE_maq"))
            .args([
                "infer",
                "--checkpoint",
                checkpoint.to_str().unwrap(),
                "--observation",
                obs_path.to_str().unwrap(),
                "--out",
                out_path.to_str().unwrap(),
            ])
            .env("RAYON_NUM_THREADS", "1")
            .output()
            .unwrap();
        assert!(res.status.success(), "{}", String::from_utf8_lossy(&res.stderr));
        let out = candle_core::safetensors::load(&out_path, d).unwrap();
        (out["action"].get(0).unwrap().to_vec2().unwrap(), out.get("gates").map(|g| g.get(0).unwrap().to_vec1().unwrap()))
    }
}

fn fixture() -> PathBuf {
    support::fixtures_root().join(FIXTURE)
}

/// The fixture as a LeRobot policy directory (fixed query).
fn act_policy(dir: &Path) -> PathBuf {
    let out = dir.join("act");
    std::fs::create_dir(&out).unwrap();
    support::policy_dir(&fixture(), &out, support::Layout::Processors).unwrap();
    out
}

/// A MAQ-ACT (N = 3, latent-pooling router) on the fixture's geometry and normalization, seeded weights.
fn maq_policy(dir: &Path, act_dir: &Path) -> PathBuf {
    let mut cfg: ActConfig = serde_json::from_str(&std::fs::read_to_string(fixture().join("config.json")).unwrap()).unwrap();
    let weights = maq_act::checkpoint::read_weights(act_dir, &Device::Cpu).unwrap();
    let normalizer = maq_act::checkpoint::read_normalizer(act_dir, &cfg, &weights, &Device::Cpu).unwrap();
    cfg.queries = QueryConfig::Mixture(MixtureConfig::new(3, RouterConfig::latent_pooling_for_width(cfg.dim_model)));
    let policy = ActPolicy::new(cfg, normalizer, 7, &Device::Cpu).unwrap();
    let out = dir.join("maq");
    std::fs::create_dir(&out).unwrap();
    policy.save_as(&out, CheckpointFormat::Maq).unwrap();
    out
}

fn rows(reply: &Value) -> Vec<Vec<f32>> {
    let (shape, values) = read_f32_ndarray(get(reply, "actions").expect("actions"));
    assert_eq!(shape.len(), 2);
    values.chunks(shape[1]).map(|r| r.to_vec()).collect()
}

fn assert_close(a: &[Vec<f32>], b: &[Vec<f32>], what: &str) {
    assert_eq!((a.len(), a[0].len()), (b.len(), b[0].len()), "{what}: shapes");
    for (x, y) in a.iter().flatten().zip(b.iter().flatten()) {
        assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "{what}: {x} vs {y}");
    }
}

fn http_get(port: u16, path: &str) -> String {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: localhost\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

#[test]
fn serve_round_trip_matches_infer_for_both_layouts() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = act_policy(dir.path());
    let obs = Obs::new(&fixture());
    let (chunk, gates) = obs.maq_infer(&ckpt, dir.path());
    assert!(gates.is_none());
    let server = Server::start(&ckpt, &["--quiet"]);
    assert!(server.banner.contains("metadata:") && server.banner.contains("observation.images.top"), "{}", server.banner);

    let health = http_get(server.port, "/healthz");
    assert!(health.starts_with("HTTP/1.1 200"), "{health}");
    assert!(http_get(server.port, "/").starts_with("HTTP/1.1 426"), "a plain GET is told to upgrade");

    let (mut ws, metadata) = server.connect();
    assert_eq!(get(&metadata, "chunk_size").and_then(|v| v.as_u64()), Some(chunk.len() as u64));
    assert_eq!(get(&metadata, "action_dim").and_then(|v| v.as_u64()), Some(chunk[0].len() as u64));
    assert_eq!(get(&metadata, "execution").and_then(|v| v.as_str()), Some("chunk"));
    assert_eq!(get(&metadata, "queries").and_then(|v| v.as_str()), Some("fixed"));
    let shape = get(get(&metadata, "inputs").unwrap(), "observation.images.top").unwrap();
    assert_eq!(shape.as_array().unwrap().iter().map(|d| d.as_u64().unwrap()).collect::<Vec<_>>(), vec![3, H as u64, W as u64]);

    for (layout, request) in [("openpi", obs.openpi()), ("lerobot", obs.lerobot())] {
        let reply = infer(&mut ws, &request);
        assert_close(&rows(&reply), &chunk, layout);
        assert!(get(&reply, "gates").is_none(), "a fixed-query policy has no gates");
        let timing = get(&reply, "server_timing").unwrap();
        assert!(get(timing, "infer_ms").and_then(|v| v.as_f64()).unwrap() > 0.0);
        assert!(get(timing, "decode_ms").and_then(|v| v.as_f64()).unwrap() >= 0.0);
    }
    // The LeRobot fixture chunk itself (PyTorch's output for the e2e observation), through the server.
    let (inputs, expected) = support::e2e(&fixture()).unwrap();
    let img = inputs["observation.images.top"].get(0).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let dims = inputs["observation.images.top"].dims()[1..].to_vec();
    let request = Value::Map(vec![
        ("observation.state".into(), f32_array(&obs.state)),
        ("observation.environment_state".into(), f32_array(&obs.env)),
        ("observation.images.top".into(), ndarray("<f4", &dims, img.iter().flat_map(|v| v.to_le_bytes()).collect())),
    ]);
    let reply = infer(&mut ws, &request);
    let torch: Vec<Vec<f32>> = expected.get(0).unwrap().to_vec2().unwrap();
    for (x, y) in rows(&reply).iter().flatten().zip(torch.iter().flatten()) {
        assert!((x - y).abs() < 1e-3, "server {x} vs LeRobot {y}");
    }
    let timing = get(&reply, "server_timing").unwrap();
    assert!(get(timing, "prev_total_ms").is_some(), "from the second request on, as openpi");
}

#[test]
fn serve_maq_gates_and_server_side_execution() {
    let dir = tempfile::tempdir().unwrap();
    let act = act_policy(dir.path());
    let ckpt = maq_policy(dir.path(), &act);
    let obs = Obs::new(&fixture());
    let (chunk, gates) = obs.maq_infer(&ckpt, dir.path());
    let gates = gates.expect("a MAQ checkpoint routes");

    let server = Server::start(&ckpt, &["--quiet"]);
    let (mut ws, metadata) = server.connect();
    assert_eq!(get(&metadata, "num_queries").and_then(|v| v.as_u64()), Some(3));
    let reply = infer(&mut ws, &obs.openpi());
    assert_close(&rows(&reply), &chunk, "maq chunk");
    let got: Vec<f32> = get(&reply, "gates").expect("gates").as_array().unwrap().iter().map(|g| g.as_f64().unwrap() as f32).collect();
    assert_close(std::slice::from_ref(&got), std::slice::from_ref(&gates), "gates");
    assert!((got.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    drop(server);

    // Open loop: the first K actions.
    let server = Server::start(&ckpt, &["--quiet", "--n-action-steps", "2"]);
    let (mut ws, metadata) = server.connect();
    assert_eq!(get(&metadata, "action_rows").and_then(|v| v.as_u64()), Some(2));
    let reply = infer(&mut ws, &obs.openpi());
    assert_close(&rows(&reply), &chunk[..2], "open loop");
    drop(server);

    // Temporal ensemble: one action per request; the same observation twice gives the same chunk, so the
    // weighted average of chunk[1] (older, weight 1) and chunk[0] (newer, weight e^-m).
    let m = 0.5f32;
    let server = Server::start(&ckpt, &["--quiet", "--temporal-ensemble", "0.5"]);
    let (mut ws, _) = server.connect();
    let first = rows(&infer(&mut ws, &obs.openpi()));
    assert_close(&first, &chunk[..1], "ensemble step 0");
    let second = rows(&infer(&mut ws, &obs.openpi()));
    let w = (-m).exp();
    let expect: Vec<f32> = chunk[1].iter().zip(&chunk[0]).map(|(a, b)| (a + w * b) / (1.0 + w)).collect();
    assert_close(&second, &[expect], "ensemble step 1");
    // `reset: true` starts a new episode: back to chunk[0].
    let mut request = obs.openpi();
    entries(&mut request).push(("reset".into(), Value::Boolean(true)));
    assert_close(&rows(&infer(&mut ws, &request)), &chunk[..1], "after reset");
}

#[test]
fn serve_survives_bad_clients_and_stops_on_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = act_policy(dir.path());
    let obs = Obs::new(&fixture());
    let mut server = Server::start(&ckpt, &["--max-message-size", "1"]);
    let (mut good, _) = server.connect();
    let expected = rows(&infer(&mut good, &obs.openpi()));

    // Garbage bytes in a binary frame.
    let (mut ws, _) = server.connect();
    ws.send(Message::binary(vec![0xc1, 0xff, 0x00])).unwrap();
    let (text, code) = expect_error(&mut ws);
    assert!(text.contains("not msgpack"), "{text}");
    assert_eq!(code, Some(CloseCode::Error), "close 1011");

    // A wrong image size: the error names the key and both shapes.
    let (mut ws, _) = server.connect();
    let mut bad = obs.openpi();
    entries(&mut bad)[2].1 = Value::Map(vec![("cam_high".into(), ndarray("|u1", &[224, 224, 3], vec![0; 224 * 224 * 3]))]);
    ws.send(Message::binary(pack(&bad))).unwrap();
    let (text, code) = expect_error(&mut ws);
    assert!(text.contains("'images.cam_high'") && text.contains("(224, 224, 3)") && text.contains("(3, 32, 64)"), "{text}");
    assert_eq!(code, Some(CloseCode::Error));

    // A wrong dtype.
    let (mut ws, _) = server.connect();
    let mut bad = obs.openpi();
    entries(&mut bad)[0].1 = ndarray(">f4", &[5], vec![0; 20]);
    ws.send(Message::binary(pack(&bad))).unwrap();
    let (text, _) = expect_error(&mut ws);
    assert!(text.contains("'state'") && text.contains(">f4"), "{text}");

    // A frame over --max-message-size 1 (MiB): an error frame or a dropped connection, never a reply.
    let (mut ws, _) = server.connect();
    let sent = ws.send(Message::binary(vec![0u8; 3 << 19]));
    if sent.is_ok() {
        match ws.read() {
            Ok(Message::Text(t)) => assert!(t.contains("too large") && t.contains("1048576"), "{t}"),
            Ok(other) => panic!("an oversized request got {other:?}"),
            Err(_) => {}
        }
    }

    // Not a websocket at all, and a client that vanishes halfway through a request.
    let mut raw = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    raw.write_all(b"\x00\x01garbage\r\n\r\n").unwrap();
    drop(raw);
    let (mut ws, _) = server.connect();
    let frame = pack(&obs.openpi());
    let stream = ws.get_mut();
    // A masked binary frame header announcing the whole request, then only half of it.
    let mut partial = vec![0x82, 0xfe];
    partial.extend_from_slice(&(frame.len() as u16).to_be_bytes());
    partial.extend_from_slice(&[0, 0, 0, 0]);
    partial.extend_from_slice(&frame[..frame.len() / 2]);
    stream.write_all(&partial).unwrap();
    drop(ws);

    // The first client never noticed; several clients at once all get the right chunk.
    assert_close(&rows(&infer(&mut good, &obs.openpi())), &expected, "after the bad clients");
    let port = server.port;
    let clients: Vec<_> = (0..4)
        .map(|_| {
            let request = pack(&obs.openpi());
            std::thread::spawn(move || {
                let stream = TcpStream::connect(("127.0.0.1", port)).unwrap();
                let (mut ws, _) = tungstenite::client(format!("ws://127.0.0.1:{port}"), stream).unwrap();
                ws.read().unwrap(); // metadata
                (0..3)
                    .map(|_| {
                        ws.send(Message::binary(request.clone())).unwrap();
                        match ws.read().unwrap() {
                            Message::Binary(b) => rows(&rmpv::decode::read_value(&mut &b[..]).unwrap()),
                            other => panic!("{other:?}"),
                        }
                    })
                    .collect::<Vec<_>>()
            })
        })
        .collect();
    for c in clients {
        for r in c.join().unwrap() {
            assert_close(&r, &expected, "concurrent client");
        }
    }

    // SIGTERM with a request in flight: it is answered, then the server closes (1001) and exits 0.
    good.send(Message::binary(pack(&obs.openpi()))).unwrap();
    let status = Command::new("kill").args(["-TERM", &server.child.id().to_string()]).status().unwrap();
    assert!(status.success());
    match good.read().unwrap() {
        Message::Binary(b) => assert_close(&rows(&rmpv::decode::read_value(&mut &b[..]).unwrap()), &expected, "in-flight request"),
        other => panic!("the in-flight request got {other:?}"),
    }
    match good.read() {
        Ok(Message::Close(Some(f))) => assert_eq!(f.code, CloseCode::Away),
        other => panic!("expected close 1001 after the reply, got {other:?}"),
    }
    let started = Instant::now();
    let exit = loop {
        if let Some(s) = server.child.try_wait().unwrap() {
            break s;
        }
        assert!(started.elapsed() < Duration::from_secs(10), "maq serve did not stop within 10 s of SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(exit.success(), "{exit:?}");
    let mut rest = String::new();
    server.stdout.read_to_string(&mut rest).unwrap();
    assert!(rest.contains("stopped after") && rest.contains("errors"), "{rest}");
}

#[test]
fn serve_runs_an_openvla_oft_checkpoint_with_the_prompt() {
    // The tiny OpenVLA-OFT checkpoint in the Hugging Face layout and its PyTorch reference (gen_oft_checkpoint.py).
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/openvla_oft_ckpt");
    let reference = candle_core::safetensors::load(fixtures.join("reference.safetensors"), &Device::Cpu).unwrap();
    let server = Server::start(&fixtures.join("checkpoint"), &["--oft-preset", "tiny", "--unnorm-key", "libero_spatial_no_noops"]);
    let (mut ws, metadata) = server.connect();
    assert_eq!(get(&metadata, "policy").and_then(|p| p.as_str()), Some("openvla-oft"));
    let images = reference["raw_images"].get(0).unwrap(); // (2 cameras, 3, 28, 28)
    let image = |i: usize| {
        let v = images.get(i).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        ndarray("<f4", &[3, 28, 28], v.iter().flat_map(|x| x.to_le_bytes()).collect())
    };
    let state = reference["proprio"].get(0).unwrap().to_vec1::<f32>().unwrap();
    let obs = Value::Map(vec![
        (Value::from("observation.images.top"), image(0)),
        (Value::from("observation.images.wrist"), image(1)),
        (Value::from("state"), f32_array(&state)),
        (Value::from("prompt"), Value::from("pick up the black bowl and place it on the plate")),
    ]);
    let want = reference["actions"].get(0).unwrap().to_vec2::<f32>().unwrap();
    let got = rows(&infer(&mut ws, &obs));
    for (x, y) in got.iter().flatten().zip(want.iter().flatten()) {
        assert!((x - y).abs() <= 1e-4, "served OpenVLA-OFT action {x} vs the reference {y}");
    }
}
