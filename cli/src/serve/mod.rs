//! `worldtokens serve`: a policy behind openpi's websocket protocol (the `openpi-client` package's
//! `WebsocketClientPolicy` connects unchanged) and starVLA's envelope on the same port, with
//! `GET /healthz` and `GET /metrics`. Connections are tasks on a small async runtime; every step
//! runs on the one device thread, in arrival order. Everything a client can make the server hold
//! is bounded (docs/RELIABILITY.md). Protocol, metadata and keys: docs/CLI.md.

mod budget;
mod connection;
mod log;
mod metrics;
mod msgpack;
mod numpy;
mod requests;
mod stream;

use clap::Args;
use msgpack::Out;
use requests::Keys;
use serde_json::json;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::net::TcpListener;
use tokio::sync::watch;
use worldtokens_engine::DeviceOptions;
use worldtokens_runtime::{Batching, Metadata, Options, Runner};

#[derive(Args)]
pub struct ServeArgs {
    /// A policy package folder or converted file (default: the built-in `small` random-weight policy)
    #[arg(long)]
    model: Option<PathBuf>,
    /// Address to listen on (0.0.0.0 to accept other machines)
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// Port (0 picks a free one and prints it)
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Observation key of each camera's image, in the package's camera order (default: openpi's
    /// LIBERO keys observation/image, observation/wrist_image)
    #[arg(long = "image-key")]
    image_keys: Vec<String>,
    /// Observation key of the robot state
    #[arg(long, default_value = "observation/state")]
    state_key: String,
    /// Observation key of the instruction
    #[arg(long, default_value = "prompt")]
    prompt_key: String,
    /// Largest request accepted, in MiB
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..=1024))]
    max_message_mib: u64,
    /// Most client connections open at once; more are answered 503 and closed
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    max_connections: u64,
    /// Most bytes all requests together may hold, in MiB, from the first byte read to the reply
    /// (a read past it fails that connection with "server busy")
    #[arg(long, default_value_t = 512, value_parser = clap::value_parser!(u64).range(1..=1 << 20))]
    max_held_mib: u64,
    /// Seconds from accepting a connection to the end of its WebSocket handshake
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=3600))]
    handshake_timeout_s: u64,
    /// Seconds a connection may stay silent between requests (pings count; openpi's client pings
    /// every 20 s)
    #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u64).range(1..=86_400))]
    idle_timeout_s: u64,
    /// Seconds a message may take to arrive once its first byte has (a client that stalls inside
    /// a large frame holds its bytes against --max-held-mib meanwhile)
    #[arg(long, default_value_t = 60, value_parser = clap::value_parser!(u64).range(1..=3600))]
    message_timeout_s: u64,
    /// Seconds a reply may take to be written before the connection is dropped (a client that
    /// never reads)
    #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u64).range(1..=3600))]
    write_timeout_s: u64,
    /// Log lines as text (key=value) or JSON objects, one per line
    #[arg(long, value_enum, default_value_t = log::Format::Text)]
    log_format: log::Format,
    /// Seed of the initial noise of each compiled step (requests may also send `noise`)
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Storage dtype of the weight matrices: bf16, f16 or f32 (default: the converted file's, else
    /// bf16); int8, int4, int4-g64 or int4-g32 quantize them while loading
    #[arg(long)]
    dtype: Option<String>,
    /// Longest instruction (in tokens) a compiled step accepts (at most 8192)
    #[arg(long, default_value_t = 64, value_parser = crate::flags::at_most(worldtokens_loader::limits::MAX_INSTRUCTION_TOKENS))]
    max_instruction_tokens: usize,
    /// Most requests one step runs (at most 256): requests of one view geometry from different
    /// connections that queue together run as one batched step, and a starVLA envelope's examples
    /// run in steps of this many. 1 runs every request alone, in arrival order
    #[arg(long, default_value_t = 1, value_parser = crate::flags::in_range(1, worldtokens_loader::limits::MAX_BATCH))]
    max_batch: usize,
    /// With --max-batch over 1: milliseconds a request may wait, from its arrival, for others to
    /// share its step. 0 batches only what queued while the device was busy (no request waits
    /// for company); a few ms fills batches of robots whose steps are not in phase
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u64).range(0..=10_000))]
    batch_window_ms: u64,
}

/// The longest a stop waits for connections to say goodbye (each closes within about 3 s).
const SHUTDOWN_GRACE: Duration = Duration::from_secs(5);

