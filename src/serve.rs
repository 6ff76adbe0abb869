//! `maq serve`: a checkpoint behind openpi's websocket policy protocol (see `maq_eval::server`).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use maq::QueryKind;
use maq_eval::server::{CameraMap, PolicyServer, ServerConfig};
use maq_eval::Execution;

use crate::args::{at_least_one, RuntimeArgs};
use crate::Invocation;

#[derive(Args)]
#[command(after_help = "Reply to each request (msgpack map):
  actions        float32 ndarray (rows, action_dim), un-normalized:
                   default             the whole chunk (rows = chunk size)
                   --n-action-steps K  the K actions to execute before the next request
                   --temporal-ensemble M
                                       one request per control step; the one action to execute now,
                                       ACT's ensemble of the chunks this connection predicted
                                       (send \"reset\": true, or reconnect, at a new episode)
  gates          MAQ policies: the N router gates of this request's chunk (list of floats)
  server_timing  infer_ms, decode_ms, prev_total_ms

Observation keys: LeRobot's feature names (observation.state, observation.images.top, ...) or openpi's
ALOHA layout (state, images.cam_high or {\"images\": {\"cam_high\": ...}}); images uint8 (3, H, W) or
(H, W, 3) at the policy's size. cam_high maps to observation.images.top (or the only camera) unless
--camera-map says otherwise. Errors come back as a text frame, then close 1011.

Example (Python, openpi-client 0.1.2):
  from openpi_client.websocket_client_policy import WebsocketClientPolicy
  policy = WebsocketClientPolicy(\"127.0.0.1\", 8000)
  actions = policy.infer({\"state\": state, \"images\": {\"cam_high\": top_uint8_hwc}})[\"actions\"]")]
pub struct ServeArgs {
    /// Policy directory (or a `maq train` output directory: its newest checkpoint is used)
    #[arg(long)]
    checkpoint: PathBuf,
    /// Address to listen on (0.0.0.0 to accept other machines: there is no authentication)
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// Port to listen on (openpi's default; 0 picks a free one, printed at start)
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Server-side temporal ensembling with coefficient m (ACT's 0.01): one request per control step,
    /// one action per reply
    #[arg(long, conflicts_with = "n_action_steps", value_parser = crate::args::finite_number)]
    temporal_ensemble: Option<f64>,
    /// Reply with the first K actions of each chunk (open loop) instead of the whole chunk
    #[arg(long, value_parser = at_least_one)]
    n_action_steps: Option<usize>,
    /// Map a request camera to a policy camera, e.g. cam_high=observation.images.top (repeatable)
    #[arg(long = "camera-map", value_name = "CAM=FEATURE", value_parser = CameraMap::parse_entry)]
    camera_map: Vec<(String, String)>,
    /// Largest request accepted, in MiB
    #[arg(long, default_value_t = 64, value_parser = at_least_one)]
    max_message_size: usize,
    /// Clients served at once; the model serves them in turn. A client over the limit takes the slot of the
    /// longest-idle connection if that one has idled --evict-idle-after seconds, else gets a 503
    #[arg(long, default_value_t = 16, value_parser = at_least_one)]
    max_connections: usize,
    /// Seconds the HTTP upgrade request may take to arrive (above 0)
    #[arg(long, default_value_t = 10.0, value_parser = parse_positive_seconds)]
    handshake_timeout: f64,
    /// Seconds a request that has begun may go without a byte (a client stalled mid-frame is closed, 1008;
    /// above 0)
    #[arg(long, default_value_t = 10.0, value_parser = parse_positive_seconds)]
    frame_timeout: f64,
    /// Close a connection that sent no request for this many seconds (1001); 0 = never. Clients between
    /// episodes idle; at the connection limit the longest-idle one gives way anyway (--evict-idle-after)
    #[arg(long, default_value_t = 600.0, value_parser = parse_seconds)]
    idle_timeout: f64,
    /// At the connection limit, a new client replaces the longest-idle connection once it has idled this many
    /// seconds (closed with 1013, try again later); 0 = never (new clients get 503)
    #[arg(long, default_value_t = 5.0, value_parser = parse_seconds)]
    evict_idle_after: f64,
    /// MiB of large request frames (≥ 1 MiB) held at once over all connections; larger ones wait their turn
    #[arg(long, default_value_t = 256, value_parser = at_least_one)]
    max_mib_in_flight: usize,
    /// No per-connection log lines on stderr
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    runtime: RuntimeArgs,
}

/// Seconds, non-negative and finite (at most a day).
fn parse_seconds(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(s) if (0.0..=86_400.0).contains(&s) => Ok(s),
        _ => Err(format!("'{text}' is not a number of seconds from 0 to 86400")),
    }
}

/// Seconds above 0 and at most a day: a timeout that cannot be turned off.
fn parse_positive_seconds(text: &str) -> Result<f64, String> {
    let seconds = parse_seconds(text)?;
    if seconds > 0.0 {
        Ok(seconds)
    } else {
        Err("0 would close every connection at once; this timeout cannot be turned off".into())
    }
}

pub fn run(args: ServeArgs, cli: &Invocation) -> anyhow::Result<()> {
    let (policy, dir) = cli.registry.load(&args.checkpoint, &args.runtime.runtime()?, &cli.options)?;
    let spec = policy.spec().clone();
    let queries = policy.query_provider();
    let mut metadata = vec![
        ("policy".into(), rmpv::Value::from(spec.backbone.as_str())),
        ("queries".into(), queries.kind().name().into()),
        ("checkpoint".into(), dir.display().to_string().into()),
        ("action_dim".into(), (spec.action_dim as u64).into()),
        ("chunk_size".into(), (spec.chunk_size as u64).into()),
        (
            "inputs".into(),
            rmpv::Value::Map(
                spec.inputs
                    .iter()
                    .map(|f| (f.name.as_str().into(), rmpv::Value::Array(f.shape.iter().map(|d| (*d as u64).into()).collect())))
                    .collect(),
            ),
        ),
    ];
    if queries.kind() == QueryKind::Maq {
        metadata.push(("num_queries".into(), (queries.num_queries() as u64).into()));
    }
    let execution = match (args.temporal_ensemble, args.n_action_steps) {
        (Some(m), _) => Some(Execution::TemporalEnsemble(m)),
        (None, Some(k)) => Some(Execution::OpenLoop(k)),
        (None, None) => None,
    };
    let config = ServerConfig {
        host: args.host.clone(),
        port: args.port,
        execution,
        cameras: CameraMap(args.camera_map),
        max_message_size: args.max_message_size.checked_mul(1 << 20).context("--max-message-size is too large")?,
        max_connections: args.max_connections,
        log: !args.quiet,
        handshake_timeout: Duration::from_secs_f64(args.handshake_timeout),
        frame_timeout: Duration::from_secs_f64(args.frame_timeout),
        idle_timeout: (args.idle_timeout > 0.0).then(|| Duration::from_secs_f64(args.idle_timeout)),
        evict_idle_after: (args.evict_idle_after > 0.0).then(|| Duration::from_secs_f64(args.evict_idle_after)),
        max_bytes_in_flight: args.max_mib_in_flight.checked_mul(1 << 20).context("--max-mib-in-flight is too large")?,
    };
    let server = PolicyServer::bind(policy, config, rmpv::Value::Map(metadata)).context("cannot start the server")?;
    let addr = server.local_addr()?;
    let shutdown = server.shutdown_handle();
    // SIGINT and SIGTERM (the `termination` feature) stop accepting, finish in-flight requests and close.
    ctrlc::set_handler(move || shutdown.shutdown()).context("cannot install the SIGINT/SIGTERM handler")?;
    println!("maq serve: listening on ws://{addr} (GET http://{addr}/healthz)");
    println!("metadata: {}", server.metadata());
    use std::io::Write;
    std::io::stdout().flush()?;
    let stats = server.serve()?;
    println!("maq serve: stopped after {} connections, {} requests, {} errors", stats.connections, stats.requests, stats.errors);
    Ok(())
}
