//! Limits against misbehaving clients, each with the real server (in-process, port 0) and a
//! raw socket or bare HTTP/2 client doing the misbehaving: oversized and too many HTTP
//! headers, a slow request head (slowloris), idle keep-alive connections, too many
//! connections (per listener and from one address), oversized gRPC metadata, gRPC answers over the size limit, the HTTP/2 stream
//! limit. Each test also checks that a well-behaved client is still served.

mod common;

use std::{
    net::SocketAddr,
    time::{Duration, Instant},
};

use common::{
    TestConfig, grpc_client, http_client, metric_of, pb_copies, pb_pose, pb_request, pose_json,
    scrape, start,
};
use sdr_gain::server::ServerOptions;
use serde_json::json;
use tokio::{
    io::{AsyncReadExt, AsyncWriteExt},
    net::TcpStream,
};
use tonic::{Code, Request};

/// A well-formed `POST /v1/complete` head and body, with `extra` header lines.
fn request(extra: &str) -> Vec<u8> {
    let body = serde_json::to_vec(&json!({ "poses": [pose_json(&[4])] })).unwrap();
    let mut out = format!(
        "POST /v1/complete HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n{extra}content-length: {}\r\n\r\n",
        body.len()
    )
    .into_bytes();
    out.extend_from_slice(&body);
    out
}

/// Reads what the server sends until it closes the connection (or `limit` passes: then
/// `None`).
async fn read_until_closed(tcp: &mut TcpStream, limit: Duration) -> Option<Vec<u8>> {
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let until = Instant::now() + limit;
    loop {
        let left = until.checked_duration_since(Instant::now())?;
        match tokio::time::timeout(left, tcp.read(&mut buf)).await {
            Err(_) => return None,
            Ok(Ok(0)) | Ok(Err(_)) => return Some(got),
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
        }
    }
}

/// Status line of the first answer in `bytes`.
fn status_line(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes)
        .lines()
        .next()
        .unwrap_or("")
        .to_string()
}

/// A well-behaved client gets its completion.
async fn still_served(addr: SocketAddr) {
    let r = http_client()
        .post(format!("http://{addr}/v1/complete"))
        .json(&json!({ "poses": [pose_json(&[4])] }))
        .send()
        .await
        .expect("a good request");
    assert_eq!(r.status(), 200);
}

fn limits(f: impl FnOnce(&mut TestConfig)) -> TestConfig {
    let mut cfg = TestConfig::default();
    f(&mut cfg);
    cfg
}

/// Opens a connection and completes one request on it (so it is admitted and served).
async fn served_connection(addr: SocketAddr) -> TcpStream {
    served(TcpStream::connect(addr).await.unwrap()).await
}

/// Sends a request on `tcp`, which the server must close without an answer (refused at a
/// connection limit).
async fn refused(mut tcp: TcpStream) {
    let _ = tcp.write_all(&request("")).await;
    let got = read_until_closed(&mut tcp, Duration::from_secs(5)).await;
    assert_eq!(
        got.as_deref(),
        Some(&[][..]),
        "refused: {:?}",
        got.as_deref().map(status_line)
    );
}

/// A connection to `addr` from the loopback address `source` (any 127.x.y.z is this host).
async fn connect_from(source: [u8; 4], addr: SocketAddr) -> TcpStream {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.bind(SocketAddr::from((source, 0))).unwrap();
    socket.connect(addr).await.unwrap()
}

