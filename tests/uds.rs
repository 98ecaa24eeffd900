//! Unix domain sockets (for a perception stack on the same host) against the real server:
//! HTTP over the socket with a raw HTTP/1.1 exchange, gRPC through tonic over the socket; a
//! stale socket file is replaced, a path holding something else stops the start, and the
//! socket files are removed when the server stops.

mod common;

use std::time::Duration;

use common::{TestConfig, pb_pose, pb_request, pose_json, start};
use sdr_gain::{grpc::pb::pose_completion_client::PoseCompletionClient, server::Listeners};
use serde_json::json;
use tokio::{
    io::{AsyncReadExt, AsyncWriteExt},
    net::UnixStream,
};

/// TCP listeners on loopback port 0, to add Unix sockets to.
async fn loopback() -> Listeners {
    let any = "127.0.0.1:0".parse().unwrap();
    Listeners::bind(any, any, None).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_and_grpc_over_unix_sockets() {
    let dir = std::env::temp_dir().join(format!("sdr-gain-uds-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (http, grpc) = (dir.join("http.sock"), dir.join("grpc.sock"));
    // a stale socket where the HTTP one goes: replaced
    drop(std::os::unix::net::UnixListener::bind(&http).unwrap());
    assert!(http.exists());
    let server = start(TestConfig {
        http_uds: Some(http.clone()),
        grpc_uds: Some(grpc.clone()),
        ..TestConfig::default()
    })
    .await;

    let body = serde_json::to_vec(&json!({ "poses": [pose_json(&[4])] })).unwrap();
    let mut req = format!(
        "POST /v1/complete HTTP/1.1\r\nhost: localhost\r\ncontent-type: application/json\r\nconnection: close\r\ncontent-length: {}\r\n\r\n",
        body.len()
    )
    .into_bytes();
    req.extend_from_slice(&body);
    let mut s = UnixStream::connect(&http).await.unwrap();
    s.write_all(&req).await.unwrap();
    let mut answer = Vec::new();
    tokio::time::timeout(Duration::from_secs(10), s.read_to_end(&mut answer))
        .await
        .unwrap()
        .unwrap();
    let text = String::from_utf8_lossy(&answer);
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    assert!(text.contains("\"imputed\""), "{text}");

    let path = grpc.clone();
    let channel = common::channel_over(move || UnixStream::connect(path.clone()))
        .await
        .unwrap();
    // a second server cannot take over a socket someone listens on
    let l = loopback().await;
    let e = l.with_unix(None, Some(&grpc)).unwrap_err();
    assert!(e.to_string().contains("another process listens"), "{e}");
    assert!(grpc.exists(), "the live socket is left alone");
    let resp = PoseCompletionClient::new(channel)
        .complete(pb_request(vec![pb_pose(&[4])]))
        .await
        .expect("gRPC over the Unix socket")
        .into_inner();
    assert!(resp.poses[0].imputed[4]);

    server.stop().await.unwrap();
    // the socket files go with the server (the listeners are dropped as its tasks end)
    for _ in 0..100 {
        if !http.exists() && !grpc.exists() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(!http.exists() && !grpc.exists(), "socket files removed");

    // a path that holds a regular file is not taken over
    let file = dir.join("not-a-socket");
    std::fs::write(&file, "data").unwrap();
    let l = loopback().await;
    let e = l.with_unix(Some(&file), None).unwrap_err();
    assert!(
        e.to_string().contains("not-a-socket") && e.to_string().contains("not a socket"),
        "{e}"
    );
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "data");
    std::fs::remove_dir_all(&dir).unwrap();
}
