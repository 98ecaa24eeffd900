//! The HTTP/1.1 accept loop (hyper, configured, where `axum::serve` is not): request heads
//! bounded in size and header count (431 past them), a client that sends its head too slowly
//! is disconnected (slowloris), so is one whose request body or answer does not move within
//! the request timeout, an idle keep-alive connection is closed, open connections
//! are bounded ([`ConnectionLimit`]); on the stop signal, no new connections, and each open
//! one finishes the request it has and closes.
//!
//! hyper's own header-read timer also runs while a keep-alive connection waits for its next
//! request, so it would close idle connections after the (short) slowloris timeout; instead
//! each connection's [`Activity`] says which phase it is in, and its task enforces the
//! timeout of that phase.

use std::{
    pin::Pin,
    sync::{
        Arc,
        atomic::{AtomicBool, AtomicU64, Ordering},
    },
    task::{Context, Poll},
    time::{Duration, Instant},
};

use axum::{Router, extract::Request};
use hyper::{body::Incoming, server::conn::http1};
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::{
    io::{AsyncRead, AsyncWrite, ReadBuf},
    sync::watch,
    task::JoinSet,
};
use tower_service::Service;

use crate::{
    connections::{ConnectionLimit, Listener},
    tls::{Conn, Tls},
};

/// The HTTP/1 limits (the `--max-header-*`, `--header-read-timeout-ms` and
/// `--idle-timeout-ms` options).
#[derive(Clone, Copy, Debug)]
pub struct HttpLimits {
    /// Largest request head (request line and headers) in bytes.
    pub max_header_bytes: usize,
    /// Most headers in a request.
    pub max_headers: usize,
    /// Time from the first byte of a request to the end of its head.
    pub header_read_timeout: Duration,
    /// A keep-alive connection with no request for this long is closed.
    pub idle_timeout: Duration,
    /// Time from the end of a request's head to the end of its answer's writing (a body sent
    /// too slowly, an answer not read): past it, the connection is dropped.
    pub request_timeout: Duration,
}

/// Serves `app` on `listener` until `stop` turns true, then lets open connections finish
/// their requests (the caller bounds that wait). TLS applies to TCP listeners only.
pub async fn serve(
    listener: Listener,
    app: Router,
    limits: HttpLimits,
    connections: ConnectionLimit,
    tls: Option<Tls>,
    mut stop: watch::Receiver<bool>,
) -> std::io::Result<()> {
    let mut builder = http1::Builder::new();
    builder
        .timer(TokioTimer::new())
        .max_headers(limits.max_headers)
        .max_header_size(limits.max_header_bytes)
        // phases are timed by `Activity` (hyper's timer would also close idle connections)
        .header_read_timeout(None);
    // a Unix socket is local: no TLS on it
    let tls = tls.filter(|_| matches!(listener, Listener::Tcp(_)));
    let mut open = JoinSet::new();
    loop {
        let (stream, peer) = tokio::select! {
            // the guard `wait_for` returns is not Send: dropped inside
            _ = async { let _ = stop.wait_for(|s| *s).await; } => break,
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                Err(e) => {
                    // e.g. out of file descriptors: wait a little instead of spinning
                    tracing::warn!(error = %e, "cannot accept an HTTP connection");
                    tokio::time::sleep(Duration::from_millis(10)).await;
                    continue;
                }
            },
        };
        // reap finished connections so the set holds only open ones
        while open.try_join_next().is_some() {}
        let Some(admitted) = connections.admit(stream, peer) else {
            continue;
        };
        let activity = Arc::new(Activity::new());
        let service = {
            let activity = activity.clone();
            let app = app.clone();
            hyper::service::service_fn(move |req: hyper::Request<Incoming>| {
                activity.set(Phase::InFlight);
                let mut app = app.clone();
                let activity = activity.clone();
                async move {
                    let (parts, body) = req.into_parts();
                    // Router is always ready (axum documents it): no poll_ready needed
                    let response = app
                        .call(Request::from_parts(parts, axum::body::Body::new(body)))
                        .await;
                    // the request is done when its answer has been written, not before
                    response.map(|r| {
                        r.map(|body| {
                            axum::body::Body::new(Tracked {
                                body,
                                activity: Some(activity),
                            })
                        })
                    })
                }
            })
        };
        let (builder, tls, stop) = (builder.clone(), tls.clone(), stop.clone());
        open.spawn(async move {
            // the handshake on the connection's own task, within the head's time
            let conn = match tls {
                None => Conn::Plain(admitted),
                Some(tls) => match tls.handshake(admitted, limits.header_read_timeout).await {
                    Some(conn) => conn,
                    None => return,
                },
            };
            let io = Watched {
                io: conn,
                activity: activity.clone(),
            };
            let conn = builder.serve_connection(TokioIo::new(io), service);
            connection(conn, activity, limits, stop).await;
        });
    }
    drop(listener);
    while open.join_next().await.is_some() {}
    Ok(())
}

