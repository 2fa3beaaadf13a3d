//! `worldtokens serve` through the real binary on the tiny preset: the real `openpi-client` (from
//! PyPI) gets the metadata, the same actions as `worldtokens act`, its RuntimeError on a bad
//! request, and two clients run at once; pings are answered while a step runs; starVLA's envelope
//! (infer, ping, per-request unnorm_key, errors inside the reply); `GET /healthz`; a clean stop on
//! SIGINT.

use rmpv::Value;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};
use tungstenite::Message;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_worldtokens")
}

/// The tiny preset, synthesized once per test binary.
fn tiny() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("wt-serve-tiny-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let out = Command::new(bin()).args(["synth", "--preset", "tiny", "--out"]).arg(&dir).output().unwrap();
        assert!(out.status.success(), "synth: {}", String::from_utf8_lossy(&out.stderr));
        dir
    })
}

struct Server {
    child: Child,
    port: u16,
    /// The server's stderr lines so far.
    log: Arc<Mutex<Vec<String>>>,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve(extra: &[&str]) -> Server {
    let mut child = Command::new(bin())
        .args(["--software", "serve", "--port", "0", "--model"])
        .arg(tiny())
        .args(extra)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let port = loop {
        let line = lines.next().expect("the server exited before listening").unwrap();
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

fn connect(port: u16) -> tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>> {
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

fn get<'a>(v: &'a Value, key: &str) -> Option<&'a Value> {
    v.as_map()?.iter().find(|(k, _)| k.as_str() == Some(key) || k.as_slice() == Some(key.as_bytes())).map(|(_, v)| v)
}

fn array(dtype: &str, data: Vec<u8>, shape: &[usize]) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
        (Value::Binary(b"shape".to_vec()), Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect())),
    ])
}

fn f32s(v: &Value) -> (Vec<f32>, Vec<usize>) {
    let data = get(v, "data").and_then(Value::as_slice).unwrap();
    let shape =
        get(v, "shape").and_then(Value::as_array).unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
    (data.chunks(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(), shape)
}

fn views() -> Vec<(Vec<u8>, usize, usize)> {
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/assets");
    ["primary_224x224.png", "wrist_300x200.png"]
        .iter()
        .map(|f| {
            let img = worldtokens_loader::Rgb8::open(&assets.join(f)).unwrap();
            (img.data.clone(), img.height, img.width)
        })
        .collect()
}

fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).unwrap();
    out
}

