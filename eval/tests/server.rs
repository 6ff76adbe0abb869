//! The policy server in-process, around a small deterministic policy: settings are validated, a
//! connection over the limit is refused with 503, and the shutdown handle stops `serve` with its counts.

mod support;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;

use candle_core::{Device, Tensor};
use maq::{Batch, Feature, FeatureKind};
use maq_eval::server::{PolicyServer, ServerConfig};
use maq_eval::{Execution, FnPolicy, ServerError};
use tungstenite::Message;

/// Chunk row t = state + t, gates (0.25, 0.75): easy to check through the wire.
struct Offsets;

impl Offsets {
    #[allow(clippy::new_ret_no_self)]
    fn new() -> Box<dyn maq::Policy> {
        let inputs = vec![Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![2] }];
        Box::new(FnPolicy::new(inputs, 4, 2, |batch: &Batch| {
            let state = batch.get("observation.state")?.to_vec2::<f32>()?;
            let rows: Vec<f32> = (0..4).flat_map(|t| state[0].iter().map(move |s| s + t as f32)).collect();
            Ok((Tensor::from_vec(rows, (1, 4, 2), &Device::Cpu)?, Some(Tensor::new(&[[0.25f32, 0.75]], &Device::Cpu)?)))
        }))
    }
}

fn config() -> ServerConfig {
    ServerConfig { port: 0, log: false, max_connections: 1, ..ServerConfig::default() }
}

#[test]
fn settings_are_checked_before_listening() {
    let bad = ServerConfig { execution: Some(Execution::OpenLoop(5)), ..config() };
    let e = PolicyServer::bind(Offsets::new(), bad, rmpv::Value::Nil).err().expect("n_action_steps 5 > chunk 4");
    assert!(matches!(&e, ServerError::Config(m) if m.contains("n_action_steps (5)")), "{e}");
    let bad = ServerConfig { cameras: maq_eval::CameraMap(vec![("cam_high".into(), "observation.images.top".into())]), ..config() };
    let e = PolicyServer::bind(Offsets::new(), bad, rmpv::Value::Nil).err().expect("no such camera");
    assert!(e.to_string().contains("no camera 'observation.images.top'"), "{e}");
    let e = PolicyServer::bind(Offsets::new(), config(), rmpv::Value::from(3)).err().expect("metadata must be a map");
    assert!(e.to_string().contains("must be a map"), "{e}");
}

#[test]
fn open_loop_rows_connection_limit_and_shutdown() {
    let cfg = ServerConfig { execution: Some(Execution::OpenLoop(3)), ..config() };
    let server = PolicyServer::bind(Offsets::new(), cfg, rmpv::Value::Map(vec![("policy".into(), "offsets".into())])).unwrap();
    let addr = server.local_addr().unwrap();
    let shutdown = server.shutdown_handle();
    let serving = std::thread::spawn(move || server.serve());

    let (mut ws, _) = tungstenite::client(format!("ws://{addr}"), TcpStream::connect(addr).unwrap()).unwrap();
    let metadata = match ws.read().unwrap() {
        Message::Binary(b) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
        other => panic!("{other:?}"),
    };
    let meta = |k: &str| metadata.as_map().unwrap().iter().find(|(key, _)| key.as_str() == Some(k)).map(|(_, v)| v.clone());
    assert_eq!(meta("policy").and_then(|v| v.as_str().map(String::from)).as_deref(), Some("offsets"));
    assert_eq!(meta("action_rows").and_then(|v| v.as_u64()), Some(3));

    ws.send(Message::binary(support::state_request())).unwrap();
    let reply = match ws.read().unwrap() {
        Message::Binary(b) => b,
        other => panic!("{other:?}"),
    };
    let reply = maq_eval::server::msgpack::decode(&reply).unwrap();
    let actions = maq_eval::server::msgpack::ndarray(reply.get("actions").unwrap(), "actions").unwrap().unwrap();
    assert_eq!(actions.shape, vec![3, 2], "the n_action_steps rows");
    assert_eq!((0..6).map(|i| actions.get_f32(i)).collect::<Vec<_>>(), vec![1., 2., 2., 3., 3., 4.]);
    assert_eq!(
        reply.get("gates"),
        Some(&maq_eval::server::msgpack::Value::Array(vec![
            maq_eval::server::msgpack::Value::Float(0.25),
            maq_eval::server::msgpack::Value::Float(0.75)
        ]))
    );

    // max_connections = 1: a second client is refused while the first is connected.
    let mut second = TcpStream::connect(addr).unwrap();
    second.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    second.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    let mut text = String::new();
    let _ = second.read_to_string(&mut text);
    assert!(text.starts_with("HTTP/1.1 503"), "{text}");

    shutdown.shutdown();
    match ws.read() {
        Ok(Message::Close(Some(f))) => assert_eq!(u16::from(f.code), 1001),
        other => panic!("expected close 1001, got {other:?}"),
    }
    while ws.read().is_ok() {}
    let stats = serving.join().unwrap().unwrap();
    assert_eq!((stats.connections, stats.requests, stats.errors), (2, 1, 0));
}
