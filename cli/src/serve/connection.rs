//! One client connection, a task on the server's runtime: the HTTP request head (`GET /healthz`
//! and `GET /metrics` are answered and closed), the WebSocket handshake, the metadata, then
//! requests — openpi's plain observation maps, or starVLA's envelope — one at a time. While a
//! step runs on the device thread the connection keeps reading, so pings are answered; one
//! message that arrives meanwhile waits (held, counted), and reading stops after it, so a client
//! that sends faster than the device steps is slowed by TCP, not buffered without end.

use super::budget::{self, Held, Slot};
use super::log::Log;
use super::metrics::{Metrics, Outcome, Protocol};
use super::msgpack::{self, Out};
use super::numpy;
use super::requests::{self, EnvelopeKind, Keys, Message as Parsed};
use super::stream::Stream;
use futures_util::stream::FusedStream;
use futures_util::{SinkExt, StreamExt};
use serde_json::json;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::{mpsc, watch};
use tokio::time::timeout;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tokio_tungstenite::tungstenite::{Bytes, Error as WsError, Message};
use tokio_tungstenite::WebSocketStream;
use worldtokens_runtime::{Answer, Error, Field, Reply, Request, Runner};

/// The per-connection limits (docs/RELIABILITY.md lists them with their flags).
pub struct Limits {
    pub max_message: usize,
    /// From accept to the end of the WebSocket handshake.
    pub handshake: Duration,
    /// The longest wait for a client's next frame between requests (pings count).
    pub idle: Duration,
    /// The longest a reply may take to be written (a client that never reads).
    pub write: Duration,
    /// The longest a message may take to arrive once its first byte has.
    pub message: Duration,
    pub msgpack: msgpack::Limits,
}

/// What every connection shares.
pub struct Server {
    pub keys: Keys,
    pub runner: Runner,
    pub limits: Limits,
    pub metrics: Arc<Metrics>,
    pub budget: Arc<budget::Budget>,
    pub log: Log,
    /// The metadata message, encoded once.
    pub metadata: Vec<u8>,
    /// Turns true when the server stops.
    pub stopping: watch::Receiver<bool>,
}

type Ws = WebSocketStream<Stream>;

/// A message that arrived while a step ran, with its bytes held.
type Waiting = Option<(Message, Held)>;

/// Why a connection ended, for its log line.
type Ended = String;

pub async fn handle(tcp: TcpStream, peer: SocketAddr, id: u64, slot: Slot, server: Arc<Server>) {
    let mut conn =
        Connection { id, s: &server, slot, requests: 0, prev_total_ms: None, stopping: server.stopping.clone() };
    let (ended, websocket) = conn.run(tcp).await;
    // Plain HTTP requests (health checks, scrapes) are not logged: they would drown the requests.
    if websocket {
        server.log.event(
            "connection",
            &[
                ("conn", json!(id)),
                ("peer", json!(peer.to_string())),
                ("requests", json!(conn.requests)),
                ("closed", json!(ended)),
            ],
        );
    }
}

struct Connection<'a> {
    id: u64,
    s: &'a Server,
    slot: Slot,
    requests: u64,
    prev_total_ms: Option<f64>,
    stopping: watch::Receiver<bool>,
}

/// A decoded message, owning what it needs (the message's bytes are gone).
enum Work {
    Observation(Result<Request, String>),
    Envelope { id: Out, job: Job },
}

enum Job {
    Ping,
    Bad(String),
    Infer(Result<Vec<Request>, String>),
}

/// How one request went wrong.
enum Failure {
    /// The request was answered with an error; `Outcome` says which kind.
    Request(Outcome, String),
    /// The connection is over (the client left, the server stops, a socket error).
    Over(Ended),
}

