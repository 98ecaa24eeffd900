//! OpenTelemetry traces end to end: the real binary exports to an OTLP/gRPC receiver run by
//! the test (the collector's `TraceService` on port 0). A request is a server span, a child
//! of the caller's W3C `traceparent` (HTTP header, gRPC metadata) or the root of a new trace,
//! with a child span per stage; the last spans are exported on shutdown; without
//! `--otlp-endpoint` nothing is sent, even with the standard OTEL_* variables set.

mod common;

use std::{
    collections::HashMap,
    net::SocketAddr,
    sync::{Arc, Mutex},
    time::{Duration, Instant},
};

use common::{grpc_client, http_client, pb_copies, pose_json, process::Spawned};
use opentelemetry_proto::tonic::{
    collector::trace::v1::{
        ExportTraceServiceRequest, ExportTraceServiceResponse,
        trace_service_server::{TraceService, TraceServiceServer},
    },
    common::v1::any_value::Value,
    trace::v1::Span,
};
use sdr_gain::grpc::{
    oip::pb as oip_pb, oip::pb::grpc_inference_service_client::GrpcInferenceServiceClient, pb,
};
use tokio::net::TcpListener;
use tokio_stream::wrappers::TcpListenerStream;

/// The caller's trace and span (W3C trace-context example values), sampled.
const TRACE_ID: &str = "4bf92f3577b34da6a3ce929d0e0e4736";
const CALLER_SPAN: &str = "00f067aa0ba902b7";
const GRPC_TRACE_ID: &str = "0af7651916cd43dd8448eb211c80319c";
const GRPC_CALLER_SPAN: &str = "b7ad6b7169203331";
const STREAM_TRACE_ID: &str = "5b8efff798038103d269b633813fc60c";
const OIP_TRACE_ID: &str = "6e0c63257de34c926f9efcd03899e9f1";

/// SpanKind SERVER in the OTLP protobuf.
const SERVER: i32 = 2;

/// What the receiver got: the export calls, and every span with its resource's service.name.
#[derive(Default)]
struct Received {
    calls: usize,
    spans: Vec<(String, Span)>,
}

/// The in-test collector: records every export.
#[derive(Clone, Default)]
struct Receiver(Arc<Mutex<Received>>);

#[tonic::async_trait]
impl TraceService for Receiver {
    async fn export(
        &self,
        request: tonic::Request<ExportTraceServiceRequest>,
    ) -> Result<tonic::Response<ExportTraceServiceResponse>, tonic::Status> {
        let mut got = self.0.lock().unwrap();
        got.calls += 1;
        for rs in request.into_inner().resource_spans {
            let service = rs
                .resource
                .iter()
                .flat_map(|r| &r.attributes)
                .find(|kv| kv.key == "service.name")
                .and_then(|kv| text(kv.value.as_ref()?.value.as_ref()?))
                .unwrap_or_default();
            for ss in rs.scope_spans {
                for span in ss.spans {
                    got.spans.push((service.clone(), span));
                }
            }
        }
        Ok(tonic::Response::new(ExportTraceServiceResponse {
            partial_success: None,
        }))
    }
}

