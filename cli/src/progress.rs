//! A progress bar on stderr for long work (synthesis, conversion, benchmarks). On a terminal it
//! redraws one line; otherwise (CI logs, pipes) it prints a line at each quarter, so logs stay short.

use std::io::{IsTerminal, Write};
use std::time::Instant;

pub struct Progress {
    label: String,
    total: usize,
    unit: Unit,
    start: Instant,
    tty: bool,
    shown: usize,
}

#[derive(Clone, Copy)]
pub enum Unit {
    Bytes,
    Steps,
}

impl Progress {
    pub fn new(label: &str, total: usize, unit: Unit) -> Progress {
        Progress {
            label: label.to_string(),
            total: total.max(1),
            unit,
            start: Instant::now(),
            tty: std::io::stderr().is_terminal(),
            shown: usize::MAX,
        }
    }

    fn amount(&self, n: usize) -> String {
        match self.unit {
            Unit::Bytes if self.total >= 1 << 30 => format!("{:.2} GB", n as f64 / 1e9),
            Unit::Bytes => format!("{:.1} MB", n as f64 / 1e6),
            Unit::Steps => n.to_string(),
        }
    }

    pub fn set(&mut self, done: usize) {
        let done = done.min(self.total);
        let (pct, secs) = (done * 100 / self.total, self.start.elapsed().as_secs_f64());
        let mut err = std::io::stderr();
        if self.tty {
            if pct == self.shown && done != self.total {
                return;
            }
            let filled = pct * 30 / 100;
            let bar = format!("{}{}", "#".repeat(filled), ".".repeat(30 - filled));
            let _ = write!(
                err,
                "\r{} [{bar}] {pct:>3}% {}/{} {secs:.0} s ",
                self.label,
                self.amount(done),
                self.amount(self.total)
            );
            if done == self.total {
                let _ = writeln!(err);
            }
        } else {
            let quarter = pct / 25;
            if self.shown != usize::MAX && quarter == self.shown {
                return;
            }
            let _ = writeln!(
                err,
                "{}: {pct}% ({}/{}, {secs:.1} s)",
                self.label,
                self.amount(done),
                self.amount(self.total)
            );
            self.shown = quarter;
            return;
        }
        self.shown = pct;
    }
}
