//! `worldtokens serve` against clients that are hostile or careless (docs/RELIABILITY.md, "The
//! server's limits"): every limit refuses with a clear error while the server keeps serving
//! everyone else, memory stays bounded whatever is sent, fields of the wrong type are named, and a
//! soak of mixed good and bad requests from eight clients leaves every good reply correct and the
//! resident memory flat. Each test starts its own server on the tiny preset.

mod common;

use common::*;
use rmpv::Value;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::process::Command;
use std::time::{Duration, Instant};
use tungstenite::stream::MaybeTlsStream;
use tungstenite::Message;

/// One raw message, bypassing the client's own encoder (for bytes no encoder would write).
fn send_raw(ws: &mut Client, bytes: Vec<u8>) -> (String, Option<u16>) {
    ws.send(Message::binary(bytes)).unwrap();
    refusal(ws)
}

/// The observation with one key set to `v` (added if absent).
fn with(key: &str, v: Value) -> Value {
    let mut obs = observation();
    if let Value::Map(m) = &mut obs {
        m.retain(|(k, _)| k.as_str() != Some(key));
        m.push((Value::from(key), v));
    }
    obs
}

fn http_get(port: u16, path: &str) -> String {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nhost: x\r\n\r\n").unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    text
}

/// The value of one unlabelled metric (or a labelled one, by its whole name and labels).
fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|v| v.strip_prefix(' ')))
        .unwrap_or_else(|| panic!("no metric {name} in\n{text}"))
        .parse()
        .unwrap()
}

/// A client, retrying for a few seconds while the server is at its connection cap.
fn connect_retrying(port: u16) -> Client {
    let until = Instant::now() + Duration::from_secs(10);
    loop {
        match tungstenite::connect(format!("ws://127.0.0.1:{port}")) {
            Ok((mut ws, _)) => {
                ws.read().unwrap();
                return ws;
            }
            Err(tungstenite::Error::Http(r)) if r.status().as_u16() == 503 && Instant::now() < until => {
                std::thread::sleep(Duration::from_millis(20))
            }
            Err(e) => panic!("connecting: {e}"),
        }
    }
}

/// The plain TCP stream under a client, to write frames by hand.
fn tcp(ws: &mut Client) -> &mut TcpStream {
    match ws.get_mut() {
        MaybeTlsStream::Plain(s) => s,
        _ => unreachable!("the tests connect without TLS"),
    }
}

/// A masked binary frame's header announcing `len` bytes (mask 0, so the payload goes as is).
fn frame_header(len: usize) -> Vec<u8> {
    let mut h = vec![0x82, 0x80 | 127];
    h.extend_from_slice(&(len as u64).to_be_bytes());
    h.extend_from_slice(&[0, 0, 0, 0]);
    h
}

