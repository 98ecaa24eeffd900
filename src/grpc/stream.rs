//! `CompleteStream`: frames are read in arrival order and each is started at once
//! (pipelined, at most [`STREAM_WINDOW`] unanswered); a writer answers them strictly in the
//! order they were read. A bad frame gets an answer with an error and the stream goes on; on
//! shutdown, the frames read are answered and the stream ends with UNAVAILABLE; a message
//! that cannot be read ends it with INVALID_ARGUMENT; a caller that goes away takes its
//! queued frames with it.

use std::time::Instant;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, Status, Streaming};
use tracing::{Instrument, Span};

use super::{
    answer::StreamAnswer,
    answered,
    convert::{error_pb, from_pb_frame},
    failed, pb,
};
use crate::{
    core::{CompleteResponse, Core},
    error::Error,
    metrics::RouteMetrics,
};

/// Frames of one stream being processed at once (pipelining depth); the stream reads no
/// further frames while this many are unanswered.
const STREAM_WINDOW: usize = 32;

/// What the stream answers with.
pub type Answers = ReceiverStream<Result<StreamAnswer, Status>>;

/// Starts the reader and the writer of one stream (in `span`) and returns its answers.
pub fn start(
    core: Core,
    metrics: RouteMetrics,
    inbound: Streaming<pb::CompleteStreamRequest>,
    span: Span,
) -> Answers {
    let (order_tx, order_rx) = mpsc::channel::<Ordered>(STREAM_WINDOW);
    let (out_tx, out_rx) = mpsc::channel(STREAM_WINDOW);
    tokio::spawn(read_frames(core, inbound, order_tx, metrics.clone()).instrument(span.clone()));
    tokio::spawn(answer_in_order(order_rx, out_tx, metrics).instrument(span));
    ReceiverStream::new(out_rx)
}

/// A frame's task, aborted when dropped unanswered (the caller went away), so its poses leave
/// the queue instead of being computed for nobody.
struct FrameTask(tokio::task::JoinHandle<Result<CompleteResponse, Error>>);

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

/// The reader: takes frames in arrival order and starts each at once, until the caller ends
/// the stream, the writer is gone, or the server drains (then the stream ends with
/// UNAVAILABLE after the frames read).
async fn read_frames(
    core: Core,
    mut inbound: Streaming<pb::CompleteStreamRequest>,
    order: mpsc::Sender<Ordered>,
    metrics: RouteMetrics,
) {
    let mut draining = core.drain_signal();
    loop {
        let next = tokio::select! {
            biased;
            // The guard `wait_for` returns is not Send: drop it inside.
            _ = async { let _ = draining.wait_for(|d| *d).await; } => None,
            _ = order.closed() => break,
            next = inbound.message() => Some(next),
        };
        let item = match next {
            // Draining: answer what was read, then end with UNAVAILABLE.
            None => Ordered::End(Status::unavailable(Error::ShuttingDown.to_string())),
            Some(Ok(Some(frame))) => start_frame(&core, frame),
            Some(Ok(None)) => break,
            Some(Err(status)) => Ordered::End(refused(&metrics, status)),
        };
        let end = matches!(item, Ordered::End(_));
        if order.send(item).await.is_err() || end {
            break;
        }
    }
}

/// A message the stream could not read (undecodable, over the size limit, a broken frame):
/// the caller's fault, so it ends the stream with INVALID_ARGUMENT (OUT_OF_RANGE over the
/// limit), counted as invalid; a caller that cancelled or whose connection broke is not
/// counted.
fn refused(metrics: &RouteMetrics, status: Status) -> Status {
    // a caller that cancelled or whose connection broke (h2/io errors: UNKNOWN) went away:
    // not counted, nobody reads the answer
    if matches!(status.code(), Code::Cancelled | Code::Unknown) {
        return status;
    }
    tracing::warn!(grpc = ?status.code(), message = status.message(), "stream message refused");
    metrics.count("invalid");
    match status.code() {
        Code::Internal => Status::invalid_argument(status.message()),
        _ => status,
    }
}

/// Starts one frame's completion on its own task.
fn start_frame(core: &Core, frame: pb::CompleteStreamRequest) -> Ordered {
    let core = core.clone();
    let started = Instant::now();
    let frame_id = frame.frame_id;
    // with traces on, each frame's stages are under a span of their own in the stream's
    let span = match crate::telemetry::enabled() {
        true => tracing::info_span!("frame", frame_id),
        false => Span::current(),
    };
    let task = FrameTask(tokio::spawn(
        async move {
            let req = from_pb_frame(frame)?;
            core.complete(&req).await
        }
        .instrument(span),
    ));
    Ordered::Frame {
        frame_id,
        started,
        task,
    }
}

/// The writer: answers frames strictly in the order they were read, until the end item, or
/// the caller goes away (then every frame task of the stream is dropped, so queued frames
/// leave the batcher instead of being computed for nobody; dropping `order` stops the
/// reader).
async fn answer_in_order(
    mut order: mpsc::Receiver<Ordered>,
    out: mpsc::Sender<Result<StreamAnswer, Status>>,
    metrics: RouteMetrics,
) {
    while let Some(item) = order.recv().await {
        let (frame_id, started, mut task) = match item {
            Ordered::Frame {
                frame_id,
                started,
                task,
            } => (frame_id, started, task),
            Ordered::End(status) => {
                let _ = out.send(Err(status)).await;
                break;
            }
        };
        // Waiting for the oldest frame, watch for the caller going away too.
        let joined = tokio::select! {
            r = &mut task.0 => r,
            _ = out.closed() => break,
        };
        let result =
            joined.unwrap_or_else(|e| Err(Error::Internal(format!("frame task failed: {e}"))));
        let answer = frame_answer(frame_id, result, started, &metrics);
        if out.send(Ok(answer)).await.is_err() {
            break;
        }
    }
}

/// A frame's answer (its response or its error), recorded in the stream's metrics.
fn frame_answer(
    frame_id: u64,
    result: Result<CompleteResponse, Error>,
    started: Instant,
    metrics: &RouteMetrics,
) -> StreamAnswer {
    match result {
        Ok(resp) => {
            answered(metrics, started);
            StreamAnswer::new(frame_id, Ok(&resp))
        }
        Err(e) => {
            failed(metrics, started, &e);
            StreamAnswer::new(frame_id, Err(&error_pb(&e)))
        }
    }
}