/// Connections over `--max-connections` answered 503 at once; more are closed unanswered.
const MAX_REFUSING: usize = 64;

pub fn run(device: DeviceOptions, a: &ServeArgs) -> Result<(), String> {
    let model = match &a.model {
        Some(m) => m.clone(),
        None => crate::builtin::preset_package("small")?,
    };
    let opts = Options {
        dtype: a.dtype.clone(),
        seed: a.seed,
        max_instruction_tokens: a.max_instruction_tokens,
        batching: Batching {
            max_batch: a.max_batch,
            coalesce: (a.max_batch > 1).then(|| Duration::from_millis(a.batch_window_ms)),
        },
        ..Options::new(device, model.clone())
    };
    let runner = Runner::start(opts).map_err(|e| e.to_string())?;
    let meta = runner.metadata.clone();
    let cams = &meta.cameras;
    let images = if !a.image_keys.is_empty() {
        a.image_keys.clone()
    } else {
        match cams.len() {
            1 => vec!["observation/image".to_string()],
            2 => vec!["observation/image".to_string(), "observation/wrist_image".to_string()],
            n => {
                return Err(format!(
                    "the policy has {n} cameras ({}); name their keys with --image-key, in order",
                    cams.join(", ")
                ))
            }
        }
    };
    if images.len() != cams.len() {
        return Err(format!("{} --image-key given for {} cameras ({})", images.len(), cams.len(), cams.join(", ")));
    }
    let keys = Keys {
        images,
        state: a.state_key.clone(),
        prompt: a.prompt_key.clone(),
        // A policy without a state encoder refuses any state with the runtime's own message.
        state_values: if meta.state_dim == 0 { worldtokens_loader::limits::MAX_ACTION_DIM } else { meta.state_dim },
        noise_values: meta.action_horizon * meta.action_dim,
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| format!("cannot start the server's runtime: {e}"))?;
    let listener = rt
        .block_on(TcpListener::bind((a.host.as_str(), a.port)))
        .map_err(|e| format!("cannot listen on {}:{}: {e}", a.host, a.port))?;
    let addr = listener.local_addr().map_err(|e| e.to_string())?;
    eprintln!(
        "serving {} ({}{}) on {}",
        model.display(),
        meta.architecture,
        if meta.random_weights { ", RANDOM weights" } else { "" },
        meta.adapter
    );
    for (cam, key) in cams.iter().zip(&keys.images) {
        eprintln!("  camera {cam:<12} ← {key}");
    }
    eprintln!("  state ← {}, instruction ← {}", keys.state, keys.prompt);
    if a.max_batch > 1 {
        eprintln!("  batches of up to {} requests, gathered for up to {} ms", a.max_batch, a.batch_window_ms);
    }
    let (stop, stopping) = watch::channel(false);
    let server = Arc::new(connection::Server {
        metadata: metadata(&meta, &keys, a.max_batch).encode(),
        keys,
        runner,
        limits: connection::Limits {
            max_message: (a.max_message_mib << 20) as usize,
            handshake: Duration::from_secs(a.handshake_timeout_s),
            idle: Duration::from_secs(a.idle_timeout_s),
            write: Duration::from_secs(a.write_timeout_s),
            message: Duration::from_secs(a.message_timeout_s),
            msgpack: msgpack::Limits::default(),
        },
        metrics: Arc::default(),
        budget: budget::Budget::new((a.max_held_mib << 20) as usize, a.max_connections as usize),
        log: log::Log { format: a.log_format },
        stopping,
    });
    eprintln!("listening on ws://{addr} (GET /healthz, /metrics); Ctrl-C stops");
    rt.block_on(serve(listener, server, stop));
    // Connections still open after the grace period are dropped with the runtime.
    rt.shutdown_timeout(Duration::from_millis(100));
    eprintln!("stopped");
    Ok(())
}

