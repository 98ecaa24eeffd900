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