fn observation() -> Value {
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

const STATE: &str = "0.1,-0.2,0.3,0,0.5,-0.6,1";

/// The interpreter with openpi-client: WORLDTOKENS_TEST_PYTHON, else python3 if it has it.
fn python() -> String {
    let py = std::env::var("WORLDTOKENS_TEST_PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = Command::new(&py).args(["-c", "import openpi_client"]).output().is_ok_and(|o| o.status.success());
    assert!(
        ok,
        "this test drives the real openpi client: `python3 -m venv v && v/bin/pip install openpi-client==0.1.2 \
         typing_extensions` and set WORLDTOKENS_TEST_PYTHON=v/bin/python (.ci/run does)"
    );
    py
}

#[test]
fn the_real_openpi_client_gets_metadata_the_act_actions_errors_and_concurrency() {
    let py = python();
    let server = serve(&[]);
    let dir = std::env::temp_dir().join(format!("wt-serve-views-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut args = vec![server.port.to_string()];
    for (i, (data, h, w)) in views().into_iter().enumerate() {
        let f = dir.join(format!("view{i}.rgb"));
        std::fs::write(&f, data).unwrap();
        args.extend([f.display().to_string(), h.to_string(), w.to_string()]);
    }
    args.push(STATE.into());
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/serve_client.py");
    let out = Command::new(&py).arg(&script).args(&args).output().unwrap();
    assert!(out.status.success(), "client: {}", String::from_utf8_lossy(&out.stderr));
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();

    let meta = &got["metadata"];
    assert_eq!(meta["cameras"], serde_json::json!(["primary", "wrist"]));
    assert_eq!((meta["action_horizon"].as_u64(), meta["action_dim"].as_u64()), (Some(8), Some(7)));
    assert_eq!(meta["random_weights"], true);
    assert_eq!((got["dtype"].as_str(), &got["shape"]), (Some("float32"), &serde_json::json!([8, 7])));
    assert!(got["server_timing"][0]["infer_ms"].as_f64().unwrap() > 0.0);
    assert!(got["server_timing"][0].get("prev_total_ms").is_none(), "prev_total_ms from the second reply on");
    assert!(got["server_timing"][1]["prev_total_ms"].as_f64().unwrap() > 0.0);
    let err = got["error"].as_str().expect("the bad request raised RuntimeError");
    assert!(err.contains("observation/wrist_image"), "{err}");

    // The same inputs and noise seed through `worldtokens act`.
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/assets");
    let act = Command::new(bin())
        .args(["--software", "act", "--json", "--model"])
        .arg(tiny())
        .arg("--image")
        .arg(assets.join("primary_224x224.png"))
        .arg("--image")
        .arg(assets.join("wrist_300x200.png"))
        .args(["--instruction", "put the black bowl on the plate", &format!("--state={STATE}")])
        .output()
        .unwrap();
    assert!(act.status.success(), "act: {}", String::from_utf8_lossy(&act.stderr));
    let want: serde_json::Value = serde_json::from_slice(&act.stdout).unwrap();
    let as_f32 = |v: &serde_json::Value| -> Vec<f32> {
        v.as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32))
            .collect()
    };
    assert_eq!(as_f32(&got["actions"]), as_f32(&want["actions"]), "serve and act differ");
    let (a, b) = (as_f32(&got["concurrent"][0]), as_f32(&got["concurrent"][1]));
    assert_eq!(a, b, "two concurrent clients with the same inputs and noise");
    assert!(a.iter().all(|x| x.is_finite()) && a != as_f32(&got["actions"]), "the explicit noise was used");
}

#[test]
fn pings_are_answered_while_a_step_runs() {
    let server = serve(&[]);
    let mut ws = connect(server.port);
    ws.send(Message::binary(pack(&observation()))).unwrap();
    ws.send(Message::Ping(b"keepalive".to_vec().into())).unwrap();
    let mut order = Vec::new();
    while order.last() != Some(&"reply") {
        match ws.read().unwrap() {
            Message::Pong(p) => {
                assert_eq!(&p[..], b"keepalive");
                order.push("pong");
            }
            Message::Binary(b) => {
                let v = rmpv::decode::read_value(&mut &b[..]).unwrap();
                let (actions, shape) = f32s(get(&v, "actions").unwrap());
                assert_eq!((shape, actions.iter().all(|a| a.is_finite())), (vec![8, 7], true));
                order.push("reply");
            }
            m => panic!("unexpected {m:?}"),
        }
    }
    assert_eq!(order, ["pong", "reply"], "the ping must be answered during the step, not after it");
}

#[test]
fn starvla_envelope_infer_ping_and_errors_in_the_reply() {
    let server = serve(&[]);
    let mut ws = connect(server.port);
    let call = |ws: &mut tungstenite::WebSocket<_>, v: Value| -> Value {
        ws.send(Message::binary(pack(&v))).unwrap();
        match ws.read().unwrap() {
            Message::Binary(b) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
            m => panic!("unexpected {m:?}"),
        }
    };
    let map = |e: Vec<(&str, Value)>| Value::Map(e.into_iter().map(|(k, v)| (Value::from(k), v)).collect());
    let pong = call(&mut ws, map(vec![("type", "ping".into()), ("request_id", 7.into())]));
    assert_eq!(
        (get(&pong, "type").and_then(Value::as_str), get(&pong, "request_id")),
        (Some("pong"), Some(&Value::from(7)))
    );
    let obs = observation();
    let example = map(vec![
        (
            "image",
            Value::Array(vec![
                get(&obs, "observation/image").unwrap().clone(),
                get(&obs, "observation/wrist_image").unwrap().clone(),
            ]),
        ),
        ("lang", "stack the cups".into()),
        ("state", get(&obs, "observation/state").unwrap().clone()),
    ]);
    let infer_with = |key: Value| {
        map(vec![
            ("type", "infer".into()),
            ("request_id", "r1".into()),
            (
                "payload",
                map(vec![("examples", Value::Array(vec![example.clone(), example.clone()])), ("unnorm_key", key)]),
            ),
        ])
    };
    let infer = |key: &str| infer_with(key.into());
    // A dataset named by anything but a string is an error naming the field, never the default.
    for (key, kind) in [(Value::from(3), "an integer"), (Value::Binary(b"synthetic".to_vec()), "bytes")] {
        let wrong = call(&mut ws, infer_with(key));
        assert_eq!(get(&wrong, "status").and_then(Value::as_str), Some("error"), "{wrong}");
        let message = get(get(&wrong, "error").unwrap(), "message").and_then(Value::as_str).unwrap();
        assert!(message.contains("payload.unnorm_key") && message.contains(kind), "{message}");
    }
    let ok = call(&mut ws, infer("synthetic"));
    assert_eq!(get(&ok, "status").and_then(Value::as_str), Some("ok"), "{ok}");
    assert_eq!(get(&ok, "type").and_then(Value::as_str), Some("inference_result"));
    let (actions, shape) = f32s(get(get(&ok, "data").unwrap(), "actions").unwrap());
    assert_eq!(shape, [2, 8, 7]);
    assert!(actions.iter().all(|a| a.is_finite()));
    let bad = call(&mut ws, infer("no-such-dataset"));
    assert_eq!(get(&bad, "status").and_then(Value::as_str), Some("error"));
    let message = get(get(&bad, "error").unwrap(), "message").and_then(Value::as_str).unwrap();
    assert!(message.contains("no-such-dataset"), "{message}");
    let again = call(&mut ws, map(vec![("type", "ping".into())]));
    assert_eq!(get(&again, "type").and_then(Value::as_str), Some("pong"), "the connection stays open after an error");
}

#[test]
fn healthz_bad_requests_and_a_clean_stop() {
    let mut server = serve(&[]);
    let mut s = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\n\r\n").unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");

    let mut ws = connect(server.port);
    ws.send(Message::binary(vec![0xc1, 0x00])).unwrap();
    let mut saw_text = false;
    loop {
        match ws.read() {
            Ok(Message::Text(t)) => {
                assert!(t.contains("msgpack"), "{t}");
                saw_text = true;
            }
            Ok(Message::Close(Some(f))) => {
                assert_eq!(u16::from(f.code), 1011);
                break;
            }
            Ok(_) => {}
            Err(e) => panic!("the connection ended without a close frame: {e}"),
        }
    }
    assert!(saw_text, "the error message comes as a text frame before the close");
    // The server keeps serving.
    let mut other = connect(server.port);
    other.send(Message::binary(pack(&observation()))).unwrap();
    assert!(matches!(other.read().unwrap(), Message::Binary(_)));

    let pid = server.child.id().to_string();
    assert!(Command::new("kill").args(["-INT", &pid]).status().unwrap().success());
    let until = Instant::now() + Duration::from_secs(10);
    let status = loop {
        if let Some(s) = server.child.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < until, "the server did not stop within 10 s of SIGINT");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "SIGINT should stop the server cleanly: {status}");
}

