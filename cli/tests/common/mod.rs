//! What the server tests share: the binary, the tiny preset, a server on a free port with its log
//! kept, a client that has read the metadata, and openpi-style observations.
#![allow(dead_code)]

use rmpv::Value;
use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};
use tungstenite::Message;

pub fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_worldtokens")
}

/// The tiny preset, synthesized once per test binary.
pub fn tiny() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("wt-serve-tiny-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let out = Command::new(bin()).args(["synth", "--preset", "tiny", "--out"]).arg(&dir).output().unwrap();
        assert!(out.status.success(), "synth: {}", String::from_utf8_lossy(&out.stderr));
        dir
    })
}

pub struct Server {
    pub child: Child,
    pub port: u16,
    /// The server's stderr lines so far.
    pub log: Arc<Mutex<Vec<String>>>,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn serve(extra: &[&str]) -> Server {
    let mut cmd = Command::new(bin());
    cmd.args(["--software", "serve", "--port", "0", "--model"]).arg(tiny()).args(extra);
    Server::start(cmd)
}

impl Server {
    /// Start a server command (stderr is taken) and wait until it listens.
    pub fn start(mut cmd: Command) -> Server {
        let child = cmd.stderr(Stdio::piped()).spawn().unwrap();
        Server::listening(child)
    }

    fn listening(mut child: Child) -> Server {
        let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
        let mut before = Vec::new();
        let port = loop {
            let Some(line) = lines.next() else { panic!("the server exited before listening: {before:#?}") };
            let line = line.unwrap();
            before.push(line.clone());
            if let Some(addr) = line.strip_prefix("listening on ws://") {
                let addr = addr.split_whitespace().next().unwrap();
                break addr.rsplit(':').next().unwrap().parse().unwrap();
            }
        };
        // Keep draining stderr (so the server never blocks on a full pipe), keeping the lines.
        let log = Arc::new(Mutex::new(Vec::new()));
        let kept = log.clone();
        std::thread::spawn(move || lines.map_while(Result::ok).for_each(|l| kept.lock().unwrap().push(l)));
        Server { child, port, log }
    }
}

pub fn connect(port: u16) -> tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>> {
    let (mut ws, _) = tungstenite::connect(format!("ws://127.0.0.1:{port}")).unwrap();
    match ws.read().unwrap() {
        Message::Binary(b) => {
            let meta = rmpv::decode::read_value(&mut &b[..]).unwrap();
            assert!(get(&meta, "action_horizon").is_some(), "metadata first: {meta}");
        }
        m => panic!("expected the metadata, got {m:?}"),
    }
    ws
}

pub fn get<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    v.as_map()?.iter().find(|(k, _)| k.as_str() == Some(key) || k.as_slice() == Some(key.as_bytes())).map(|(_, v)| v)
}

pub fn array(dtype: &str, data: Vec<u8>, shape: &[usize]) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
        (Value::Binary(b"shape".to_vec()), Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect())),
    ])
}

pub fn f32s(v: &Value) -> (Vec<f32>, Vec<usize>) {
    let data = get(v, "data").and_then(Value::as_slice).unwrap();
    let shape =
        get(v, "shape").and_then(Value::as_array).unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
    (data.chunks(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(), shape)
}

pub fn views() -> Vec<(Vec<u8>, usize, usize)> {
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/assets");
    ["primary_224x224.png", "wrist_300x200.png"]
        .iter()
        .map(|f| {
            let img = worldtokens_loader::Rgb8::open(&assets.join(f)).unwrap();
            (img.data.clone(), img.height, img.width)
        })
        .collect()
}

/// The sample views as raw RGB files in `dir` (created), for the Python clients' command lines:
/// each view's path, height and width.
pub fn view_args(dir: &Path) -> Vec<String> {
    std::fs::create_dir_all(dir).unwrap();
    let mut args = Vec::new();
    for (i, (data, h, w)) in views().into_iter().enumerate() {
        let f = dir.join(format!("view{i}.rgb"));
        std::fs::write(&f, data).unwrap();
        args.extend([f.display().to_string(), h.to_string(), w.to_string()]);
    }
    args
}

pub fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).unwrap();
    out
}

pub fn observation() -> Value {
    let v = views();
    let img = |(data, h, w): &(Vec<u8>, usize, usize)| array("|u1", data.clone(), &[*h, *w, 3]);
    let state: Vec<u8> = [0.1f32; 7].iter().flat_map(|x| x.to_le_bytes()).collect();
    Value::Map(vec![
        (Value::from("observation/image"), img(&v[0])),
        (Value::from("observation/wrist_image"), img(&v[1])),
        (Value::from("observation/state"), array("<f4", state, &[7])),
        (Value::from("prompt"), Value::from("put the black bowl on the plate")),
    ])
}

pub type Client = tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>;

/// A msgpack map with str keys.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (Value::from(k), v)).collect())
}

/// Send a request and read the binary reply.
pub fn call(ws: &mut Client, v: &Value) -> Value {
    ws.send(Message::binary(pack(v))).unwrap();
    loop {
        match ws.read().unwrap() {
            Message::Binary(b) => return rmpv::decode::read_value(&mut &b[..]).unwrap(),
            Message::Text(t) => panic!("an error instead of a reply: {t}"),
            _ => {}
        }
    }
}

/// Read until the server closes: the text frames it sent and its close code.
pub fn refusal(ws: &mut Client) -> (String, Option<u16>) {
    let mut text = String::new();
    loop {
        match ws.read() {
            Ok(Message::Text(t)) => text.push_str(&t),
            Ok(Message::Close(f)) => return (text, f.map(|f| u16::from(f.code))),
            Ok(_) => {}
            Err(_) => return (text, None),
        }
    }
}

/// A starVLA ping envelope, to prove a connection (or the server) still answers.
pub fn ping() -> Value {
    map(vec![("type", "ping".into()), ("request_id", "alive".into())])
}

impl Server {
    /// The first log line that `pred` accepts, waiting up to `secs`.
    pub fn wait_log(&self, secs: u64, pred: impl Fn(&str) -> bool) -> String {
        let until = Instant::now() + Duration::from_secs(secs);
        loop {
            if let Some(l) = self.log.lock().unwrap().iter().find(|l| pred(l)) {
                return l.clone();
            }
            assert!(Instant::now() < until, "no such log line within {secs} s: {:?}", self.log.lock().unwrap());
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The server's resident memory, in MiB.
    pub fn rss_mib(&self) -> f64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap();
        let kib: f64 = status
            .lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .unwrap();
        kib / 1024.0
    }
}

/// A batched row against the same request run alone: a batch runs the same kernels on more rows,
/// which can reorder a reduction, so within the model tests' bound (2e-5 of the chunk's RMS,
/// models/tests/common) rather than bit for bit.
pub fn assert_like_alone(what: &str, got: &[f32], alone: &[f32]) {
    assert_eq!(got.len(), alone.len(), "{what}");
    let rms = (alone.iter().map(|x| (x * x) as f64).sum::<f64>() / alone.len() as f64).sqrt();
    let err = got.iter().zip(alone).map(|(a, b)| (a - b).abs() as f64).fold(0.0, f64::max);
    assert!(err <= 2e-5 * rms, "{what}: {err} from its run alone (RMS {rms})");
}
