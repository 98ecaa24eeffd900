//! Open connections per listener, bounded: every accepted connection holds a permit for its
//! lifetime; past `--max-connections` a connection is closed as soon as it is accepted (a
//! client that opens sockets without end cannot exhaust the process's file descriptors or
//! memory). Both front ends use it in their accept loops (`http::serve`,
//! `tls::grpc_incoming`).

use std::{
    io,
    pin::Pin,
    sync::Arc,
    task::{Context, Poll},
};

use prometheus::{IntCounter, IntGauge};
use tokio::{
    io::{AsyncRead, AsyncWrite, ReadBuf},
    net::TcpStream,
    sync::{OwnedSemaphorePermit, Semaphore},
};

use crate::metrics::Metrics;

/// The permits of one listener.
#[derive(Clone)]
pub struct ConnectionLimit {
    /// One permit per connection allowed.
    permits: Arc<Semaphore>,
    /// Open connections of this transport.
    open: IntGauge,
    /// Connections refused at the limit.
    refused: IntCounter,
    /// The transport, for the log line.
    transport: &'static str,
}

impl ConnectionLimit {
    /// A limit of `max` open connections for `transport` ("http", "grpc").
    pub fn new(max: usize, transport: &'static str, metrics: &Metrics) -> ConnectionLimit {
        let (open, refused) = metrics.connections(transport);
        ConnectionLimit {
            permits: Arc::new(Semaphore::new(max)),
            open,
            refused,
            transport,
        }
    }

    /// `io` with a permit, or `None` (and `io` closed) at the limit.
    pub fn admit<T>(&self, io: T) -> Option<Admitted<T>> {
        match self.permits.clone().try_acquire_owned() {
            Ok(permit) => {
                self.open.inc();
                Some(Admitted {
                    io,
                    _permit: permit,
                    open: self.open.clone(),
                })
            }
            Err(_) => {
                self.refused.inc();
                tracing::warn!(
                    transport = self.transport,
                    "connection refused: --max-connections are open"
                );
                None
            }
        }
    }
}

/// A connection holding its permit (given back, and the gauge lowered, when it is dropped).
#[derive(Debug)]
pub struct Admitted<T> {
    /// The connection.
    io: T,
    /// The permit it holds.
    _permit: OwnedSemaphorePermit,
    /// The open-connections gauge.
    open: IntGauge,
}

impl<T> Admitted<T> {
    /// The connection.
    pub fn get_ref(&self) -> &T {
        &self.io
    }
}

impl<T> Drop for Admitted<T> {
    fn drop(&mut self) {
        self.open.dec();
    }
}

impl<T: AsyncRead + Unpin> AsyncRead for Admitted<T> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_read(cx, buf)
    }
}

impl<T: AsyncWrite + Unpin> AsyncWrite for Admitted<T> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.io).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.io).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.io).poll_shutdown(cx)
    }
}

impl tonic::transport::server::Connected for Admitted<TcpStream> {
    type ConnectInfo = <TcpStream as tonic::transport::server::Connected>::ConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.io.connect_info()
    }
}
