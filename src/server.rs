//! Serving: binds the listeners and runs HTTP and gRPC until a shutdown future resolves, then
//! drains (readiness false, new work refused, admitted work answered) within a timeout.
//! Tests pass listeners bound to port 0 and their own shutdown future (mini-redis style).

use std::{
    future::Future,
    net::SocketAddr,
    path::Path,
    time::{Duration, Instant},
};

use tokio::{net::TcpListener, sync::watch, task::JoinHandle};
use tonic_health::ServingStatus;

pub use crate::http::serve::HttpLimits;
use crate::{
    auth::Auth,
    connections::{ConnectionLimit, Listener},
    core::Core,
    error::StartupError,
    grpc::{self, SERVICE_NAME},
    http,
    model::ModelOptions,
    reload::Reloader,
    tls::{self, Tls, TlsFiles},
};

/// The sockets the server listens on.
#[derive(Debug)]
pub struct Listeners {
    /// HTTP API (also /metrics).
    pub http: TcpListener,
    /// gRPC.
    pub grpc: TcpListener,
    /// Optional separate /metrics listener.
    pub metrics: Option<TcpListener>,
    /// Optional Unix domain socket for the HTTP API (clients on the same host).
    pub http_uds: Option<Listener>,
    /// Optional Unix domain socket for gRPC.
    pub grpc_uds: Option<Listener>,
}

impl Listeners {
    /// Binds the three addresses (metrics optional).
    pub async fn bind(
        http: SocketAddr,
        grpc: SocketAddr,
        metrics: Option<SocketAddr>,
    ) -> Result<Listeners, StartupError> {
        let bind = |addr: SocketAddr, what: &'static str| async move {
            TcpListener::bind(addr)
                .await
                .map_err(|source| StartupError::Io {
                    context: format!("cannot listen for {what} on {addr}"),
                    source,
                })
        };
        Ok(Listeners {
            http: bind(http, "HTTP").await?,
            grpc: bind(grpc, "gRPC").await?,
            metrics: match metrics {
                Some(a) => Some(bind(a, "metrics").await?),
                None => None,
            },
            http_uds: None,
            grpc_uds: None,
        })
    }

    /// Adds Unix domain sockets for HTTP and/or gRPC (a stale socket file is replaced).
    pub fn with_unix(
        mut self,
        http: Option<&Path>,
        grpc: Option<&Path>,
    ) -> Result<Listeners, StartupError> {
        let bind = |path: &Path, what: &str| {
            Listener::bind_unix(path).map_err(|source| StartupError::Io {
                context: format!(
                    "cannot listen for {what} on the Unix socket {}",
                    path.display()
                ),
                source,
            })
        };
        if let Some(p) = http {
            self.http_uds = Some(bind(p, "HTTP")?);
        }
        if let Some(p) = grpc {
            self.grpc_uds = Some(bind(p, "gRPC")?);
        }
        Ok(self)
    }
}

/// Server settings that are not the core's.
#[derive(Clone, Debug)]
pub struct ServerOptions {
    /// Largest request body / gRPC message in bytes.
    pub max_body_bytes: usize,
    /// Time allowed to finish admitted work after the shutdown signal.
    pub drain_timeout: Duration,
    /// Open connections per listener (HTTP, gRPC); more are closed as soon as accepted.
    pub max_connections: usize,
    /// Open connections per listener from one IP address; more are closed as soon as accepted.
    pub max_connections_per_peer: usize,
    /// HTTP/1 head size, header count and timeouts.
    pub http: HttpLimits,
    /// HTTP/2 limits of the gRPC listener.
    pub grpc: GrpcLimits,
    /// Who may call which route (off by default).
    pub auth: Auth,
    /// TLS (and mTLS) for the HTTP and gRPC listeners; `None`: plain.
    pub tls: Option<TlsFiles>,
    /// How to load a model on SIGHUP / `POST /v1/admin/reload`; `None`: no reloads.
    pub reload: Option<ModelOptions>,
}

/// HTTP/2 limits of the gRPC listener.
#[derive(Clone, Copy, Debug)]
pub struct GrpcLimits {
    /// Largest header list (metadata) of a call, in bytes.
    pub max_header_bytes: u32,
    /// Concurrent calls (HTTP/2 streams) per connection.
    pub max_concurrent_streams: u32,
    /// Interval of the HTTP/2 keep-alive pings that find dead peers.
    pub keepalive_interval: Duration,
    /// A peer that does not answer a ping within this is disconnected.
    pub keepalive_timeout: Duration,
    /// Largest answer message in bytes (the call fails with OUT_OF_RANGE past it).
    pub max_response_bytes: usize,
}

