//! Driver for `CompleteStream`: frames pipelined on long-lived bidirectional streams, one
//! stream per connection. The server answers in order, so each answer belongs to the oldest
//! unanswered frame (checked against the echoed `frame_id`).
//!
//! Open loop: each stream sends the frames of its share of the schedule when they are due,
//! however many are unanswered. Closed loop: each stream keeps `depth` frames unanswered,
//! sending the next one as soon as an answer comes. A stream that fails is reopened after
//! a short pause; its unanswered frames are counted as failures of the kind that ended it.

use std::{
    collections::VecDeque,
    sync::Arc,
    time::{Duration, Instant},
};

use bytes::Bytes;
use tokio::sync::mpsc::{self, UnboundedReceiver, UnboundedSender};
use tokio_stream::wrappers::UnboundedReceiverStream;
use tonic::{Streaming, codegen::http::uri::PathAndQuery, transport::Channel};

use crate::{
    failure::{self, Failure},
    grpc_client::{self, AnswerHead, Frame, Raw},
    record::{self, Shared},
    schedule::{Tick, Timeline},
    unary::{InFlight, InFlightGuard, RETRY_PAUSE},
};

/// Where a stream's frames come from.
pub enum Feed {
    /// The open loop's ticks for this stream.
    Open(UnboundedReceiver<Tick>),
    /// Closed loop: keep this many frames unanswered.
    Closed(usize),
}

/// One stream connection's settings.
pub struct StreamConn {
    /// Its channel (its own HTTP/2 connection).
    pub channel: Channel,
    /// The pre-encoded frame bodies.
    pub bodies: Arc<[Bytes]>,
    /// First body this stream sends (closed loop; the open loop uses the tick index).
    pub first_body: usize,
    /// Step between the bodies it sends (closed loop: the number of streams).
    pub body_stride: usize,
    /// The recorder.
    pub rec: Shared,
    /// The run's phases.
    pub timeline: Timeline,
    /// Per-frame timeout at the end of the run.
    pub timeout: Duration,
    /// Frames in flight, over every stream.
    pub flight: Arc<InFlight>,
}

/// An unanswered frame.
struct Pending {
    /// Its `frame_id`.
    id: u64,
    /// When it was due (open loop) or sent (closed loop).
    start: Instant,
    /// Counts it in flight until answered.
    _flight: InFlightGuard,
}

/// How one stream's life ended.
enum Ended {
    /// Nothing more to send and every frame answered (or timed out).
    Done,
    /// The stream failed while there was more to send: open a new one.
    Broken,
}

/// Runs one stream connection until its feed ends and its frames are answered.
pub async fn run(conn: StreamConn, mut feed: Feed) {
    let path = match grpc_client::method("CompleteStream") {
        Ok(p) => p,
        Err(e) => {
            eprintln!("sdr-gain-load: {e}");
            return;
        }
    };
    let mut next_id: u64 = 1;
    let mut next_body = conn.first_body;
    loop {
        let attempt = Instant::now();
        // A server that accepts the connection but never answers must not hang the run.
        let limit = (attempt + conn.timeout).min(conn.timeline.drain_deadline);
        let opened = tokio::time::timeout_at(
            tokio::time::Instant::from_std(limit),
            open(&conn.channel, &path),
        )
        .await
        .unwrap_or_else(|_| Err(Failure::timeout(conn.timeout)));
        match opened {
            Ok((tx, answers)) => {
                let ended =
                    serve(&conn, &mut feed, tx, answers, &mut next_id, &mut next_body).await;
                if matches!(ended, Ended::Done) {
                    return;
                }
            }
            Err(f) => {
                let now = Instant::now();
                match &mut feed {
                    // Ticks that came due while connecting fail with the connection.
                    Feed::Open(ticks) => {
                        while let Ok(t) = ticks.try_recv() {
                            record::lock(&conn.rec).record(t.due, now, Err(f.clone()));
                        }
                        if ticks.is_closed() && ticks.is_empty() {
                            return;
                        }
                    }
                    Feed::Closed(_) => record::lock(&conn.rec).record(attempt, now, Err(f)),
                }
            }
        }
        let more = match &feed {
            Feed::Open(ticks) => !(ticks.is_closed() && ticks.is_empty()),
            Feed::Closed(_) => Instant::now() < conn.timeline.measure_end,
        };
        if !more || Instant::now() >= conn.timeline.drain_deadline {
            return;
        }
        tokio::time::sleep(RETRY_PAUSE).await;
    }
}

/// Opens a stream: the sender of its frames and the stream of its answers.
async fn open(
    channel: &Channel,
    path: &PathAndQuery,
) -> Result<(UnboundedSender<Frame>, Streaming<AnswerHead>), Failure> {
    let mut grpc = grpc_client::client(channel.clone());
    grpc.ready()
        .await
        .map_err(|e| failure::source_failure(Some(&e)).unwrap_or_else(|| Failure::transport(&e)))?;
    let (tx, rx) = mpsc::unbounded_channel::<Frame>();
    let request = tonic::Request::new(UnboundedReceiverStream::new(rx));
    let response = grpc
        .streaming(request, path.clone(), Raw::<Frame, AnswerHead>::default())
        .await
        .map_err(|s| failure::classify_grpc(&s))?;
    Ok((tx, response.into_inner()))
}

