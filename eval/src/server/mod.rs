//! A policy server speaking openpi's websocket protocol (openpi-client 0.1.2, `WebsocketClientPolicy`), for
//! any [`maq::Policy`].
//!
//! The protocol, as openpi's `WebsocketPolicyServer` speaks it:
//! - on connect the server sends one **binary** frame, `msgpack(metadata)`;
//! - each binary frame `msgpack(observation)` is answered by one binary frame `msgpack(result)`;
//! - on an error the server sends the message as a **text** frame and closes with 1011 (internal error);
//!   the client raises it. A frame over the size limit is answered the same way but closed with 1009
//!   (message too big); bytes that are not websocket frames at all drop the connection.
//! - `GET /healthz` on the same port answers `200 OK`.
//!
//! Observations are decoded as [`observation`] describes (openpi's ALOHA layout or LeRobot names).
//! The result is
//! - `actions`: msgpack-numpy float32 `(rows, A)`, un-normalized. What the rows are depends on the execution:
//!   - raw chunks (the default): the whole predicted chunk, `rows = chunk_size`; the client executes it as it
//!     likes (openpi's `ActionChunkBroker(policy, action_horizon)` replays the first `action_horizon` rows);
//!   - `Execution::OpenLoop(k)`: the `k` actions to execute open loop before the next request, `rows = k`;
//!   - `Execution::TemporalEnsemble(m)`: one request per control step; the one action to execute now,
//!     `rows = 1`, ACT's weighted average of every chunk this connection predicted for the step. The history
//!     belongs to the connection: a new connection, or a request with `reset: true`, starts a new episode.
//! - `gates`: for routed (MAQ) policies, the N router gates of the chunk predicted for this request, as a
//!   plain msgpack list of floats: `ActionChunkBroker` slices every ndarray of the result by the step
//!   (`x[step]`), which would turn an `(N,)` ndarray into one gate, and fail once the step reaches N.
//! - `server_timing`: `infer_ms` (the policy's forward, normalization included), `decode_ms` (msgpack and
//!   observation → tensors) and, from the second request on, `prev_total_ms` (the previous request from
//!   receipt to reply sent), as openpi reports it.
//!
//! One thread per connection; the policy sits behind a mutex, so concurrent clients take turns at the model.
//! Connections are limited and kept moving ([`slots`], [`stream`]): the HTTP handshake must arrive within
//! `handshake_timeout`, a request must not stall for `frame_timeout` (and be whole within six), and a connection without a
//! request for `idle_timeout` is closed (1001); when every slot is taken, the connection idle longest (at
//! least `evict_idle_after`) is closed (1013, try again later) to let a new client in, and a client refused
//! under load gets a readable `503` with a body. Request frames of 1 MiB and more reserve their size from
//! `max_bytes_in_flight` before their payload is read, and a connection drops its buffers after a large
//! request, so memory is bounded by that budget plus each request's decoded tensors, not by
//! `max_connections × max_message_size`.
//! [`PolicyServer::serve`] returns once the [`ShutdownHandle`] is triggered, after every in-flight request
//! has been answered and every client has been sent a close frame (1001, going away).

pub mod msgpack;
pub mod observation;
pub mod slots;
pub mod stream;

use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use candle_core::IndexOp;
use maq::{Feature, Policy};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, Role, WebSocketConfig};
use tungstenite::{Message, WebSocket};

use crate::executor::{ChunkExecutor, OpenLoopExecutor, TemporalEnsembler};
use crate::rollout::Execution;
pub use observation::{describe_inputs, parse_request, CameraMap, Request};
use slots::{Admission, ConnState, Slots};
use stream::{ByteBudget, FrameStream, LARGE_FRAME};

