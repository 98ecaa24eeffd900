//! Open connections per listener, bounded: every accepted connection holds a permit for its
//! lifetime; past `--max-connections` a connection is closed as soon as it is accepted (a
//! client that opens sockets without end cannot exhaust the process's file descriptors or
//! memory), and past `--max-connections-per-peer` from one IP address too (so one such client
//! cannot take every place and lock the others out). Both front ends use it in their accept
//! loops (`http::serve`, `tls::grpc_incoming`).

use std::{
    collections::HashMap,
    io,
    net::IpAddr,
    pin::Pin,
    sync::{Arc, Mutex},
    task::{Context, Poll},
};

use prometheus::{IntCounter, IntGauge};
use tokio::{
    io::{AsyncRead, AsyncWrite, ReadBuf},
    net::{TcpListener, TcpStream, UnixListener, UnixStream},
    sync::{OwnedSemaphorePermit, Semaphore},
};

use crate::metrics::Metrics;

/// The permits of one listener.
#[derive(Clone)]
pub struct ConnectionLimit {
    /// One permit per connection allowed.
    permits: Arc<Semaphore>,
    /// Open TCP connections per peer address (an address without any is not kept).
    peers: Arc<Mutex<HashMap<IpAddr, usize>>>,
    /// Most open connections from one peer address.
    per_peer: usize,
    /// Open connections of this transport.
    open: IntGauge,
    /// Connections refused at the listener's limit.
    refused: IntCounter,
    /// Connections refused at the per-peer limit.
    refused_peer: IntCounter,
    /// The transport, for the log line.
    transport: &'static str,
}

impl ConnectionLimit {
    /// A limit of `max` open connections for `transport` ("http", "grpc"), `per_peer` of them
    /// from one IP address.
    pub fn new(
        max: usize,
        per_peer: usize,
        transport: &'static str,
        metrics: &Metrics,
    ) -> ConnectionLimit {
        let (open, refused, refused_peer) = metrics.connections(transport);
        ConnectionLimit {
            permits: Arc::new(Semaphore::new(max)),
            peers: Arc::default(),
            per_peer,
            open,
            refused,
            refused_peer,
            transport,
        }
    }

    /// `io` with a permit, or `None` (and `io` closed) at a limit. `peer` is the address
    /// [`Listener::accept`] gave; a Unix socket's peer is on this host and has none: only the
    /// listener's limit applies to it.
    pub fn admit(&self, io: Stream, peer: Option<IpAddr>) -> Option<Admitted<Stream>> {
        let slot = match peer {
            Some(ip) => Some(self.take_peer_slot(ip)?),
            None => None,
        };
        let Ok(permit) = self.permits.clone().try_acquire_owned() else {
            self.refused.inc();
            tracing::warn!(
                transport = self.transport,
                "connection refused: --max-connections are open"
            );
            return None;
        };
        self.open.inc();
        Some(Admitted {
            io,
            _permit: permit,
            _peer: slot,
            open: self.open.clone(),
        })
    }

    /// One of `ip`'s places, or `None` (counted and logged) when it holds them all.
    fn take_peer_slot(&self, ip: IpAddr) -> Option<PeerSlot> {
        let mut peers = self.peers.lock().unwrap_or_else(|e| e.into_inner());
        let n = peers.entry(ip).or_insert(0);
        if *n >= self.per_peer {
            drop(peers);
            self.refused_peer.inc();
            tracing::warn!(
                transport = self.transport,
                peer = %ip,
                "connection refused: --max-connections-per-peer are open from this address"
            );
            return None;
        }
        *n += 1;
        Some(PeerSlot {
            peers: self.peers.clone(),
            ip,
        })
    }
}

/// One open connection of a peer address, counted until it is dropped.
#[derive(Debug)]
struct PeerSlot {
    /// The listener's counts.
    peers: Arc<Mutex<HashMap<IpAddr, usize>>>,
    /// The peer.
    ip: IpAddr,
}

