//! `worldtokens serve` through the real binary on the tiny preset: the real `openpi-client` (from
//! PyPI) gets the metadata, the same actions as `worldtokens act`, its RuntimeError on a bad
//! request, and two clients run at once; clients batched by `--max-batch` get what they get
//! alone; pings are answered while a step runs; starVLA's envelope
//! (infer, ping, per-request unnorm_key, errors inside the reply); `GET /healthz`; a clean stop on
//! SIGINT whatever the clients do. Hostile clients and the limits: hostile.rs.

mod common;

use common::*;
use rmpv::Value;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};
use tungstenite::Message;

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
    let mut args = vec![server.port.to_string()];
    args.extend(view_args(&dir));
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
    assert_eq!(as_f32(&got["after"]), as_f32(&got["alone"][0][0]), "a client that left mid-step changed nothing");
    // Each concurrent client's replies, in order, are the ones its requests got alone.
    for client in 0..2 {
        for k in 0..3 {
            let (alone, together) = (as_f32(&got["alone"][client][k]), as_f32(&got["concurrent"][client][k]));
            assert!(alone.iter().all(|x| x.is_finite()), "client {client} request {k}");
            assert_eq!(together, alone, "client {client} request {k}: concurrent and alone differ");
        }
    }
    let distinct: std::collections::HashSet<Vec<u32>> = (0..2)
        .flat_map(|c| (0..3).map(move |k| (c, k)))
        .map(|(c, k)| as_f32(&got["alone"][c][k]).iter().map(|x| x.to_bits()).collect())
        .collect();
    assert_eq!(distinct.len(), 6, "every request differs from every other, so a mixed-up reply shows");
    // The client that left mid-step was noticed and its step answered nobody.
    let until = Instant::now() + Duration::from_secs(30);
    while !server.log.lock().unwrap().iter().any(|l| l.contains("during the step")) {
        assert!(Instant::now() < until, "no log line of the client that left: {:?}", server.log.lock().unwrap());
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn openpi_clients_batched_by_serve_get_what_they_get_alone() {
    let py = python();
    // A long window, so the six clients' first requests surely meet; the batch closes when full.
    let batched = serve(&["--max-batch", "8", "--batch-window-ms", "3000"]);
    let alone = serve(&[]);
    let dir = std::env::temp_dir().join(format!("wt-serve-batch-views-{}", std::process::id()));
    let mut args = vec![batched.port.to_string(), alone.port.to_string()];
    args.extend(view_args(&dir));
    args.push(STATE.into());
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/serve_batch_client.py");
    let out = Command::new(&py).arg(&script).args(&args).output().unwrap();
    assert!(out.status.success(), "client: {}", String::from_utf8_lossy(&out.stderr));
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(got["metadata"]["max_batch"], 8);
    assert_eq!(got["metadata"]["real_time_chunking"], true);
    let as_f32 = |v: &serde_json::Value| -> Vec<f32> {
        v.as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32))
            .collect()
    };
    let mut largest = 0;
    for client in 0..6 {
        let replies = got["batched"][client].as_array().unwrap();
        assert_eq!(replies.len(), 2, "client {client}: {replies:?}");
        for (step, reply) in replies.iter().enumerate() {
            if (client, step) == (5, 1) {
                let err = reply["error"].as_str().expect("the over-long instruction failed");
                assert!(err.contains("instruction needs"), "the error is the request's own: {err}");
                continue;
            }
            let batch = reply["server_timing"]["batch"].as_u64().unwrap();
            largest = largest.max(batch);
            let (g, w) = (as_f32(&reply["actions"]), as_f32(&got["alone"][client][step]));
            assert_like_alone(&format!("client {client} step {step} (batch {batch})"), &g, &w);
        }
    }
    assert!(largest >= 4, "the clients' requests of one geometry ran together (largest batch {largest})");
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
fn starvla_examples_match_their_single_runs_and_each_request_names_its_dataset() {
    // The tiny package with a second dataset whose bounds are twice the first's.
    let dir = std::env::temp_dir().join(format!("wt-serve-two-datasets-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for entry in std::fs::read_dir(tiny()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dir.join(entry.file_name())).unwrap();
    }
    let stats_file = dir.join("dataset_statistics.json");
    let mut stats: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats_file).unwrap()).unwrap();
    let mut wide = stats["synthetic"].clone();
    for bound in ["min", "max"] {
        let doubled: Vec<f64> =
            wide["action"][bound].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() * 2.0).collect();
        wide["action"][bound] = serde_json::json!(doubled);
    }
    stats["wide"] = wide;
    std::fs::write(&stats_file, stats.to_string()).unwrap();
    // With two datasets the package names its default.
    let config_file = dir.join("policy_config.json");
    let mut config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&config_file).unwrap()).unwrap();
    config["action_normalization"]["dataset"] = "synthetic".into();
    std::fs::write(&config_file, config.to_string()).unwrap();
    // The envelope's two examples run as one batched step.
    let mut cmd = Command::new(bin());
    cmd.args(["--software", "serve", "--port", "0", "--max-batch", "2", "--model"]).arg(&dir);
    let server = Server::start(cmd);

    let obs = observation();
    let f32_array = |v: &[f32], shape: &[usize]| array("<f4", v.iter().flat_map(|x| x.to_le_bytes()).collect(), shape);
    let noise = |k: usize| -> Vec<f32> { (0..56).map(|i| ((i * 5 + k * 11) % 13) as f32 / 6.5 - 1.0).collect() };
    let states = [[0.1f32, -0.2, 0.3, 0.0, 0.5, -0.6, 1.0], [-0.4f32, 0.2, 0.0, 0.3, -0.1, 0.6, -1.0]];
    let views =
        [get(&obs, "observation/image").unwrap().clone(), get(&obs, "observation/wrist_image").unwrap().clone()];
    let example = |k: usize| {
        map(vec![
            ("image", Value::Array(views.to_vec())),
            ("lang", format!("stack cup {k}").into()),
            ("state", f32_array(&states[k], &[7])),
            ("noise", f32_array(&noise(k), &[8, 7])),
        ])
    };
    let batch = |key: &str| {
        map(vec![
            ("type", "infer".into()),
            ("request_id", "b".into()),
            (
                "payload",
                map(vec![("examples", Value::Array(vec![example(0), example(1)])), ("unnorm_key", key.into())]),
            ),
        ])
    };
    let mut ws = connect(server.port);
    let mut actions = |key: &str| {
        let reply = call(&mut ws, &batch(key));
        assert_eq!(get(&reply, "status").and_then(Value::as_str), Some("ok"), "{reply}");
        let (a, shape) = f32s(get(get(&reply, "data").unwrap(), "actions").unwrap());
        assert_eq!(shape, [2, 8, 7]);
        a
    };
    let (narrow, wide) = (actions("synthetic"), actions("wide"));
    // Each example alone, through openpi, with the same inputs and dataset.
    let mut single = connect(server.port);
    for k in 0..2 {
        let alone = map(vec![
            ("observation/image", views[0].clone()),
            ("observation/wrist_image", views[1].clone()),
            ("observation/state", f32_array(&states[k], &[7])),
            ("prompt", format!("stack cup {k}").into()),
            ("noise", f32_array(&noise(k), &[8, 7])),
            ("unnorm_key", "wide".into()),
        ]);
        let (got, _) = f32s(get(&call(&mut single, &alone), "actions").unwrap());
        assert_like_alone(&format!("example {k}"), &wide[k * 56..(k + 1) * 56], &got);
    }
    assert_ne!(wide[..56], wide[56..], "the two examples differ");
    // The dataset is the request's: the wide bounds double every normalized dimension (the
    // gripper, dimension 6, is not normalized).
    for (i, (n, w)) in narrow.iter().zip(&wide).enumerate() {
        let want = if i % 7 == 6 { *n } else { 2.0 * n };
        assert!((w - want).abs() <= 1e-5 * want.abs().max(1.0), "action {i}: {w} vs {want}");
    }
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

    // Stopping is not held up by a client dribbling its HTTP head a byte a second, nor by one
    // that sent a request and never reads; /healthz answers meanwhile.
    let port = server.port;
    let dribbler = std::thread::spawn(move || {
        let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
        for b in b"GET / HTTP/1.1\r\nhost: a-very-slow-client\r\n".iter() {
            if s.write_all(&[*b]).is_err() {
                break;
            }
            std::thread::sleep(Duration::from_millis(500));
        }
    });
    let mut deaf = connect(server.port);
    deaf.send(Message::binary(pack(&observation()))).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let mut s = TcpStream::connect(("127.0.0.1", server.port)).unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\n\r\n").unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    assert!(text.starts_with("HTTP/1.1 200"), "/healthz while a client dribbles: {text}");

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
    drop(deaf);
    dribbler.join().unwrap();
}