/// Completes one request on `tcp`, which must be served.
async fn served(mut tcp: TcpStream) -> TcpStream {
    tcp.write_all(&request("")).await.unwrap();
    let mut buf = [0u8; 16 * 1024];
    let n = tokio::time::timeout(Duration::from_secs(10), tcp.read(&mut buf))
        .await
        .expect("an answer")
        .unwrap();
    assert!(
        status_line(&buf[..n]).contains(" 200 "),
        "{}",
        status_line(&buf[..n])
    );
    tcp
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_or_too_many_headers_get_431() {
    let server = start(TestConfig::default()).await;
    let defaults = ServerOptions::default().http;
    let big = format!("x-big: {}\r\n", "a".repeat(200 * 1024));
    let many: String = (0..defaults.max_headers + 10)
        .map(|i| format!("x-h{i}: {i}\r\n"))
        .collect();
    let just_under = format!(
        "x-big: {}\r\n",
        "a".repeat(defaults.max_header_bytes - 1024)
    );
    for (what, extra, expect) in [
        ("a 200 KB header", big.as_str(), " 431 "),
        ("too many headers", many.as_str(), " 431 "),
        ("a head just under the limit", just_under.as_str(), " 200 "),
    ] {
        let mut tcp = TcpStream::connect(server.http).await.unwrap();
        // the server may answer and close before it has read everything: ignore write errors
        let _ = tcp
            .write_all(&request(&format!("connection: close\r\n{extra}")))
            .await;
        let got = read_until_closed(&mut tcp, Duration::from_secs(5))
            .await
            .unwrap_or_default();
        assert!(
            status_line(&got).contains(expect),
            "{what}: {:?}",
            status_line(&got)
        );
    }
    still_served(server.http).await;
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_request_head_is_disconnected_others_are_served() {
    let timeout = Duration::from_millis(400);
    let server = start(limits(|c| {
        c.http.header_read_timeout = timeout;
        c.http.idle_timeout = Duration::from_secs(30);
    }))
    .await;
    // slowloris: a head sent a few bytes at a time, never finished
    let mut slow = TcpStream::connect(server.http).await.unwrap();
    let started = Instant::now();
    let head = request("");
    let dripper = tokio::spawn(async move {
        for chunk in head[..40].chunks(2) {
            if slow.write_all(chunk).await.is_err() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        read_until_closed(&mut slow, Duration::from_secs(5)).await
    });
    // meanwhile a well-behaved client is served
    still_served(server.http).await;
    let closed = dripper.await.unwrap();
    let after = started.elapsed();
    assert_eq!(closed.as_deref(), Some(&[][..]), "closed without an answer");
    assert!(
        after >= timeout && after < timeout * 2 + Duration::from_millis(500),
        "closed after {after:?} (timeout {timeout:?})"
    );
    // a client that connects and sends nothing is closed after the same time
    let mut silent = TcpStream::connect(server.http).await.unwrap();
    let started = Instant::now();
    assert_eq!(
        read_until_closed(&mut silent, Duration::from_secs(5))
            .await
            .as_deref(),
        Some(&[][..])
    );
    assert!(started.elapsed() >= timeout, "{:?}", started.elapsed());
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_keep_alive_connection_is_closed_after_the_idle_timeout() {
    // the head timeout is shorter than the idle one: an idle connection outlives it
    let (head, idle) = (Duration::from_millis(300), Duration::from_millis(1200));
    let server = start(limits(|c| {
        c.http.header_read_timeout = head;
        c.http.idle_timeout = idle;
    }))
    .await;
    let mut tcp = served_connection(server.http).await;
    let served = Instant::now();
    let closed = read_until_closed(&mut tcp, Duration::from_secs(5)).await;
    let after = served.elapsed();
    assert_eq!(closed.as_deref(), Some(&[][..]));
    assert!(
        after >= idle && after < idle * 2 + Duration::from_millis(500),
        "idle connection closed after {after:?} (idle timeout {idle:?}, head {head:?})"
    );
    // a connection in use is not idle: requests 200 ms apart for longer than the idle timeout
    let mut tcp = served_connection(server.http).await;
    let mut buf = [0u8; 16 * 1024];
    for _ in 0..8 {
        tokio::time::sleep(Duration::from_millis(200)).await;
        tcp.write_all(&request("")).await.expect("still open");
        let n = tcp.read(&mut buf).await.unwrap();
        assert!(status_line(&buf[..n]).contains(" 200 "));
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_past_the_limit_are_closed_at_once() {
    let max = 4;
    let server = start(limits(|c| {
        c.max_connections = max;
        c.metrics_port = true;
    }))
    .await;
    let mut held = Vec::new();
    for _ in 0..max {
        held.push(served_connection(server.http).await);
    }
    // one more: accepted by the kernel, closed by the server without an answer
    refused(TcpStream::connect(server.http).await.unwrap()).await;
    // gRPC has its own budget: `max` channels are served, one more is not
    let mut channels = Vec::new();
    for _ in 0..max {
        let mut c = grpc_client(server.grpc).await;
        c.complete(pb_request(vec![pb_pose(&[4])]))
            .await
            .expect("within the limit");
        channels.push(c);
    }
    let refused = tokio::time::timeout(Duration::from_secs(5), async {
        let mut c = grpc_client(server.grpc).await;
        c.complete(pb_request(vec![pb_pose(&[4])])).await
    })
    .await;
    assert!(
        !matches!(refused, Ok(Ok(_))),
        "a connection past the limit is not served"
    );
    // the scraper is not locked out (the metrics port has a budget of its own)
    let metrics = server.metrics.expect("metrics port");
    let text = scrape(metrics).await;
    assert_eq!(
        metric_of(&text, "sdr_gain_open_connections{transport=\"http\"}"),
        max as f64
    );
    assert_eq!(
        metric_of(
            &text,
            "sdr_gain_connections_refused_total{limit=\"listener\",transport=\"http\"}"
        ),
        1.0
    );
    assert!(
        metric_of(
            &text,
            "sdr_gain_connections_refused_total{limit=\"listener\",transport=\"grpc\"}"
        ) >= 1.0
    );
    // a connection closed gives its place back
    drop(held.pop());
    let until = Instant::now() + Duration::from_secs(5);
    loop {
        let text = scrape(metrics).await;
        if metric_of(&text, "sdr_gain_open_connections{transport=\"http\"}") < max as f64 {
            break;
        }
        assert!(
            Instant::now() < until,
            "the closed connection is counted out"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    still_served(server.http).await;
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_peer_cannot_take_every_connection() {
    let server = start(limits(|c| {
        c.max_connections = 8;
        c.max_connections_per_peer = 2;
        c.metrics_port = true;
    }))
    .await;
    let flooder = [127, 0, 0, 2];
    let held = [
        served(connect_from(flooder, server.http).await).await,
        served(connect_from(flooder, server.http).await).await,
    ];
    // its third: closed without an answer, though the listener has places left
    refused(connect_from(flooder, server.http).await).await;
    // another address is served, on a new connection
    let _other = served(connect_from([127, 0, 0, 3], server.http).await).await;
    let text = scrape(server.metrics.expect("metrics port")).await;
    let refused = |limit: &str| {
        metric_of(
            &text,
            &format!("sdr_gain_connections_refused_total{{limit=\"{limit}\",transport=\"http\"}}"),
        )
    };
    assert_eq!(refused("peer"), 1.0);
    assert_eq!(refused("listener"), 0.0);
    // a connection closed gives its peer's place back
    drop(held);
    let until = Instant::now() + Duration::from_secs(5);
    loop {
        let mut again = connect_from(flooder, server.http).await;
        let _ = again.write_all(&request("")).await;
        let got = read_until_closed(&mut again, Duration::from_millis(500)).await;
        // served: the answer came and the connection stays open (`None`), or an answer then close
        if got
            .as_deref()
            .is_none_or(|b| status_line(b).contains(" 200 "))
        {
            break;
        }
        assert!(Instant::now() < until, "the peer's places are given back");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_metadata_answer_size_and_streams_are_bounded() {
    let server = start(limits(|c| {
        c.grpc.max_response_bytes = 4096;
        c.grpc.max_concurrent_streams = 1;
    }))
    .await;
    // metadata over the header list limit: refused, and the server goes on
    let mut c = grpc_client(server.grpc).await;
    let mut req = Request::new(pb_request(vec![pb_pose(&[4])]));
    let big = "a".repeat(64 * 1024);
    req.metadata_mut().insert("x-big", big.parse().unwrap());
    let r = c.complete(req).await;
    assert!(r.is_err(), "64 KB of metadata is refused");
    let mut c = grpc_client(server.grpc).await;
    c.complete(pb_request(vec![pb_pose(&[4])]))
        .await
        .expect("a good call");
    // an answer over the limit: OUT_OF_RANGE naming the size and the limit
    let e = c
        .complete(pb_copies(64, &[4]))
        .await
        .expect_err("a 64-pose answer is over 4 KB");
    assert_eq!(e.code(), Code::OutOfRange, "{e:?}");
    assert!(e.message().contains("4096"), "{}", e.message());
    // one stream per connection: while a stream is open, a second call on the connection
    // waits; when it ends, the call goes through
    let channel = common::channel(server.grpc).await;
    let mut a =
        sdr_gain::grpc::pb::pose_completion_client::PoseCompletionClient::new(channel.clone());
    let mut b = sdr_gain::grpc::pb::pose_completion_client::PoseCompletionClient::new(channel);
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(sdr_gain::grpc::pb::CompleteStreamRequest {
        frame_id: 1,
        request: Some(pb_request(vec![pb_pose(&[4])])),
    })
    .await
    .unwrap();
    let mut answers = a
        .complete_stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .expect("stream")
        .into_inner();
    answers
        .message()
        .await
        .expect("first answer")
        .expect("an answer");
    let waiting = tokio::time::timeout(
        Duration::from_millis(500),
        b.complete(pb_request(vec![pb_pose(&[4])])),
    )
    .await;
    assert!(
        waiting.is_err(),
        "a second stream waits while the first is open: {waiting:?}"
    );
    drop(tx);
    while answers.message().await.expect("stream end").is_some() {}
    tokio::time::timeout(
        Duration::from_secs(5),
        b.complete(pb_request(vec![pb_pose(&[4])])),
    )
    .await
    .expect("served once the stream ended")
    .expect("ok");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_body_is_disconnected_after_the_request_timeout() {
    let timeout = Duration::from_millis(500);
    let server = start(limits(|c| {
        c.http.request_timeout = timeout;
        c.http.header_read_timeout = Duration::from_secs(5);
    }))
    .await;
    // the head in full, then 10 bytes of a 1,000-byte body, then nothing
    let mut tcp = TcpStream::connect(server.http).await.unwrap();
    tcp.write_all(b"POST /v1/complete HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: 1000\r\n\r\n{\"poses\":[")
        .await
        .unwrap();
    let started = Instant::now();
    let got = read_until_closed(&mut tcp, Duration::from_secs(5)).await;
    let after = started.elapsed();
    assert!(got.is_some(), "closed");
    assert!(
        after >= timeout && after < timeout * 2 + Duration::from_millis(500),
        "closed after {after:?} (request timeout {timeout:?})"
    );
    still_served(server.http).await;
    server.stop().await.unwrap();
}

/// A long answer read slowly while the client has already sent its next request (pipelining)
/// is written whole: the next request's head time starts when the answer is done.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pipelined_request_behind_a_slowly_read_answer_is_not_cut() {
    let server = start(limits(|c| {
        c.http.header_read_timeout = Duration::from_millis(300);
        c.max_poses = 8192;
        c.max_body_bytes = 16 * 1024 * 1024;
    }))
    .await;
    let body = serde_json::to_vec(&json!({ "poses": vec![pose_json(&[4]); 8000] })).unwrap();
    let mut req = format!(
        "POST /v1/complete HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n",
        body.len()
    )
    .into_bytes();
    req.extend_from_slice(&body);
    req.extend_from_slice(b"GET /healthz HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n");
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.set_recv_buffer_size(4096).unwrap();
    let mut tcp = socket.connect(server.http).await.unwrap();
    tcp.write_all(&req).await.unwrap();
    // read nothing for longer than the head timeout, then everything
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let got = read_until_closed(&mut tcp, Duration::from_secs(30))
        .await
        .expect("both answers");
    let text = String::from_utf8_lossy(&got);
    let head_end = text.find("\r\n\r\n").expect("a head");
    let length: usize = text[..head_end]
        .lines()
        .find_map(|l| l.strip_prefix("content-length: "))
        .expect("content-length")
        .trim()
        .parse()
        .unwrap();
    assert!(length > 1_000_000, "a long answer: {length} bytes");
    assert!(
        got.len() >= head_end + 4 + length,
        "the first answer whole: {} of {length} bytes",
        got.len() - head_end - 4
    );
    assert!(
        text[head_end + 4 + length..].starts_with("HTTP/1.1 200"),
        "then the pipelined answer"
    );
    server.stop().await.unwrap();
}
