//! `worldtokens serve`: a policy behind openpi's websocket protocol (the `openpi-client` package's
//! `WebsocketClientPolicy` connects unchanged) and starVLA's envelope on the same port, with
//! `GET /healthz`. One thread per connection; every step runs on the one device thread, in arrival
//! order. Protocol, metadata and keys: docs/CLI.md.

mod connection;
mod numpy;

use clap::Args;
use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use worldtokens_engine::DeviceOptions;
use worldtokens_runtime::{Options, Runner};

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
    #[arg(long, default_value_t = 64)]
    max_message_mib: usize,
    /// Seed of the initial noise of each compiled step (requests may also send `noise`)
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Storage dtype of the weight matrices: bf16, f16 or f32 (default: the converted file's, else bf16)
    #[arg(long)]
    dtype: Option<String>,
    /// Longest instruction (in tokens) a compiled step accepts (at most 8192)
    #[arg(long, default_value_t = 64, value_parser = crate::flags::at_most(worldtokens_loader::limits::MAX_INSTRUCTION_TOKENS))]
    max_instruction_tokens: usize,
}

static STOP: AtomicBool = AtomicBool::new(false);

pub fn run(device: DeviceOptions, a: &ServeArgs) -> Result<(), String> {
    let model = match &a.model {
        Some(m) => m.clone(),
        None => crate::builtin::preset_package("small")?,
    };
    let opts = Options {
        dtype: a.dtype.clone(),
        seed: a.seed,
        max_instruction_tokens: a.max_instruction_tokens,
        ..Options::new(device, model.clone())
    };
    let runner = Runner::start(opts).map_err(|e| e.to_string())?;
    let meta = &runner.metadata;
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
    let keys = connection::Keys { images, state: a.state_key.clone(), prompt: a.prompt_key.clone() };
    let listener = TcpListener::bind((a.host.as_str(), a.port))
        .map_err(|e| format!("cannot listen on {}:{}: {e}", a.host, a.port))?;
    listener.set_nonblocking(true).map_err(|e| e.to_string())?;
    let addr = listener.local_addr().map_err(|e| e.to_string())?;
    ctrlc::set_handler(|| STOP.store(true, Ordering::Relaxed)).map_err(|e| format!("cannot handle SIGINT: {e}"))?;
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
    eprintln!("listening on ws://{addr} (GET /healthz); Ctrl-C stops");
    let max_message = a.max_message_mib.checked_mul(1 << 20).ok_or("--max-message-mib is too large")?;
    let mut last_accept_error = None;
    std::thread::scope(|scope| {
        while !STOP.load(Ordering::Relaxed) {
            match listener.accept() {
                Ok((stream, peer)) => {
                    let _ = stream.set_nonblocking(false);
                    let shared = connection::Shared { keys: &keys, runner: runner.clone(), max_message, stop: &STOP };
                    scope.spawn(move || {
                        if let Err(e) = connection::handle(stream, shared) {
                            eprintln!("{peer}: {}", for_log(&e));
                        }
                    });
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(20)),
                // Out of file descriptors, say: the error repeats until a connection closes, so
                // back off instead of spinning, and say so at most once a second.
                Err(e) => {
                    if last_accept_error.is_none_or(|t: Instant| t.elapsed() >= Duration::from_secs(1)) {
                        eprintln!("accept: {e} (retrying)");
                        last_accept_error = Some(Instant::now());
                    }
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
        }
    });
    eprintln!("stopped");
    Ok(())
}

/// Text that may carry what a client sent (a dtype, a key), made safe for a log line: control
/// characters escaped (no forged lines, no terminal escapes) and at most 300 characters kept.
fn for_log(text: &str) -> String {
    const KEEP: usize = 300;
    let mut out: String = text
        .chars()
        .take(KEEP)
        .flat_map(|c| -> Box<dyn Iterator<Item = char>> {
            if c.is_control() {
                Box::new(c.escape_default())
            } else {
                Box::new(std::iter::once(c))
            }
        })
        .collect();
    let more = text.chars().count().saturating_sub(KEEP);
    if more > 0 {
        out.push_str(&format!("… ({more} more characters)"));
    }
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn client_text_is_escaped_and_truncated_for_the_log() {
        let line = super::for_log("bad dtype `\u{1b}[31m<f4\nforged: ok`");
        assert!(!line.contains('\u{1b}') && !line.contains('\n'), "{line}");
        assert!(line.contains("\\u{1b}[31m<f4\\nforged"), "{line}");
        let long = super::for_log(&"x".repeat(1000));
        assert!(long.starts_with(&"x".repeat(300)) && long.ends_with("(700 more characters)"), "{long}");
    }
}