impl Default for ServerOptions {
    fn default() -> Self {
        ServerOptions {
            max_body_bytes: 4 * 1024 * 1024,
            drain_timeout: Duration::from_secs(10),
            max_connections: 1024,
            max_connections_per_peer: 256,
            http: HttpLimits {
                max_header_bytes: 16 * 1024,
                max_headers: 64,
                header_read_timeout: Duration::from_secs(5),
                idle_timeout: Duration::from_secs(60),
                request_timeout: Duration::from_secs(30),
            },
            grpc: GrpcLimits {
                max_header_bytes: 16 * 1024,
                max_concurrent_streams: 256,
                keepalive_interval: Duration::from_secs(30),
                keepalive_timeout: Duration::from_secs(10),
                max_response_bytes: 64 * 1024 * 1024,
            },
            auth: Auth::off(),
            tls: None,
            reload: None,
        }
    }
}

/// Waits until the watch turns true (or its sender is gone).
async fn until_true(mut rx: watch::Receiver<bool>) {
    let _ = rx.wait_for(|v| *v).await;
}

/// Serves HTTP and gRPC on `listeners` until `shutdown` resolves, then drains: readiness
/// goes false (HTTP /readyz 503, gRPC health NOT_SERVING), new requests are refused with
/// 503 / UNAVAILABLE, admitted ones are answered, and the servers stop, all within
/// `options.drain_timeout`.
pub async fn run(
    core: Core,
    listeners: Listeners,
    options: ServerOptions,
    shutdown: impl Future<Output = ()>,
) -> Result<(), StartupError> {
    let (stop_tx, stop_rx) = watch::channel(false);
    let http_addr = listeners.http.local_addr().ok();
    let grpc_addr = listeners.grpc.local_addr().ok();

    let reloader = options
        .reload
        .clone()
        .map(|o| Reloader::new(core.clone(), o));
    if let Some(r) = &reloader {
        r.reload_on_sighup();
    }
    let app = http::router(
        core.clone(),
        options.max_body_bytes,
        options.auth.clone(),
        reloader,
    );
    let http_tls = options
        .tls
        .as_ref()
        .map(|files| Tls::start(files, b"http/1.1"))
        .transpose()?;
    let http_connections = ConnectionLimit::new(
        options.max_connections,
        options.max_connections_per_peer,
        "http",
        core.metrics(),
    );
    // the Unix socket shares the HTTP listener's connection budget
    let http_uds_task = listeners.http_uds.map(|l| {
        tokio::spawn(http::serve::serve(
            l,
            app.clone(),
            options.http,
            http_connections.clone(),
            None,
            stop_rx.clone(),
        ))
    });
    let http_task: JoinHandle<std::io::Result<()>> = tokio::spawn(http::serve::serve(
        Listener::Tcp(listeners.http),
        app,
        options.http,
        http_connections,
        http_tls,
        stop_rx.clone(),
    ));

    // the metrics port has a budget of its own: a flood of API connections cannot lock out
    // the scraper
    let metrics_task = listeners.metrics.map(|l| {
        let app = http::metrics_router(core.clone(), options.auth.clone());
        tokio::spawn(http::serve::serve(
            Listener::Tcp(l),
            app,
            options.http,
            ConnectionLimit::new(
                options.max_connections,
                options.max_connections_per_peer,
                "metrics",
                core.metrics(),
            ),
            // plain: a scraper on the node's own network, like the health probes
            None,
            stop_rx.clone(),
        ))
    });

    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_service_status(SERVICE_NAME, ServingStatus::Serving)
        .await;
    health
        .set_service_status(grpc::oip::SERVICE_NAME, ServingStatus::Serving)
        .await;
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(grpc::pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(grpc::oip::pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()
        .map_err(|e| StartupError::Config(format!("gRPC reflection: {e}")))?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(grpc::pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(grpc::oip::pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()
        .map_err(|e| StartupError::Config(format!("gRPC reflection: {e}")))?;
    let grpc_tls = options
        .tls
        .as_ref()
        .map(|files| Tls::start(files, b"h2"))
        .transpose()?;
    let incoming = tls::grpc_incoming(
        std::iter::once(Listener::Tcp(listeners.grpc))
            .chain(listeners.grpc_uds)
            .collect(),
        ConnectionLimit::new(
            options.max_connections,
            options.max_connections_per_peer,
            "grpc",
            core.metrics(),
        ),
        grpc_tls,
        options.http.header_read_timeout,
    );
    let limits = options.grpc;
    let grpc_service = grpc::Service::new(core.clone())
        .into_server(options.max_body_bytes, limits.max_response_bytes);
    let oip_service = grpc::oip::OipService::new(core.clone());
    let edge = oip_service.edge_routes().fold(
        grpc::edge::EdgeLayer::new(
            core.metrics().route("grpc", "Complete"),
            core.metrics().route("grpc", "CompleteStream"),
            options.auth.clone(),
        ),
        |edge, (path, metrics)| edge.with_unary(path, metrics),
    );
    let oip_service = oip_service.into_server(options.max_body_bytes, limits.max_response_bytes);
    let grpc_task = tokio::spawn(
        tonic::transport::Server::builder()
            .http2_max_header_list_size(limits.max_header_bytes)
            .max_concurrent_streams(limits.max_concurrent_streams)
            .http2_keepalive_interval(Some(limits.keepalive_interval))
            .http2_keepalive_timeout(Some(limits.keepalive_timeout))
            .layer(edge)
            .add_service(health_service)
            .add_service(reflection_v1)
            .add_service(reflection_v1alpha)
            .add_service(grpc_service)
            .add_service(oip_service)
            .serve_with_incoming_shutdown(incoming, until_true(stop_rx.clone())),
    );

    tracing::info!(
        http = ?http_addr,
        grpc = ?grpc_addr,
        model = %core.info().id,
        provider = core.info().provider,
        "serving"
    );

    // Serve until the shutdown signal (a server that dies early is an error).
    let mut http_task = http_task;
    let mut grpc_task = grpc_task;
    tokio::select! {
        _ = shutdown => {}
        r = &mut http_task => {
            return Err(StartupError::Io {
                context: "HTTP server stopped".into(),
                source: flatten(r),
            });
        }
        r = &mut grpc_task => {
            let reason = match r {
                Ok(Ok(())) => "stopped".to_string(),
                Ok(Err(e)) => e.to_string(),
                Err(e) => e.to_string(),
            };
            return Err(StartupError::Io {
                context: "gRPC server stopped".into(),
                source: std::io::Error::other(reason),
            });
        }
    }

    let started = Instant::now();
    tracing::info!(
        drain_timeout_ms = options.drain_timeout.as_millis() as u64,
        "shutdown signal received"
    );
    core.begin_drain();
    health
        .set_service_status("", ServingStatus::NotServing)
        .await;
    for service in [SERVICE_NAME, grpc::oip::SERVICE_NAME] {
        health
            .set_service_status(service, ServingStatus::NotServing)
            .await;
    }
    let idle = core.wait_idle(options.drain_timeout).await;
    // Stop accepting; let connections finish what they have.
    let _ = stop_tx.send(true);
    let left = options.drain_timeout.saturating_sub(started.elapsed());
    // the servers themselves, to stop them (aborting the waiting tasks below would only
    // detach them); an HTTP server's connections go with it
    let servers: Vec<tokio::task::AbortHandle> = [
        Some(&http_task),
        metrics_task.as_ref(),
        http_uds_task.as_ref(),
    ]
    .into_iter()
    .flatten()
    .map(JoinHandle::abort_handle)
    .chain([grpc_task.abort_handle()])
    .collect();
    let mut tasks: Vec<JoinHandle<()>> = vec![
        tokio::spawn(async move {
            let _ = http_task.await;
        }),
        tokio::spawn(async move {
            let _ = grpc_task.await;
        }),
    ];
    for t in [metrics_task, http_uds_task].into_iter().flatten() {
        tasks.push(tokio::spawn(async move {
            let _ = t.await;
        }));
    }
    let all = async {
        for t in &mut tasks {
            let _ = t.await;
        }
    };
    let finished = tokio::time::timeout(left.max(Duration::from_millis(50)), all)
        .await
        .is_ok();
    if !(idle && finished) {
        tracing::warn!(
            in_flight = core.in_flight(),
            "drain timeout reached; closing remaining connections"
        );
        for s in &servers {
            s.abort();
        }
    }
    tracing::info!(
        drained_in_ms = started.elapsed().as_millis() as u64,
        "stopped"
    );
    Ok(())
}

fn flatten(r: Result<std::io::Result<()>, tokio::task::JoinError>) -> std::io::Error {
    match r {
        Ok(Ok(())) => std::io::Error::other("stopped unexpectedly"),
        Ok(Err(e)) => e,
        Err(e) => std::io::Error::other(e.to_string()),
    }
}

/// Resolves on SIGTERM or SIGINT (Ctrl-C). The handlers are installed when this is called,
/// not when the future is first polled: called before [`run`] (inside the runtime), a signal
/// that comes as soon as the listeners answer starts the drain instead of killing the
/// process.
pub fn shutdown_signal() -> impl Future<Output = ()> + Send + 'static {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{Signal, SignalKind, signal};
        let term = signal(SignalKind::terminate());
        let interrupt = signal(SignalKind::interrupt());
        let next = |installed: std::io::Result<Signal>| async move {
            match installed {
                Ok(mut s) => {
                    s.recv().await;
                }
                Err(_) => std::future::pending::<()>().await,
            }
        };
        async move {
            tokio::select! {
                _ = next(term) => {}
                _ = next(interrupt) => {}
            }
        }
    }
    #[cfg(not(unix))]
    async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    }
}
