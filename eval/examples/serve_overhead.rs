//! Policy-server overhead per request on loopback: round trip − `server_timing.infer_ms`, for openpi's
//! ALOHA observation (14-d state + one 480×640 uint8 HWC camera), and what serialization costs.
//!
//! ```text
//! cargo run --release -p maq-eval --example serve_overhead [-- --requests 300]
//! cargo run --release -p maq-eval --example serve_overhead -- --url ws://127.0.0.1:8000 [--camera cam_high]
//! ```
//! By default the server runs in this process around a policy that only reads its inputs and returns a
//! zero chunk (100 × 14) and 8 gates: the overhead does not depend on the model, and a real ACT at
//! 480×640 would make each request seconds long on 2 cores. With `--url`, it measures a running
//! `maq serve` instead (whose policy must read a 14-d state and one 480×640 camera).

use std::net::TcpStream;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use maq::{Batch, Feature, FeatureKind};
use maq_eval::server::{encode_reply, msgpack, parse_request, CameraMap, PolicyServer, ServerConfig};
use maq_eval::FnPolicy;
use rmpv::Value;
use tungstenite::Message;

const STATE: usize = 14;
const H: usize = 480;
const W: usize = 640;
const CHUNK: usize = 100;
const GATES: usize = 8;

/// Reads every input (so the tensors are really built) and answers a zero chunk and uniform gates.
fn zero_policy(inputs: Vec<Feature>) -> Box<dyn maq::Policy> {
    let names: Vec<String> = inputs.iter().map(|f| f.name.clone()).collect();
    Box::new(FnPolicy::new(inputs, CHUNK, STATE, move |batch: &Batch| {
        for name in &names {
            batch.get(name)?;
        }
        Ok((Tensor::zeros((1, CHUNK, STATE), DType::F32, &Device::Cpu)?, Some(Tensor::full(1.0 / GATES as f32, (1, GATES), &Device::Cpu)?)))
    }))
}

/// openpi's ALOHA policy inputs under LeRobot's names.
fn policy_inputs() -> (Vec<Feature>, CameraMap) {
    let inputs = vec![
        Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![STATE] },
        Feature { name: "observation.images.top".into(), kind: FeatureKind::Visual, shape: vec![3, H, W] },
    ];
    (inputs, CameraMap::default())
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn ndarray(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
        (Value::Binary(b"shape".to_vec()), Value::Array(shape.iter().map(|d| Value::from(*d as u64)).collect())),
    ])
}

fn timed<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let t = Instant::now();
    let out = f();
    (out, t.elapsed().as_secs_f64() * 1e3)
}