/// How often an idle connection and the accept loop look at the shutdown flag.
const POLL: Duration = Duration::from_millis(50);
/// A client that does not read its reply for this long is dropped (its thread would otherwise hang).
const WRITE_TIMEOUT: Duration = Duration::from_secs(30);
/// The HTTP upgrade request must fit in this size.
const MAX_HTTP_HEAD: usize = 16 * 1024;
/// A request must arrive whole within this many `frame_timeout`s of its first byte (a minute by default),
/// however steadily it trickles in.
const WHOLE_REQUEST_TIMEOUTS: u32 = 6;
/// At most this many refused clients are answered at once (each by a short-lived thread that reads their
/// request before answering, so that they see the 503 rather than a reset); more are closed at once.
const MAX_REFUSING: usize = 32;

#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error("cannot listen on {addr}")]
    Bind { addr: String, source: std::io::Error },
    #[error("invalid server setting: {0}")]
    Config(String),
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub host: String,
    /// 0 picks a free port (see [`PolicyServer::local_addr`]).
    pub port: u16,
    /// `None`: reply with the raw chunk.
    pub execution: Option<Execution>,
    pub cameras: CameraMap,
    /// The largest request accepted, in bytes (frame and message alike: clients send one frame).
    pub max_message_size: usize,
    /// Connections served at once; more are answered `503` and closed (see `evict_idle_after`).
    pub max_connections: usize,
    /// One line per connection and per error on stderr.
    pub log: bool,
    /// The HTTP upgrade request must arrive whole within this time of connecting.
    pub handshake_timeout: Duration,
    /// A request that has begun must not go this long without a byte, and must be whole within six times
    /// this (a client stalled mid-frame holds a slot and its buffers); it is closed with 1008 (policy
    /// violation). Time spent waiting for `max_bytes_in_flight` does not count.
    pub frame_timeout: Duration,
    /// A connection without a request for this long is closed with 1001; `None`: never.
    pub idle_timeout: Option<Duration>,
    /// When every connection slot is taken, a new client gets the slot of the connection idle longest if
    /// that one has been idle at least this long (it is closed with 1013, try again later); `None`: new
    /// clients are refused with 503 instead.
    pub evict_idle_after: Option<Duration>,
    /// Bytes of request frames of 1 MiB or more held at once over all connections: a larger frame waits
    /// (the client is slowed by TCP) until its size is free. A frame over the whole budget takes all of it.
    pub max_bytes_in_flight: usize,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            port: 8000,
            execution: None,
            cameras: CameraMap::default(),
            max_message_size: 64 << 20,
            max_connections: 16,
            log: true,
            handshake_timeout: Duration::from_secs(10),
            frame_timeout: Duration::from_secs(10),
            idle_timeout: Some(Duration::from_secs(600)),
            evict_idle_after: Some(Duration::from_secs(5)),
            max_bytes_in_flight: 256 << 20,
        }
    }
}

/// Stops a running [`PolicyServer::serve`] (from a signal handler or another thread).
#[derive(Debug, Clone, Default)]
pub struct ShutdownHandle(Arc<AtomicBool>);

impl ShutdownHandle {
    pub fn shutdown(&self) {
        self.0.store(true, Ordering::SeqCst);
    }
    pub fn is_shutdown(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}

/// What a finished [`PolicyServer::serve`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ServeStats {
    pub connections: usize,
    pub requests: usize,
    pub errors: usize,
    /// Connections answered 503 (every slot busy).
    pub refused: usize,
    /// Idle connections closed to let a new client in.
    pub evicted: usize,
}

/// State every connection thread shares.
struct Shared {
    policy: Mutex<Box<dyn Policy>>,
    inputs: Vec<Feature>,
    chunk_size: usize,
    config: ServerConfig,
    metadata_frame: Vec<u8>,
    shutdown: ShutdownHandle,
    slots: Slots,
    budget: Arc<ByteBudget>,
    /// Threads answering refused clients.
    refusing: Arc<AtomicUsize>,
    requests: AtomicUsize,
    errors: AtomicUsize,
}