impl Receiver {
    /// Starts the receiver on 127.0.0.1 port 0; its endpoint URL.
    async fn start() -> (Receiver, String) {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr: SocketAddr = listener.local_addr().unwrap();
        let receiver = Receiver::default();
        let service = TraceServiceServer::new(receiver.clone());
        tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(service)
                .serve_with_incoming(TcpListenerStream::new(listener)),
        );
        (receiver, format!("http://{addr}"))
    }

    fn calls(&self) -> usize {
        self.0.lock().unwrap().calls
    }

    fn spans(&self) -> Vec<(String, Span)> {
        self.0.lock().unwrap().spans.clone()
    }

    /// The server span of request `id` and its children, once all of `children` (names) have
    /// arrived; panics after 30 s.
    async fn request(&self, id: &str, children: &[&str]) -> (String, Span, Vec<Span>) {
        let until = Instant::now() + Duration::from_secs(30);
        loop {
            if let Some(found) = self.find(id)
                && children
                    .iter()
                    .all(|c| found.2.iter().any(|s| s.name == *c))
            {
                return found;
            }
            assert!(
                Instant::now() < until,
                "no span of request {id} with children {children:?} within 30 s; got {:?}",
                self.spans()
                    .iter()
                    .map(|(_, s)| (&s.name, attr(s, "request_id")))
                    .collect::<Vec<_>>()
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// The server span of request `id` (and its resource's service name) and its children.
    fn find(&self, id: &str) -> Option<(String, Span, Vec<Span>)> {
        let spans = self.spans();
        let (service, server) = spans
            .iter()
            .find(|(_, s)| attr(s, "request_id").as_deref() == Some(id))?
            .clone();
        let children = spans
            .into_iter()
            .map(|(_, s)| s)
            .filter(|s| s.parent_span_id == server.span_id && s.trace_id == server.trace_id)
            .collect();
        Some((service, server, children))
    }
}

fn text(v: &Value) -> Option<String> {
    match v {
        Value::StringValue(s) => Some(s.clone()),
        _ => None,
    }
}

/// An attribute of a span, as text (strings as they are, numbers and booleans printed).
fn attr(span: &Span, key: &str) -> Option<String> {
    let v = span
        .attributes
        .iter()
        .find(|kv| kv.key == key)?
        .value
        .as_ref()?
        .value
        .as_ref()?;
    Some(match v {
        Value::StringValue(s) => s.clone(),
        Value::IntValue(i) => i.to_string(),
        Value::BoolValue(b) => b.to_string(),
        Value::DoubleValue(d) => d.to_string(),
        other => format!("{other:?}"),
    })
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The stage children every completed request has (one each); `inference` is checked apart.
fn assert_stages(children: &[Span], stages: &[&str]) {
    let mut count: HashMap<&str, usize> = HashMap::new();
    for c in children {
        *count.entry(c.name.as_str()).or_default() += 1;
    }
    for stage in stages {
        assert_eq!(count.get(stage), Some(&1), "{stage} in {count:?}");
    }
}

fn child<'a>(children: &'a [Span], name: &str) -> &'a Span {
    children
        .iter()
        .find(|s| s.name == name)
        .unwrap_or_else(|| panic!("no {name} span"))
}

/// POST /v1/complete of one pose missing a wrist, with these extra headers; the status.
async fn complete_http(server: &Spawned, headers: &[(&str, &str)]) -> u16 {
    complete_http_traced(server, headers).await.0
}

/// [`complete_http`], also giving the answer's `traceparent`.
async fn complete_http_traced(server: &Spawned, headers: &[(&str, &str)]) -> (u16, Option<String>) {
    let mut req = http_client()
        .post(format!("http://{}/v1/complete", server.http))
        .json(&serde_json::json!({ "poses": [pose_json(&[4])] }));
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    let response = req.send().await.expect("HTTP request");
    let traceparent = response
        .headers()
        .get("traceparent")
        .map(|v| v.to_str().unwrap().to_owned());
    (response.status().as_u16(), traceparent)
}

/// gRPC Complete of one pose missing a wrist, with this metadata; the answer's
/// `traceparent`.
async fn complete_grpc(server: &Spawned, metadata: &[(&'static str, &str)]) -> Option<String> {
    let mut client = grpc_client(server.grpc).await;
    let mut req = tonic::Request::new(pb_copies(1, &[4]));
    for (k, v) in metadata {
        req.metadata_mut().insert(*k, v.parse().unwrap());
    }
    let response = client.complete(req).await.expect("gRPC Complete");
    response
        .metadata()
        .get("traceparent")
        .map(|v| v.to_str().unwrap().to_owned())
}

/// The `traceparent` of a server span.
fn traceparent_of(span: &Span) -> String {
    format!("00-{}-{}-01", hex(&span.trace_id), hex(&span.span_id))
}

/// Stops the server (SIGTERM) and waits for it to exit cleanly.
async fn stop(mut server: Spawned) {
    server.sigterm();
    let status = server.wait_exit(Duration::from_secs(30)).await;
    assert!(status.is_some_and(|s| s.success()), "exit: {status:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn request_spans_continue_the_callers_trace() {
    let (receiver, endpoint) = Receiver::start().await;
    // every job goes through the queue to an inference thread; spans exported every 100 ms
    let server = Spawned::start_with_env(
        &[
            "--otlp-endpoint",
            &endpoint,
            "--otlp-service-name",
            "sdr-gain-test",
            "--inline-max-poses",
            "0",
        ],
        &[("OTEL_BSP_SCHEDULE_DELAY", "100")],
    );
    let traceparent = format!("00-{TRACE_ID}-{CALLER_SPAN}-01");
    let (status, http_echo) = complete_http_traced(
        &server,
        &[
            ("traceparent", &traceparent),
            ("tracestate", "vendor=1"),
            ("x-request-id", "otel-http"),
        ],
    )
    .await;
    assert_eq!(status, 200);
    let grpc_traceparent = format!("00-{GRPC_TRACE_ID}-{GRPC_CALLER_SPAN}-01");
    let grpc_echo = complete_grpc(
        &server,
        &[
            ("traceparent", &grpc_traceparent),
            ("x-request-id", "otel-grpc"),
        ],
    )
    .await;
    // an Open Inference Protocol call: the same server span, from the call's metadata
    let oip_traceparent = format!("00-{OIP_TRACE_ID}-{GRPC_CALLER_SPAN}-01");
    let mut req = tonic::Request::new(oip_pb::ModelReadyRequest {
        name: "no-such-model".into(),
        version: String::new(),
    });
    req.metadata_mut()
        .insert("traceparent", oip_traceparent.parse().unwrap());
    req.metadata_mut()
        .insert("x-request-id", "otel-oip".parse().unwrap());
    let refused = GrpcInferenceServiceClient::new(common::channel(server.grpc).await)
        .model_ready(req)
        .await
        .expect_err("unknown model");
    assert_eq!(refused.code(), tonic::Code::NotFound);
    let oip_echo = refused
        .metadata()
        .get("traceparent")
        .map(|v| v.to_str().unwrap().to_owned());
    // a stream of two frames
    let stream_traceparent = format!("00-{STREAM_TRACE_ID}-{GRPC_CALLER_SPAN}-01");
    let frames: Vec<pb::CompleteStreamRequest> = (7..9)
        .map(|frame_id| pb::CompleteStreamRequest {
            frame_id,
            request: Some(pb_copies(1, &[4])),
        })
        .collect();
    let mut req = tonic::Request::new(tokio_stream::iter(frames));
    req.metadata_mut()
        .insert("traceparent", stream_traceparent.parse().unwrap());
    req.metadata_mut()
        .insert("x-request-id", "otel-stream".parse().unwrap());
    let mut answers = grpc_client(server.grpc)
        .await
        .complete_stream(req)
        .await
        .expect("CompleteStream")
        .into_inner();
    let mut answered = 0;
    while let Some(answer) = answers.message().await.expect("stream answer") {
        assert!(matches!(
            answer.result,
            Some(pb::complete_stream_response::Result::Response(_))
        ));
        answered += 1;
    }
    assert_eq!(answered, 2);
    assert_eq!(
        complete_http(&server, &[("x-request-id", "otel-root")]).await,
        200
    );
    // an invalid traceparent is ignored: a new trace, and the request is answered
    assert_eq!(
        complete_http(
            &server,
            &[
                ("traceparent", "00-not-a-trace-context-01"),
                ("x-request-id", "otel-invalid")
            ]
        )
        .await,
        200
    );

    // probes are not traced
    let probe = http_client()
        .get(format!("http://{}/readyz", server.http))
        .header("traceparent", &traceparent)
        .send()
        .await
        .expect("GET /readyz");
    assert_eq!(probe.status().as_u16(), 200);
    assert!(probe.headers().get("traceparent").is_none());

    let stages = [
        "preprocess",
        "queue_wait",
        "inference",
        "postprocess",
        "encode",
    ];

    // HTTP: the caller's trace, the caller's span as parent, the route and outcome
    let (service, server_span, children) = receiver.request("otel-http", &stages).await;
    assert_eq!(service, "sdr-gain-test");
    assert_eq!(hex(&server_span.trace_id), TRACE_ID);
    assert_eq!(hex(&server_span.parent_span_id), CALLER_SPAN);
    assert_eq!(server_span.trace_state, "vendor=1");
    assert_eq!(server_span.kind, SERVER);
    assert_eq!(server_span.name, "POST /v1/complete");
    // the answer names the server span
    assert_eq!(http_echo, Some(traceparent_of(&server_span)));
    for (key, want) in [
        ("http.route", "/v1/complete"),
        ("http.response.status_code", "200"),
        ("outcome", "ok"),
        ("poses", "1"),
    ] {
        assert_eq!(attr(&server_span, key).as_deref(), Some(want), "{key}");
    }
    let model = attr(&server_span, "model");
    assert!(
        model
            .as_deref()
            .is_some_and(|m| m.starts_with("sdr-gain-coco@")),
        "{model:?}"
    );
    assert_stages(&children, &stages);
    let inference = child(&children, "inference");
    assert_eq!(attr(inference, "inline").as_deref(), Some("false"));
    assert_eq!(attr(inference, "batch_jobs").as_deref(), Some("1"));
    assert_eq!(attr(inference, "batch_poses").as_deref(), Some("1"));
    // the stages nest in the request span and follow one another
    let pre = child(&children, "preprocess");
    let post = child(&children, "postprocess");
    assert!(server_span.start_time_unix_nano <= pre.start_time_unix_nano);
    assert!(pre.end_time_unix_nano <= inference.start_time_unix_nano);
    assert!(inference.end_time_unix_nano <= post.start_time_unix_nano);
    assert!(post.end_time_unix_nano <= server_span.end_time_unix_nano);

    // gRPC: the same from the call's metadata
    let (_, grpc_span, children) = receiver.request("otel-grpc", &stages).await;
    assert_eq!(hex(&grpc_span.trace_id), GRPC_TRACE_ID);
    assert_eq!(hex(&grpc_span.parent_span_id), GRPC_CALLER_SPAN);
    assert_eq!(grpc_span.kind, SERVER);
    assert_eq!(grpc_span.name, "sdrgain.v1.PoseCompletion/Complete");
    assert_eq!(grpc_echo, Some(traceparent_of(&grpc_span)));
    for (key, want) in [
        ("rpc.system", "grpc"),
        ("rpc.method", "Complete"),
        ("rpc.grpc.status_code", "0"),
        ("outcome", "ok"),
        ("poses", "1"),
    ] {
        assert_eq!(attr(&grpc_span, key).as_deref(), Some(want), "{key}");
    }
    assert_stages(&children, &stages);

    let (_, oip_span, _) = receiver.request("otel-oip", &[]).await;
    assert_eq!(hex(&oip_span.trace_id), OIP_TRACE_ID);
    assert_eq!(hex(&oip_span.parent_span_id), GRPC_CALLER_SPAN);
    assert_eq!(oip_span.kind, SERVER);
    assert_eq!(oip_span.name, "inference.GRPCInferenceService/ModelReady");
    assert_eq!(oip_echo, Some(traceparent_of(&oip_span)));
    for (key, want) in [
        ("rpc.method", "ModelReady"),
        ("rpc.grpc.status_code", "5"),
        ("outcome", "invalid"),
    ] {
        assert_eq!(attr(&oip_span, key).as_deref(), Some(want), "{key}");
    }

    // a stream: one span, a frame span per frame, each frame's stages under it
    let (_, stream_span, frame_spans) = receiver.request("otel-stream", &["frame"]).await;
    assert_eq!(hex(&stream_span.trace_id), STREAM_TRACE_ID);
    assert_eq!(hex(&stream_span.parent_span_id), GRPC_CALLER_SPAN);
    assert_eq!(stream_span.name, "sdrgain.v1.PoseCompletion/CompleteStream");
    let mut ids: Vec<String> = frame_spans
        .iter()
        .filter_map(|f| attr(f, "frame_id"))
        .collect();
    ids.sort();
    assert_eq!(ids, ["7", "8"]);
    for frame in &frame_spans {
        let stages: Vec<String> = receiver
            .spans()
            .into_iter()
            .filter(|(_, s)| s.parent_span_id == frame.span_id)
            .map(|(_, s)| s.name)
            .collect();
        for stage in ["preprocess", "queue_wait", "inference", "postprocess"] {
            assert!(stages.iter().any(|s| s == stage), "{stage} in {stages:?}");
        }
    }

    // without a (valid) traceparent: the root of a trace of its own
    for id in ["otel-root", "otel-invalid"] {
        let (_, root, children) = receiver.request(id, &stages).await;
        assert!(root.parent_span_id.is_empty(), "{id}: {root:?}");
        assert_eq!(root.trace_id.len(), 16);
        assert_ne!(hex(&root.trace_id), TRACE_ID);
        assert_ne!(hex(&root.trace_id), GRPC_TRACE_ID);
        assert_stages(&children, &stages);
    }

    // a caller that did not sample its trace: the server follows it, nothing is exported
    let unsampled = format!("00-{TRACE_ID}-{CALLER_SPAN}-00");
    complete_http(
        &server,
        &[
            ("traceparent", &unsampled),
            ("x-request-id", "otel-unsampled"),
        ],
    )
    .await;
    complete_http(&server, &[("x-request-id", "otel-last")]).await;
    stop(server).await;
    assert!(receiver.find("otel-last").is_some(), "exported by exit");
    assert!(receiver.find("otel-unsampled").is_none());
    let spans = receiver.spans();
    assert!(
        spans
            .iter()
            .all(|(_, s)| attr(s, "path").as_deref() != Some("/readyz")),
        "a probe was traced"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_last_spans_are_exported_on_shutdown() {
    let (receiver, endpoint) = Receiver::start().await;
    // a schedule delay far longer than the test: only the flush at exit exports
    let server = Spawned::start_with_env(
        &["--otlp-endpoint", &endpoint],
        &[("OTEL_BSP_SCHEDULE_DELAY", "600000")],
    );
    let status = complete_http(&server, &[("x-request-id", "otel-inline")]).await;
    assert_eq!(status, 200);
    stop(server).await;
    let (service, span, children) = receiver
        .find("otel-inline")
        .expect("the request's span exported at exit");
    assert_eq!(service, "sdr-gain");
    // an idle server runs a small request inline: no queue wait
    assert_stages(
        &children,
        &["preprocess", "inference", "postprocess", "encode"],
    );
    assert!(children.iter().all(|c| c.name != "queue_wait"));
    let inference = child(&children, "inference");
    assert_eq!(attr(inference, "inline").as_deref(), Some("true"));
    assert!(span.parent_span_id.is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_an_endpoint_nothing_is_sent() {
    let (receiver, endpoint) = Receiver::start().await;
    // the standard variables alone do not turn traces on
    let server = Spawned::start_with_env(
        &[],
        &[
            ("OTEL_EXPORTER_OTLP_ENDPOINT", &endpoint),
            ("OTEL_EXPORTER_OTLP_TRACES_ENDPOINT", &endpoint),
            ("OTEL_BSP_SCHEDULE_DELAY", "10"),
        ],
    );
    let traceparent = format!("00-{TRACE_ID}-{CALLER_SPAN}-01");
    let (status, echo) = complete_http_traced(&server, &[("traceparent", &traceparent)]).await;
    assert_eq!((status, echo), (200, None));
    assert_eq!(
        complete_grpc(&server, &[("traceparent", &traceparent)]).await,
        None
    );
    stop(server).await;
    assert_eq!(receiver.calls(), 0);
}

#[test]
fn a_bad_endpoint_stops_the_start() {
    for (endpoint, why) in [
        ("localhost:4317", "expected http://host:port"),
        ("http://", "--otlp-endpoint"),
        ("https://collector:4317", "https is not supported"),
    ] {
        let out = common::process::sdr_gain()
            .args([
                "serve",
                "--http-addr",
                "127.0.0.1:0",
                "--grpc-addr",
                "127.0.0.1:0",
            ])
            .args(["--otlp-endpoint", endpoint])
            .output()
            .expect("run sdr-gain");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{endpoint}: {stderr}");
        assert!(stderr.contains(why), "{endpoint}: {stderr}");
    }
    let out = common::process::sdr_gain()
        .args(["serve", "--otlp-sample-ratio", "2"])
        .output()
        .expect("run sdr-gain");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("from 0 to 1"));
}