/// What a connection is doing, for its timeouts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    /// Waiting for the next request (the idle timeout runs).
    Idle = 0,
    /// Receiving a request head (the header read timeout runs); a new connection starts here.
    Head = 1,
    /// A request is being read, answered and its answer written (the request timeout runs:
    /// a body sent too slowly, or an answer not read, cannot hold the connection forever).
    InFlight = 2,
}

/// A connection's phase and when it began, in one atomic (milliseconds since `base` shifted
/// left by two, the phase in the low bits): the reads, the service and the connection task
/// share it.
#[derive(Debug)]
struct Activity {
    /// The time origin.
    base: Instant,
    /// Phase and start, packed.
    state: AtomicU64,
    /// Bytes of a next (pipelined) request arrived while one was in flight.
    early: AtomicBool,
    /// An answer is being written and not yet flushed (a slow reader): the request timeout
    /// applies, counted from the last write that made progress, whatever the phase.
    unflushed: AtomicBool,
    /// When a write last made progress (milliseconds since `base`).
    last_write: AtomicU64,
}

impl Activity {
    fn new() -> Activity {
        Activity {
            base: Instant::now(),
            state: AtomicU64::new(Phase::Head as u64),
            early: AtomicBool::new(false),
            unflushed: AtomicBool::new(false),
            last_write: AtomicU64::new(0),
        }
    }

    fn pack(&self, phase: Phase) -> u64 {
        ((self.base.elapsed().as_millis() as u64) << 2) | phase as u64
    }

    fn set(&self, phase: Phase) {
        self.state.store(self.pack(phase), Ordering::Relaxed);
    }

    /// A request's answer has been written (or dropped): the connection waits for the next
    /// request, or is already receiving it if its bytes came early.
    fn finished(&self) {
        if self.early.swap(false, Ordering::Relaxed) {
            self.set(Phase::Head);
        } else {
            self.set(Phase::Idle);
        }
    }

    /// The first bytes after an idle time begin a request head; bytes during a request are
    /// the next request's, whose head time starts when this one is done.
    fn bytes_read(&self) {
        let now = self.state.load(Ordering::Relaxed);
        if now & 3 == Phase::InFlight as u64 {
            self.early.store(true, Ordering::Relaxed);
        }
        if now & 3 == Phase::Idle as u64 {
            let _ = self.state.compare_exchange(
                now,
                self.pack(Phase::Head),
                Ordering::Relaxed,
                Ordering::Relaxed,
            );
        }
    }

    /// A write was attempted (and made progress, or not).
    fn writing(&self, polled: &Poll<std::io::Result<usize>>) {
        self.unflushed.store(true, Ordering::Relaxed);
        if let Poll::Ready(Ok(n)) = polled
            && *n > 0
        {
            self.last_write
                .store(self.base.elapsed().as_millis() as u64, Ordering::Relaxed);
        }
    }

    /// Everything written is flushed; a pipelined head's time starts now.
    fn flushed(&self) {
        if self.unflushed.swap(false, Ordering::Relaxed)
            && self.state.load(Ordering::Relaxed) & 3 == Phase::Head as u64
        {
            self.set(Phase::Head);
        }
    }

    /// How long ago a write last made progress, while an answer is unflushed.
    fn stalled_write(&self) -> Option<Duration> {
        self.unflushed.load(Ordering::Relaxed).then(|| {
            let at = Duration::from_millis(self.last_write.load(Ordering::Relaxed));
            self.base.elapsed().saturating_sub(at)
        })
    }