pub struct PolicyServer {
    shared: Arc<Shared>,
    listener: TcpListener,
    metadata: rmpv::Value,
}

impl PolicyServer {
    /// Binds the listening socket. `metadata` (a msgpack map) is sent to every client on connect, with the
    /// server's own entries added: `execution`, `action_rows`, `observation` (the accepted keys) and
    /// `max_message_size`.
    pub fn bind(policy: Box<dyn Policy>, mut config: ServerConfig, metadata: rmpv::Value) -> Result<Self, ServerError> {
        let inputs = policy.spec().inputs.clone();
        let chunk_size = policy.spec().chunk_size;
        config.cameras = std::mem::take(&mut config.cameras).with_defaults(&inputs).map_err(ServerError::Config)?;
        if config.max_message_size == 0 || config.max_connections == 0 || config.max_bytes_in_flight == 0 {
            return Err(ServerError::Config("max_message_size, max_connections and max_bytes_in_flight must be at least 1".into()));
        }
        let timeouts = [config.handshake_timeout, config.frame_timeout].into_iter().chain(config.idle_timeout);
        if timeouts.chain(config.evict_idle_after).any(|t| t.is_zero()) {
            return Err(ServerError::Config(
                "the handshake, frame, idle and eviction timeouts must be positive (None turns the last two off)".into(),
            ));
        }
        let (execution, rows) = match config.execution {
            None => ("chunk".to_string(), chunk_size),
            Some(e) => {
                new_executor(e, chunk_size).map_err(ServerError::Config)?;
                match e {
                    Execution::OpenLoop(k) => (format!("open_loop (n_action_steps = {k})"), k),
                    Execution::TemporalEnsemble(m) => (format!("temporal_ensemble (m = {m})"), 1),
                }
            }
        };
        let mut entries = match metadata {
            rmpv::Value::Map(entries) => entries,
            rmpv::Value::Nil => Vec::new(),
            other => return Err(ServerError::Config(format!("server metadata must be a map, got {other}"))),
        };
        entries.push(("execution".into(), execution.into()));
        entries.push(("action_rows".into(), (rows as u64).into()));
        entries.push(("observation".into(), describe_inputs(&inputs, &config.cameras).into()));
        entries.push(("max_message_size".into(), (config.max_message_size as u64).into()));
        let metadata = rmpv::Value::Map(entries);
        let mut metadata_frame = Vec::new();
        rmpv::encode::write_value(&mut metadata_frame, &metadata)
            .map_err(|e| ServerError::Config(format!("cannot encode the metadata: {e}")))?;
        // (host, port) rather than "host:port", so that IPv6 literals such as ::1 work too.
        let listener = TcpListener::bind((config.host.as_str(), config.port))
            .map_err(|source| ServerError::Bind { addr: format!("{}:{}", config.host, config.port), source })?;
        // Non-blocking so that the accept loop notices a shutdown within POLL.
        listener.set_nonblocking(true)?;
        let shared = Shared {
            policy: Mutex::new(policy),
            inputs,
            chunk_size,
            slots: Slots::new(config.max_connections, config.evict_idle_after),
            budget: Arc::new(ByteBudget::new(config.max_bytes_in_flight as u64)),
            refusing: Arc::new(AtomicUsize::new(0)),
            config,
            metadata_frame,
            shutdown: ShutdownHandle::default(),
            requests: AtomicUsize::new(0),
            errors: AtomicUsize::new(0),
        };
        Ok(Self { shared: Arc::new(shared), listener, metadata })
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// The metadata frame every client receives on connect.
    pub fn metadata(&self) -> &rmpv::Value {
        &self.metadata
    }

    pub fn shutdown_handle(&self) -> ShutdownHandle {
        self.shared.shutdown.clone()
    }

    /// Serves until shut down; then finishes in-flight requests, closes every connection and returns.
    pub fn serve(self) -> Result<ServeStats, ServerError> {
        let mut threads: Vec<JoinHandle<()>> = Vec::new();
        let mut stats = ServeStats::default();
        while !self.shared.shutdown.is_shutdown() {
            match self.listener.accept() {
                Ok((stream, peer)) => {
                    threads.retain(|t| !t.is_finished());
                    stats.connections += 1;
                    let (state, evicted) = match self.shared.slots.admit() {
                        Admission::Admitted { state, evicted } => (state, evicted),
                        Admission::Full => {
                            stats.refused += 1;
                            self.shared.refuse(stream, peer);
                            continue;
                        }
                    };
                    if evicted {
                        stats.evicted += 1;
                        self.shared.log(&format!(
                            "{peer}: all {} slots taken: closing the connection idle longest",
                            self.shared.config.max_connections
                        ));
                    }
                    let shared = self.shared.clone();
                    let slot = state.clone();
                    let spawned = std::thread::Builder::new().name(format!("maq-serve {peer}")).spawn(move || {
                        shared.connection(stream, peer, &slot);
                        shared.slots.leave(&slot);
                    });
                    match spawned {
                        Ok(t) => threads.push(t),
                        Err(e) => {
                            self.shared.slots.leave(&state);
                            self.shared.log(&format!("{peer}: cannot start a thread: {e}"));
                        }
                    }
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => std::thread::sleep(POLL),
                // A client that reset before accept, or out of file descriptors: keep serving the others.
                Err(e) => {
                    self.shared.log(&format!("accept: {e}"));
                    std::thread::sleep(POLL);
                }
            }
        }
        for t in threads {
            // A panicked connection thread already dropped its client; nothing more to do for it.
            let _ = t.join();
        }
        stats.requests = self.shared.requests.load(Ordering::SeqCst);
        stats.errors = self.shared.errors.load(Ordering::SeqCst);
        Ok(stats)
    }
}

fn new_executor(e: Execution, chunk_size: usize) -> Result<Box<dyn ChunkExecutor + Send>, String> {
    Ok(match e {
        Execution::OpenLoop(k) => Box::new(OpenLoopExecutor::new(chunk_size, k).map_err(|e| e.to_string())?),
        Execution::TemporalEnsemble(m) => Box::new(TemporalEnsembler::new(m, chunk_size).map_err(|e| e.to_string())?),
    })
}

/// Reads an HTTP request head (through the blank line) within `timeout`; returns it and any bytes read
/// past it. Gives up when the server shuts down or the connection's slot is given away.
fn read_http_head(
    stream: &mut TcpStream,
    shutdown: &ShutdownHandle,
    timeout: Duration,
    slot: Option<&ConnState>,
) -> std::io::Result<(Vec<u8>, Vec<u8>)> {
    let started = Instant::now();
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 4096];
    loop {
        if let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let rest = buf.split_off(end + 4);
            return Ok((buf, rest));
        }
        if buf.len() > MAX_HTTP_HEAD {
            return Err(std::io::Error::new(ErrorKind::InvalidData, format!("HTTP request head over {MAX_HTTP_HEAD} bytes")));
        }
        if started.elapsed() > timeout || shutdown.is_shutdown() || slot.is_some_and(|s| s.evicted()) {
            return Err(std::io::Error::new(
                ErrorKind::TimedOut,
                format!("no complete HTTP request within {:.1} s", started.elapsed().as_secs_f64()),
            ));
        }
        match stream.read(&mut chunk) {
            Ok(0) => return Err(std::io::Error::new(ErrorKind::UnexpectedEof, "closed before the HTTP request ended")),
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted) => {}
            Err(e) => return Err(e),
        }
    }
}

