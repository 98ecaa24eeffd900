//! gRPC front end (tonic): `sdrgain.v1.PoseCompletion` (unary `Complete` and bidirectional
//! `CompleteStream`), `grpc.health.v1` and server reflection.

use std::{
    pin::Pin,
    sync::Arc,
    time::{Duration, Instant},
};

use tokio::sync::mpsc;
use tokio_stream::{Stream, wrappers::ReceiverStream};
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::{
    core::{self, Core},
    error::Error,
    layout::Layout,
    metrics::RouteMetrics,
    server::request_id,
    transforms::Status as PartStatus,
};

/// Generated protobuf types and service stubs for `sdrgain.v1`.
#[allow(missing_docs, clippy::all)]
pub mod pb {
    tonic::include_proto!("sdrgain.v1");

    /// Encoded descriptor set of `sdrgain.v1`, for server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("sdrgain_descriptor");
}

use pb::pose_completion_server::{PoseCompletion, PoseCompletionServer};

/// Frames of one stream being processed at once (pipelining depth); the stream reads no
/// further frames while this many are unanswered.
const STREAM_WINDOW: usize = 32;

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

    /// The tonic server for this service, with the message size limit.
    pub fn into_server(self, max_message_bytes: usize) -> PoseCompletionServer<Service> {
        PoseCompletionServer::new(self)
            .max_decoding_message_size(max_message_bytes)
            .max_encoding_message_size(usize::MAX)
    }
}

/// The fully qualified service name (health status is reported under it).
pub const SERVICE_NAME: &str = "sdrgain.v1.PoseCompletion";

/// Converts a protobuf request to the core's request (the same rules as JSON).
pub fn from_pb(req: pb::CompleteRequest) -> Result<core::CompleteRequest, Error> {
    let layout = match req.layout {
        0 | 1 => Layout::Openpose18,
        2 => Layout::Coco17,
        3 => Layout::Body25,
        other => {
            return Err(Error::invalid(
                "layout",
                format!(
                    "unknown layout value {other}; expected LAYOUT_OPENPOSE18 (1), \
                     LAYOUT_COCO17 (2) or LAYOUT_BODY25 (3)"
                ),
            ));
        }
    };
    Ok(core::CompleteRequest {
        layout,
        min_confidence: req.min_confidence,
        poses: req
            .poses
            .into_iter()
            .map(|p| core::Pose {
                keypoints: p
                    .keypoints
                    .into_iter()
                    .map(|k| Some([k.x, k.y, k.c]))
                    .collect(),
            })
            .collect(),
    })
}

/// Converts one frame of `CompleteStream` to the core's request: the frame must carry a
/// request, which follows the rules of [`from_pb`]. (The frame id is echoed, not interpreted.)
pub fn from_pb_frame(frame: pb::CompleteStreamRequest) -> Result<core::CompleteRequest, Error> {
    let req = frame
        .request
        .ok_or_else(|| Error::invalid("request", "every frame needs a request"))?;
    from_pb(req)
}

fn layout_pb(layout: Layout) -> pb::Layout {
    match layout {
        Layout::Openpose18 => pb::Layout::Openpose18,
        Layout::Coco17 => pb::Layout::Coco17,
        Layout::Body25 => pb::Layout::Body25,
    }
}

fn status_pb(status: PartStatus) -> pb::PartStatus {
    match status {
        PartStatus::Imputed => pb::PartStatus::Imputed,
        PartStatus::Complete => pb::PartStatus::Complete,
        PartStatus::TooFewObserved => pb::PartStatus::TooFewObserved,
        PartStatus::Degenerate => pb::PartStatus::DegenerateExtent,
    }
}

