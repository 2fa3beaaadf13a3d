//! Scale-out with real parts: two `worldtokens serve` on the tiny preset behind haproxy (the
//! Debian package), configured by the committed examples/haproxy/haproxy.cfg with only its
//! addresses replaced; eight real openpi clients; one server killed while they run. Every request
//! a client resends after the loss gets the actions the surviving server gives it directly, and
//! haproxy's health check (`GET /healthz`) marks the killed server DOWN.

mod common;

use common::*;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

const STATE: &str = "0.1,-0.2,0.3,0,0.5,-0.6,1";

/// haproxy from PATH or where Debian puts it (/usr/sbin is not on every user's PATH).
fn haproxy() -> PathBuf {
    let found = ["haproxy", "/usr/sbin/haproxy"]
        .into_iter()
        .find(|h| Command::new(h).arg("-v").output().is_ok_and(|o| o.status.success()));
    PathBuf::from(found.expect("this test runs the real haproxy: `apt install haproxy` (.ci/run does)"))
}

fn python() -> String {
    let py = std::env::var("WORLDTOKENS_TEST_PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = Command::new(&py).args(["-c", "import openpi_client"]).output().is_ok_and(|o| o.status.success());
    assert!(ok, "the openpi client is needed: see cli/tests/requirements-serve.txt (.ci/run installs it)");
    py
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

struct Balancer(Child);

impl Drop for Balancer {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn haproxy_spreads_clients_over_two_servers_and_a_killed_one_loses_no_retried_request() {
    let (haproxy, py) = (haproxy(), python());
    let (gpu0, gpu1) = (serve(&[]), serve(&[]));
    let (front, stats) = (free_port(), free_port());
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    let committed = std::fs::read_to_string(manifest.join("../examples/haproxy/haproxy.cfg")).unwrap();
    let mut config = committed.clone();
    for (from, to) in [
        ("127.0.0.1:8080", front),
        ("127.0.0.1:8000", gpu0.port),
        ("127.0.0.1:8001", gpu1.port),
        ("127.0.0.1:8404", stats),
    ] {
        assert_eq!(committed.matches(from).count(), 1, "the committed config names {from} once");
        config = config.replace(from, &format!("127.0.0.1:{to}"));
    }
    let dir = std::env::temp_dir().join(format!("wt-scale-out-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("haproxy.cfg");
    std::fs::write(&cfg, config).unwrap();
    // -db: in the foreground, logging to its stdout (dropped here).
    let _balancer = Balancer(
        Command::new(haproxy)
            .arg("-db")
            .arg("-f")
            .arg(&cfg)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );

    let mut args = vec![
        front.to_string(),
        stats.to_string(),
        gpu0.child.id().to_string(),
        "gpu0".to_string(),
        gpu1.port.to_string(),
    ];
    args.extend(view_args(&dir));
    args.push(STATE.into());
    let out = Command::new(&py).arg(manifest.join("tests/scale_out_client.py")).args(&args).output().unwrap();
    assert!(out.status.success(), "clients: {}", String::from_utf8_lossy(&out.stderr));
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();

    assert_eq!(got["errors"], serde_json::json!([]), "a request was lost for good");
    let retries: u64 = got["retries"].as_array().unwrap().iter().map(|r| r.as_u64().unwrap()).sum();
    assert!(retries > 0, "no client was on the killed server, so the test showed nothing");
    assert_eq!(got["servers"], serde_json::json!({"gpu0": "DOWN", "gpu1": "UP"}));
    for c in 0..8 {
        for k in 0..5 {
            let (through, direct) = (&got["results"][c][k], &got["alone"][c][k]);
            assert!(through.is_array(), "client {c} request {k} unanswered");
            assert_eq!(through, direct, "client {c} request {k}: through haproxy and direct differ");
        }
    }
}