fn http_response(stream: &mut TcpStream, status: &str, body: &str) {
    let response =
        format!("HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}", body.len());
    let _ = stream.write_all(response.as_bytes());
    let _ = stream.flush();
}

/// Answers a client refused under load: reads its request first (closing a socket with unread input
/// sends a reset, which the client may see before the response), answers `503` with a body, and waits
/// briefly for the client to close. Returns once done; at most a few seconds.
fn refuse(mut stream: TcpStream, body: &str) {
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_read_timeout(Some(POLL));
    let _ = stream.set_write_timeout(Some(Duration::from_secs(1)));
    let _ = read_http_head(&mut stream, &ShutdownHandle::default(), Duration::from_secs(2), None);
    let response = format!(
        "HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\nRetry-After: 1\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.write_all(response.as_bytes());
    let _ = stream.flush();
    let _ = stream.shutdown(std::net::Shutdown::Write);
    let deadline = Instant::now() + Duration::from_secs(1);
    let mut sink = [0u8; 4096];
    while Instant::now() < deadline {
        match stream.read(&mut sink) {
            Ok(0) => break,
            Ok(_) => {}
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted) => {}
            Err(_) => break,
        }
    }
}

/// What ended a connection's request loop.
enum End {
    /// The client closed or vanished.
    Gone,
    /// Tell the client why, then close with this code.
    Error(String, CloseCode),
    /// Shutdown: close with 1001.
    Shutdown,
    /// Close with this code and reason (idle, or its slot given to a new client).
    Close(CloseCode, String),
}