impl<'a> Connection<'a> {
    /// Serve the connection to its end; says why it ended and whether it was a WebSocket.
    async fn run(&mut self, tcp: TcpStream) -> (Ended, bool) {
        let mut stream = Stream::new(tcp, self.slot.meter());
        // One limit from accept to the end of the handshake, the HTTP head included.
        let handshake_until = Instant::now() + self.s.limits.handshake;
        let head = match stream.head(self.s.limits.handshake).await {
            Ok(h) => h.to_ascii_lowercase(),
            Err(e) => return (e, false),
        };
        if !head.contains("upgrade: websocket") {
            // The head is answered from its copy; its bytes are not held while the reply is made.
            drop(self.slot.claim(0));
            return (self.http(&mut stream, &head).await, false);
        }
        let max = self.s.limits.max_message;
        let config = WebSocketConfig::default().max_message_size(Some(max)).max_frame_size(Some(max));
        let mut ws = match timeout(
            handshake_until.saturating_duration_since(Instant::now()),
            tokio_tungstenite::accept_async_with_config(stream, Some(config)),
        )
        .await
        {
            Ok(Ok(ws)) => ws,
            Ok(Err(e)) => return (format!("handshake: {e}"), true),
            Err(_) => return (format!("no handshake within {} s", self.s.limits.handshake.as_secs()), true),
        };
        // The handshake's bytes are spent (the head at most 16 KiB).
        drop(self.slot.claim(0));
        if let Err(e) = self.send(&mut ws, Message::binary(self.s.metadata.clone())).await {
            return (e, true);
        }
        (self.serve(&mut ws).await, true)
    }

    /// A plain HTTP request: health, metrics, or a pointer to the protocol.
    async fn http(&self, stream: &mut Stream, head: &str) -> Ended {
        let path = head.split_whitespace().nth(1).unwrap_or("");
        let (status, kind, body) = match path {
            "/healthz" => ("200 OK", "text/plain", "ok\n".to_string()),
            "/metrics" => ("200 OK", "text/plain; version=0.0.4", self.s.metrics.render(&self.s.budget)),
            _ => (
                "426 Upgrade Required",
                "text/plain",
                "a websocket policy server (openpi protocol); GET /healthz for health, /metrics for metrics\n".into(),
            ),
        };
        let reply = format!(
            "HTTP/1.1 {status}\r\ncontent-type: {kind}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
            body.len()
        );
        let write = async {
            stream.write_all(reply.as_bytes()).await?;
            stream.shutdown().await
        };
        match timeout(self.s.limits.write, write).await {
            Ok(Ok(())) => format!("http {path}"),
            Ok(Err(e)) => format!("http {path}: {e}"),
            Err(_) => format!("http {path}: write timed out"),
        }
    }

    async fn serve(&mut self, ws: &mut Ws) -> Ended {
        let mut waiting: Waiting = None;
        loop {
            let (msg, held) = match waiting.take() {
                Some(w) => w,
                None => match self.next(ws).await {
                    Ok(m) => m,
                    Err(ended) => return ended,
                },
            };
            let start = Instant::now();
            self.requests += 1;
            let bytes = match msg {
                Message::Binary(b) => b,
                _ => {
                    let error = "requests are binary msgpack maps, not text".to_string();
                    return self.refuse(ws, (0, &[], start), Outcome::Invalid, &error).await;
                }
            };
            match self.request(ws, bytes, start, &mut waiting).await {
                Ok(()) => {}
                Err(ended) => return ended,
            }
            // The request's count is freed once it is answered.
            drop(held);
            self.prev_total_ms = Some(start.elapsed().as_secs_f64() * 1e3);
        }
    }

    /// The client's next data message, waiting at most the idle limit; pings are answered by
    /// reading on.
    async fn next(&mut self, ws: &mut Ws) -> Result<(Message, Held), Ended> {
        let idle = self.s.limits.idle;
        let message_limit = self.s.limits.message;
        // Bytes of a message that has begun to arrive are held; it must be whole within the
        // message limit of its first byte (seen to a second), or the connection goes, so a client
        // stalling inside a large frame cannot keep its bytes against the budget.
        let mut begun: Option<Instant> = None;
        let mut check = tokio::time::interval(Duration::from_secs(1));
        // The idle limit runs from the last frame, across the checks' wake-ups.
        let mut idle_until = tokio::time::Instant::now() + idle;
        loop {
            let frame = tokio::select! {
                f = tokio::time::timeout_at(idle_until, ws.next()) => f,
                _ = check.tick() => {
                    if self.slot.unclaimed() == 0 {
                        begun = None;
                        continue;
                    }
                    // A message on its way is not silence: its own limit governs it.
                    idle_until = tokio::time::Instant::now() + idle;
                    if begun.get_or_insert_with(Instant::now).elapsed() > message_limit {
                        let why = format!(
                            "a message still incomplete after {} s (--message-timeout-s)",
                            message_limit.as_secs()
                        );
                        return Err(self.refuse(ws, (0, &[], Instant::now()), Outcome::Busy, &why).await);
                    }
                    continue;
                }
                _ = self.stopping.changed() => return Err(self.goodbye(ws).await),
            };
            match frame {
                Err(_) => {
                    let why = format!("idle for {} s (--idle-timeout-s)", idle.as_secs());
                    self.close(ws, CloseCode::Away, &why).await;
                    return Err(why);
                }
                Ok(frame) => match self.frame(ws, frame).await? {
                    Some(m) => return Ok(m),
                    None => idle_until = tokio::time::Instant::now() + idle,
                },
            }
        }
    }

