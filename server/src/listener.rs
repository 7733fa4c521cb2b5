//! Accepting client connections within bounds: at most `max_connections` open at once and
//! `max_connections_per_ip` from one address (more are closed at accept), and a connection
//! that sends no byte (no HTTP/2 preface, no TLS hello) within `handshake_timeout` is closed
//! before it is handed to the gRPC server. What the server does with a connection once it
//! speaks (streams per connection, keepalive pings) is tonic's, configured in `server`.

use std::collections::HashMap;
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use parking_lot::Mutex;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::server::{Connected, TcpConnectInfo};

use crate::metrics::metrics;

/// Connection caps and the first-byte timeout.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    pub max_connections: usize,
    pub max_per_ip: usize,
    pub handshake_timeout: Duration,
}

/// Open connections, in all and per address; one owner, shared by every connection's guard.
#[derive(Default)]
struct OpenConnections {
    total: usize,
    per_ip: HashMap<IpAddr, usize>,
}

/// A place among the open connections, released when the connection is dropped.
struct Place {
    open: Arc<Mutex<OpenConnections>>,
    ip: IpAddr,
}

impl Place {
    fn take(open: &Arc<Mutex<OpenConnections>>, ip: IpAddr, limits: &ConnectionLimits) -> Option<Self> {
        let mut o = open.lock();
        let here = o.per_ip.get(&ip).copied().unwrap_or(0);
        if o.total >= limits.max_connections || here >= limits.max_per_ip {
            return None;
        }
        o.total += 1;
        *o.per_ip.entry(ip).or_insert(0) += 1;
        metrics().connections_open.inc();
        Some(Self { open: open.clone(), ip })
    }
}

impl Drop for Place {
    fn drop(&mut self) {
        let mut o = self.open.lock();
        o.total -= 1;
        if let Some(n) = o.per_ip.get_mut(&self.ip) {
            *n -= 1;
            if *n == 0 {
                o.per_ip.remove(&self.ip);
            }
        }
        metrics().connections_open.dec();
    }
}

/// An accepted connection holding its place.
pub struct Connection {
    stream: TcpStream,
    _place: Place,
}

impl Connected for Connection {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.stream.connect_info()
    }
}

impl AsyncRead for Connection {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for Connection {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }

    fn poll_write_vectored(mut self: Pin<&mut Self>, cx: &mut Context<'_>, bufs: &[io::IoSlice<'_>]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

/// Accepts on `listener` until the returned task is aborted; connections that pass the caps
/// and send a first byte in time come out of the stream.
pub fn accept(listener: TcpListener, limits: ConnectionLimits) -> (ReceiverStream<io::Result<Connection>>, tokio::task::JoinHandle<()>) {
    let (tx, rx) = mpsc::channel(64);
    let open = Arc::new(Mutex::new(OpenConnections::default()));
    let task = tokio::spawn(async move {
        loop {
            let (stream, peer): (TcpStream, SocketAddr) = match listener.accept().await {
                Ok(c) => c,
                Err(e) => {
                    // Out of descriptors and the like: wait a little instead of spinning.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            };
            let Some(place) = Place::take(&open, peer.ip(), &limits) else {
                metrics().connections_refused.inc();
                tracing::debug!(%peer, "connection refused: limits.max_connections or max_connections_per_ip reached");
                continue;
            };
            let _ = stream.set_nodelay(true);
            let tx = tx.clone();
            tokio::spawn(async move {
                // `peek` waits for a first byte without taking it (readiness alone can be
                // reported before any byte is there).
                let mut first = [0u8; 1];
                match tokio::time::timeout(limits.handshake_timeout, stream.peek(&mut first)).await {
                    Ok(Ok(n)) if n > 0 => {
                        let _ = tx.send(Ok(Connection { stream, _place: place })).await;
                    }
                    Ok(_) => {} // closed or failed before a byte
                    Err(_) => {
                        metrics().connections_refused.inc();
                        tracing::debug!(%peer, "connection closed: nothing received within limits.handshake_timeout");
                    }
                }
            });
        }
    });
    (ReceiverStream::new(rx), task)
}
