//! gRPC front end (tonic): `sdrgain.v1.PoseCompletion` (unary `Complete` and bidirectional
//! `CompleteStream`), the Open Inference Protocol's `inference.GRPCInferenceService`
//! ([`oip`]), `grpc.health.v1` and server reflection.
//!
//! [`convert`] maps the protobuf messages to the core's types and back, `stream` runs
//! `CompleteStream`, [`codec`] is the protobuf codec the generated code uses, [`edge`] the
//! layer in front of every gRPC service (request ids, calls refused before their handler).
//! Here: the service, the call metadata (request id, deadline) and the one failure path
//! (`failed`).

pub mod answer;
pub mod codec;
pub mod convert;
pub mod edge;
pub mod oip;
mod stream;

use std::{
    sync::Arc,
    time::{Duration, Instant},
};

use tonic::{Request, Response, Status, Streaming};
use tracing::{Instrument, field::Empty};

use crate::{core::Core, error::Error, metrics::RouteMetrics, request_id, telemetry};

/// Generated protobuf types and service stubs for `sdrgain.v1`.
#[allow(missing_docs, clippy::all)]
pub mod pb {
    tonic::include_proto!("sdrgain.v1");

    /// Encoded descriptor set of `sdrgain.v1`, for server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("sdrgain_descriptor");
}

/// The generated `PoseCompletion` server, whose answers are [`answer::Answer`] and
/// [`answer::StreamAnswer`] (`build.rs`).
#[allow(missing_docs, clippy::all)]
mod server {
    include!(concat!(env!("OUT_DIR"), "/server/sdrgain.v1.rs"));
}

use answer::Answer;
use server::pose_completion_server::{PoseCompletion, PoseCompletionServer};

/// The fully qualified service name (health status is reported under it).
pub const SERVICE_NAME: &str = "sdrgain.v1.PoseCompletion";

/// The `PoseCompletion` service.
#[derive(Clone)]
pub struct Service {
    /// The inference core.
    core: Core,
    /// Metrics of `Complete`.
    unary: RouteMetrics,
    /// Metrics of `CompleteStream` (per frame).
    stream: RouteMetrics,
}

impl Service {
    /// A service on `core`.
    pub fn new(core: Core) -> Service {
        let unary = core.metrics().route("grpc", "Complete");
        let stream = core.metrics().route("grpc", "CompleteStream");
        Service {
            core,
            unary,
            stream,
        }
    }

    /// The tonic server for this service, with the message size limits (OUT_OF_RANGE past
    /// either, from tonic's codec).
    pub fn into_server(
        self,
        max_request_bytes: usize,
        max_response_bytes: usize,
    ) -> PoseCompletionServer<Service> {
        PoseCompletionServer::new(self)
            .max_decoding_message_size(max_request_bytes)
            .max_encoding_message_size(max_response_bytes)
    }
}

/// Deadline from the `grpc-timeout` header, answered a little early (5 ms, or a tenth of a
/// short timeout; timers have millisecond resolution) so the caller gets DEADLINE_EXCEEDED
/// from us before its own timer fires.
fn deadline_of<T>(req: &Request<T>) -> Option<Instant> {
    let raw = req.metadata().get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = raw.split_at(raw.len().checked_sub(1)?);
    let n: u64 = digits.parse().ok()?;
    let timeout = match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    };
    let margin = (timeout / 10).min(Duration::from_millis(5));
    Instant::now().checked_add(timeout.saturating_sub(margin))
}

/// Request id from `x-request-id` metadata, or a new one.
fn id_of<T>(req: &Request<T>) -> Arc<str> {
    let sent = req
        .metadata()
        .get(request_id::HEADER)
        .and_then(|v| v.to_str().ok());
    request_id::from_caller(sent)
}

/// The span of a call, carrying its request id. With traces on, it is the call's server span
/// (a child of the caller's `traceparent` metadata, if any); the empty fields cost nothing
/// otherwise.
fn call_span<T>(
    req: &Request<T>,
    id: &str,
    service: &'static str,
    method: &'static str,
) -> tracing::Span {
    let span = tracing::info_span!(
        "grpc",
        request_id = %id,
        method,
        otel.name = Empty,
        otel.kind = Empty,
        otel.status_code = Empty,
        rpc.system = Empty,
        rpc.service = Empty,
        rpc.method = Empty,
        rpc.grpc.status_code = Empty,
        outcome = Empty,
        model = Empty,
        poses = Empty,
    );
    if telemetry::enabled() {
        telemetry::adopt_caller(&span, req.metadata().as_ref());
        span.record("otel.kind", "server");
        span.record("otel.name", format!("{service}/{method}"));
        span.record("rpc.system", "grpc");
        span.record("rpc.service", service);
        span.record("rpc.method", method);
    }
    span
}