    /// One frame as read: a data message (with its bytes claimed), `None` for a control frame, or
    /// the connection's end.
    async fn frame(
        &mut self,
        ws: &mut Ws,
        frame: Option<Result<Message, WsError>>,
    ) -> Result<Option<(Message, Held)>, Ended> {
        match frame {
            Some(Ok(m @ (Message::Binary(_) | Message::Text(_)))) => {
                let held = self.slot.claim(m.len());
                Ok(Some((m, held)))
            }
            Some(Ok(Message::Close(_))) | None => Err("closed by the client".into()),
            Some(Ok(m)) => {
                self.slot.control(m.len());
                Ok(None)
            }
            // A message refused while it arrives is still a request, logged and counted.
            Some(Err(WsError::Capacity(e))) => {
                let e = format!("{e} (the server's --max-message-mib is {})", self.s.limits.max_message >> 20);
                Err(self.refuse(ws, (0, &[], Instant::now()), Outcome::Invalid, &e).await)
            }
            Some(Err(WsError::Io(e))) if budget::is_busy(&e) => {
                let e = e.to_string();
                Err(self.refuse(ws, (0, &[], Instant::now()), Outcome::Busy, &e).await)
            }
            Some(Err(WsError::Protocol(e))) => {
                self.close(ws, CloseCode::Protocol, &e.to_string()).await;
                Err(format!("protocol error: {e}"))
            }
            Some(Err(e)) => Err(format!("read: {e}")),
        }
    }

    /// Decode one message, free its bytes (the decoded requests stand in for them under the same
    /// held count), and answer it.
    async fn request(&mut self, ws: &mut Ws, bytes: Bytes, start: Instant, waiting: &mut Waiting) -> Result<(), Ended> {
        let len = bytes.len();
        let work = match msgpack::parse(&bytes, self.s.limits.msgpack).and_then(requests::message) {
            Err(e) => Err(e),
            Ok(Parsed::Observation(obs)) => Ok(Work::Observation(requests::observation(&obs, &self.s.keys))),
            Ok(Parsed::Envelope { id, kind }) => Ok(Work::Envelope {
                id,
                job: match kind {
                    EnvelopeKind::Ping => Job::Ping,
                    EnvelopeKind::Bad(e) => Job::Bad(e),
                    EnvelopeKind::Infer(msg) => Job::Infer(requests::examples(&msg, &self.s.keys)),
                },
            }),
        };
        drop(bytes);
        let work = match work {
            Ok(w) => w,
            Err(e) => {
                return Err(self.refuse(ws, (len, &[], start), Outcome::Invalid, &e).await);
            }
        };
        match work {
            Work::Observation(req) => {
                let (step, views) = match req {
                    Ok(req) => {
                        let views = views(&req);
                        (self.step(ws, req, waiting).await, views)
                    }
                    Err(e) => (Err(Failure::Request(Outcome::Invalid, e)), vec![]),
                };
                match step {
                    Ok(r) => {
                        self.logged(Protocol::Openpi, len, &views, start, Outcome::Ok, None, Some(r.infer_ms));
                        let reply = self.openpi_reply(&r).encode();
                        self.send(ws, Message::binary(reply)).await
                    }
                    Err(Failure::Request(outcome, e)) => Err(self.refuse(ws, (len, &views, start), outcome, &e).await),
                    Err(Failure::Over(ended)) => {
                        self.logged(Protocol::Openpi, len, &views, start, Outcome::Failed, Some(&ended), None);
                        Err(ended)
                    }
                }
            }
            Work::Envelope { id, job } => {
                let (reply, (outcome, error, views, ms)) = match job {
                    Job::Ping => (envelope_ok(&id, "pong", None), (Outcome::Ok, None, vec![], None)),
                    Job::Bad(e) => (envelope_error(&id, &e), (Outcome::Invalid, Some(e), vec![], None)),
                    Job::Infer(Err(e)) => (envelope_error(&id, &e), (Outcome::Invalid, Some(e), vec![], None)),
                    Job::Infer(Ok(examples)) => match self.infer(ws, examples, waiting).await {
                        Ok((actions, shape, views, ms)) => {
                            let data = Out::map(vec![("actions", numpy::f32_array(&actions, &shape))]);
                            (envelope_ok(&id, "inference_result", Some(data)), (Outcome::Ok, None, views, Some(ms)))
                        }
                        Err((Failure::Request(outcome, e), views)) => {
                            (envelope_error(&id, &e), (outcome, Some(e), views, None))
                        }
                        Err((Failure::Over(ended), views)) => {
                            self.logged(Protocol::Starvla, len, &views, start, Outcome::Failed, Some(&ended), None);
                            return Err(ended);
                        }
                    },
                };
                self.logged(Protocol::Starvla, len, &views, start, outcome, error.as_deref(), ms);
                self.send(ws, Message::binary(reply.encode())).await
            }
        }
    }

