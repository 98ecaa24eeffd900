//! A bare HTTP/2 gRPC client (h2): sends exactly the bytes a test gives it (malformed
//! messages, broken frames) and does not time calls itself, so what comes back, and when, is
//! the server's own answer.

use std::{
    net::SocketAddr,
    time::{Duration, Instant},
};

/// What a bare gRPC call came back with.
#[derive(Debug)]
pub struct RawAnswer {
    /// `grpc-status` (0 OK, 3 INVALID_ARGUMENT, 4 DEADLINE_EXCEEDED, ...).
    pub status: i32,
    /// `grpc-message`, percent-decoded.
    pub message: String,
    /// The response headers (`x-request-id`, and the status of a trailers-only answer).
    pub headers: http::HeaderMap,
    /// The response body: the answer's gRPC message frames.
    pub body: Vec<u8>,
    /// From sending the request to the end of the answer.
    pub elapsed: Duration,
}

/// One gRPC message frame: not compressed, the length, the message.
pub fn frame(message: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(5 + message.len());
    out.push(0);
    out.extend_from_slice(&u32::try_from(message.len()).unwrap().to_be_bytes());
    out.extend_from_slice(message);
    out
}

/// Calls `method` (e.g. `sdrgain.v1.PoseCompletion/Complete`) on a connection of its own with
/// the extra `metadata`, sending `body` as the whole request body (framed or not: the test
/// decides), and reads the whole answer.
pub async fn call(
    addr: SocketAddr,
    method: &str,
    metadata: &[(&str, &str)],
    body: Vec<u8>,
) -> RawAnswer {
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (client, connection) = h2::client::handshake(tcp).await.expect("h2 handshake");
    let connection = tokio::spawn(connection);
    let mut client = client.ready().await.expect("h2 ready");
    let mut request = http::Request::post(format!("http://{addr}/{method}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers");
    for (k, v) in metadata {
        request = request.header(*k, *v);
    }
    let started = Instant::now();
    let (response, mut send) = client
        .send_request(request.body(()).unwrap(), false)
        .expect("send request");
    send.send_data(body.into(), true).expect("send body");
    let response = response.await.expect("response headers");
    let value = |h: &http::HeaderMap, name: &str| {
        h.get(name)
            .map(|v| v.to_str().unwrap_or_default().to_string())
    };
    let headers = response.headers().clone();
    // A trailers-only answer carries grpc-status in its headers.
    let (status, message, body) = match value(&headers, "grpc-status") {
        Some(s) => (
            s,
            value(&headers, "grpc-message").unwrap_or_default(),
            Vec::new(),
        ),
        None => {
            let mut body = response.into_body();
            let mut buf = Vec::new();
            while let Some(chunk) = body.data().await {
                let chunk = chunk.expect("response body");
                let _ = body.flow_control().release_capacity(chunk.len());
                buf.extend_from_slice(&chunk);
            }
            let trailers = body.trailers().await.expect("trailers").unwrap_or_default();
            (
                value(&trailers, "grpc-status").expect("grpc-status trailer"),
                value(&trailers, "grpc-message").unwrap_or_default(),
                buf,
            )
        }
    };
    let elapsed = started.elapsed();
    connection.abort();
    RawAnswer {
        status: status.parse().expect("numeric grpc-status"),
        message: percent_decoded(&message),
        headers,
        body,
        elapsed,
    }
}

/// `grpc-message` is percent-encoded.
fn percent_decoded(message: &str) -> String {
    let mut decoded = Vec::new();
    let mut bytes = message.bytes();
    while let Some(b) = bytes.next() {
        let hex = |b: Option<u8>| (b? as char).to_digit(16);
        match b {
            b'%' => match (hex(bytes.next()), hex(bytes.next())) {
                (Some(h), Some(l)) => decoded.push((h * 16 + l) as u8),
                _ => decoded.push(b'?'),
            },
            b => decoded.push(b),
        }
    }
    String::from_utf8_lossy(&decoded).into_owned()
}