/// Accept until SIGINT or SIGTERM, then tell every connection and wait for them (bounded).
async fn serve(listener: TcpListener, server: Arc<connection::Server>, stop: watch::Sender<bool>) {
    let mut tasks = tokio::task::JoinSet::new();
    let mut last_accept_error: Option<Instant> = None;
    let mut ids = 0u64;
    let refusing = Arc::new(AtomicUsize::new(0));
    let signal = stop_signal();
    tokio::pin!(signal);
    loop {
        let accepted = tokio::select! {
            a = listener.accept() => a,
            _ = &mut signal => break,
            // Reap finished connections as they end.
            Some(_) = tasks.join_next(), if !tasks.is_empty() => continue,
        };
        match accepted {
            Ok((tcp, peer)) => {
                let _ = tcp.set_nodelay(true);
                ids += 1;
                match server.budget.connect() {
                    Some(slot) => {
                        tasks.spawn(connection::handle(tcp, peer, ids, slot, server.clone()));
                    }
                    None => {
                        server.metrics.refused();
                        // At most `MAX_REFUSING` turned-away connections are answered at once;
                        // beyond them a connection is closed unanswered (a connect flood must
                        // not cost a descriptor for 2 s each).
                        if refusing.load(Ordering::Relaxed) < MAX_REFUSING {
                            refusing.fetch_add(1, Ordering::Relaxed);
                            let (open, refusing) = (server.budget.connections(), refusing.clone());
                            tasks.spawn(async move {
                                refuse(tcp, open).await;
                                refusing.fetch_sub(1, Ordering::Relaxed);
                            });
                        }
                    }
                }
            }
            // Out of file descriptors, say: the error repeats until a connection closes, so
            // back off instead of spinning, and say so at most once a second.
            Err(e) => {
                if last_accept_error.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                    server.log.event("accept", &[("error", json!(e.to_string())), ("retry", json!("100 ms"))]);
                    last_accept_error = Some(Instant::now());
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    }
    eprintln!("stopping: closing {} connection(s)", server.budget.connections());
    let _ = stop.send(true);
    let _ = tokio::time::timeout(SHUTDOWN_GRACE, async { while tasks.join_next().await.is_some() {} }).await;
}

/// SIGINT (Ctrl-C) or, where there is one, SIGTERM (what `docker stop` and systemd send).
async fn stop_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        if let Ok(mut term) = signal(SignalKind::terminate()) {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            return;
        }
    }
    let _ = tokio::signal::ctrl_c().await;
}

/// A connection over the cap: a short 503 and close. What the client sent is read for a moment
/// and dropped (closing with it unread would reset the connection, and the client might not see
/// the 503), never kept.
async fn refuse(mut tcp: tokio::net::TcpStream, open: usize) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let body = format!("too many connections ({open} open, --max-connections); retry later\n");
    let reply = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: text/plain\r\ncontent-length: {}\r\nretry-after: 1\r\nconnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = tokio::time::timeout(Duration::from_secs(2), async {
        tcp.write_all(reply.as_bytes()).await?;
        tcp.shutdown().await?;
        let mut sink = [0u8; 4096];
        let mut left = 64usize << 10;
        while left > 0 {
            match tcp.read(&mut sink).await? {
                0 => break,
                n => left = left.saturating_sub(n),
            }
        }
        std::io::Result::Ok(())
    })
    .await;
}

fn metadata(m: &Metadata, keys: &Keys, max_batch: usize) -> Out {
    // [H, W], the order numpy and starVLA's `training_obs_image_size` use.
    let hw = m.image_size.map(|[w, h]| Out::Array(vec![Out::from(h), Out::from(w)])).unwrap_or(Out::Nil);
    Out::map(vec![
        ("engine", Out::from(concat!("worldtokens ", env!("CARGO_PKG_VERSION")))),
        ("architecture", Out::from(m.architecture)),
        ("random_weights", Out::from(m.random_weights)),
        ("adapter", Out::from(m.adapter.as_str())),
        ("cameras", Out::strs(&m.cameras)),
        ("image_keys", Out::strs(&keys.images)),
        ("state_key", Out::from(keys.state.as_str())),
        ("prompt_key", Out::from(keys.prompt.as_str())),
        ("image_size", hw.clone()),
        ("training_obs_image_size", hw),
        ("action_horizon", Out::from(m.action_horizon)),
        ("action_chunk_size", Out::from(m.action_horizon)),
        ("action_dim", Out::from(m.action_dim)),
        ("state_dim", Out::from(m.state_dim)),
        ("datasets", Out::strs(&m.datasets)),
        ("available_unnorm_keys", Out::strs(&m.datasets)),
        ("default_unnorm_key", m.default_dataset.as_deref().map(Out::from).unwrap_or(Out::Nil)),
        ("max_batch", Out::from(max_batch)),
        // Real-time chunking: requests may carry `prev_actions` (docs/CLI.md).
        ("real_time_chunking", Out::from(true)),
    ])
}