    /// A starVLA batch, its examples run together (in steps of up to `--max-batch`). Returns the
    /// actions (B, T, D), the views and the longest request time of the examples.
    #[allow(clippy::type_complexity)]
    async fn infer(
        &mut self,
        ws: &mut Ws,
        examples: Vec<Request>,
        waiting: &mut Waiting,
    ) -> Result<(Vec<f32>, Vec<usize>, Vec<[usize; 2]>, f64), (Failure, Vec<[usize; 2]>)> {
        let n = examples.len();
        let views: Vec<[usize; 2]> = examples.iter().flat_map(views).collect();
        let replies = self.steps(ws, examples, waiting).await.map_err(|(i, f)| {
            let f = match f {
                Failure::Request(o, e) if n > 1 => Failure::Request(o, format!("examples[{i}]: {e}")),
                f => f,
            };
            (f, views.clone())
        })?;
        let (h, a) = (replies[0].chunk.horizon, replies[0].chunk.action_dim);
        let ms = replies.iter().map(|r| r.infer_ms).fold(0.0, f64::max);
        let all = replies.into_iter().flat_map(|r| r.chunk.actions).collect();
        Ok((all, vec![n, h, a], views, ms))
    }

    /// Run one request on the device thread (with whatever other connections' requests it is
    /// batched with); meanwhile read on (pings), keep the first message that arrives, and notice a
    /// client that leaves or a server that stops.
    async fn step(&mut self, ws: &mut Ws, req: Request, waiting: &mut Waiting) -> Result<Reply, Failure> {
        let mut replies = self.steps(ws, vec![req], waiting).await.map_err(|(_, f)| f)?;
        Ok(replies.remove(0))
    }

