//! The policy server's memory under 16 concurrent 60 MiB requests (issue 14: 1.45 GB resident once idle).
//! Large frames reserve their size from `max_bytes_in_flight` before being read, and a connection drops its
//! buffers after a large request, so the server holds about the budget at its peak and returns to its
//! baseline once the clients idle. Alone in its test binary: it reads the process's resident set.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::Arc;
use std::time::Duration;

use candle_core::{Device, Tensor};
use maq::{Batch, Feature, FeatureKind};
use maq_eval::server::{PolicyServer, ServerConfig};
use maq_eval::FnPolicy;

/// A zero chunk, once the whole prompt has arrived.
fn echo(features: Vec<Feature>) -> Box<dyn maq::Policy> {
    Box::new(FnPolicy::new(features, 1, 2, |batch: &Batch| {
        assert_eq!(batch.instructions[0].len(), PROMPT, "the whole prompt arrived");
        Ok((Tensor::zeros((1, 1, 2), candle_core::DType::F32, &Device::Cpu)?, None))
    }))
}

const PROMPT: usize = 60 << 20;
const CLIENTS: usize = 16;
const MIB: u64 = 1 << 20;

/// A `/proc/self/status` field in MiB (VmRSS: resident now, VmHWM: the peak since the last reset).
fn status_mib(field: &str) -> u64 {
    maq::io::process_memory_mib(field).expect("a /proc/self/status memory field") as u64
}

/// One masked binary frame (mask key 0) of `{"state": [1, 2], "prompt": <60 MiB of 'a'>}`, built once
/// and shared by every client so that the clients add nothing to the process's memory.
fn request_frame() -> Vec<u8> {
    let mut payload = Vec::with_capacity(PROMPT + 64);
    rmp::encode::write_map_len(&mut payload, 2).unwrap();
    rmp::encode::write_str(&mut payload, "state").unwrap();
    rmp::encode::write_array_len(&mut payload, 2).unwrap();
    rmp::encode::write_f32(&mut payload, 1.0).unwrap();
    rmp::encode::write_f32(&mut payload, 2.0).unwrap();
    rmp::encode::write_str(&mut payload, "prompt").unwrap();
    rmp::encode::write_str_len(&mut payload, PROMPT as u32).unwrap();
    payload.resize(payload.len() + PROMPT, b'a');
    let mut frame = vec![0x82, 0x80 | 127];
    frame.extend((payload.len() as u64).to_be_bytes());
    frame.extend([0u8; 4]);
    frame.extend(payload);
    frame
}

/// Reads one unmasked server frame; returns its opcode and payload length.
fn read_frame(s: &mut TcpStream) -> (u8, usize) {
    let mut h = [0u8; 2];
    s.read_exact(&mut h).unwrap();
    let len = match h[1] & 0x7f {
        126 => {
            let mut b = [0u8; 2];
            s.read_exact(&mut b).unwrap();
            u16::from_be_bytes(b) as usize
        }
        127 => {
            let mut b = [0u8; 8];
            s.read_exact(&mut b).unwrap();
            u64::from_be_bytes(b) as usize
        }
        n => n as usize,
    };
    let mut payload = vec![0u8; len];
    s.read_exact(&mut payload).unwrap();
    (h[0] & 0x0f, len)
}

/// A raw websocket client: handshake, metadata, one request, its reply; the socket stays open.
fn client(addr: SocketAddr, frame: &[u8]) -> TcpStream {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    s.write_all(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n").unwrap();
    let mut head = Vec::new();
    let mut byte = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        s.read_exact(&mut byte).unwrap();
        head.push(byte[0]);
    }
    assert!(head.starts_with(b"HTTP/1.1 101"), "{}", String::from_utf8_lossy(&head));
    assert_eq!(read_frame(&mut s).0, 2, "the metadata frame");
    s.write_all(frame).unwrap();
    let (opcode, len) = read_frame(&mut s);
    assert!(opcode == 2 && len > 0, "a binary reply, not an error (opcode {opcode})");
    s
}

#[test]
fn sixteen_concurrent_60_mib_requests_leave_the_server_near_its_baseline() {
    let budget = 128 << 20;
    let features = vec![Feature { name: "observation.state".into(), kind: FeatureKind::State, shape: vec![2] }];
    let config = ServerConfig { port: 0, log: false, max_bytes_in_flight: budget, ..ServerConfig::default() };
    let server = PolicyServer::bind(echo(features), config, rmpv::Value::Nil).unwrap();
    let (addr, shutdown) = (server.local_addr().unwrap(), server.shutdown_handle());
    let serving = std::thread::spawn(move || server.serve());
    let frame = Arc::new(request_frame());
    std::fs::write("/proc/self/clear_refs", "5").unwrap(); // resets VmHWM
    let baseline = status_mib("VmRSS");

    let clients: Vec<_> = (0..CLIENTS)
        .map(|_| {
            let frame = frame.clone();
            std::thread::spawn(move || client(addr, &frame))
        })
        .collect();
    let sockets: Vec<TcpStream> = clients.into_iter().map(|c| c.join().unwrap()).collect();
    std::thread::sleep(Duration::from_millis(300));
    let (idle, peak) = (status_mib("VmRSS"), status_mib("VmHWM"));
    eprintln!(
        "server memory with {CLIENTS} × 60 MiB requests: baseline {baseline} MiB, peak {peak} MiB, idle after {idle} MiB (budget {} MiB)",
        budget >> 20
    );
    // Each request in flight holds its frame and the decoded prompt (2 × 60 MiB); the budget admits two.
    assert!(peak <= baseline + (budget as u64 / MIB) * 2 + 200, "peak {peak} MiB over a baseline of {baseline}");
    assert!(idle <= baseline + 100, "{idle} MiB resident with every client idle (baseline {baseline})");
    drop(sockets);
    shutdown.shutdown();
    let stats = serving.join().unwrap().unwrap();
    assert_eq!(stats.requests, CLIENTS);
}
