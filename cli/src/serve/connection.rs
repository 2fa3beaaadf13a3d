//! One client connection: the HTTP request line (a `GET /healthz` is answered 200 and closed), the
//! WebSocket handshake, the metadata, then requests — openpi's plain observation maps, or
//! starVLA's `{"type": "infer" | "ping", …}` envelope — each passed to the device thread while
//! this thread keeps reading, so pings are answered during long steps.

use super::numpy::{self, get};
use rmpv::Value;
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tungstenite::{Message, WebSocket};
use worldtokens_loader::Rgb8;
use worldtokens_runtime::{Error, Field, Metadata, Noise, Reply, Request, Runner, State};

/// Which observation keys feed which input.
pub struct Keys {
    /// One per camera, in the package's camera order.
    pub images: Vec<String>,
    pub state: String,
    pub prompt: String,
}

/// How often a waiting connection looks at its socket (pings) and the shutdown flag.
const POLL: Duration = Duration::from_millis(20);
/// The longest HTTP request head accepted before the handshake.
const MAX_HEAD: usize = 16 << 10;

/// What a connection needs from the server.
pub struct Shared<'a> {
    pub keys: &'a Keys,
    pub runner: Runner,
    pub max_message: usize,
    pub stop: &'a AtomicBool,
}

/// The TCP stream with the bytes already read while looking at the request head put back in front.
struct Replay {
    head: Vec<u8>,
    at: usize,
    stream: TcpStream,
}

impl Read for Replay {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if self.at < self.head.len() {
            let n = buf.len().min(self.head.len() - self.at);
            buf[..n].copy_from_slice(&self.head[self.at..self.at + n]);
            self.at += n;
            return Ok(n);
        }
        self.stream.read(buf)
    }
}

impl Write for Replay {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.stream.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.stream.flush()
    }
}

pub fn handle(mut stream: TcpStream, s: Shared) -> Result<(), String> {
    stream.set_read_timeout(Some(Duration::from_secs(10))).map_err(|e| e.to_string())?;
    let head = read_head(&mut stream)?;
    let text = String::from_utf8_lossy(&head).to_ascii_lowercase();
    let path = text.split_whitespace().nth(1).unwrap_or("").to_string();
    if !text.contains("upgrade: websocket") {
        let (status, body) = match path.as_str() {
            "/healthz" => ("200 OK", "ok\n"),
            _ => ("426 Upgrade Required", "a websocket policy server (openpi protocol); GET /healthz for health\n"),
        };
        let reply = format!(
            "HTTP/1.1 {status}\r\ncontent-type: text/plain\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
            body.len()
        );
        return stream.write_all(reply.as_bytes()).map_err(|e| e.to_string());
    }
    let config = WebSocketConfig::default().max_message_size(Some(s.max_message)).max_frame_size(Some(s.max_message));
    let replay = Replay { head, at: 0, stream };
    let mut ws = tungstenite::accept_with_config(replay, Some(config)).map_err(|e| format!("handshake: {e}"))?;
    ws.get_mut().stream.set_read_timeout(Some(POLL)).map_err(|e| e.to_string())?;
    ws.send(Message::binary(numpy::encode(&metadata(&s.runner.metadata, s.keys)))).map_err(|e| e.to_string())?;
    serve(&mut ws, &s)
}

fn read_head(stream: &mut TcpStream) -> Result<Vec<u8>, String> {
    let mut head = Vec::new();
    let mut buf = [0u8; 1024];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") {
        if head.len() > MAX_HEAD {
            return Err("an HTTP request head over 16 KiB".into());
        }
        let n = stream.read(&mut buf).map_err(|e| format!("reading the request: {e}"))?;
        if n == 0 {
            return Err("the client closed before sending a request".into());
        }
        head.extend_from_slice(&buf[..n]);
    }
    Ok(head)
}

type Ws = WebSocket<Replay>;

/// The next data message, `None` when the client has gone or the server stops. Pings are answered
/// by tungstenite as they are read.
fn next_message(ws: &mut Ws, stop: &AtomicBool, queued: &mut VecDeque<Message>) -> Option<Message> {
    if let Some(m) = queued.pop_front() {
        return Some(m);
    }
    loop {
        if stop.load(Ordering::Relaxed) {
            let _ = ws.close(Some(CloseFrame { code: CloseCode::Away, reason: "server shutting down".into() }));
            let _ = ws.flush();
            return None;
        }
        match pump(ws) {
            Pumped::Message(m) => return Some(m),
            Pumped::Nothing => {}
            Pumped::Closed => return None,
        }
    }
}

