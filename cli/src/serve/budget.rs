//! What the server holds for its clients, counted and capped: connections, and the bytes of
//! requests — from the socket read that brings them in until their reply is sent. Reading a byte
//! that would take the total over the cap fails that connection's read with [`busy`], so a flood
//! of large messages costs the flooder its connection and everyone else nothing.

use std::io;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

/// The server-wide counts and caps.
pub struct Budget {
    bytes: AtomicUsize,
    max_bytes: usize,
    connections: AtomicUsize,
    max_connections: usize,
}

impl Budget {
    pub fn new(max_bytes: usize, max_connections: usize) -> Arc<Budget> {
        Arc::new(Budget { bytes: AtomicUsize::new(0), max_bytes, connections: AtomicUsize::new(0), max_connections })
    }

    /// Bytes of requests held now.
    pub fn bytes(&self) -> usize {
        self.bytes.load(Ordering::Relaxed)
    }

    pub fn connections(&self) -> usize {
        self.connections.load(Ordering::Relaxed)
    }

    /// A connection's place, or `None` when every place is taken.
    pub fn connect(self: &Arc<Budget>) -> Option<Slot> {
        self.connections
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| (n < self.max_connections).then_some(n + 1))
            .ok()
            .map(|_| Slot { budget: self.clone(), unclaimed: Arc::new(AtomicUsize::new(0)) })
    }

    fn take(&self, n: usize) -> io::Result<()> {
        self.bytes
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |b| b.checked_add(n).filter(|&t| t <= self.max_bytes))
            .map(|_| ())
            .map_err(|held| busy(held, self.max_bytes))
    }

    fn give(&self, n: usize) {
        self.bytes.fetch_sub(n, Ordering::AcqRel);
    }
}

/// The error a read over the cap gets; the connection tells its client before closing.
fn busy(held: usize, max: usize) -> io::Error {
    io::Error::new(
        io::ErrorKind::OutOfMemory,
        format!(
            "server busy: requests hold {} of the {} MiB allowed (--max-held-mib); retry later",
            held >> 20,
            max >> 20
        ),
    )
}

/// Whether an I/O error is the budget's refusal (and not the client's socket failing).
pub fn is_busy(e: &io::Error) -> bool {
    e.kind() == io::ErrorKind::OutOfMemory
}

/// One connection's place and the bytes it has read that no message has claimed yet (a message
/// on its way in). Dropping it frees both.
pub struct Slot {
    budget: Arc<Budget>,
    unclaimed: Arc<AtomicUsize>,
}

impl Slot {
    /// A counter for the connection's stream: every byte read is taken from the budget first.
    pub fn meter(&self) -> Meter {
        Meter { budget: self.budget.clone(), unclaimed: self.unclaimed.clone() }
    }

    /// A message of `len` bytes has arrived: it keeps up to that many of the bytes read so far
    /// (until the returned guard drops), and the rest (frame headers, pings) is freed. Bytes the
    /// WebSocket layer has already read ahead for the next message are freed too, so the count
    /// can run below the truth by one read buffer per connection, never above it.
    pub fn claim(&self, len: usize) -> Held {
        let read = self.unclaimed.swap(0, Ordering::AcqRel);
        let kept = read.min(len);
        self.budget.give(read - kept);
        Held { budget: self.budget.clone(), bytes: kept }
    }
}

impl Slot {
    /// Bytes read that no message has claimed yet: a message on its way in.
    pub fn unclaimed(&self) -> usize {
        self.unclaimed.load(Ordering::Acquire)
    }

    /// A control frame (ping, pong) of `payload` bytes has arrived: free its own bytes only (a
    /// client's control frame is 2 header bytes, a 4-byte mask and at most 125 of payload), so
    /// pings between the fragments of a large message never free the fragments' count.
    pub fn control(&self, payload: usize) {
        let own = payload + 6;
        let freed = self.unclaimed.fetch_update(Ordering::AcqRel, Ordering::Acquire, |u| Some(u.saturating_sub(own)));
        if let Ok(before) = freed {
            self.budget.give(before.min(own));
        }
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.budget.give(self.unclaimed.swap(0, Ordering::AcqRel));
        self.budget.connections.fetch_sub(1, Ordering::AcqRel);
    }
}

/// The budget as the connection's stream sees it.
pub struct Meter {
    budget: Arc<Budget>,
    unclaimed: Arc<AtomicUsize>,
}

impl Meter {
    /// Count `n` bytes just read, or refuse them.
    pub fn read(&self, n: usize) -> io::Result<()> {
        self.budget.take(n)?;
        self.unclaimed.fetch_add(n, Ordering::AcqRel);
        Ok(())
    }
}

/// A request's bytes, held until it is answered.
pub struct Held {
    budget: Arc<Budget>,
    bytes: usize,
}

impl Drop for Held {
    fn drop(&mut self) {
        self.budget.give(self.bytes);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_and_connections_are_capped_and_freed() {
        let budget = Budget::new(100, 2);
        let a = budget.connect().unwrap();
        let b = budget.connect().unwrap();
        assert!(budget.connect().is_none(), "a third connection over the cap of two");
        let (ma, mb) = (a.meter(), b.meter());
        ma.read(60).unwrap();
        let e = mb.read(50).unwrap_err();
        assert!(is_busy(&e) && e.to_string().contains("--max-held-mib"), "{e}");
        mb.read(40).unwrap();
        assert_eq!(budget.bytes(), 100);
        // A 50-byte message claims 50 of the 60 read; the other 10 (headers) are freed.
        let held = a.claim(50);
        assert_eq!(budget.bytes(), 90);
        drop(held);
        assert_eq!(budget.bytes(), 40);
        // A ping inside a fragmented message frees its own 6 + 4 bytes, not the fragments'.
        b.control(4);
        assert_eq!(budget.bytes(), 30);
        drop(b);
        assert_eq!((budget.bytes(), budget.connections()), (0, 1), "a closed connection frees its unread bytes");
        assert!(budget.connect().is_some());
    }
}
