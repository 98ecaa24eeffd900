//! HTTP/1.1 client side: `POST /v1/complete` with a pre-encoded JSON body on keep-alive
//! connections (hyper's connection-level client, no pooling library in between).
//!
//! HTTP/1.1 carries one request per connection at a time, so the open loop needs as many
//! connections as requests in flight: they are opened on demand, up to `max_connections`,
//! and reused most-recently-idle first. A request that finds every connection busy at the
//! limit waits for one (and that wait is part of its latency, as it would be for a real
//! client).

use std::{
    net::SocketAddr,
    sync::{
        Arc, Mutex,
        atomic::{AtomicU64, Ordering},
    },
    time::Duration,
};

use bytes::Bytes;
use http_body_util::{BodyExt, Full};
use hyper::{
    Request, StatusCode,
    client::conn::http1::{self, SendRequest},
    header::{CONTENT_TYPE, HOST, HeaderValue},
};
use hyper_util::rt::TokioIo;
use tokio::{net::TcpStream, sync::Semaphore};

use crate::{failure::Failure, unary::Unary};

/// The resolved `--url`.
#[derive(Clone, Debug)]
pub struct HttpUrl {
    /// Where to connect.
    pub addr: SocketAddr,
    /// `host:port` for the Host header.
    pub authority: String,
    /// Path (and query) to POST to.
    pub path: String,
}

impl HttpUrl {
    /// Parses `http://host:port/path`, `http://host:port` (path `/v1/complete`) or
    /// `host:port`; only plain `http` (the service speaks plain HTTP/1.1).
    pub fn parse(text: &str) -> Result<HttpUrl, String> {
        let full = if text.contains("://") {
            text.to_string()
        } else {
            format!("http://{text}")
        };
        let uri: hyper::Uri = full
            .parse()
            .map_err(|e| format!("--url {text:?}: not a URL: {e}"))?;
        if uri.scheme_str() != Some("http") {
            return Err(format!(
                "--url {text:?}: only http:// is supported (the service speaks plain HTTP/1.1)"
            ));
        }
        let authority = uri
            .authority()
            .ok_or_else(|| format!("--url {text:?}: no host"))?;
        let port = authority.port_u16().unwrap_or(80);
        let host = authority
            .host()
            .trim_start_matches('[')
            .trim_end_matches(']');
        let addr = crate::cli::resolve(host, port).map_err(|e| format!("--url {text:?}: {e}"))?;
        let path = match uri.path_and_query().map(|p| p.as_str()) {
            None | Some("") | Some("/") => "/v1/complete".to_string(),
            Some(p) => p.to_string(),
        };
        Ok(HttpUrl {
            addr,
            authority: authority.as_str().to_string(),
            path,
        })
    }
}

/// POSTs pre-encoded bodies over a bounded set of keep-alive connections.
pub struct HttpTarget {
    /// The server.
    url: HttpUrl,
    /// Host header value.
    host: HeaderValue,
    /// The pre-encoded bodies.
    bodies: Arc<[Bytes]>,
    /// Idle connections, most recently used last.
    idle: Mutex<Vec<SendRequest<Full<Bytes>>>>,
    /// One permit per connection that may exist.
    slots: Semaphore,
    /// Connections opened so far.
    opened: Arc<AtomicU64>,
    /// Most time a TCP connect may take.
    connect_timeout: Duration,
    /// The answer status that counts as a success (200, or 422 with `--refused`).
    expect: StatusCode,
}

impl HttpTarget {
    /// A target posting `bodies` to `url` over at most `max_connections` connections.
    pub fn new(
        url: HttpUrl,
        bodies: Arc<[Bytes]>,
        max_connections: usize,
        connect_timeout: Duration,
        opened: Arc<AtomicU64>,
        expect: StatusCode,
    ) -> Result<HttpTarget, String> {
        let host = HeaderValue::from_str(&url.authority)
            .map_err(|e| format!("--url: bad host {:?}: {e}", url.authority))?;
        if bodies.is_empty() {
            return Err("no request bodies".into());
        }
        Ok(HttpTarget {
            url,
            host,
            bodies,
            idle: Mutex::new(Vec::new()),
            slots: Semaphore::new(max_connections.clamp(1, Semaphore::MAX_PERMITS)),
            opened,
            connect_timeout,
            expect,
        })
    }