impl Shared {
    fn log(&self, line: &str) {
        if self.config.log {
            eprintln!("maq serve: {line}");
        }
    }

    /// Answers a client refused because every slot is busy, on a thread of its own when few are.
    fn refuse(&self, stream: TcpStream, peer: SocketAddr) {
        let max = self.config.max_connections;
        self.log(&format!("{peer}: refused (all {max} connections busy)"));
        let body = format!("maq serve: all {max} connections are busy; try again later\n");
        if self.refusing.fetch_add(1, Ordering::SeqCst) >= MAX_REFUSING {
            // Too many at once: answer without reading (the client may see a reset instead).
            self.refusing.fetch_sub(1, Ordering::SeqCst);
            let mut stream = stream;
            let _ = stream.set_nonblocking(false);
            let _ = stream.set_write_timeout(Some(POLL));
            http_response(&mut stream, "503 Service Unavailable", &body);
            return;
        }
        let refusing = self.refusing.clone();
        let spawned = std::thread::Builder::new().name(format!("maq-serve refuse {peer}")).spawn(move || {
            refuse(stream, &body);
            refusing.fetch_sub(1, Ordering::SeqCst);
        });
        if spawned.is_err() {
            self.refusing.fetch_sub(1, Ordering::SeqCst);
        }
    }

    /// Reads the HTTP request and answers it: `/healthz`, an error, or the websocket upgrade, for which
    /// it returns the socket and the bytes read past the request.
    fn handshake(&self, mut stream: TcpStream, peer: SocketAddr, slot: &ConnState) -> Option<(TcpStream, Vec<u8>)> {
        // Accepted sockets may inherit the listener's non-blocking mode on some platforms.
        let setup = stream
            .set_nonblocking(false)
            .and_then(|_| stream.set_nodelay(true))
            .and_then(|_| stream.set_read_timeout(Some(POLL)))
            .and_then(|_| stream.set_write_timeout(Some(WRITE_TIMEOUT)));
        if let Err(e) = setup {
            self.log(&format!("{peer}: socket setup failed: {e}"));
            return None;
        }
        let (head, rest) = match read_http_head(&mut stream, &self.shutdown, self.config.handshake_timeout, Some(slot)) {
            Ok(h) => h,
            Err(e) => {
                self.log(&format!("{peer}: dropped: {e}"));
                return None;
            }
        };
        let mut headers = [httparse::EMPTY_HEADER; 64];
        let mut request = httparse::Request::new(&mut headers);
        if !matches!(request.parse(&head), Ok(httparse::Status::Complete(_))) {
            http_response(&mut stream, "400 Bad Request", "not an HTTP request\n");
            return None;
        }
        let header = |name: &str| {
            request.headers.iter().find(|h| h.name.eq_ignore_ascii_case(name)).map(|h| String::from_utf8_lossy(h.value).to_string())
        };
        if request.method == Some("GET") && request.path == Some("/healthz") {
            http_response(&mut stream, "200 OK", "OK\n");
            return None;
        }
        let upgrade = header("upgrade").is_some_and(|u| u.eq_ignore_ascii_case("websocket"));
        let Some(key) = header("sec-websocket-key").filter(|_| upgrade && request.method == Some("GET")) else {
            http_response(
                &mut stream,
                "426 Upgrade Required",
                "this is an openpi websocket policy server: connect with a websocket client, or GET /healthz\n",
            );
            return None;
        };
        if header("sec-websocket-version").as_deref() != Some("13") {
            http_response(&mut stream, "400 Bad Request", "Sec-WebSocket-Version must be 13\n");
            return None;
        }
        let accept = tungstenite::handshake::derive_accept_key(key.trim().as_bytes());
        let response = format!(
            "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Accept: {accept}\r\n\r\n"
        );
        stream.write_all(response.as_bytes()).ok()?;
        Some((stream, rest))
    }