    /// The phase and how long it has lasted.
    fn get(&self) -> (Phase, Duration) {
        let v = self.state.load(Ordering::Relaxed);
        let phase = match v & 3 {
            0 => Phase::Idle,
            1 => Phase::Head,
            _ => Phase::InFlight,
        };
        let since = Duration::from_millis(v >> 2);
        (phase, self.base.elapsed().saturating_sub(since))
    }
}

/// An answer's body, telling its connection's [`Activity`] when it has been written (or
/// dropped: the connection closed).
struct Tracked {
    /// The answer.
    body: axum::body::Body,
    /// Told once.
    activity: Option<Arc<Activity>>,
}

impl http_body::Body for Tracked {
    type Data = axum::body::Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        let polled = Pin::new(&mut self.body).poll_frame(cx);
        if let Poll::Ready(None) = polled
            && let Some(a) = self.activity.take()
        {
            a.finished();
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.body.size_hint()
    }
}

impl Drop for Tracked {
    fn drop(&mut self) {
        if let Some(a) = self.activity.take() {
            a.finished();
        }
    }
}

/// A connection's socket, telling its [`Activity`] when bytes arrive.
struct Watched<T> {
    /// The socket.
    io: T,
    /// The connection's phase.
    activity: Arc<Activity>,
}

impl<T: AsyncRead + Unpin> AsyncRead for Watched<T> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let polled = Pin::new(&mut self.io).poll_read(cx, buf);
        if buf.filled().len() > before {
            self.activity.bytes_read();
        }
        polled
    }
}

impl<T: AsyncWrite + Unpin> AsyncWrite for Watched<T> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        let polled = Pin::new(&mut self.io).poll_write(cx, buf);
        self.activity.writing(&polled);
        polled
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        let polled = Pin::new(&mut self.io).poll_write_vectored(cx, bufs);
        self.activity.writing(&polled);
        polled
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        let polled = Pin::new(&mut self.io).poll_flush(cx);
        if let Poll::Ready(Ok(())) = polled {
            self.activity.flushed();
        }
        polled
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.io).poll_shutdown(cx)
    }
}

/// Drives one connection until it closes. A request head that takes longer than the header
/// read timeout drops the connection; an idle time past the idle timeout, or `stop`, closes it
/// gracefully (after the request in progress, if any).
async fn connection<I, S>(
    conn: http1::Connection<I, S>,
    activity: Arc<Activity>,
    limits: HttpLimits,
    mut stop: watch::Receiver<bool>,
) where
    I: hyper::rt::Read + hyper::rt::Write + Unpin + Send + 'static,
    S: hyper::service::HttpService<Incoming> + Send,
    S::Future: Send,
    S::ResBody: Send + 'static,
    <S::ResBody as hyper::body::Body>::Error: Into<Box<dyn std::error::Error + Send + Sync>>,
{
    // checked four times per shortest timeout: closes within 125 % of it
    let tick = (limits
        .header_read_timeout
        .min(limits.idle_timeout)
        .min(limits.request_timeout)
        / 4)
    .max(Duration::from_millis(10));
    let mut conn = std::pin::pin!(conn);
    let mut closing = false;
    loop {
        tokio::select! {
            result = conn.as_mut() => {
                if let Err(e) = result {
                    tracing::debug!(error = %e, "HTTP connection ended with an error");
                }
                return;
            }
            _ = async { let _ = stop.wait_for(|s| *s).await; }, if !closing => {
                closing = true;
                conn.as_mut().graceful_shutdown();
            }
            // also while closing: a graceful close waits for the request in flight, which
            // must not wait forever
            _ = tokio::time::sleep(tick) => match (activity.stalled_write(), activity.get()) {
                // an answer still being written: only the reader's progress counts
                (Some(stalled), _) if stalled >= limits.request_timeout => {
                    tracing::debug!("answer not read within the request timeout; disconnecting");
                    return;
                }
                (Some(_), _) => {}
                (None, (Phase::Head, t)) if t >= limits.header_read_timeout => {
                    tracing::debug!("request head not received within the header read timeout; disconnecting");
                    return;
                }
                (None, (Phase::InFlight, t)) if t >= limits.request_timeout => {
                    tracing::debug!("request not read and answered within the request timeout; disconnecting");
                    return;
                }
                (None, (Phase::Idle, t)) if t >= limits.idle_timeout && !closing => {
                    closing = true;
                    conn.as_mut().graceful_shutdown();
                }
                _ => {}
            },
        }
    }
}