enum Pumped {
    Message(Message),
    Nothing,
    Closed,
}

/// Read what has arrived (within one poll interval) and flush the replies tungstenite queued.
fn pump(ws: &mut Ws) -> Pumped {
    let r = match ws.read() {
        Ok(m @ (Message::Binary(_) | Message::Text(_))) => Pumped::Message(m),
        Ok(Message::Close(_)) => Pumped::Closed,
        Ok(_) => Pumped::Nothing,
        Err(tungstenite::Error::Io(e))
            if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) =>
        {
            Pumped::Nothing
        }
        Err(_) => Pumped::Closed,
    };
    let _ = ws.flush();
    r
}

fn serve(ws: &mut Ws, s: &Shared) -> Result<(), String> {
    let mut queued = VecDeque::new();
    let mut prev_total_ms: Option<f64> = None;
    loop {
        let start = Instant::now();
        let Some(msg) = next_message(ws, s.stop, &mut queued) else { return Ok(()) };
        let bytes = match msg {
            Message::Binary(b) => b,
            _ => return fail(ws, "requests are binary msgpack maps, not text"),
        };
        let request = match numpy::decode(&bytes) {
            Ok(v) => v,
            Err(e) => return fail(ws, &e),
        };
        if let Some(kind) = get(&request, "type").and_then(Value::as_str) {
            let reply = starvla(ws, s, &mut queued, kind, &request);
            ws.send(Message::binary(numpy::encode(&reply))).map_err(|e| e.to_string())?;
            continue;
        }
        match openpi(ws, s, &mut queued, &request) {
            Ok(r) => {
                let mut timing = vec![("infer_ms", Value::from(r.infer_ms))];
                if let Some(p) = prev_total_ms {
                    timing.push(("prev_total_ms", Value::from(p)));
                }
                let reply = numpy::map(vec![
                    ("actions", numpy::f32_array(&r.chunk.actions, &[r.chunk.horizon, r.chunk.action_dim])),
                    ("server_timing", numpy::map(timing)),
                    ("policy_timing", policy_timing(&r)),
                ]);
                ws.send(Message::binary(numpy::encode(&reply))).map_err(|e| e.to_string())?;
            }
            Err(e) => return fail(ws, &e),
        }
        prev_total_ms = Some(start.elapsed().as_secs_f64() * 1e3);
    }
}

/// openpi's error path: the message as a text frame, then close with 1011 (internal error).
fn fail(ws: &mut Ws, message: &str) -> Result<(), String> {
    let _ = ws.send(Message::text(format!("worldtokens: {message}")));
    let reason = "request failed; see the text frame".into();
    let _ = ws.close(Some(CloseFrame { code: CloseCode::Error, reason }));
    // Let the close handshake finish (bounded), so the client sees the text frame first.
    let until = Instant::now() + Duration::from_secs(2);
    while Instant::now() < until && !matches!(pump(ws), Pumped::Closed) {}
    Err(message.to_string())
}

/// Run one observation on the device thread, answering pings (and queueing anything else that
/// arrives) until the reply comes.
fn run(ws: &mut Ws, s: &Shared, queued: &mut VecDeque<Message>, req: Request) -> Result<Reply, String> {
    let rx = s.runner.submit(req).map_err(|e| e.to_string())?;
    loop {
        match rx.recv_timeout(POLL) {
            Ok(r) => return r.map_err(|e| keyed(e, s.keys)),
            Err(mpsc::RecvTimeoutError::Disconnected) => return Err("the device thread has stopped".into()),
            Err(mpsc::RecvTimeoutError::Timeout) => match pump(ws) {
                Pumped::Message(m) => queued.push_back(m),
                Pumped::Nothing => {}
                Pumped::Closed => return Err("the client closed the connection during the step".into()),
            },
        }
    }
}

/// A request's problem in the protocol's words: the observation key that carries the field first.
fn keyed(e: Error, keys: &Keys) -> String {
    let Error::Invalid(i) = &e else { return e.to_string() };
    let key = match i.field {
        Field::Images => keys.images.join("`, `"),
        Field::Instruction => keys.prompt.clone(),
        Field::State => keys.state.clone(),
        Field::Noise => "noise".into(),
        Field::UnnormKey => "unnorm_key".into(),
    };
    format!("`{key}`: {}", i.problem)
}