    /// A websocket over `stream` (through [`FrameStream`], which sees every byte tungstenite reads).
    fn websocket(&self, stream: FrameStream) -> WebSocket<FrameStream> {
        let limit = self.config.max_message_size;
        // Reads in 1 MiB steps: a 480×640 camera is 0.9 MB, so one request is a few reads, not dozens.
        let ws_config = WebSocketConfig::default().max_message_size(Some(limit)).max_frame_size(Some(limit)).read_buffer_size(1 << 20);
        WebSocket::from_raw_socket(stream, Role::Server, Some(ws_config))
    }

    fn connection(&self, stream: TcpStream, peer: SocketAddr, slot: &ConnState) {
        let Some((stream, rest)) = self.handshake(stream, peer, slot) else { return };
        let stream =
            FrameStream::new(stream, rest, self.budget.clone()).with_message_deadline(self.config.frame_timeout * WHOLE_REQUEST_TIMEOUTS);
        let ws = self.websocket(stream);
        self.log(&format!("{peer}: connected"));
        let (mut ws, end) = self.requests(ws, slot);
        let (code, reason) = match end {
            End::Gone => {
                self.log(&format!("{peer}: disconnected"));
                return;
            }
            End::Error(message, code) => {
                self.errors.fetch_add(1, Ordering::SeqCst);
                self.log(&format!("{peer}: error: {message}"));
                // openpi's client raises the text frame's message; the close frame says what kind of failure.
                if ws.send(Message::text(message)).is_err() {
                    return;
                }
                (code, "error: see the previous text frame".to_string())
            }
            End::Shutdown => (CloseCode::Away, "server shutting down".to_string()),
            End::Close(code, reason) => {
                self.log(&format!("{peer}: {reason}"));
                (code, reason)
            }
        };
        let _ = ws.close(Some(CloseFrame { code, reason: reason.into() }));
        // Wait briefly for the client's close reply so that it sees a clean close, not a reset.
        let deadline = Instant::now() + Duration::from_secs(2);
        while Instant::now() < deadline {
            match ws.read() {
                Ok(_) => {}
                Err(tungstenite::Error::Io(e)) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
                Err(_) => break,
            }
        }
        self.log(&format!("{peer}: closed ({})", u16::from(code)));
    }

