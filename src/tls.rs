//! TLS for the HTTP and gRPC listeners (rustls with ring), optionally mutual: with a client
//! CA, a client must present a certificate it signed and that is valid now (no certificate,
//! another CA's, an expired one: the handshake fails). The certificate, key and CA files are
//! watched (modification time and size, every `reload_interval`) and reloaded when they
//! change: new connections get the new files, open ones keep theirs; files that do not load
//! are logged and the previous ones stay in use.
//!
//! Both listeners serve [`Conn`]: a plain or a TLS connection holding its
//! [`connections::Admitted`] permit. The handshake runs on the connection's own task, bounded
//! by the header read timeout, so a client that stalls it delays nobody else.

use std::{
    io,
    path::{Path, PathBuf},
    sync::{Arc, RwLock},
    time::{Duration, SystemTime},
};

use rustls::{
    RootCertStore, ServerConfig,
    pki_types::{CertificateDer, PrivateKeyDer, pem::PemObject},
    server::WebPkiClientVerifier,
};
use tokio::sync::mpsc;
use tokio_rustls::{TlsAcceptor, server::TlsStream};
use tokio_stream::wrappers::ReceiverStream;

use crate::{
    connections::{Admitted, ConnectionLimit, Listener, Stream},
    error::StartupError,
};

/// Where the TLS material is (the `--tls-*` options).
#[derive(Clone, Debug)]
pub struct TlsFiles {
    /// The server's certificate chain (PEM), leaf first.
    pub cert: PathBuf,
    /// Its private key (PEM: PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
    /// CA certificates (PEM) that client certificates must chain to; `None`: no client
    /// certificates asked for.
    pub client_ca: Option<PathBuf>,
    /// How often the files are checked for changes.
    pub reload_interval: Duration,
}

/// The current TLS configuration of one listener (cheap to clone; reloaded in place).
#[derive(Clone)]
pub struct Tls {
    /// The configuration new connections get.
    current: Arc<RwLock<Arc<ServerConfig>>>,
}

impl Tls {
    /// Loads `files` for a listener speaking `alpn` (`h2` for gRPC, `http/1.1` for HTTP) and
    /// starts watching them (inside the runtime). Files that do not load stop the start.
    pub fn start(files: &TlsFiles, alpn: &'static [u8]) -> Result<Tls, StartupError> {
        let config = load(files, alpn).map_err(StartupError::Config)?;
        let tls = Tls {
            current: Arc::new(RwLock::new(Arc::new(config))),
        };
        tokio::spawn(watch(files.clone(), alpn, Arc::downgrade(&tls.current)));
        Ok(tls)
    }

    /// An acceptor with the current configuration.
    fn acceptor(&self) -> TlsAcceptor {
        let config = match self.current.read() {
            Ok(c) => c.clone(),
            Err(poisoned) => poisoned.into_inner().clone(),
        };
        TlsAcceptor::from(config)
    }

    /// Runs the handshake on `io` within `timeout`; `None` (logged) if it fails or stalls.
    pub async fn handshake(&self, io: Admitted<Stream>, timeout: Duration) -> Option<Conn> {
        match tokio::time::timeout(timeout, self.acceptor().accept(io)).await {
            Ok(Ok(tls)) => Some(Conn::Tls(Box::new(tls))),
            Ok(Err(e)) => {
                tracing::debug!(error = %e, "TLS handshake failed");
                None
            }
            Err(_) => {
                tracing::debug!("TLS handshake not finished within the header read timeout");
                None
            }
        }
    }
}

/// Reads the files into a server configuration.
fn load(files: &TlsFiles, alpn: &'static [u8]) -> Result<ServerConfig, String> {
    let read_certs = |path: &Path, what: &str| -> Result<Vec<CertificateDer<'static>>, String> {
        let certs = CertificateDer::pem_file_iter(path)
            .and_then(|it| it.collect::<Result<Vec<_>, _>>())
            .map_err(|e| format!("{what} {}: {e}", path.display()))?;
        if certs.is_empty() {
            return Err(format!(
                "{what} {}: no PEM certificate in it",
                path.display()
            ));
        }
        Ok(certs)
    };
    let certs = read_certs(&files.cert, "TLS certificate")?;
    let key = PrivateKeyDer::from_pem_file(&files.key)
        .map_err(|e| format!("TLS key {}: {e}", files.key.display()))?;
    // ring, not aws-lc-rs: it builds with the C compiler alone (no cmake) here and in the
    // image; rustls deprecates it for lacking post-quantum key exchange
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let builder = ServerConfig::builder_with_provider(provider.clone())
        .with_safe_default_protocol_versions()
        .map_err(|e| format!("TLS: {e}"))?;
    let builder = match &files.client_ca {
        None => builder.with_no_client_auth(),
        Some(ca) => {
            let mut roots = RootCertStore::empty();
            for cert in read_certs(ca, "TLS client CA")? {
                roots
                    .add(cert)
                    .map_err(|e| format!("TLS client CA {}: {e}", ca.display()))?;
            }
            let verifier = WebPkiClientVerifier::builder_with_provider(Arc::new(roots), provider)
                .build()
                .map_err(|e| format!("TLS client CA {}: {e}", ca.display()))?;
            builder.with_client_cert_verifier(verifier)
        }
    };
    let mut config = builder.with_single_cert(certs, key).map_err(|e| {
        format!(
            "TLS certificate {} and key {}: {e}",
            files.cert.display(),
            files.key.display()
        )
    })?;
    config.alpn_protocols = vec![alpn.to_vec()];
    Ok(config)
}