    /// Run requests on the device thread as one batch (a single one is batched with other
    /// connections' under `--max-batch`), reading on meanwhile as `step` does. An error names
    /// the request's index.
    async fn steps(
        &mut self,
        ws: &mut Ws,
        reqs: Vec<Request>,
        waiting: &mut Waiting,
    ) -> Result<Vec<Reply>, (usize, Failure)> {
        // Checked here too, so a request the policy cannot take never waits for the device.
        for (i, req) in reqs.iter().enumerate() {
            req.check(&self.s.runner.metadata)
                .map_err(|e| (i, Failure::Request(Outcome::Invalid, keyed(e, &self.s.keys))))?;
        }
        let n = reqs.len();
        let (tx, mut rx) = mpsc::unbounded_channel();
        let mut answers: Vec<(Request, Box<dyn Answer>)> = reqs
            .into_iter()
            .enumerate()
            .map(|(index, req)| {
                let waiter = Waiter { tx: Some(tx.clone()), index, metrics: self.s.metrics.clone() };
                (req, Box::new(waiter) as Box<dyn Answer>)
            })
            .collect();
        // Only the waiters hold senders: when the device thread drops them all, `recv` ends.
        drop(tx);
        self.s.metrics.queue(n as i64);
        let submitted = if n == 1 {
            let (req, answer) = answers.remove(0);
            self.s.runner.submit_to(req, answer)
        } else {
            self.s.runner.submit_together(answers)
        };
        submitted.map_err(|e| (0, Failure::Request(Outcome::Failed, e.to_string())))?;
        let mut replies: Vec<Option<Reply>> = (0..n).map(|_| None).collect();
        let mut left = n;
        while left > 0 {
            tokio::select! {
                answer = rx.recv() => {
                    let Some((i, answer)) = answer else {
                        return Err((0, Failure::Request(Outcome::Failed, "the device thread has stopped".into())));
                    };
                    match answer {
                        Ok(r) => {
                            self.s.metrics.step(r.infer_ms, r.batch);
                            replies[i] = Some(r);
                            left -= 1;
                        }
                        Err(e) => {
                            let outcome = if e.is_input() { Outcome::Invalid } else { Outcome::Failed };
                            return Err((i, Failure::Request(outcome, keyed(e, &self.s.keys))));
                        }
                    }
                }
                frame = ws.next(), if waiting.is_none() => {
                    if let Some(m) = self.frame(ws, frame).await.map_err(|e| (0, Failure::Over(format!("{e} during the step"))))? {
                        *waiting = Some(m);
                    }
                }
                _ = self.stopping.changed() => return Err((0, Failure::Over(self.goodbye(ws).await))),
            }
        }
        Ok(replies.into_iter().map(|r| r.expect("every reply arrived")).collect())
    }

    /// Write one message within the write limit.
    async fn send(&self, ws: &mut Ws, m: Message) -> Result<(), Ended> {
        match timeout(self.s.limits.write, ws.send(m)).await {
            Ok(Ok(())) => Ok(()),
            Ok(Err(e)) => Err(format!("write: {e}")),
            Err(_) => {
                Err(format!("the client read nothing for {} s (--write-timeout-s)", self.s.limits.write.as_secs()))
            }
        }
    }

    /// An openpi request (of `bytes` bytes, these views, begun at `start`) refused: logged and
    /// counted with its outcome, then openpi's error path.
    async fn refuse(
        &mut self,
        ws: &mut Ws,
        (bytes, views, start): (usize, &[[usize; 2]], Instant),
        outcome: Outcome,
        error: &str,
    ) -> Ended {
        self.logged(Protocol::Openpi, bytes, views, start, outcome, Some(error), None);
        self.fail(ws, error).await
    }

    /// openpi's error path: the message as a text frame, then close with 1011 (internal error).
    async fn fail(&mut self, ws: &mut Ws, message: &str) -> Ended {
        let _ = self.send(ws, Message::text(format!("worldtokens: {message}"))).await;
        self.close(ws, CloseCode::Error, "request failed; see the text frame").await;
        message.to_string()
    }

    /// The server is stopping: say so, and go.
    async fn goodbye(&mut self, ws: &mut Ws) -> Ended {
        self.close(ws, CloseCode::Away, "server shutting down").await;
        "the server stopped".into()
    }

    /// Close with `code`, and let the client's close (or its end) arrive for a moment, so it
    /// reads what was sent before the socket goes; what it sends meanwhile is dropped unkept.
    async fn close(&mut self, ws: &mut Ws, code: CloseCode, reason: &str) {
        // A close reason is at most 123 bytes; ours are short and ASCII.
        let reason: String = reason.chars().take(100).collect();
        let frame = CloseFrame { code, reason: reason.into() };
        let ended_before = ws.is_terminated();
        if timeout(Duration::from_secs(1), ws.close(Some(frame))).await.is_err() {
            return;
        }
        let slot = &self.slot;
        if ended_before {
            // The stream ended on an error (a message over the limit): drain the socket itself.
            let _ = timeout(Duration::from_secs(2), drain_raw(ws.get_mut(), slot)).await;
            return;
        }
        let drain = async {
            while let Some(Ok(_)) = ws.next().await {
                drop(slot.claim(0));
            }
        };
        let _ = timeout(Duration::from_secs(2), drain).await;
    }