/// Converts the core's response to protobuf.
pub fn to_pb(resp: core::CompleteResponse) -> pb::CompleteResponse {
    pb::CompleteResponse {
        model: resp.model.to_string(),
        layout: layout_pb(resp.layout) as i32,
        poses: resp
            .poses
            .into_iter()
            .map(|p| pb::CompletedPose {
                keypoints: p
                    .keypoints
                    .into_iter()
                    .map(|k| {
                        // gRPC requests carry no nulls, so every keypoint is present.
                        let [x, y, c] = k.unwrap_or([0.0; 3]);
                        pb::Keypoint { x, y, c }
                    })
                    .collect(),
                imputed: p.imputed,
                parts: p
                    .parts
                    .0
                    .into_iter()
                    .map(|(name, status)| pb::PartResult {
                        name: name.to_string(),
                        status: status_pb(status) as i32,
                    })
                    .collect(),
            })
            .collect(),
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
    req.metadata()
        .get("x-request-id")
        .and_then(|v| v.to_str().ok())
        .filter(|v| !v.is_empty() && v.len() <= 128)
        .map(Arc::from)
        .unwrap_or_else(|| request_id().into())
}

/// Logs one line for a failed request with its cause.
fn log_failure(e: &Error) {
    if e.is_server_fault() {
        tracing::error!(code = e.code(), error = %e, "request failed");
    } else {
        tracing::warn!(code = e.code(), grpc = ?e.grpc_code(), error = %e, "request rejected");
    }
}

/// A frame's task, aborted when dropped unanswered (the caller went away), so its poses leave
/// the queue instead of being computed for nobody.
struct FrameTask(tokio::task::JoinHandle<Result<core::CompleteResponse, Error>>);

impl Drop for FrameTask {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// One item for the stream's ordered writer.
enum Ordered {
    /// A frame being processed.
    Frame {
        /// The caller's frame id.
        frame_id: u64,
        /// When it was read.
        started: Instant,
        /// Its answer, when ready.
        task: FrameTask,
    },
    /// End the stream with this status after the frames before it.
    End(Status),
}

#[tonic::async_trait]
impl PoseCompletion for Service {
    async fn complete(
        &self,
        request: Request<pb::CompleteRequest>,
    ) -> Result<Response<pb::CompleteResponse>, Status> {
        let started = Instant::now();
        let id = id_of(&request);
        let deadline = deadline_of(&request);
        let span = tracing::info_span!("grpc", request_id = %id, method = "Complete");
        let result = async {
            let req = from_pb(request.into_inner())?;
            self.core.complete_with_deadline(&req, deadline).await
        }
        .instrument(span.clone())
        .await;
        match result {
            Ok(resp) => {
                self.unary.record(started.elapsed(), "ok");
                Ok(Response::new(to_pb(resp)))
            }
            Err(e) => {
                span.in_scope(|| log_failure(&e));
                self.unary.record(started.elapsed(), e.outcome());
                Err(e.into())
            }
        }
    }

    type CompleteStreamStream =
        Pin<Box<dyn Stream<Item = Result<pb::CompleteStreamResponse, Status>> + Send + 'static>>;

    async fn complete_stream(
        &self,
        request: Request<Streaming<pb::CompleteStreamRequest>>,
    ) -> Result<Response<Self::CompleteStreamStream>, Status> {
        let id = id_of(&request);
        let span = tracing::info_span!("grpc", request_id = %id, method = "CompleteStream");
        let mut inbound = request.into_inner();
        let (order_tx, mut order_rx) = mpsc::channel::<Ordered>(STREAM_WINDOW);
        let (out_tx, out_rx) = mpsc::channel(STREAM_WINDOW);
        let mut draining = self.core.drain_signal();

        // Reader: takes frames in arrival order and starts each at once (pipelined).
        let core = self.core.clone();
        let reader_tx = order_tx.clone();
        tokio::spawn(
            async move {
                loop {
                    let next = tokio::select! {
                        biased;
                        // The guard `wait_for` returns is not Send: drop it inside.
                        _ = async { let _ = draining.wait_for(|d| *d).await; } => None,
                        _ = reader_tx.closed() => break,
                        next = inbound.message() => Some(next),
                    };
                    let Some(next) = next else {
                        // Draining: answer what was read, then end with UNAVAILABLE.
                        let end = Status::unavailable(Error::ShuttingDown.to_string());
                        let _ = reader_tx.send(Ordered::End(end)).await;
                        break;
                    };
                    match next {
                        Ok(Some(frame)) => {
                            let core = core.clone();
                            let started = Instant::now();
                            let frame_id = frame.frame_id;
                            let task = FrameTask(tokio::spawn(
                                async move {
                                    let req = from_pb_frame(frame)?;
                                    core.complete(&req).await
                                }
                                .in_current_span(),
                            ));
                            let item = Ordered::Frame {
                                frame_id,
                                started,
                                task,
                            };
                            if reader_tx.send(item).await.is_err() {
                                break;
                            }
                        }
                        Ok(None) => break,
                        Err(status) => {
                            let _ = reader_tx.send(Ordered::End(status)).await;
                            break;
                        }
                    }
                }
            }
            .instrument(span.clone()),
        );
        drop(order_tx);

        // Writer: answers frames strictly in the order they were read.
        let metrics = self.stream.clone();
        tokio::spawn(
            async move {
                while let Some(item) = order_rx.recv().await {
                    let (frame_id, started, mut task) = match item {
                        Ordered::Frame {
                            frame_id,
                            started,
                            task,
                        } => (frame_id, started, task),
                        Ordered::End(status) => {
                            let _ = out_tx.send(Err(status)).await;
                            break;
                        }
                    };
                    // Waiting for the oldest frame, watch for the caller going away too: breaking
                    // out drops every frame task of the stream, so queued frames are dropped
                    // from the batcher instead of being computed for nobody.
                    let joined = tokio::select! {
                        r = &mut task.0 => r,
                        _ = out_tx.closed() => break,
                    };
                    let result = joined.unwrap_or_else(|e| {
                        Err(Error::Internal(format!("frame task failed: {e}")))
                    });
                    let result = match result {
                        Ok(resp) => {
                            metrics.record(started.elapsed(), "ok");
                            pb::complete_stream_response::Result::Response(to_pb(resp))
                        }
                        Err(e) => {
                            log_failure(&e);
                            metrics.record(started.elapsed(), e.outcome());
                            pb::complete_stream_response::Result::Error(pb::Error {
                                code: e.grpc_code() as i32,
                                reason: e.code().to_string(),
                                message: e.to_string(),
                            })
                        }
                    };
                    let answer = pb::CompleteStreamResponse {
                        frame_id,
                        result: Some(result),
                    };
                    if out_tx.send(Ok(answer)).await.is_err() {
                        // The caller went away; dropping order_rx stops the reader.
                        break;
                    }
                }
            }
            .instrument(span),
        );
        Ok(Response::new(Box::pin(ReceiverStream::new(out_rx))))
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

    #[test]
    fn unknown_layout_is_invalid() {
        let e = from_pb(pb::CompleteRequest {
            layout: 9,
            min_confidence: 0.0,
            poses: vec![],
        })
        .unwrap_err();
        assert!(e.to_string().starts_with("layout: unknown layout value 9"));
        assert_eq!(e.grpc_code(), tonic::Code::InvalidArgument);
    }
}