#[test]
fn client_text_reaches_the_log_escaped() {
    let server = serve(&[]);
    // An image whose dtype carries a terminal escape and a forged log line.
    let mut obs = observation();
    let forged = "\u{1b}[31m<f4\nforged: request ok";
    if let Value::Map(entries) = &mut obs {
        entries[0].1 = array(forged, vec![0; 12], &[2, 2, 3]);
    }
    let mut ws = connect(server.port);
    ws.send(Message::binary(pack(&obs))).unwrap();
    let reply = loop {
        match ws.read() {
            Ok(Message::Text(t)) => break t.to_string(),
            Ok(_) => {}
            Err(e) => panic!("no error message: {e}"),
        }
    };
    assert!(reply.contains("observation/image"), "{reply}");
    let until = Instant::now() + Duration::from_secs(30);
    let line = loop {
        let found = server.log.lock().unwrap().iter().find(|l| l.contains("observation/image")).cloned();
        if let Some(l) = found {
            break l;
        }
        assert!(Instant::now() < until, "the failed request was not logged: {:?}", server.log.lock().unwrap());
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(line.contains("\\u{1b}[31m<f4\\nforged"), "{line}");
    let log = server.log.lock().unwrap();
    assert!(log.iter().all(|l| !l.contains('\u{1b}') && !l.starts_with("forged")), "{log:?}");
}