fn openpi(ws: &mut Ws, s: &Shared, queued: &mut VecDeque<Message>, obs: &Value) -> Result<Reply, String> {
    let images = s
        .keys
        .images
        .iter()
        .map(|k| {
            image(
                get(obs, k)
                    .ok_or_else(|| format!("the observation has no `{k}` (cameras: {})", s.keys.images.join(", ")))?,
                k,
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    let instruction = match get(obs, &s.keys.prompt) {
        Some(Value::String(p)) => p.as_str().ok_or("the prompt is not valid UTF-8")?.to_string(),
        Some(_) => return Err(format!("`{}` must be a string", s.keys.prompt)),
        None => return Err(format!("the observation has no `{}`", s.keys.prompt)),
    };
    let state = get(obs, &s.keys.state).map(|v| vector(v, &s.keys.state)).transpose()?;
    let noise = get(obs, "noise").map(noise).transpose()?;
    let unnorm_key = dataset(get(obs, "unnorm_key"), "unnorm_key")?;
    let req = Request {
        state: state.map_or(State::Absent, State::Given),
        noise,
        unnorm_key,
        ..Request::new(images, instruction)
    };
    run(ws, s, queued, req)
}

/// starVLA's envelope: errors go back inside the reply and the connection stays open.
fn starvla(ws: &mut Ws, s: &Shared, queued: &mut VecDeque<Message>, kind: &str, msg: &Value) -> Value {
    let id = get(msg, "request_id").cloned().unwrap_or(Value::Nil);
    let ok = |kind: &str, data: Option<Value>| {
        let mut m = vec![("status", Value::from("ok")), ("ok", Value::from(true)), ("type", Value::from(kind))];
        m.push(("request_id", id.clone()));
        if let Some(d) = data {
            m.push(("data", d));
        }
        numpy::map(m)
    };
    let result = match kind {
        "ping" => return ok("pong", None),
        "infer" => starvla_infer(ws, s, queued, msg),
        other => Err(format!("unknown request type `{other}` (infer, ping)")),
    };
    match result {
        Ok((actions, shape)) => {
            ok("inference_result", Some(numpy::map(vec![("actions", numpy::f32_array(&actions, &shape))])))
        }
        Err(message) => numpy::map(vec![
            ("status", Value::from("error")),
            ("ok", Value::from(false)),
            ("type", Value::from("inference_result")),
            ("request_id", id),
            ("error", numpy::map(vec![("message", Value::from(message))])),
        ]),
    }
}

fn starvla_infer(
    ws: &mut Ws,
    s: &Shared,
    queued: &mut VecDeque<Message>,
    msg: &Value,
) -> Result<(Vec<f32>, Vec<usize>), String> {
    let payload = get(msg, "payload").ok_or("an infer request needs a `payload`")?;
    let examples = match get(payload, "examples") {
        Some(Value::Array(e)) if !e.is_empty() => e,
        _ => return Err("`payload.examples` must be a non-empty list".into()),
    };
    let unnorm_key = dataset(get(payload, "unnorm_key"), "payload.unnorm_key")?;
    let mut all = Vec::new();
    let (mut h, mut a) = (0, 0);
    for (i, ex) in examples.iter().enumerate() {
        let images = match get(ex, "image") {
            Some(Value::Array(v)) => {
                v.iter().map(|im| image(im, &format!("examples[{i}].image"))).collect::<Result<Vec<_>, _>>()?
            }
            _ => return Err(format!("examples[{i}].image must be a list of HWC uint8 arrays")),
        };
        let instruction =
            get(ex, "lang").and_then(Value::as_str).ok_or(format!("examples[{i}].lang must be a string"))?;
        let state = get(ex, "state").map(|v| vector(v, "state")).transpose()?;
        let req = Request {
            state: state.map_or(State::Absent, State::Given),
            unnorm_key: unnorm_key.clone(),
            ..Request::new(images, instruction)
        };
        let r = run(ws, s, queued, req)?;
        (h, a) = (r.chunk.horizon, r.chunk.action_dim);
        all.extend(r.chunk.actions);
    }
    Ok((all, vec![examples.len(), h, a]))
}

/// The dataset a request names: a string, or nil (or no key) for the package's default. Any other
/// type is an error: falling back to the default statistics would give plausible actions in the
/// wrong units.
fn dataset(v: Option<&Value>, what: &str) -> Result<Option<String>, String> {
    match v {
        None | Some(Value::Nil) => Ok(None),
        Some(Value::String(s)) => match s.as_str() {
            Some(s) => Ok(Some(s.to_string())),
            None => Err(format!("`{what}` is not valid UTF-8")),
        },
        Some(other) => Err(format!("`{what}` must be a string (a dataset name) or nil, got {}", kind(other))),
    }
}

/// A msgpack value's type, for messages (never its contents: they are the client's).
fn kind(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "a boolean",
        Value::Integer(_) => "an integer",
        Value::F32(_) | Value::F64(_) => "a float",
        Value::String(_) => "a string",
        Value::Binary(_) => "bytes",
        Value::Array(_) => "a list",
        Value::Map(_) => "a map",
        Value::Ext(..) => "an extension value",
    }
}

/// An (H, W, 3) uint8 array as an image (numpy's order: rows first).
fn image(v: &Value, what: &str) -> Result<Rgb8, String> {
    let a = numpy::as_array(v)
        .map_err(|e| format!("`{what}`: {e}"))?
        .ok_or_else(|| format!("`{what}` must be a NumPy array (H, W, 3) of uint8"))?;
    if a.dtype != "|u1" || a.shape.len() != 3 || a.shape[2] != 3 {
        return Err(format!("`{what}` is {} {:?}; images are (H, W, 3) uint8 (numpy's HWC)", a.dtype, a.shape));
    }
    Rgb8::new(a.shape[1], a.shape[0], a.data.to_vec()).map_err(|e| format!("`{what}`: {e}"))
}

fn vector(v: &Value, what: &str) -> Result<Vec<f32>, String> {
    let (vals, shape) = numpy::to_f32(v).map_err(|e| format!("`{what}`: {e}"))?;
    if shape.len() > 1 {
        return Err(format!("`{what}` must be one vector, got shape {shape:?}"));
    }
    Ok(vals)
}

/// The noise array as sent; its shape is checked with the rest of the request.
fn noise(v: &Value) -> Result<Noise, String> {
    let (values, shape) = numpy::to_f32(v).map_err(|e| format!("`noise`: {e}"))?;
    Ok(Noise { values, shape })
}

fn policy_timing(r: &Reply) -> Value {
    let mut m = vec![("infer_ms".to_string(), Value::from(r.infer_ms))];
    m.extend(r.chunk.gpu_ms.iter().map(|(n, ms)| (format!("{n}_ms"), Value::from(*ms))));
    Value::Map(m.into_iter().map(|(k, v)| (Value::from(k), v)).collect())
}

fn metadata(m: &Metadata, keys: &Keys) -> Value {
    let strs = |v: &[String]| Value::Array(v.iter().map(|s| Value::from(s.as_str())).collect());
    // [H, W], the order numpy and starVLA's `training_obs_image_size` use.
    let hw = m
        .image_size
        .map(|[w, h]| Value::Array(vec![Value::from(h as u64), Value::from(w as u64)]))
        .unwrap_or(Value::Nil);
    numpy::map(vec![
        ("engine", Value::from(concat!("worldtokens ", env!("CARGO_PKG_VERSION")))),
        ("architecture", Value::from(m.architecture)),
        ("random_weights", Value::from(m.random_weights)),
        ("adapter", Value::from(m.adapter.as_str())),
        ("cameras", strs(&m.cameras)),
        ("image_keys", strs(&keys.images)),
        ("state_key", Value::from(keys.state.as_str())),
        ("prompt_key", Value::from(keys.prompt.as_str())),
        ("image_size", hw.clone()),
        ("training_obs_image_size", hw),
        ("action_horizon", Value::from(m.action_horizon as u64)),
        ("action_chunk_size", Value::from(m.action_horizon as u64)),
        ("action_dim", Value::from(m.action_dim as u64)),
        ("state_dim", Value::from(m.state_dim as u64)),
        ("datasets", strs(&m.datasets)),
        ("available_unnorm_keys", strs(&m.datasets)),
        ("default_unnorm_key", m.default_dataset.as_deref().map(Value::from).unwrap_or(Value::Nil)),
    ])
}