#[test]
fn client_text_reaches_the_log_escaped() {
    let server = serve(&[]);
    // An image whose dtype carries a terminal escape and a forged log line.
    let mut obs = observation();
    // (15 bytes: a dtype over 16 is refused without being repeated.)
    let forged = "\u{1b}[31m<f4\nforged";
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

#[test]
fn prev_actions_guide_a_served_chunk_and_bad_prefix_keys_are_named() {
    let server = serve(&[]);
    let mut ws = connect(server.port);
    let with = |extra: Vec<(&str, Value)>| {
        let Value::Map(mut m) = observation() else { unreachable!() };
        let noise: Vec<u8> = (0..56).flat_map(|i| (((i * 7) % 11) as f32 / 5.5 - 1.0).to_le_bytes()).collect();
        m.push((Value::from("noise"), array("<f4", noise, &[8, 7])));
        m.extend(extra.into_iter().map(|(k, v)| (Value::from(k), v)));
        Value::Map(m)
    };
    let (plain, _) = f32s(get(&call(&mut ws, &with(vec![])), "actions").unwrap());
    let target: Vec<f32> = plain.iter().map(|a| a - 0.5).collect();
    let prev = array("<f4", target[..6 * 7].iter().flat_map(|x| x.to_le_bytes()).collect(), &[6, 7]);
    let guided_request = with(vec![
        ("prev_actions", prev.clone()),
        ("inference_delay", Value::from(2)),
        ("prefix_schedule", Value::from("linear")),
        ("max_guidance", Value::F64(5.0)),
    ]);
    let (guided, _) = f32s(get(&call(&mut ws, &guided_request), "actions").unwrap());
    let gap = |a: &[f32]| a[..2 * 7].iter().zip(&target).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(gap(&guided) < 0.2 * gap(&plain), "guided {} vs plain {}", gap(&guided), gap(&plain));
    // The same request again gives the same chunk (nothing of the last one carries over).
    let (again, _) = f32s(get(&call(&mut ws, &guided_request), "actions").unwrap());
    assert_eq!(again, guided);
    for (extra, says) in [
        (vec![("inference_delay", Value::from(1))], "`inference_delay` is given without `prev_actions`"),
        (
            vec![("prev_actions", prev.clone()), ("prefix_horizon", Value::from(7))],
            "`prefix_horizon`: the prefix horizon is 7",
        ),
        (vec![("prev_actions", prev.clone()), ("inference_delay", Value::from(-2))], "`inference_delay` is -2"),
        (vec![("prev_actions", Value::from("none"))], "`prev_actions` must be a float NumPy array"),
    ] {
        let mut bad = connect(server.port);
        bad.send(Message::binary(pack(&with(extra.clone())))).unwrap();
        match bad.read().unwrap() {
            Message::Text(t) => assert!(t.contains(says), "{extra:?}: {t}"),
            m => panic!("{extra:?}: expected the error text, got {m:?}"),
        }
    }
}