impl Drop for PeerSlot {
    fn drop(&mut self) {
        let mut peers = self.peers.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(n) = peers.get_mut(&self.ip) {
            *n -= 1;
            if *n == 0 {
                peers.remove(&self.ip);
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
    /// Its place among its peer's connections (TCP).
    _peer: Option<PeerSlot>,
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

/// A listening socket: TCP, or a Unix domain socket for clients on the same host.
#[derive(Debug)]
pub enum Listener {
    /// TCP.
    Tcp(TcpListener),
    /// Unix domain socket, its path and the (device, inode) of the socket file it made (the
    /// file is removed when the listener is dropped, if it is still that one).
    Unix(UnixListener, std::path::PathBuf, (u64, u64)),
}

/// Device and inode of `path`.
fn identity(path: &std::path::Path) -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    std::fs::symlink_metadata(path)
        .ok()
        .map(|m| (m.dev(), m.ino()))
}

impl Drop for Listener {
    fn drop(&mut self) {
        if let Listener::Unix(_, path, made) = self
            && identity(path) == Some(*made)
        {
            let _ = std::fs::remove_file(path);
        }
    }
}

impl Listener {
    /// The next connection and its peer's address (none on a Unix socket); TCP without
    /// Nagle: small request/response exchanges.
    pub async fn accept(&self) -> io::Result<(Stream, Option<IpAddr>)> {
        match self {
            Listener::Tcp(l) => {
                let (tcp, peer) = l.accept().await?;
                let _ = tcp.set_nodelay(true);
                Ok((Stream::Tcp(tcp), Some(peer.ip())))
            }
            Listener::Unix(l, ..) => Ok((Stream::Unix(l.accept().await?.0), None)),
        }
    }

    /// Binds a Unix domain socket at `path`, replacing a stale socket file there (one no
    /// process listens on). A socket someone answers on, or a path that holds anything else,
    /// is an error.
    pub fn bind_unix(path: &std::path::Path) -> io::Result<Listener> {
        use std::os::unix::fs::FileTypeExt;
        if let Ok(meta) = std::fs::symlink_metadata(path) {
            if !meta.file_type().is_socket() {
                return Err(io::Error::new(
                    io::ErrorKind::AlreadyExists,
                    "the path exists and is not a socket",
                ));
            }
            if std::os::unix::net::UnixStream::connect(path).is_ok() {
                return Err(io::Error::new(
                    io::ErrorKind::AddrInUse,
                    "another process listens on this socket",
                ));
            }
            std::fs::remove_file(path)?;
        }
        let listener = UnixListener::bind(path)?;
        let made = identity(path).unwrap_or_default();
        Ok(Listener::Unix(listener, path.to_path_buf(), made))
    }
}

/// An accepted connection of a [`Listener`].
#[derive(Debug)]
pub enum Stream {
    /// TCP.
    Tcp(TcpStream),
    /// Unix domain socket.
    Unix(UnixStream),
}

/// `AsyncRead` and `AsyncWrite` for an enum each of whose variants holds one (a plain or TLS
/// connection, a TCP or Unix stream): every call goes to the variant's stream.
macro_rules! either_io {
    ($ty:ty, $($variant:ident),+) => {
        impl tokio::io::AsyncRead for $ty {
            fn poll_read(
                self: std::pin::Pin<&mut Self>,
                cx: &mut std::task::Context<'_>,
                buf: &mut tokio::io::ReadBuf<'_>,
            ) -> std::task::Poll<std::io::Result<()>> {
                match self.get_mut() {
                    $(Self::$variant(s) => std::pin::Pin::new(s).poll_read(cx, buf),)+
                }
            }
        }

        impl tokio::io::AsyncWrite for $ty {
            fn poll_write(
                self: std::pin::Pin<&mut Self>,
                cx: &mut std::task::Context<'_>,
                buf: &[u8],
            ) -> std::task::Poll<std::io::Result<usize>> {
                match self.get_mut() {
                    $(Self::$variant(s) => std::pin::Pin::new(s).poll_write(cx, buf),)+
                }
            }

            fn poll_write_vectored(
                self: std::pin::Pin<&mut Self>,
                cx: &mut std::task::Context<'_>,
                bufs: &[std::io::IoSlice<'_>],
            ) -> std::task::Poll<std::io::Result<usize>> {
                match self.get_mut() {
                    $(Self::$variant(s) => std::pin::Pin::new(s).poll_write_vectored(cx, bufs),)+
                }
            }

            fn is_write_vectored(&self) -> bool {
                match self {
                    $(Self::$variant(s) => s.is_write_vectored(),)+
                }
            }

            fn poll_flush(
                self: std::pin::Pin<&mut Self>,
                cx: &mut std::task::Context<'_>,
            ) -> std::task::Poll<std::io::Result<()>> {
                match self.get_mut() {
                    $(Self::$variant(s) => std::pin::Pin::new(s).poll_flush(cx),)+
                }
            }

            fn poll_shutdown(
                self: std::pin::Pin<&mut Self>,
                cx: &mut std::task::Context<'_>,
            ) -> std::task::Poll<std::io::Result<()>> {
                match self.get_mut() {
                    $(Self::$variant(s) => std::pin::Pin::new(s).poll_shutdown(cx),)+
                }
            }
        }
    };
}
pub(crate) use either_io;

either_io!(Stream, Tcp, Unix);

impl tonic::transport::server::Connected for Admitted<Stream> {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        match &self.io {
            Stream::Tcp(s) => s.connect_info(),
            // a peer on the same host: no addresses
            Stream::Unix(_) => tonic::transport::server::TcpConnectInfo {
                local_addr: None,
                remote_addr: None,
            },
        }
    }
}
