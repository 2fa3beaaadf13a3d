//! A client's TCP stream as the server reads it: every byte counted against the [`Budget`]
//! (super::budget) before it is kept, and the HTTP request head — read first, to tell a
//! `GET /healthz` from a WebSocket upgrade — put back in front for the handshake.

use super::budget::Meter;
use std::io;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;

/// The longest HTTP request head accepted before the handshake.
const MAX_HEAD: usize = 16 << 10;

pub struct Stream {
    tcp: TcpStream,
    meter: Meter,
    replay: Vec<u8>,
    at: usize,
}

impl Stream {
    pub fn new(tcp: TcpStream, meter: Meter) -> Stream {
        Stream { tcp, meter, replay: Vec::new(), at: 0 }
    }

    /// Read the HTTP request head (within `limit`), keeping it to be read again by the handshake.
    pub async fn head(&mut self, limit: Duration) -> Result<String, String> {
        let mut head = Vec::new();
        let mut buf = [0u8; 1024];
        let read = async {
            // Only the bytes new since the last read (and the 3 before them) are searched.
            let mut searched: usize = 0;
            while !head[searched.saturating_sub(3)..].windows(4).any(|w| w == b"\r\n\r\n") {
                searched = head.len();
                let n = self.read(&mut buf).await.map_err(|e| format!("reading the request: {e}"))?;
                if n == 0 {
                    return Err("the client closed before sending a request".into());
                }
                head.extend_from_slice(&buf[..n]);
                if head.len() > MAX_HEAD {
                    return Err("an HTTP request head over 16 KiB".to_string());
                }
            }
            Ok(())
        };
        match tokio::time::timeout(limit, read).await {
            Ok(r) => r?,
            Err(_) => return Err(format!("no HTTP request within {} s", limit.as_secs())),
        }
        let text = String::from_utf8_lossy(&head).into_owned();
        self.replay = head;
        self.at = 0;
        Ok(text)
    }
}

impl AsyncRead for Stream {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let me = &mut *self;
        if me.at < me.replay.len() {
            let n = buf.remaining().min(me.replay.len() - me.at);
            buf.put_slice(&me.replay[me.at..me.at + n]);
            me.at += n;
            if me.at == me.replay.len() {
                me.replay = Vec::new();
                me.at = 0;
            }
            return Poll::Ready(Ok(()));
        }
        let before = buf.filled().len();
        match Pin::new(&mut me.tcp).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                let n = buf.filled().len() - before;
                if let Err(e) = me.meter.read(n) {
                    // Over the cap: the bytes are not kept.
                    buf.set_filled(before);
                    return Poll::Ready(Err(e));
                }
                Poll::Ready(Ok(()))
            }
            other => other,
        }
    }
}

impl AsyncWrite for Stream {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, data: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.tcp).poll_write(cx, data)
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.tcp).poll_flush(cx)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.tcp).poll_shutdown(cx)
    }
}