    /// Why a connection waiting for its next request is to end, if it is: its slot was given away, its
    /// request stalled, or it has been idle too long.
    fn expired(&self, stream: &FrameStream, slot: &ConnState) -> Option<End> {
        if slot.evicted() {
            return Some(End::Close(CloseCode::Again, "idle: its slot was given to a new client; reconnect".into()));
        }
        if let (Some(since), Some(quiet)) = (stream.partial_since(), stream.quiet_for()) {
            let limit = self.config.frame_timeout;
            let message = if quiet > limit {
                Some(format!("the request stalled: no byte of it for {:.1} s", quiet.as_secs_f64()))
            } else if since.elapsed() > limit * WHOLE_REQUEST_TIMEOUTS {
                Some(format!("the request did not arrive whole within {:.0} s of its first byte", since.elapsed().as_secs_f64()))
            } else {
                None
            };
            if let Some(message) = message {
                return Some(End::Error(message, CloseCode::Policy));
            }
        }
        let idle = self.config.idle_timeout.filter(|t| !stream.in_message() && slot.idle_for() > *t)?;
        Some(End::Close(CloseCode::Away, format!("idle: no request for {:.0} s", idle.as_secs_f64())))
    }

    /// The request loop of one websocket connection; returns the websocket (it may have been rebuilt) and
    /// why the loop ended.
    fn requests(&self, mut ws: WebSocket<FrameStream>, slot: &ConnState) -> (WebSocket<FrameStream>, End) {
        if ws.send(Message::binary(self.metadata_frame.clone())).is_err() {
            return (ws, End::Gone);
        }
        let mut executor = match self.config.execution.map(|e| new_executor(e, self.chunk_size)).transpose() {
            Ok(e) => e,
            Err(e) => return (ws, End::Error(e, CloseCode::Error)),
        };
        let mut prev_total_ms = None;
        loop {
            let frame = match ws.read() {
                Ok(Message::Binary(bytes)) => bytes,
                Ok(Message::Text(_)) => {
                    return (ws, End::Error("requests are msgpack in binary frames, not text".into(), CloseCode::Error))
                }
                Ok(Message::Close(_)) => {
                    // Reading on sends tungstenite's close reply and ends with ConnectionClosed.
                    while ws.read().is_ok() {}
                    return (ws, End::Gone);
                }
                // Pings are answered by tungstenite itself on the next read or write.
                Ok(_) => continue,
                Err(tungstenite::Error::Io(e)) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                    if self.shutdown.is_shutdown() {
                        return (ws, End::Shutdown);
                    }
                    if let Some(end) = self.expired(ws.get_ref(), slot) {
                        return (ws, end);
                    }
                    slot.set_busy(ws.get_ref().in_message());
                    continue;
                }
                Err(tungstenite::Error::Capacity(e)) => {
                    let message = format!(
                        "request too large ({e}); the server accepts up to {} bytes (--max-message-size)",
                        self.config.max_message_size
                    );
                    return (ws, End::Error(message, CloseCode::Size));
                }
                Err(tungstenite::Error::Protocol(e)) => {
                    return (ws, End::Error(format!("websocket protocol error: {e}"), CloseCode::Protocol))
                }
                Err(_) => return (ws, End::Gone),
            };
            slot.set_busy(true);
            let received = Instant::now();
            let reply = match self.reply(&frame, &mut executor, prev_total_ms) {
                Ok(r) => r,
                Err(e) => return (ws, End::Error(e, CloseCode::Error)),
            };
            let large = frame.len() as u64 >= LARGE_FRAME;
            drop(frame);
            if ws.send(Message::binary(reply)).is_err() {
                return (ws, End::Gone);
            }
            ws.get_mut().release();
            if large {
                // tungstenite keeps a buffer the size of the largest frame for as long as the connection
                // lasts; between messages it holds no bytes (FrameStream stops at message ends), so the
                // websocket can be rebuilt around the socket and the buffer returned.
                ws = self.websocket(ws.into_inner());
            }
            slot.touch();
            slot.set_busy(ws.get_ref().in_message());
            self.requests.fetch_add(1, Ordering::SeqCst);
            prev_total_ms = Some(received.elapsed().as_secs_f64() * 1e3);
            // A client sending back to back never lets the read time out: look at the flag here too.
            if self.shutdown.is_shutdown() {
                return (ws, End::Shutdown);
            }
        }
    }

    /// Decodes one request, runs the policy and encodes the reply.
    fn reply(
        &self,
        frame: &[u8],
        executor: &mut Option<Box<dyn ChunkExecutor + Send>>,
        prev_total_ms: Option<f64>,
    ) -> Result<Vec<u8>, String> {
        let started = Instant::now();
        let value = msgpack::decode(frame).map_err(|e| format!("the request is not msgpack: {e}"))?;
        let request = parse_request(&value, &self.inputs, &self.config.cameras)?;
        let decode_ms = started.elapsed().as_secs_f64() * 1e3;
        let infer_started = Instant::now();
        let prediction = {
            // A panic in another client's forward poisons the lock but leaves the policy usable.
            let policy = self.policy.lock().unwrap_or_else(|e| e.into_inner());
            policy.predict(&request.batch).map_err(|e| format!("policy: {e}"))?
        };
        let (chunk, gates) = (prediction.actions, prediction.routing.map(|r| r.gates));
        let infer_ms = infer_started.elapsed().as_secs_f64() * 1e3;
        let chunk = chunk.i(0).and_then(|c| c.to_vec2::<f32>()).map_err(|e| format!("policy output: {e}"))?;
        let gates = gates.map(|g| g.i(0).and_then(|g| g.to_vec1::<f32>())).transpose().map_err(|e| format!("policy gates: {e}"))?;
        let rows: Vec<Vec<f32>> = match executor {
            None => chunk,
            Some(ex) => {
                if request.reset {
                    ex.reset();
                }
                ex.push_chunk(&chunk).map_err(|e| e.to_string())?;
                let mut rows = vec![ex.next_action().map_err(|e| e.to_string())?];
                // Open loop: every action of the chunk that is to be executed, not just the first.
                while !ex.needs_chunk() && !matches!(self.config.execution, Some(Execution::TemporalEnsemble(_))) {
                    rows.push(ex.next_action().map_err(|e| e.to_string())?);
                }
                rows
            }
        };
        Ok(encode_reply(&rows, gates.as_deref(), infer_ms, decode_ms, prev_total_ms))
    }
}

