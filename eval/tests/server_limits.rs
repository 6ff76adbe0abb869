//! The policy server under the attacks of issue 14's campaign: clients that connect and idle, stall in
//! their handshake or mid-frame, or hold every slot, must not lock other clients out, and a client refused
//! under load reads a 503 with a body rather than a reset.

mod support;

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use maq::{Batch, Feature, FeatureKind};
use maq_eval::server::{PolicyServer, ServeStats, ServerConfig, ShutdownHandle};
use maq_eval::{FnPolicy, ServerError};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::Message;

/// Chunk rows = the state, four times.
fn echo(features: Vec<Feature>) -> Box<dyn maq::Policy> {
    Box::new(FnPolicy::new(features, 4, 2, |batch: &Batch| {
        let state = batch.get("observation.state")?.to_vec2::<f32>()?;
        Ok((Tensor::from_vec(state[0].repeat(4), (1, 4, 2), &Device::Cpu)?, None))
    }))
}

struct Running {
    addr: SocketAddr,
    shutdown: ShutdownHandle,
    serving: JoinHandle<Result<ServeStats, ServerError>>,
}

impl Running {
    fn start(config: ServerConfig) -> Self {
        let features = vec![Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![2] }];
        let server = PolicyServer::bind(echo(features), ServerConfig { port: 0, log: false, ..config }, rmpv::Value::Nil).unwrap();
        let (addr, shutdown) = (server.local_addr().unwrap(), server.shutdown_handle());
        Self { addr, shutdown, serving: std::thread::spawn(move || server.serve()) }
    }

    fn stop(self) -> ServeStats {
        self.shutdown.shutdown();
        self.serving.join().unwrap().unwrap()
    }

    /// A websocket client past the metadata frame.
    fn client(&self) -> tungstenite::WebSocket<TcpStream> {
        let socket = TcpStream::connect(self.addr).unwrap();
        socket.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let (mut ws, _) = tungstenite::client(format!("ws://{}", self.addr), socket).unwrap();
        assert!(matches!(ws.read().unwrap(), Message::Binary(_)), "the metadata frame");
        ws
    }
}

fn served(ws: &mut tungstenite::WebSocket<TcpStream>) {
    ws.send(Message::binary(support::state_request())).unwrap();
    assert!(matches!(ws.read().unwrap(), Message::Binary(_)), "a reply");
}

/// The close code the server ends the connection with, and how long it took; text frames before it are
/// collected.
fn close_of(ws: &mut tungstenite::WebSocket<TcpStream>) -> (CloseCode, String, Duration) {
    let started = Instant::now();
    let mut text = String::new();
    loop {
        match ws.read() {
            Ok(Message::Close(Some(f))) => return (f.code, format!("{text}{}", f.reason), started.elapsed()),
            Ok(Message::Text(t)) => text.push_str(&t),
            Ok(_) => {}
            Err(e) => panic!("no close frame: {e}"),
        }
    }
}

fn quick() -> ServerConfig {
    ServerConfig {
        handshake_timeout: Duration::from_millis(400),
        frame_timeout: Duration::from_millis(400),
        idle_timeout: Some(Duration::from_millis(600)),
        evict_idle_after: Some(Duration::from_millis(200)),
        ..ServerConfig::default()
    }
}

#[test]
fn a_silent_or_stalled_handshake_is_dropped() {
    let server = Running::start(quick());
    for prefix in [&b""[..], b"GET / HTTP/1.1\r\nHost: x\r\n"] {
        let mut socket = TcpStream::connect(server.addr).unwrap();
        socket.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        socket.write_all(prefix).unwrap();
        let started = Instant::now();
        let mut rest = Vec::new();
        let _ = socket.read_to_end(&mut rest);
        assert!(started.elapsed() < Duration::from_secs(2), "dropped after the handshake timeout, not {:?}", started.elapsed());
    }
    server.stop();
}