/// Waits for the next tick of an open feed (never, for a closed one).
async fn next_tick(feed: &mut Feed) -> Option<Tick> {
    match feed {
        Feed::Open(ticks) => ticks.recv().await,
        Feed::Closed(_) => std::future::pending().await,
    }
}

/// Sends frames on one open stream and matches its answers, until the feed is exhausted
/// and answered (`Done`) or the stream fails (`Broken`).
async fn serve(
    conn: &StreamConn,
    feed: &mut Feed,
    tx: UnboundedSender<Frame>,
    mut answers: Streaming<AnswerHead>,
    next_id: &mut u64,
    next_body: &mut usize,
) -> Ended {
    let n = conn.bodies.len().max(1);
    let depth = match feed {
        Feed::Open(_) => 0,
        Feed::Closed(d) => *d,
    };
    let open_loop = matches!(feed, Feed::Open(_));
    let mut pending: VecDeque<Pending> = VecDeque::new();
    // `None` once the sending side is closed: by us when the feed is over, or because the
    // stream failed (the answer side then says why).
    let mut tx = Some(tx);
    // Nothing more to send on this connection (the schedule ended, or the measurement).
    let mut feed_over = false;
    let measure_end = tokio::time::Instant::from_std(conn.timeline.measure_end);
    let drain = tokio::time::Instant::from_std(conn.timeline.drain_deadline);
    let fail_all = |pending: &mut VecDeque<Pending>, f: &Failure| {
        let now = Instant::now();
        let mut r = record::lock(&conn.rec);
        for p in pending.drain(..) {
            r.record(p.start, now, Err(f.clone()));
        }
    };
    let ended = |feed_over: bool| {
        if feed_over {
            Ended::Done
        } else {
            Ended::Broken
        }
    };
    loop {
        if feed_over && pending.is_empty() {
            return Ended::Done;
        }
        let room = !open_loop
            && !feed_over
            && tx.is_some()
            && pending.len() < depth
            && Instant::now() < conn.timeline.measure_end;
        tokio::select! {
            biased;
            answer = answers.message() => match answer {
                Ok(Some(head)) => {
                    let now = Instant::now();
                    let Some(p) = pending.pop_front() else {
                        let f = Failure::out_of_order(0, head.frame_id);
                        record::lock(&conn.rec).record(now, now, Err(f));
                        continue;
                    };
                    let result = if head.frame_id != p.id {
                        Err(Failure::out_of_order(p.id, head.frame_id))
                    } else if let Some(e) = head.error {
                        Err(Failure::grpc(tonic::Code::from_i32(e.code), &e.message))
                    } else {
                        Ok(())
                    };
                    record::lock(&conn.rec).record(p.start, now, result);
                }
                Ok(None) => {
                    fail_all(&mut pending, &Failure::stream_ended());
                    return ended(feed_over);
                }
                Err(status) => {
                    fail_all(&mut pending, &failure::classify_grpc(&status));
                    return ended(feed_over);
                }
            },
            tick = next_tick(feed), if open_loop && !feed_over => match tick {
                Some(t) => {
                    record::lock(&conn.rec).record_lag(t.due, Instant::now());
                    let body = conn.bodies[(t.index % n as u64) as usize].clone();
                    send(&mut tx, &mut pending, next_id, body, t.due, &conn.flight);
                }
                // The schedule is over: half-close, the server answers what it has.
                None => {
                    feed_over = true;
                    tx = None;
                }
            },
            _ = std::future::ready(()), if room => {
                let body = conn.bodies[*next_body % n].clone();
                *next_body = (*next_body + conn.body_stride.max(1)) % n;
                send(&mut tx, &mut pending, next_id, body, Instant::now(), &conn.flight);
            },
            _ = tokio::time::sleep_until(measure_end), if !open_loop && !feed_over => {
                feed_over = true;
                tx = None;
            },
            _ = tokio::time::sleep_until(drain) => {
                fail_all(&mut pending, &Failure::timeout(conn.timeout));
                return Ended::Done;
            },
        }
    }
}

/// Queues one frame on the stream. If the stream's sending side is gone the frame is still
/// pending: the answer stream reports why the stream ended, and the frame fails with it.
fn send(
    tx: &mut Option<UnboundedSender<Frame>>,
    pending: &mut VecDeque<Pending>,
    next_id: &mut u64,
    body: Bytes,
    start: Instant,
    flight: &Arc<InFlight>,
) {
    let id = *next_id;
    *next_id += 1;
    pending.push_back(Pending {
        id,
        start,
        _flight: flight.enter(),
    });
    if let Some(sender) = tx
        && sender.send(Frame { id, body }).is_err()
    {
        *tx = None;
    }
}