/// Modification time and size of each file, to notice a change.
fn stamp(files: &TlsFiles) -> Vec<Option<(SystemTime, u64)>> {
    [
        Some(&files.cert),
        Some(&files.key),
        files.client_ca.as_ref(),
    ]
    .into_iter()
    .flatten()
    .map(|p| {
        let m = std::fs::metadata(p).ok()?;
        Some((m.modified().ok()?, m.len()))
    })
    .collect()
}

/// Reloads the configuration when the files change, until the listener is gone.
async fn watch(
    files: TlsFiles,
    alpn: &'static [u8],
    current: std::sync::Weak<RwLock<Arc<ServerConfig>>>,
) {
    let mut seen = stamp(&files);
    loop {
        tokio::time::sleep(files.reload_interval).await;
        let Some(current) = current.upgrade() else {
            return;
        };
        let now = stamp(&files);
        if now == seen {
            continue;
        }
        seen = now;
        match load(&files, alpn) {
            Ok(config) => {
                match current.write() {
                    Ok(mut c) => *c = Arc::new(config),
                    Err(poisoned) => *poisoned.into_inner() = Arc::new(config),
                }
                tracing::info!(cert = %files.cert.display(), "TLS files reloaded");
            }
            Err(e) => {
                tracing::warn!(error = %e, "TLS files changed but do not load; keeping the previous ones");
            }
        }
    }
}

/// A served connection: plain, or TLS over it.
pub enum Conn {
    /// No TLS.
    Plain(Admitted<Stream>),
    /// TLS (boxed: the session state is large).
    Tls(Box<TlsStream<Admitted<Stream>>>),
}

crate::connections::either_io!(Conn, Plain, Tls);

impl tonic::transport::server::Connected for Conn {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        match self {
            Conn::Plain(c) => c.connect_info(),
            Conn::Tls(c) => c.get_ref().0.connect_info(),
        }
    }
}

/// The gRPC listeners' connections: accepted, within `limit`, and with `tls` (TCP only: a
/// Unix socket is local) after a handshake on a task of its own (bounded by
/// `handshake_timeout`), for tonic's `serve_with_incoming_shutdown`. Each listener stops
/// accepting when tonic drops the stream.
pub fn grpc_incoming(
    listeners: Vec<Listener>,
    limit: ConnectionLimit,
    tls: Option<Tls>,
    handshake_timeout: Duration,
) -> impl tokio_stream::Stream<Item = io::Result<Conn>> {
    let (tx, rx) = mpsc::channel::<io::Result<Conn>>(64);
    for listener in listeners {
        let tls = tls.clone().filter(|_| matches!(listener, Listener::Tcp(_)));
        let (tx, limit) = (tx.clone(), limit.clone());
        tokio::spawn(async move {
            loop {
                let (stream, peer) = tokio::select! {
                    _ = tx.closed() => return,
                    accepted = listener.accept() => match accepted {
                        Ok(accepted) => accepted,
                        Err(e) => {
                            // e.g. out of file descriptors: wait a little instead of spinning
                            tracing::warn!(error = %e, "cannot accept a gRPC connection");
                            tokio::time::sleep(Duration::from_millis(10)).await;
                            continue;
                        }
                    },
                };
                let Some(admitted) = limit.admit(stream, peer) else {
                    continue;
                };
                match &tls {
                    None => {
                        if tx.send(Ok(Conn::Plain(admitted))).await.is_err() {
                            return;
                        }
                    }
                    Some(tls) => {
                        let (tls, tx) = (tls.clone(), tx.clone());
                        tokio::spawn(async move {
                            if let Some(conn) = tls.handshake(admitted, handshake_timeout).await {
                                let _ = tx.send(Ok(conn)).await;
                            }
                        });
                    }
                }
            }
        });
    }
    ReceiverStream::new(rx)
}