    /// An idle open connection, if there is one.
    fn take_idle(&self) -> Option<SendRequest<Full<Bytes>>> {
        let mut idle = self.idle.lock().unwrap_or_else(|p| p.into_inner());
        while let Some(conn) = idle.pop() {
            if !conn.is_closed() {
                return Some(conn);
            }
        }
        None
    }

    fn put_idle(&self, conn: SendRequest<Full<Bytes>>) {
        if !conn.is_closed() {
            self.idle
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .push(conn);
        }
    }

    /// Opens a connection (TCP_NODELAY) and starts its driver task.
    async fn connect(&self) -> Result<SendRequest<Full<Bytes>>, Failure> {
        let stream = tokio::time::timeout(self.connect_timeout, TcpStream::connect(self.url.addr))
            .await
            .map_err(|_| {
                Failure::connect(format!(
                    "no connection within {} ms",
                    self.connect_timeout.as_millis()
                ))
            })?
            .map_err(|e| Failure::connect(format!("{}: {e}", self.url.addr)))?;
        stream.set_nodelay(true).map_err(Failure::connect)?;
        let (sender, connection) = http1::handshake(TokioIo::new(stream))
            .await
            .map_err(Failure::connect)?;
        tokio::spawn(async move {
            // Ends when the connection closes; its errors surface on the requests.
            let _ = connection.await;
        });
        self.opened.fetch_add(1, Ordering::Relaxed);
        Ok(sender)
    }
}

impl Unary for HttpTarget {
    fn bodies(&self) -> usize {
        self.bodies.len()
    }

    async fn call(&self, _slot: usize, body: usize) -> Result<(), Failure> {
        let _permit = self
            .slots
            .acquire()
            .await
            .map_err(|_| Failure::transport("connection slots closed"))?;
        let mut conn = match self.take_idle() {
            Some(c) => c,
            None => self.connect().await?,
        };
        conn.ready().await.map_err(Failure::transport)?;
        let request = Request::post(self.url.path.as_str())
            .header(HOST, self.host.clone())
            .header(CONTENT_TYPE, HeaderValue::from_static("application/json"))
            .body(Full::new(self.bodies[body % self.bodies.len()].clone()))
            .map_err(Failure::transport)?;
        let response = conn
            .send_request(request)
            .await
            .map_err(Failure::transport)?;
        let status = response.status();
        let mut answer = response.into_body();
        while let Some(frame) = answer.frame().await {
            frame.map_err(Failure::transport)?;
        }
        self.put_idle(conn);
        if status == self.expect {
            Ok(())
        } else {
            Err(Failure::http_status(
                status.as_u16(),
                status.canonical_reason().unwrap_or(""),
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn url_forms() {
        let u = HttpUrl::parse("http://127.0.0.1:8080/v1/complete").unwrap();
        assert_eq!(u.addr, "127.0.0.1:8080".parse().unwrap());
        assert_eq!(
            (u.authority.as_str(), u.path.as_str()),
            ("127.0.0.1:8080", "/v1/complete")
        );
        let u = HttpUrl::parse("127.0.0.1:9").unwrap();
        assert_eq!(u.path, "/v1/complete");
        let u = HttpUrl::parse("http://[::1]:81/").unwrap();
        assert_eq!(u.addr, "[::1]:81".parse().unwrap());
        let u = HttpUrl::parse("http://localhost").unwrap();
        assert_eq!(u.addr.port(), 80);
        assert!(
            HttpUrl::parse("https://x:1")
                .unwrap_err()
                .contains("only http://")
        );
        assert!(HttpUrl::parse("http://").unwrap_err().starts_with("--url"));
    }
}
