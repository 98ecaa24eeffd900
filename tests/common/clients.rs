//! Clients of the server under test: HTTP (reqwest, never through a proxy, every request
//! bounded in time so that a hang fails instead of blocking) and gRPC (tonic).

use std::{net::SocketAddr, time::Duration};

use reqwest::Client;
use sdr_gain::grpc::pb::pose_completion_client::PoseCompletionClient;
use tonic::transport::Channel;

/// A pooled HTTP client; every request gives up after 30 s.
pub fn http_client() -> Client {
    Client::builder()
        .no_proxy()
        .timeout(Duration::from_secs(30))
        .build()
        .unwrap()
}

/// An HTTP client that opens a new connection for every request (gives up after 10 s).
pub fn fresh_connection_client() -> Client {
    Client::builder()
        .no_proxy()
        .pool_max_idle_per_host(0)
        .timeout(Duration::from_secs(10))
        .build()
        .unwrap()
}

/// A gRPC channel (one HTTP/2 connection) to `addr`.
pub async fn channel(addr: SocketAddr) -> Channel {
    Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .expect("gRPC connect")
}

/// A `PoseCompletion` client on a channel of its own.
pub async fn grpc_client(addr: SocketAddr) -> PoseCompletionClient<Channel> {
    PoseCompletionClient::new(channel(addr).await)
}

/// tonic's connector over the connections a closure makes (TLS, Unix sockets).
#[derive(Clone)]
struct Connect<F>(F);

impl<F, Fut, Io> tower_service::Service<http::Uri> for Connect<F>
where
    F: Fn() -> Fut,
    Fut: std::future::Future<Output = std::io::Result<Io>> + Send + 'static,
    Io: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    type Response = hyper_util::rt::TokioIo<Io>;
    type Error = std::io::Error;
    type Future = std::pin::Pin<
        Box<dyn std::future::Future<Output = Result<Self::Response, Self::Error>> + Send>,
    >;

    fn poll_ready(
        &mut self,
        _: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Result<(), Self::Error>> {
        std::task::Poll::Ready(Ok(()))
    }

    fn call(&mut self, _: http::Uri) -> Self::Future {
        let connecting = (self.0)();
        Box::pin(async move { Ok(hyper_util::rt::TokioIo::new(connecting.await?)) })
    }
}

/// A gRPC channel whose connections `connect` makes.
pub async fn channel_over<F, Fut, Io>(connect: F) -> Result<Channel, tonic::transport::Error>
where
    F: Fn() -> Fut + Clone + Send + Sync + 'static,
    Fut: std::future::Future<Output = std::io::Result<Io>> + Send + 'static,
    Io: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    tonic::transport::Endpoint::from_static("http://localhost")
        .connect_with_connector(Connect(connect))
        .await
}
