//! The server's counters, served at `GET /metrics` in the Prometheus text format (docs/CLI.md
//! lists them): requests by protocol and outcome, the device time of each step and the batch
//! each request ran in as histograms, the requests waiting for the device, connections, refused
//! connections and the bytes held.

use super::budget::Budget;
use std::fmt::Write;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Protocol {
    Openpi,
    Starvla,
}

impl Protocol {
    pub fn name(self) -> &'static str {
        match self {
            Protocol::Openpi => "openpi",
            Protocol::Starvla => "starvla",
        }
    }
}

/// How a request ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    Ok,
    /// The client's request was wrong (a field, the message's form).
    Invalid,
    /// A limit of the server's (held bytes): retry later.
    Busy,
    /// The engine failed, or the client left before its answer.
    Failed,
}

impl Outcome {
    const ALL: [Outcome; 4] = [Outcome::Ok, Outcome::Invalid, Outcome::Busy, Outcome::Failed];

    pub fn name(self) -> &'static str {
        match self {
            Outcome::Ok => "ok",
            Outcome::Invalid => "invalid",
            Outcome::Busy => "busy",
            Outcome::Failed => "failed",
        }
    }
}

/// Upper bounds of the step-time histogram, in seconds: from a fast GPU's step to a software
/// adapter's.
const BUCKETS: [f64; 12] = [0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0];

/// Upper bounds of the batch-size histogram (`--max-batch` is at most 256).
const BATCH_BUCKETS: [usize; 9] = [1, 2, 4, 8, 16, 32, 64, 128, 256];

#[derive(Default)]
pub struct Metrics {
    requests: [[AtomicU64; 4]; 2],
    batch_buckets: [AtomicU64; BATCH_BUCKETS.len()],
    batch_rows: AtomicU64,
    step_buckets: [AtomicU64; BUCKETS.len()],
    step_count: AtomicU64,
    step_micros: AtomicU64,
    queued: AtomicI64,
    refused: AtomicU64,
}

impl Metrics {
    pub fn request(&self, protocol: Protocol, outcome: Outcome) {
        self.requests[protocol as usize][outcome as usize].fetch_add(1, Ordering::Relaxed);
    }

    /// One answered request: its time and the number of requests its step ran.
    pub fn step(&self, ms: f64, batch: usize) {
        for (b, &le) in self.batch_buckets.iter().zip(&BATCH_BUCKETS) {
            if batch <= le {
                b.fetch_add(1, Ordering::Relaxed);
            }
        }
        self.batch_rows.fetch_add(batch as u64, Ordering::Relaxed);
        let s = ms / 1e3;
        for (b, &le) in self.step_buckets.iter().zip(&BUCKETS) {
            if s <= le {
                b.fetch_add(1, Ordering::Relaxed);
            }
        }
        self.step_count.fetch_add(1, Ordering::Relaxed);
        self.step_micros.fetch_add((ms * 1e3).max(0.0) as u64, Ordering::Relaxed);
    }

    /// A request given to the device thread (+1) or answered or dropped (-1).
    pub fn queue(&self, delta: i64) {
        self.queued.fetch_add(delta, Ordering::Relaxed);
    }

    /// A connection turned away at the connection cap.
    pub fn refused(&self) {
        self.refused.fetch_add(1, Ordering::Relaxed);
    }

    pub fn render(&self, budget: &Budget) -> String {
        let mut o = String::new();
        let family = |o: &mut String, name: &str, kind: &str, help: &str| {
            let _ = writeln!(o, "# HELP worldtokens_{name} {help}\n# TYPE worldtokens_{name} {kind}");
        };
        family(&mut o, "requests_total", "counter", "Requests answered, by protocol and outcome.");
        for p in [Protocol::Openpi, Protocol::Starvla] {
            for out in Outcome::ALL {
                let n = self.requests[p as usize][out as usize].load(Ordering::Relaxed);
                let _ = writeln!(
                    o,
                    "worldtokens_requests_total{{protocol=\"{}\",outcome=\"{}\"}} {n}",
                    p.name(),
                    out.name()
                );
            }
        }
        family(
            &mut o,
            "step_seconds",
            "histogram",
            "Time of each answered request on the device thread (its step, and a compile it needed).",
        );
        for (b, le) in self.step_buckets.iter().zip(BUCKETS) {
            let _ = writeln!(o, "worldtokens_step_seconds_bucket{{le=\"{le}\"}} {}", b.load(Ordering::Relaxed));
        }
        let count = self.step_count.load(Ordering::Relaxed);
        let _ = writeln!(o, "worldtokens_step_seconds_bucket{{le=\"+Inf\"}} {count}");
        let sum = self.step_micros.load(Ordering::Relaxed) as f64 / 1e6;
        let _ = writeln!(o, "worldtokens_step_seconds_sum {sum}\nworldtokens_step_seconds_count {count}");
        family(&mut o, "batch_size", "histogram", "Requests in the step of each answered request.");
        for (b, le) in self.batch_buckets.iter().zip(BATCH_BUCKETS) {
            let _ = writeln!(o, "worldtokens_batch_size_bucket{{le=\"{le}\"}} {}", b.load(Ordering::Relaxed));
        }
        let _ = writeln!(o, "worldtokens_batch_size_bucket{{le=\"+Inf\"}} {count}");
        let rows = self.batch_rows.load(Ordering::Relaxed);
        let _ = writeln!(o, "worldtokens_batch_size_sum {rows}\nworldtokens_batch_size_count {count}");
        family(&mut o, "queue_depth", "gauge", "Requests given to the device and not yet answered.");
        let _ = writeln!(o, "worldtokens_queue_depth {}", self.queued.load(Ordering::Relaxed).max(0));
        family(&mut o, "connections", "gauge", "Open client connections.");
        let _ = writeln!(o, "worldtokens_connections {}", budget.connections());
        family(&mut o, "connections_refused_total", "counter", "Connections turned away at --max-connections.");
        let _ = writeln!(o, "worldtokens_connections_refused_total {}", self.refused.load(Ordering::Relaxed));
        family(&mut o, "bytes_held", "gauge", "Bytes of requests held (read and not yet answered).");
        let _ = writeln!(o, "worldtokens_bytes_held {}", budget.bytes());
        o
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_text_format_counts_what_happened() {
        let m = Metrics::default();
        m.request(Protocol::Openpi, Outcome::Ok);
        m.request(Protocol::Starvla, Outcome::Invalid);
        m.step(30.0, 1);
        m.step(3000.0, 3);
        let text = m.render(&Budget::new(1 << 20, 4));
        for line in [
            "worldtokens_requests_total{protocol=\"openpi\",outcome=\"ok\"} 1",
            "worldtokens_requests_total{protocol=\"starvla\",outcome=\"invalid\"} 1",
            "worldtokens_requests_total{protocol=\"openpi\",outcome=\"busy\"} 0",
            "worldtokens_step_seconds_bucket{le=\"0.025\"} 0",
            "worldtokens_step_seconds_bucket{le=\"0.05\"} 1",
            "worldtokens_step_seconds_bucket{le=\"5\"} 2",
            "worldtokens_step_seconds_bucket{le=\"+Inf\"} 2",
            "worldtokens_step_seconds_count 2",
            "worldtokens_step_seconds_sum 3.03",
            "worldtokens_connections 0",
            "worldtokens_batch_size_bucket{le=\"2\"} 1",
            "worldtokens_batch_size_bucket{le=\"4\"} 2",
            "worldtokens_batch_size_sum 4",
        ] {
            assert!(text.lines().any(|l| l == line), "no line `{line}` in\n{text}");
        }
    }
}