#[test]
fn every_limit_refuses_clearly_and_the_server_keeps_serving() {
    let server = serve(&[
        "--max-message-mib",
        "4",
        "--max-held-mib",
        "6",
        "--max-connections",
        "6",
        "--idle-timeout-s",
        "2",
        "--handshake-timeout-s",
        "1",
        "--message-timeout-s",
        "2",
    ]);
    let mut good = connect(server.port);
    let first = call(&mut good, &observation());
    assert!(get(&first, "actions").is_some());
    let rss0 = server.rss_mib();

    // A message over --max-message-mib.
    let mut ws = connect(server.port);
    let (text, code) = send_raw(&mut ws, vec![0xc0; 5 << 20]);
    assert!(text.contains("--max-message-mib is 4"), "{text}");
    assert_eq!(code, Some(1011));

    // An instruction far over what the compiled step can hold: refused before tokenizing.
    let mut ws = connect(server.port);
    let t = Instant::now();
    ws.send(Message::binary(pack(&with("prompt", Value::from("word ".repeat(700_000)))))).unwrap();
    let (text, _) = refusal(&mut ws);
    assert!(text.contains("`prompt`") && text.contains("tokens"), "{text}");
    eprintln!("a 3.3 MiB prompt refused in {:.0} ms", t.elapsed().as_secs_f64() * 1e3);

    // Structure bombs, refused at their headers: a list of a million nils, 200 nested lists, and
    // 20 lists of 4096 nils (over 65536 values).
    let mut nils = vec![0xdd];
    nils.extend_from_slice(&1_000_000u32.to_be_bytes());
    nils.resize(nils.len() + 1_000_000, 0xc0);
    let deep = [vec![0x91; 200], vec![0xc0]].concat();
    let mut wide = vec![0xdc, 0, 20];
    for _ in 0..20 {
        wide.extend_from_slice(&[0xdc, 0x10, 0x00]);
        wide.resize(wide.len() + 4096, 0xc0);
    }
    for (bytes, want) in [(nils, "at most 4096"), (deep, "nested over 16"), (wide, "over 65536 values")] {
        let mut ws = connect(server.port);
        let (text, code) = send_raw(&mut ws, bytes);
        assert!(text.contains(want), "{want}: {text}");
        assert_eq!(code, Some(1011));
    }

    // Bytes held: one client stalls 3.5 MiB into a 4 MiB frame; a second client's 3 MiB message
    // then takes the total over --max-held-mib 6 and gets "server busy"; once the first has
    // gone the same message is read.
    let mut staller = connect(server.port);
    let part = 7 << 19;
    tcp(&mut staller).write_all(&[frame_header(4 << 20), vec![0xc0; part]].concat()).unwrap();
    let until = Instant::now() + Duration::from_secs(10);
    while metric(&http_get(server.port, "/metrics"), "worldtokens_bytes_held") < part as f64 {
        assert!(Instant::now() < until, "the stalled bytes were never counted");
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut ws = connect(server.port);
    let (text, code) = send_raw(&mut ws, vec![0xc0; 3 << 20]);
    assert!(text.contains("server busy") && text.contains("--max-held-mib"), "{text}");
    assert_eq!(code, Some(1011));
    drop(staller);
    let until = Instant::now() + Duration::from_secs(10);
    while metric(&http_get(server.port, "/metrics"), "worldtokens_bytes_held") > 0.0 {
        assert!(Instant::now() < until, "a closed connection's bytes were never freed");
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut ws = connect(server.port);
    let (text, _) = send_raw(&mut ws, vec![0xc0; 3 << 20]);
    assert!(text.contains("after the msgpack value"), "read this time: {text}");

    // A message stalled half-way is dropped after --message-timeout-s, freeing its bytes.
    let mut slow = connect(server.port);
    tcp(&mut slow).write_all(&[frame_header(1 << 20), vec![0xc0; 1000]].concat()).unwrap();
    let t = Instant::now();
    let (text, code) = refusal(&mut slow);
    assert!(text.contains("--message-timeout-s") && code == Some(1011), "{text} {code:?}");
    assert!(t.elapsed() < Duration::from_secs(15), "dropped after {:?}", t.elapsed());

    // Connections: once every earlier one has gone (the scrape itself is one), six fill the six
    // places and the next is turned away with 503.
    drop((good, ws, slow));
    let until = Instant::now() + Duration::from_secs(10);
    while metric(&http_get(server.port, "/metrics"), "worldtokens_connections") > 1.0 {
        assert!(Instant::now() < until, "closed connections were never counted out");
        std::thread::sleep(Duration::from_millis(20));
    }
    // (A scrape's place is given back just after its reply, so a 503 here is retried briefly.)
    let mut open: Vec<Client> = (0..6).map(|_| connect_retrying(server.port)).collect();
    match tungstenite::connect(format!("ws://127.0.0.1:{}", server.port)) {
        Err(tungstenite::Error::Http(r)) => assert_eq!(r.status().as_u16(), 503),
        other => panic!("a seventh connection was not refused: {:?}", other.map(|_| ())),
    }
    open.pop();
    let until = Instant::now() + Duration::from_secs(10);
    let mut again = loop {
        if let Ok((mut ws, _)) = tungstenite::connect(format!("ws://127.0.0.1:{}", server.port)) {
            ws.read().unwrap();
            break ws;
        }
        assert!(Instant::now() < until, "a freed place was never given again");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(get(&call(&mut again, &ping()), "type").and_then(Value::as_str), Some("pong"));
    drop(open);
    drop(again);

    // Idle: a connection silent for --idle-timeout-s is closed with 1001.
    let mut idle = connect_retrying(server.port);
    let t = Instant::now();
    let (_, code) = refusal(&mut idle);
    assert_eq!(code, Some(1001), "after {:?}", t.elapsed());
    assert!(t.elapsed() < Duration::from_secs(15));

    // Handshake: a TCP client that sends nothing is dropped after --handshake-timeout-s, and
    // meanwhile /healthz answers.
    let mut silent = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    assert!(http_get(server.port, "/healthz").starts_with("HTTP/1.1 200"));
    silent.set_read_timeout(Some(Duration::from_secs(15))).unwrap();
    assert_eq!(silent.read(&mut [0u8; 16]).unwrap(), 0, "the silent client was never dropped");

    // And the server still serves.
    let mut good = connect_retrying(server.port);
    let again = call(&mut good, &observation());
    assert!(get(&again, "actions").is_some());
    let metrics = http_get(server.port, "/metrics");
    assert!(metric(&metrics, "worldtokens_requests_total{protocol=\"openpi\",outcome=\"ok\"}") >= 2.0, "{metrics}");
    assert!(metric(&metrics, "worldtokens_requests_total{protocol=\"openpi\",outcome=\"invalid\"}") >= 4.0);
    assert!(metric(&metrics, "worldtokens_connections_refused_total") >= 1.0);
    assert!(metric(&metrics, "worldtokens_step_seconds_count") >= 2.0);
    assert_eq!(metric(&metrics, "worldtokens_queue_depth"), 0.0);
    let grew = server.rss_mib() - rss0;
    eprintln!("resident memory grew {grew:.0} MiB through the limit checks");
    assert!(grew < 256.0, "the server grew {grew:.0} MiB");
}

#[test]
fn fields_of_the_wrong_type_are_named_with_the_type_received() {
    let server = serve(&["--log-format", "json"]);
    let f32s = |v: &[f32], shape: &[usize]| array("<f4", v.iter().flat_map(|x| x.to_le_bytes()).collect(), shape);
    let cases = [
        ("prompt", Value::Binary(b"pick".to_vec()), "`prompt` must be a string, got bytes"),
        ("prompt", Value::from(3), "`prompt` must be a string, got an integer"),
        (
            "observation/state",
            Value::from("0.1,0.2"),
            "`observation/state` must be a float array or a list of numbers, got a string",
        ),
        ("observation/state", f32s(&[0.0; 14], &[2, 7]), "must be one vector"),
        ("observation/state", array("<i4", vec![0; 28], &[7]), "float array"),
        ("noise", Value::Array(vec![Value::from(0.5); 56]), "`noise` must be a float NumPy array, got a list"),
        ("unnorm_key", Value::from(7), "`unnorm_key` must be a string (a dataset name) or nil, got an integer"),
        (
            "observation/image",
            Value::Array(vec![]),
            "`observation/image` must be a NumPy array (H, W, 3) of uint8, got a list",
        ),
    ];
    let n_cases = cases.len();
    for (key, v, want) in cases {
        let mut ws = connect(server.port);
        ws.send(Message::binary(pack(&with(key, v)))).unwrap();
        let (text, code) = refusal(&mut ws);
        assert!(text.contains(want), "{key}: {text}");
        assert_eq!(code, Some(1011), "{key}");
    }
    // The envelope's own fields: errors inside the reply, the connection stays open.
    let mut ws = connect(server.port);
    for (msg, want) in [
        (
            map(vec![("type", "ping".into()), ("request_id", Value::Array(vec![]))]),
            "`request_id` must be a string, an integer or nil, got a list",
        ),
        (map(vec![("type", Value::from(1))]), "`type` must be a string, got an integer"),
        (map(vec![("type", "infer".into()), ("payload", Value::from("x"))]), "`payload` must be a map, got a string"),
        (map(vec![("type", "stop".into())]), "unknown request type `stop`"),
    ] {
        let reply = call(&mut ws, &msg);
        assert_eq!(get(&reply, "status").and_then(Value::as_str), Some("error"), "{reply}");
        let message = get(get(&reply, "error").unwrap(), "message").and_then(Value::as_str).unwrap();
        assert!(message.contains(want), "{message}");
    }
    assert_eq!(get(&call(&mut ws, &ping()), "request_id").and_then(Value::as_str), Some("alive"));
    // One JSON object per request in the log, the client's text kept inside the JSON string.
    let line = server.wait_log(10, |l| l.contains("unknown request type"));
    let v: serde_json::Value = serde_json::from_str(&line).unwrap();
    assert_eq!(
        (v["event"].as_str(), v["protocol"].as_str(), v["outcome"].as_str()),
        (Some("request"), Some("starvla"), Some("invalid"))
    );
    assert!(v["conn"].as_u64().is_some() && v["ms"].as_f64().is_some(), "{line}");
    let requests = || server.log.lock().unwrap().iter().filter(|l| l.contains("\"event\":\"request\"")).count();
    let until = Instant::now() + Duration::from_secs(10);
    while requests() < n_cases + 5 {
        assert!(Instant::now() < until, "{} request lines for {} requests", requests(), n_cases + 5);
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(requests(), n_cases + 5, "one line per request");
}

#[test]
fn a_flood_of_large_messages_leaves_memory_bounded() {
    let server = serve(&[]);
    let mut good = connect(server.port);
    call(&mut good, &observation());
    let rss0 = server.rss_mib();
    // The attacks of docs/RELIABILITY.md, each under the default 64 MiB message limit: a 60 MiB
    // prompt, a 60 MiB list of nils, and a client that sends requests without reading replies.
    let mut ws = connect(server.port);
    let t = Instant::now();
    ws.send(Message::binary(pack(&with("prompt", Value::from("x".repeat(60 << 20)))))).unwrap();
    let (text, _) = refusal(&mut ws);
    assert!(text.contains("`prompt`"), "{text}");
    let prompt_ms = t.elapsed().as_secs_f64() * 1e3;
    let mut nils = vec![0xdd];
    nils.extend_from_slice(&(60u32 << 20).to_be_bytes());
    nils.resize(nils.len() + (60 << 20), 0xc0);
    let mut ws = connect(server.port);
    let (text, _) = send_raw(&mut ws, nils);
    assert!(text.contains("at most 4096"), "{text}");
    // The flood: requests written as fast as the server lets them in, for 5 s, never reading.
    let mut flood = connect(server.port);
    let request = pack(&observation());
    let raw = tcp(&mut flood);
    raw.set_write_timeout(Some(Duration::from_millis(500))).unwrap();
    let (mut sent, until) = (0usize, Instant::now() + Duration::from_secs(5));
    let mut peak: f64 = 0.0;
    while Instant::now() < until {
        let frame = [frame_header(request.len()), request.clone()].concat();
        if raw.write_all(&frame).is_err() {
            // Written part-way: the connection is unusable, which is the point.
            break;
        }
        sent += 1;
        peak = peak.max(server.rss_mib());
    }
    peak = peak.max(server.rss_mib());
    drop(flood);
    let grew = peak - rss0;
    eprintln!(
        "60 MiB prompt refused in {prompt_ms:.0} ms; flood: {sent} requests of {} KiB in 5 s; resident memory peak +{grew:.0} MiB",
        request.len() >> 10
    );
    assert!(grew < 512.0, "the server grew {grew:.0} MiB");
    assert!(sent < 5_000, "the server read {sent} requests in 5 s: no backpressure");
    let mut after = connect(server.port);
    assert!(get(&call(&mut after, &observation()), "actions").is_some(), "the server still serves");
}

#[test]
fn out_of_file_descriptors_accept_backs_off_and_recovers() {
    // A server with few file descriptors: connections beyond them fail to be accepted.
    let mut cmd = Command::new("sh");
    cmd.arg("-c")
        .arg("ulimit -n 48 && exec \"$0\" --software serve --port 0 --model \"$1\" --max-connections 1000")
        .arg(bin())
        .arg(tiny());
    let server = Server::start(cmd);
    let clients: Vec<TcpStream> = (0..80).filter_map(|_| TcpStream::connect(("127.0.0.1", server.port)).ok()).collect();
    std::thread::sleep(Duration::from_secs(3));
    let accept_lines = server.log.lock().unwrap().iter().filter(|l| l.starts_with("accept")).count();
    assert!((1..=5).contains(&accept_lines), "{accept_lines} accept error lines in 3 s (at most one a second)");
    drop(clients);
    let until = Instant::now() + Duration::from_secs(20);
    let mut ws = loop {
        if let Ok((mut ws, _)) = tungstenite::connect(format!("ws://127.0.0.1:{}", server.port)) {
            if ws.read().is_ok() {
                break ws;
            }
        }
        assert!(Instant::now() < until, "the server never accepted again");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(get(&call(&mut ws, &ping()), "type").and_then(Value::as_str), Some("pong"));
}

#[test]
fn soak_of_mixed_requests_from_eight_clients() {
    let server = serve(&["--max-connections", "32"]);
    let noise = |seed: u32| -> Vec<f32> { (0..56).map(|i| ((i * 7 + seed * 13) % 17) as f32 / 8.5 - 1.0).collect() };
    let good = |variant: u32| {
        let obs = with("noise", array("<f4", noise(variant).iter().flat_map(|x| x.to_le_bytes()).collect(), &[8, 7]));
        let mut obs = obs;
        if let Value::Map(m) = &mut obs {
            m.retain(|(k, _)| k.as_str() != Some("prompt"));
            m.push(("prompt".into(), format!("task number {variant}").into()));
        }
        obs
    };
    let mut reference = connect(server.port);
    let want: Vec<Vec<f32>> =
        (0..2).map(|v| f32s(get(&call(&mut reference, &good(v)), "actions").unwrap()).0).collect();
    assert_ne!(want[0], want[1]);
    drop(reference);
    let rss0 = server.rss_mib();
    let port = server.port;
    let clients: Vec<_> = (0..8u32)
        .map(|c| {
            let (good_req, want) = (pack(&good(c % 2)), want[(c % 2) as usize].clone());
            std::thread::spawn(move || {
                let mut policy = connect(port);
                let mut envelope = connect(port);
                let mut counts = [0usize; 3];
                for k in 0..32u32 {
                    match k % 8 {
                        0 if k % 16 == 0 => {
                            policy.send(Message::binary(good_req.clone())).unwrap();
                            let reply = loop {
                                if let Message::Binary(b) = policy.read().unwrap() {
                                    break rmpv::decode::read_value(&mut &b[..]).unwrap();
                                }
                            };
                            assert_eq!(f32s(get(&reply, "actions").unwrap()).0, want, "client {c} request {k}");
                            counts[0] += 1;
                        }
                        0 | 1 | 2 | 4 | 5 | 6 => {
                            // A bad envelope: the error comes back inside the reply.
                            let bad = match k % 8 {
                                1 => map(vec![("type", "infer".into()), ("payload", map(vec![]))]),
                                2 => map(vec![("type", "infer".into()), ("request_id", Value::Map(vec![]))]),
                                4 => map(vec![("type", "nope".into())]),
                                5 => map(vec![("type", Value::Binary(b"infer".to_vec()))]),
                                _ => map(vec![
                                    ("type", "infer".into()),
                                    ("payload", map(vec![("examples", Value::Array(vec![Value::from(1)]))])),
                                ]),
                            };
                            let reply = call(&mut envelope, &bad);
                            assert_eq!(get(&reply, "ok"), Some(&Value::from(false)), "client {c} request {k}");
                            counts[1] += 1;
                        }
                        _ => {
                            // A bad openpi request on a connection of its own: text, then 1011.
                            let mut once = connect(port);
                            let bytes = if k % 16 == 3 { vec![0xc1] } else { pack(&with("prompt", Value::Nil)) };
                            let (text, code) = send_raw(&mut once, bytes);
                            assert!(!text.is_empty() && code == Some(1011), "client {c} request {k}: {text}");
                            counts[2] += 1;
                        }
                    }
                }
                counts
            })
        })
        .collect();
    let mut total = [0usize; 3];
    for c in clients {
        let counts = c.join().unwrap();
        (0..3).for_each(|i| total[i] += counts[i]);
    }
    let grew = server.rss_mib() - rss0;
    eprintln!("soak: {total:?} good / bad envelope / bad openpi requests; resident memory grew {grew:.1} MiB");
    assert_eq!(total, [16, 176, 64]);
    assert!(grew < 64.0, "resident memory grew {grew:.1} MiB over the soak");
}