/// `{"actions": ndarray f32 (rows, A), "gates": [N floats], "server_timing": {...}}`.
pub fn encode_reply(rows: &[Vec<f32>], gates: Option<&[f32]>, infer_ms: f64, decode_ms: f64, prev_total_ms: Option<f64>) -> Vec<u8> {
    let a = rows.first().map_or(0, |r| r.len());
    let flat: Vec<f32> = rows.iter().flatten().copied().collect();
    let mut out = Vec::with_capacity(flat.len() * 4 + 256);
    let w = "writing to a Vec cannot fail";
    rmp::encode::write_map_len(&mut out, 2 + gates.is_some() as u32).expect(w);
    rmp::encode::write_str(&mut out, "actions").expect(w);
    msgpack::write_f32_ndarray(&mut out, &[rows.len(), a], &flat);
    if let Some(gates) = gates {
        rmp::encode::write_str(&mut out, "gates").expect(w);
        rmp::encode::write_array_len(&mut out, gates.len() as u32).expect(w);
        for g in gates {
            rmp::encode::write_f32(&mut out, *g).expect(w);
        }
    }
    rmp::encode::write_str(&mut out, "server_timing").expect(w);
    rmp::encode::write_map_len(&mut out, 2 + prev_total_ms.is_some() as u32).expect(w);
    for (k, v) in [("infer_ms", Some(infer_ms)), ("decode_ms", Some(decode_ms)), ("prev_total_ms", prev_total_ms)] {
        if let Some(v) = v {
            rmp::encode::write_str(&mut out, k).expect(w);
            rmp::encode::write_f64(&mut out, v).expect(w);
        }
    }
    out
}
