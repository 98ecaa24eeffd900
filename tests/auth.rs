//! Authentication against the real server (in-process, port 0): HTTP with reqwest, gRPC with
//! tonic. Without a token, a wrong one or a malformed header: 401 / UNAUTHENTICATED, counted
//! under `outcome="unauthenticated"`; with a good one (Bearer or x-api-key): served; health and
//! metrics open unless configured otherwise. Every HTTP answer is checked against
//! docs/openapi.json.

mod common;

use std::sync::OnceLock;

use common::{
    TestConfig, grpc_client, http_client, metric, openapi::OpenApi, pb_pose, pb_request, pose_json,
    scrape, start,
};
use sdr_gain::{auth::Auth, grpc::pb::CompleteStreamRequest};
use serde_json::{Value, json};
use tonic::{Code, Request};
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

const TOKEN: &str = "test-token-0123456789";

/// Checks an answer against docs/openapi.json.
fn documented(
    method: &str,
    path: &str,
    status: u16,
    headers: &reqwest::header::HeaderMap,
    body: &str,
) {
    static API: OnceLock<OpenApi> = OnceLock::new();
    let content_type = headers.get("content-type").and_then(|v| v.to_str().ok());
    API.get_or_init(OpenApi::load)
        .check(method, path, status, content_type, body.as_bytes());
}

fn with_auth(health: bool, metrics: bool) -> TestConfig {
    TestConfig {
        metrics_port: true,
        auth: Auth::new([TOKEN, "second-token-0123456789"], health, metrics),
        ..TestConfig::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_routes_need_an_accepted_token() {
    let server = start(with_auth(false, false)).await;
    let client = http_client();
    let url = format!("http://{}/v1/complete", server.http);
    let body = json!({ "poses": [pose_json(&[4])] });
    for (what, header, status) in [
        ("no token", None, 401),
        (
            "a wrong token",
            Some(("authorization", "Bearer wrong-token-0123456789")),
            401,
        ),
        (
            "another scheme",
            Some(("authorization", &*format!("Basic {TOKEN}"))),
            401,
        ),
        (
            "a good Bearer token",
            Some(("authorization", &*format!("Bearer {TOKEN}"))),
            200,
        ),
        (
            "a good x-api-key",
            Some(("x-api-key", "second-token-0123456789")),
            200,
        ),
    ] {
        let mut req = client.post(&url).json(&body);
        if let Some((k, v)) = header {
            req = req.header(k, v);
        }
        let r = req.send().await.unwrap();
        assert_eq!(r.status().as_u16(), status, "{what}");
        let headers = r.headers().clone();
        let text = r.text().await.unwrap();
        documented("POST", "/v1/complete", status, &headers, &text);
        if status == 401 {
            assert_eq!(headers.get("www-authenticate").unwrap(), "Bearer", "{what}");
            let v: Value = serde_json::from_str(&text).unwrap();
            assert_eq!(v["error"]["code"], "unauthenticated", "{what}");
            assert!(!text.contains(TOKEN), "{what}: the token is never echoed");
        }
    }
    // health and metrics are open by default, the demo page always, the rest of the API is not
    for (path, status) in [
        ("/healthz", 200),
        ("/demo", 200),
        ("/readyz", 200),
        ("/metrics", 200),
        ("/v1/models", 401),
        ("/openapi.json", 401),
    ] {
        let r = client
            .get(format!("http://{}{path}", server.http))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), status, "{path}");
        let headers = r.headers().clone();
        documented("GET", path, status, &headers, &r.text().await.unwrap());
    }
    let text = scrape(server.http).await;
    let series = "sdr_gain_requests_total{outcome=\"unauthenticated\",route=\"/v1/complete\",transport=\"http\"}";
    assert_eq!(metric(&text, series), Some(3.0), "{text}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_and_metrics_can_need_a_token_too() {
    let server = start(with_auth(true, true)).await;
    let client = http_client();
    let metrics = server.metrics.expect("metrics port");
    for url in [
        format!("http://{}/healthz", server.http),
        format!("http://{}/readyz", server.http),
        format!("http://{}/metrics", server.http),
        format!("http://{metrics}/metrics"),
    ] {
        let r = client.get(&url).send().await.unwrap();
        assert_eq!(r.status(), 401, "{url}");
        let r = client.get(&url).bearer_auth(TOKEN).send().await.unwrap();
        assert_eq!(r.status(), 200, "{url}");
    }
    // the demo page holds no data: open still (its calls to the API need the token)
    let r = client
        .get(format!("http://{}/demo", server.http))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    // gRPC health too
    let channel = common::channel(server.grpc).await;
    let e = HealthClient::new(channel.clone())
        .check(HealthCheckRequest {
            service: String::new(),
        })
        .await
        .expect_err("health needs a token");
    assert_eq!(e.code(), Code::Unauthenticated);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_calls_need_an_accepted_token() {
    let server = start(with_auth(false, false)).await;
    let mut c = grpc_client(server.grpc).await;
    let e = c
        .complete(pb_request(vec![pb_pose(&[4])]))
        .await
        .expect_err("no token");
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
    assert!(e.message().contains("needs a token"), "{}", e.message());
    let mut req = Request::new(pb_request(vec![pb_pose(&[4])]));
    req.metadata_mut().insert(
        "authorization",
        "Bearer nope-nope-nope-nope".parse().unwrap(),
    );
    assert_eq!(
        c.complete(req).await.unwrap_err().code(),
        Code::Unauthenticated
    );
    let mut req = Request::new(pb_request(vec![pb_pose(&[4])]));
    req.metadata_mut()
        .insert("x-api-key", TOKEN.parse().unwrap());
    req.metadata_mut()
        .insert("x-request-id", "auth-ok".parse().unwrap());
    let ok = c.complete(req).await.expect("a good token");
    assert_eq!(ok.metadata().get("x-request-id").unwrap(), "auth-ok");
    // a stream without a token is refused before it starts
    let frames = tokio_stream::iter(vec![CompleteStreamRequest {
        frame_id: 1,
        request: Some(pb_request(vec![pb_pose(&[4])])),
    }]);
    let e = c.complete_stream(frames).await.expect_err("no token");
    assert_eq!(e.code(), Code::Unauthenticated);
    // health stays open by default
    HealthClient::new(common::channel(server.grpc).await)
        .check(HealthCheckRequest {
            service: String::new(),
        })
        .await
        .expect("health is open");
    let text = scrape(server.http).await;
    let series = |route: &str| {
        format!(
            "sdr_gain_requests_total{{outcome=\"unauthenticated\",route=\"{route}\",transport=\"grpc\"}}"
        )
    };
    assert_eq!(metric(&text, &series("Complete")), Some(2.0), "{text}");
    assert_eq!(
        metric(&text, &series("CompleteStream")),
        Some(1.0),
        "{text}"
    );
    server.stop().await.unwrap();
}