fn row(name: &str, mut ms: Vec<f64>) -> String {
    ms.sort_by(|a, b| a.total_cmp(b));
    format!("| {name} | {:.3} | {:.3} | {:.3} |", percentile(&ms, 0.5), percentile(&ms, 0.9), ms[ms.len() - 1])
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    let requests: usize = arg("--requests").map(|s| s.parse()).transpose()?.unwrap_or(300);
    let camera = arg("--camera").unwrap_or_else(|| "cam_high".into());
    let mut in_process = None;
    let url = match arg("--url") {
        Some(u) => u,
        None => {
            let (inputs, _) = policy_inputs();
            let cfg = ServerConfig { port: 0, log: false, ..ServerConfig::default() };
            let server = PolicyServer::bind(zero_policy(inputs), cfg, Value::Nil)?;
            let url = format!("ws://{}", server.local_addr()?);
            let shutdown = server.shutdown_handle();
            in_process = Some((shutdown, std::thread::spawn(move || server.serve())));
            url
        }
    };

    // The observation openpi's ALOHA client sends: float64 agent_pos-like state and a uint8 HWC camera.
    let state: Vec<u8> = (0..STATE).flat_map(|i| (i as f64 * 0.1).to_le_bytes()).collect();
    let image: Vec<u8> = (0..H * W * 3).map(|i| (i % 251) as u8).collect();
    let obs = Value::Map(vec![
        ("state".into(), ndarray("<f8", &[STATE], state)),
        ("images".into(), Value::Map(vec![(camera.as_str().into(), ndarray("|u1", &[H, W, 3], image))])),
    ]);
    let addr = url.trim_start_matches("ws://").to_string();
    let stream = TcpStream::connect(&addr)?;
    stream.set_nodelay(true)?;
    let (mut ws, _) = tungstenite::client(url.as_str(), stream)?;
    ws.read()?; // metadata

    let (mut encode, mut decode, mut rtt, mut overhead, mut server_decode, mut infer) = (vec![], vec![], vec![], vec![], vec![], vec![]);
    for i in 0..requests + 10 {
        let (frame, enc_ms) = timed(|| {
            let mut out = Vec::with_capacity(H * W * 3 + 1024);
            rmpv::encode::write_value(&mut out, &obs).expect("Vec write");
            out
        });
        let t = Instant::now();
        ws.send(Message::binary(frame))?;
        let reply = match ws.read()? {
            Message::Binary(b) => b,
            Message::Text(t) => return Err(format!("server error: {t}").into()),
            other => return Err(format!("unexpected {other:?}").into()),
        };
        let rt_ms = t.elapsed().as_secs_f64() * 1e3;
        let (value, dec_ms) = timed(|| msgpack::decode(&reply).map(|v| (v.get("server_timing").cloned(), v.get("actions").is_some())));
        let (timing, has_actions) = value?;
        assert!(has_actions, "a reply without actions");
        let num = |k: &str| match timing.as_ref().and_then(|t| t.get(k)) {
            Some(msgpack::Value::Float(v)) => *v,
            _ => f64::NAN,
        };
        if i >= 10 {
            // The first requests warm caches and the allocator; they are not what a control loop sees.
            encode.push(enc_ms);
            decode.push(dec_ms);
            rtt.push(rt_ms);
            overhead.push(rt_ms - num("infer_ms"));
            server_decode.push(num("decode_ms"));
            infer.push(num("infer_ms"));
        }
    }
    // The server's reply encoding, timed here on the same chunk and gates (it is not in server_timing).
    let rows = vec![vec![0f32; STATE]; CHUNK];
    let gates = vec![1.0 / GATES as f32; GATES];
    let reply_encode: Vec<f64> = (0..requests).map(|_| timed(|| encode_reply(&rows, Some(&gates), 1.0, 1.0, Some(1.0))).1).collect();
    // The request decoding alone, without the socket: msgpack, then the observation into tensors.
    let mut frame = Vec::new();
    rmpv::encode::write_value(&mut frame, &obs)?;
    let (inputs, cameras) = policy_inputs();
    let cameras = cameras.with_defaults(&inputs)?;
    let (mut msgpack_only, mut to_tensors) = (vec![], vec![]);
    for _ in 0..requests {
        let (value, ms) = timed(|| msgpack::decode(&frame));
        let value = value?;
        msgpack_only.push(ms);
        let (request, ms) = timed(|| parse_request(&value, &inputs, &cameras));
        request?;
        to_tensors.push(ms);
    }

    println!(
        "{requests} requests to {url}: 14-d state (f8) + one 480×640×3 uint8 image ({:.2} MB per request)\n",
        (H * W * 3) as f64 / 1e6
    );
    println!("| ms per request | median | p90 | max |\n|---|---|---|---|");
    for (name, v) in [
        ("**server overhead** (round trip − infer_ms)", overhead),
        ("round trip (client send → reply read)", rtt),
        ("server infer_ms (the policy)", infer),
        ("server decode_ms (msgpack → tensors, HWC→CHW /255)", server_decode),
        ("  of which msgpack decode (in-process, no socket)", msgpack_only),
        ("  of which observation → tensors (in-process)", to_tensors),
        ("server reply encode (100 × 14 f32 + gates)", reply_encode),
        ("client request encode (rmpv)", encode),
        ("client reply decode", decode),
    ] {
        println!("{}", row(name, v));
    }
    ws.close(None)?;
    if let Some((shutdown, handle)) = in_process {
        // Let the close handshake finish, then stop the server.
        while ws.read().is_ok() {}
        shutdown.shutdown();
        handle.join().expect("server thread")?;
    }
    Ok(())
}