#[test]
fn a_client_stalled_mid_frame_is_closed_and_an_idle_one_too() {
    let server = Running::start(quick());
    let mut stalled = server.client();
    // A binary frame announcing 1000 payload bytes, of which 10 arrive.
    let mut partial = vec![0x82, 0x80 | 126, 0x03, 0xe8, 0, 0, 0, 0];
    partial.extend([0u8; 10]);
    stalled.get_mut().write_all(&partial).unwrap();
    let (code, text, took) = close_of(&mut stalled);
    assert_eq!(code, CloseCode::Policy, "{text}");
    assert!(text.contains("the request stalled"), "{text}");
    assert!(took < Duration::from_secs(2), "{took:?}");
    // A request trickling in a byte at a time is cut off too, once six frame timeouts have passed.
    let mut slow = server.client();
    let mut writer = slow.get_ref().try_clone().unwrap();
    let bytes = partial.clone();
    let trickle = std::thread::spawn(move || {
        for byte in bytes.iter().cycle().take(400) {
            if writer.write_all(&[*byte]).is_err() {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    });
    let started = Instant::now();
    let (code, text, _) = close_of(&mut slow);
    assert_eq!(code, CloseCode::Policy, "{text}");
    assert!(text.contains("did not arrive whole within") && started.elapsed() >= Duration::from_millis(2300), "{text}");
    trickle.join().unwrap();

    let mut idle = server.client();
    served(&mut idle);
    let (code, text, took) = close_of(&mut idle);
    assert_eq!(code, CloseCode::Away);
    assert!(text.contains("idle") && took >= Duration::from_millis(500), "{text} after {took:?}");
    server.stop();
}

#[test]
fn idle_clients_at_the_limit_give_way_to_new_ones() {
    let server = Running::start(ServerConfig { max_connections: 3, idle_timeout: None, ..quick() });
    let mut idle: Vec<_> = (0..3).map(|_| server.client()).collect();
    served(&mut idle[2]); // the most recently used of the three
    std::thread::sleep(Duration::from_millis(300));
    // A new client gets in: the connection idle longest (the first) is closed with "try again later".
    let mut newcomer = server.client();
    served(&mut newcomer);
    let (code, text, _) = close_of(&mut idle[0]);
    assert_eq!(code, CloseCode::Again, "{text}");
    served(&mut idle[2]);
    let stats = server.stop();
    assert_eq!(stats.evicted, 1);
}

#[test]
fn clients_refused_under_load_read_a_503_with_a_body() {
    let server = Running::start(ServerConfig { max_connections: 1, evict_idle_after: None, ..quick() });
    let mut first = server.client();
    served(&mut first);
    // A request with a large body: unread input at close would send the client a reset instead.
    let mut refused = TcpStream::connect(server.addr).unwrap();
    refused.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let body = vec![b'x'; 256 << 10];
    let head = format!("POST / HTTP/1.1\r\nHost: x\r\nContent-Length: {}\r\n\r\n", body.len());
    refused.write_all(head.as_bytes()).unwrap();
    let _ = refused.write_all(&body);
    let mut text = String::new();
    refused.read_to_string(&mut text).expect("the response, not a reset");
    assert!(text.starts_with("HTTP/1.1 503 Service Unavailable"), "{text}");
    assert!(text.contains("Retry-After: 1") && text.ends_with("all 1 connections are busy; try again later\n"), "{text}");
    served(&mut first);
    let stats = server.stop();
    assert_eq!((stats.refused, stats.evicted), (1, 0));
}

#[test]
fn timeouts_and_the_budget_are_checked_at_bind() {
    let bind =
        |c: ServerConfig| PolicyServer::bind(echo(vec![]), ServerConfig { port: 0, ..c }, rmpv::Value::Nil).err().map(|e| e.to_string());
    assert!(bind(ServerConfig { frame_timeout: Duration::ZERO, ..ServerConfig::default() }).unwrap().contains("timeouts must be positive"));
    assert!(bind(ServerConfig { max_bytes_in_flight: 0, ..ServerConfig::default() }).unwrap().contains("max_bytes_in_flight"));
}