    fn openpi_reply(&self, r: &Reply) -> Out {
        let mut timing = vec![("infer_ms", Out::from(r.infer_ms)), ("batch", Out::from(r.batch))];
        if let Some(p) = self.prev_total_ms {
            timing.push(("prev_total_ms", Out::from(p)));
        }
        let mut policy = vec![("infer_ms".to_string(), Out::from(r.infer_ms))];
        policy.extend(r.chunk.gpu_ms.iter().map(|(n, ms)| (format!("{n}_ms"), Out::from(*ms))));
        Out::map(vec![
            ("actions", numpy::f32_array(&r.chunk.actions, &[r.chunk.horizon, r.chunk.action_dim])),
            ("server_timing", Out::map(timing)),
            ("policy_timing", Out::Map(policy.into_iter().map(|(k, v)| (Out::from(k), v)).collect())),
        ])
    }

    /// The request's log line, and its count in the metrics.
    #[allow(clippy::too_many_arguments)]
    fn logged(
        &self,
        protocol: Protocol,
        bytes: usize,
        views: &[[usize; 2]],
        start: Instant,
        outcome: Outcome,
        error: Option<&str>,
        infer_ms: Option<f64>,
    ) {
        self.s.metrics.request(protocol, outcome);
        let views: Vec<String> = views.iter().map(|[w, h]| format!("{w}x{h}")).collect();
        let mut fields = vec![
            ("conn", json!(self.id)),
            ("protocol", json!(protocol.name())),
            ("bytes", json!(bytes)),
            ("views", json!(views.join(","))),
            ("ms", json!(round(start.elapsed().as_secs_f64() * 1e3))),
        ];
        if let Some(ms) = infer_ms {
            fields.push(("infer_ms", json!(round(ms))));
        }
        fields.push(("outcome", json!(outcome.name())));
        if let Some(e) = error {
            fields.push(("error", json!(e)));
        }
        self.s.log.event("request", &fields);
    }
}

fn round(ms: f64) -> f64 {
    (ms * 100.0).round() / 100.0
}

/// The (width, height) of each view of a request, for the log.
fn views(r: &Request) -> Vec<[usize; 2]> {
    r.images.iter().map(|im| [im.width, im.height]).collect()
}

/// Read and drop what the client still sends, until it closes (the caller bounds the time).
async fn drain_raw(stream: &mut Stream, slot: &Slot) {
    let mut buf = vec![0u8; 16 << 10];
    while let Ok(n) = stream.read(&mut buf).await {
        drop(slot.claim(0));
        if n == 0 {
            break;
        }
    }
}

/// Where the device thread's answer goes: the connection's channel, with the request's index,
/// unless the connection has gone (then the request is dropped unrun). Counts the queue depth
/// down however it ends.
struct Waiter {
    tx: Option<mpsc::UnboundedSender<(usize, worldtokens_runtime::Result<Reply>)>>,
    index: usize,
    metrics: Arc<Metrics>,
}

impl Answer for Waiter {
    fn wanted(&self) -> bool {
        self.tx.as_ref().is_some_and(|tx| !tx.is_closed())
    }
    fn send(mut self: Box<Self>, answer: worldtokens_runtime::Result<Reply>) {
        if let Some(tx) = self.tx.take() {
            // Off the queue before the answer can reach the client: a client that reads
            // /metrics right after its answer must not still see its request queued.
            self.metrics.queue(-1);
            // A connection that has gone does not want it.
            let _ = tx.send((self.index, answer));
        }
    }
}

impl Drop for Waiter {
    /// A request dropped unanswered (its client gone, or the device thread stopped) leaves the
    /// queue here; an answered one left it in `send`.
    fn drop(&mut self) {
        if self.tx.is_some() {
            self.metrics.queue(-1);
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
        Field::Prefix => "prev_actions".into(),
        Field::PrefixHorizon => "prefix_horizon".into(),
        Field::MaxGuidance => "max_guidance".into(),
    };
    format!("`{key}`: {}", i.problem)
}

fn envelope_ok(id: &Out, kind: &str, data: Option<Out>) -> Out {
    let mut m = vec![
        ("status", Out::from("ok")),
        ("ok", Out::from(true)),
        ("type", Out::from(kind)),
        ("request_id", id.clone()),
    ];
    if let Some(d) = data {
        m.push(("data", d));
    }
    Out::map(m)
}

fn envelope_error(id: &Out, message: &str) -> Out {
    Out::map(vec![
        ("status", Out::from("error")),
        ("ok", Out::from(false)),
        ("type", Out::from("inference_result")),
        ("request_id", id.clone()),
        ("error", Out::map(vec![("message", Out::from(message))])),
    ])
}