/// Puts the `traceparent` of the call's server span in the answer's metadata, so that the
/// caller can find it without tracing of its own.
fn echo_traceparent(span: &tracing::Span, metadata: &mut tonic::metadata::MetadataMap) {
    if let Some(v) = telemetry::traceparent(span).and_then(|t| t.parse().ok()) {
        metadata.insert(telemetry::TRACEPARENT, v);
    }
}

/// Records an answered unary call on its server span (when traced) and echoes the span's
/// `traceparent` in the answer.
fn traced_ok<R>(span: &tracing::Span, response: &mut Response<R>) {
    if telemetry::enabled() {
        span.record("outcome", "ok");
        span.record("rpc.grpc.status_code", 0);
        echo_traceparent(span, response.metadata_mut());
    }
}

/// Records a failed unary call on its server span (when traced); its status, with the span's
/// `traceparent` in its metadata.
fn traced_err(span: &tracing::Span, e: Error) -> Status {
    let traced = telemetry::enabled();
    if traced {
        span.record("outcome", e.outcome());
        span.record("rpc.grpc.status_code", e.grpc_code() as i32);
        if e.is_server_fault() {
            span.record("otel.status_code", "error");
        }
    }
    let mut status = Status::from(e);
    if traced {
        echo_traceparent(span, status.metadata_mut());
    }
    status
}

/// Records an answered call or stream frame.
fn answered(metrics: &RouteMetrics, started: Instant) {
    metrics.record(started.elapsed(), "ok");
}

/// The failure path of the gRPC front end, for a call or a stream frame: logs one line with
/// the cause and records the outcome of the typed error.
fn failed(metrics: &RouteMetrics, started: Instant, e: &Error) {
    if e.is_server_fault() {
        tracing::error!(code = e.code(), error = %e, "request failed");
    } else {
        tracing::warn!(code = e.code(), grpc = ?e.grpc_code(), error = %e, "request rejected");
    }
    metrics.record(started.elapsed(), e.outcome());
}

#[tonic::async_trait]
impl PoseCompletion for Service {
    async fn complete(
        &self,
        request: Request<pb::CompleteRequest>,
    ) -> Result<Response<Answer>, Status> {
        let started = Instant::now();
        edge::Reached::mark(request.extensions());
        let id = id_of(&request);
        let deadline = deadline_of(&request);
        let span = call_span(&request, &id, SERVICE_NAME, "Complete");
        let result = async {
            let req = convert::from_pb(request.into_inner())?;
            self.core.complete_with_deadline(&req, deadline).await
        }
        .instrument(span.clone())
        .await;
        match result {
            Ok(resp) => {
                answered(&self.unary, started);
                let answer =
                    span.in_scope(|| crate::stage_span!("encode").in_scope(|| Answer::new(&resp)));
                let mut response = Response::new(answer);
                traced_ok(&span, &mut response);
                Ok(response)
            }
            Err(e) => {
                span.in_scope(|| failed(&self.unary, started, &e));
                Err(traced_err(&span, e))
            }
        }
    }

    type CompleteStreamStream = stream::Answers;

    async fn complete_stream(
        &self,
        request: Request<Streaming<pb::CompleteStreamRequest>>,
    ) -> Result<Response<Self::CompleteStreamStream>, Status> {
        let id = id_of(&request);
        let span = call_span(&request, &id, SERVICE_NAME, "CompleteStream");
        let answers = stream::start(
            self.core.clone(),
            self.stream.clone(),
            request.into_inner(),
            span,
        );
        Ok(Response::new(answers))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeout_parsing() {
        let mut req = Request::new(());
        assert!(deadline_of(&req).is_none());
        req.metadata_mut()
            .insert("grpc-timeout", "100m".parse().unwrap());
        let d = deadline_of(&req).unwrap();
        let left = d - Instant::now();
        assert!(left <= Duration::from_millis(95) && left > Duration::from_millis(85));
        req.metadata_mut()
            .insert("grpc-timeout", "bogus".parse().unwrap());
        assert!(deadline_of(&req).is_none());
    }
}
