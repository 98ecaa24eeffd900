//! Faults and overload against the real server: real loopback sockets, the shipped model, real
//! clients (reqwest, tonic, raw TCP for the misbehaving ones, a bare HTTP/2 client for gRPC
//! deadlines). Overload and drain run the real binary as a child process (SIGTERM, exit code,
//! VmRSS); the client tests run the server in-process on port 0.
//!
//! Only externally observable behaviour is checked, never which thread ran a request. Where
//! work must wait in the queue, it waits behind a large request (hundreds of poses) whose
//! batch the inference thread holds open (`max_wait`), or behind real inference (one pose per
//! session run); no test relies on a small request being queued rather than run at once.
//!
//! "No work was run" and "no work was leaked" are read from the server's own Prometheus
//! metrics: the batch-size histograms (rows that reached ONNX Runtime, per part), the queue
//! depth and in-flight gauges, the cancelled-jobs counter and the request counters. Work that
//! must not run uses poses whose missing keypoint is in the head part only, while the work
//! around it misses body keypoints only, so "the head model never ran" is an exact check (those
//! tests run the paper-architecture model, whose head and body are separate session runs).
//!
//! These are correctness tests, not benchmarks: time bounds are generous (a loaded 2-core CI
//! machine), and the measured numbers are printed (`--nocapture`). The tests of this file run
//! one at a time (they measure capacity and latency).
//! Run: `cargo test --release --test faults -- --nocapture`.

mod common;

use std::{
    sync::{
        Arc,
        atomic::{AtomicBool, AtomicUsize, Ordering},
    },
    time::{Duration, Instant},
};

use bytes::Bytes;
use common::{
    TestConfig, channel, fresh_connection_client, grpc_client, http_client, metric, metric_of,
    metric_settles, metrics_until, pb_copies, pose_json, process::Spawned, raw_grpc, start,
};
use prost::Message;
use reqwest::{Client, StatusCode};
use sdr_gain::{
    batcher::BatcherConfig,
    grpc::pb::{
        self, CompleteStreamRequest, complete_stream_response::Result as FrameResult,
        pose_completion_client::PoseCompletionClient,
    },
};
use serde_json::{Value, json};
use tokio::{
    io::{AsyncReadExt, AsyncWriteExt},
    sync::mpsc,
    task::JoinHandle,
};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, transport::Channel};
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

/// The tests of this file run one at a time: each measures what the machine can do.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

// The head/body constants below address the paper-architecture model (`held_queue`), whose
// two parts run as separate session runs; the default model is one whole-pose part.

/// Missing l_ear: only the head part goes to the model.
const HEAD: &[usize] = &[17];
/// Missing r_elbow: only the body part goes to the model.
const BODY: &[usize] = &[3];
/// Missing r_elbow and l_ear: both parts go to the model.
const BOTH: &[usize] = &[3, 17];

const HEAD_RUNS: &str = "sdr_gain_batch_size_poses_count{part=\"head\"}";
const HEAD_ROWS: &str = "sdr_gain_batch_size_poses_sum{part=\"head\"}";
const BODY_ROWS: &str = "sdr_gain_batch_size_poses_sum{part=\"body\"}";
const HEAD_IMPUTED: &str = "sdr_gain_keypoints_imputed_total{part=\"head\"}";
const QUEUE_DEPTH: &str = "sdr_gain_queue_depth";
const IN_FLIGHT: &str = "sdr_gain_in_flight_requests";
const CANCELLED: &str = "sdr_gain_cancelled_jobs_total";
/// Requests preprocessed so far. A request is submitted to the batcher in the same poll as
/// its preprocessing is recorded, so once this counts it, it is admitted: whatever its caller
/// does next, its job is in the queue (the queue depth would not say so reliably, as a job
/// whose caller is already gone may be dropped from it again at any moment).
const PREPROCESSED: &str = "sdr_gain_stage_duration_seconds_count{stage=\"preprocess\"}";

fn requests_series(transport: &str, route: &str, outcome: &str) -> String {
    format!(
        "sdr_gain_requests_total{{outcome=\"{outcome}\",route=\"{route}\",transport=\"{transport}\"}}"
    )
}

/// `POST /v1/complete` JSON with `n` copies of PERSON18 missing `missing`.
fn json_body(n: usize, missing: &[usize]) -> Vec<u8> {
    serde_json::to_vec(&json!({ "poses": vec![pose_json(missing); n] })).unwrap()
}

/// A raw HTTP/1.1 request carrying `body`.
fn raw_request(body: &[u8]) -> Vec<u8> {
    let mut req = format!(
        "POST /v1/complete HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n",
        body.len()
    )
    .into_bytes();
    req.extend_from_slice(body);
    req
}

/// What a bare gRPC `Complete` call came back with.
#[derive(Debug)]
struct RawAnswer {
    /// `grpc-status` (0 OK, 4 DEADLINE_EXCEEDED, ...).
    status: i32,
    /// `grpc-message`, if any.
    message: String,
    /// The response, when OK.
    response: Option<pb::CompleteResponse>,
    /// From sending the request to the end of the answer.
    elapsed: Duration,
}

/// `Complete` over a bare HTTP/2 connection with `grpc-timeout: {timeout}`. Unlike tonic's
/// client, this one does not time the call itself, so what comes back (and when) is the
/// server's own answer.
async fn raw_grpc_complete(
    addr: std::net::SocketAddr,
    req: &pb::CompleteRequest,
    timeout: Duration,
) -> RawAnswer {
    let timeout = format!("{}m", timeout.as_millis());
    let answer = raw_grpc::call(
        addr,
        "sdrgain.v1.PoseCompletion/Complete",
        &[("grpc-timeout", &timeout)],
        raw_grpc::frame(&req.encode_to_vec()),
    )
    .await;
    let response = (answer.status == 0).then(|| {
        assert!(answer.body.len() >= 5, "a gRPC message frame");
        pb::CompleteResponse::decode(&answer.body[5..]).expect("CompleteResponse")
    });
    RawAnswer {
        status: answer.status,
        message: answer.message,
        response,
        elapsed: answer.elapsed,
    }
}

/// The `p`-quantile (0..=1) of `v` (sorted here), or zero when empty.
fn quantile(v: &mut [Duration], p: f64) -> Duration {
    if v.is_empty() {
        return Duration::ZERO;
    }
    v.sort();
    let i = ((v.len() as f64 - 1.0) * p).round() as usize;
    v[i.min(v.len() - 1)]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn mib(kib: u64) -> f64 {
    kib as f64 / 1024.0
}

/// The server holds no work: nothing queued, nothing in flight.
async fn assert_idle(addr: std::net::SocketAddr, context: &str) -> String {
    // Gauges drop as each answer is built; give the last ones a moment.
    let text = metrics_until(addr, Duration::from_secs(5), context, |t| {
        metric_of(t, QUEUE_DEPTH) == 0.0 && metric_of(t, IN_FLIGHT) == 0.0
    })
    .await;
    println!("{context}: queue depth 0, in flight 0");
    text
}

// ---------------------------------------------------------------------------------------------
// Overload

/// What one offered request came to.
#[derive(Debug)]
enum Outcome {
    /// Answered with the completed poses.
    Ok(Duration),
    /// 429 `overloaded` / RESOURCE_EXHAUSTED.
    Refused(Duration),
    /// Anything else (a failure of the test).
    Failed(String),
}

#[derive(Clone)]
struct Target {
    http: Client,
    url: String,
    body: Bytes,
    grpc: PoseCompletionClient<Channel>,
    request: pb::CompleteRequest,
    poses: usize,
}

impl Target {
    async fn http(&self) -> Outcome {
        let t = Instant::now();
        let r = self
            .http
            .post(&self.url)
            .header("content-type", "application/json")
            .body(self.body.clone())
            .send()
            .await;
        let r = match r {
            Ok(r) => r,
            Err(e) => return Outcome::Failed(format!("HTTP: {e}")),
        };
        let status = r.status();
        let bytes = match r.bytes().await {
            Ok(b) => b,
            Err(e) => return Outcome::Failed(format!("HTTP body: {e}")),
        };
        let elapsed = t.elapsed();
        let text = String::from_utf8_lossy(&bytes);
        match status {
            StatusCode::OK if text.matches("\"imputed\":[").count() == self.poses => {
                Outcome::Ok(elapsed)
            }
            StatusCode::TOO_MANY_REQUESTS if text.contains("\"overloaded\"") => {
                Outcome::Refused(elapsed)
            }
            _ => Outcome::Failed(format!("HTTP {status}: {text:.300}")),
        }
    }

    async fn grpc(&self) -> Outcome {
        let t = Instant::now();
        let r = self.grpc.clone().complete(self.request.clone()).await;
        let elapsed = t.elapsed();
        match r {
            Ok(r) if r.get_ref().poses.len() == self.poses => Outcome::Ok(elapsed),
            Ok(r) => Outcome::Failed(format!("gRPC: {} poses", r.get_ref().poses.len())),
            Err(s) if s.code() == Code::ResourceExhausted => Outcome::Refused(elapsed),
            Err(s) => Outcome::Failed(format!("gRPC: {s:?}")),
        }
    }

    /// Every fourth request over gRPC, the rest over HTTP.
    async fn call(&self, i: usize) -> (bool, Outcome) {
        if i % 4 == 3 {
            (true, self.grpc().await)
        } else {
            (false, self.http().await)
        }
    }
}

/// Tallies of a set of outcomes.
#[derive(Default, Debug)]
struct Tally {
    ok: Vec<Duration>,
    refused: Vec<Duration>,
    failed: Vec<String>,
    http_ok: usize,
    http_refused: usize,
    grpc_ok: usize,
    grpc_refused: usize,
}

impl Tally {
    fn add(&mut self, grpc: bool, o: Outcome) {
        match o {
            Outcome::Ok(d) => {
                self.ok.push(d);
                if grpc {
                    self.grpc_ok += 1
                } else {
                    self.http_ok += 1
                }
            }
            Outcome::Refused(d) => {
                self.refused.push(d);
                if grpc {
                    self.grpc_refused += 1
                } else {
                    self.http_refused += 1
                }
            }
            Outcome::Failed(e) => self.failed.push(e),
        }
    }

    fn merge(&mut self, other: Tally) {
        self.ok.extend(other.ok);
        self.refused.extend(other.refused);
        self.failed.extend(other.failed);
        self.http_ok += other.http_ok;
        self.http_refused += other.http_refused;
        self.grpc_ok += other.grpc_ok;
        self.grpc_refused += other.grpc_refused;
    }
}

/// Closed loop for `secs`: four callers (three HTTP, one gRPC) back to back.
async fn closed_loop(target: &Target, secs: f64) -> Tally {
    let workers: Vec<JoinHandle<Tally>> = (0..4)
        .map(|w| {
            let target = target.clone();
            tokio::spawn(async move {
                let mut tally = Tally::default();
                let t = Instant::now();
                let mut i = w;
                while t.elapsed().as_secs_f64() < secs {
                    let (grpc, o) = target.call(i).await;
                    tally.add(grpc, o);
                    i += 4;
                }
                tally
            })
        })
        .collect();
    let mut tally = Tally::default();
    for w in workers {
        tally.merge(w.await.unwrap());
    }
    tally
}

/// Open loop at `rate` for `secs`: requests are started on schedule whether or not earlier
/// ones are answered. The requests (to be awaited) and how long offering them took.
async fn open_loop(
    target: &Target,
    rate: f64,
    secs: f64,
) -> (Vec<JoinHandle<(bool, Outcome)>>, f64) {
    let total = (rate * secs).round() as usize;
    let mut offered: Vec<JoinHandle<(bool, Outcome)>> = Vec::with_capacity(total);
    let started = Instant::now();
    while offered.len() < total {
        let due = ((started.elapsed().as_secs_f64() * rate) as usize).clamp(1, total);
        while offered.len() < due {
            let target = target.clone();
            let i = offered.len();
            offered.push(tokio::spawn(async move { target.call(i).await }));
        }
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    (offered, started.elapsed().as_secs_f64())
}

/// After the load has dropped the service must be back at once: sequential requests until
/// the first success (the tail of the burst may still fill the queue for a moment), then
/// every one of 20 more must succeed promptly. The requests until the first success, when it
/// came (after `load_stopped`), and the latencies of the 20.
async fn recover(target: &Target, load_stopped: Instant) -> (Tally, Duration, Vec<Duration>) {
    let mut recovery = Tally::default();
    let recovered_after = loop {
        let o = target.http().await;
        let ok = matches!(o, Outcome::Ok(_));
        recovery.add(false, o);
        if ok {
            break load_stopped.elapsed();
        }
        assert!(
            load_stopped.elapsed() < Duration::from_secs(5),
            "not recovered 5 s after the load stopped: {recovery:?}"
        );
        tokio::time::sleep(Duration::from_millis(2)).await;
    };
    let mut after = Vec::new();
    for i in 0..20 {
        match target.call(i).await.1 {
            Outcome::Ok(d) => after.push(d),
            other => panic!("after recovery, request {i}: {other:?}"),
        }
    }
    (recovery, recovered_after, after)
}

/// The peak VmRSS of a process, sampled every 50 ms until stopped.
struct RssPeak {
    sampling: Arc<AtomicBool>,
    task: JoinHandle<u64>,
}

impl RssPeak {
    fn start(pid: u32) -> RssPeak {
        let sampling = Arc::new(AtomicBool::new(true));
        let task = {
            let sampling = sampling.clone();
            tokio::spawn(async move {
                let mut peak = 0;
                while sampling.load(Ordering::Acquire) {
                    peak = peak.max(common::process::rss_kib(pid));
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                peak
            })
        };
        RssPeak { sampling, task }
    }

    /// Stops sampling; the peak (KiB).
    async fn stop(self) -> u64 {
        self.sampling.store(false, Ordering::Release);
        self.task.await.unwrap()
    }
}

/// Offer 3× the capacity measured just before: the excess is refused at once, what is admitted
/// is answered with bounded latency, memory stays bounded, and the service is back to normal as
/// soon as the load stops. The server (real binary) runs one pose per session run on one
/// inference thread, so inference, the stage that admission control protects, is the
/// bottleneck rather than HTTP or JSON; its queue holds four requests.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_at_three_times_capacity_is_refused_at_once_and_recovers() {
    let _serial = SERIAL.lock().await;
    const POSES: usize = 128;
    let server = Spawned::start(&[
        "--max-batch",
        "1",
        "--queue-capacity",
        &(4 * POSES).to_string(),
        "--max-poses-per-request",
        &POSES.to_string(),
    ]);
    let target = Target {
        http: http_client(),
        url: format!("http://{}/v1/complete", server.http),
        body: json_body(POSES, BOTH).into(),
        grpc: grpc_client(server.grpc).await,
        request: pb_copies(POSES, BOTH),
        poses: POSES,
    };
    let mut all = Tally::default();

    // Closed loop. The first 300 ms warm up (connections, allocator) and are not counted.
    all.merge(closed_loop(&target, 0.3).await);
    let measured = Instant::now();
    let capacity_phase = closed_loop(&target, 1.5).await;
    let capacity = capacity_phase.ok.len() as f64 / measured.elapsed().as_secs_f64();
    let mut closed_lat = capacity_phase.ok.clone();
    println!(
        "capacity (closed loop, 4 callers, {POSES} poses a request, both parts, max batch 1): \
         {capacity:.0} requests/s ({:.0} poses/s), p50 {:.2} ms, p99 {:.2} ms, {} refused",
        capacity * POSES as f64,
        ms(quantile(&mut closed_lat, 0.5)),
        ms(quantile(&mut closed_lat, 0.99)),
        capacity_phase.refused.len()
    );
    all.merge(capacity_phase);
    assert!(
        capacity > 10.0,
        "capacity {capacity:.1}/s is implausibly low"
    );

    // Open loop at 3× for 3 s, VmRSS sampled meanwhile; then the recovery.
    let rss_before = server.rss_kib();
    let sampler = RssPeak::start(server.pid());
    let (offered, offer_secs) = open_loop(&target, 3.0 * capacity, 3.0).await;
    let load_stopped = Instant::now();

    let (recovery, recovered_after, mut after) = recover(&target, load_stopped).await;

    let mut overload = Tally::default();
    for h in offered {
        let (grpc, o) = h.await.unwrap();
        overload.add(grpc, o);
    }
    let rss_peak = sampler.stop().await.max(rss_before);
    let rss_after = server.rss_kib();

    let n = overload.ok.len() + overload.refused.len() + overload.failed.len();
    let mut ok_lat = overload.ok.clone();
    let mut refused_lat = overload.refused.clone();
    let (ok_p50, ok_p99, ok_max) = (
        quantile(&mut ok_lat, 0.5),
        quantile(&mut ok_lat, 0.99),
        quantile(&mut ok_lat, 1.0),
    );
    let (ref_p50, ref_p99, ref_max) = (
        quantile(&mut refused_lat, 0.5),
        quantile(&mut refused_lat, 0.99),
        quantile(&mut refused_lat, 1.0),
    );
    println!(
        "offered {n} requests in {offer_secs:.2} s ({:.0}/s, {:.1}× capacity; 1 in 4 over gRPC): \
         {} answered ({:.0}/s goodput), {} refused ({:.0} %), {} failed",
        n as f64 / offer_secs,
        n as f64 / offer_secs / capacity,
        overload.ok.len(),
        overload.ok.len() as f64 / offer_secs,
        overload.refused.len(),
        100.0 * overload.refused.len() as f64 / n as f64,
        overload.failed.len()
    );
    println!(
        "admitted under overload: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        ms(ok_p50),
        ms(ok_p99),
        ms(ok_max)
    );
    println!(
        "refused under overload: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        ms(ref_p50),
        ms(ref_p99),
        ms(ref_max)
    );
    println!(
        "recovery: first success {:.1} ms after the load stopped ({} refused before it); \
         next 20 all answered, max {:.2} ms",
        ms(recovered_after),
        recovery.refused.len(),
        ms(quantile(&mut after, 1.0))
    );
    println!(
        "server VmRSS: {:.1} MiB before, {:.1} MiB peak during, {:.1} MiB after",
        mib(rss_before),
        mib(rss_peak),
        mib(rss_after)
    );

    assert!(
        overload.failed.is_empty(),
        "every offered request is answered or refused; {} were not, e.g. {:?}",
        overload.failed.len(),
        &overload.failed[..overload.failed.len().min(5)]
    );
    assert!(
        overload.refused.len() * 4 >= n,
        "at 3× capacity, the excess is refused: only {} of {n} were",
        overload.refused.len()
    );
    assert!(
        overload.http_refused > 0 && overload.grpc_refused > 0,
        "both front ends refuse: {overload:?}"
    );
    // Refusing is cheap enough that the server keeps doing useful work (no livelock); the
    // bound is low because other processes of a loaded machine take their share as well.
    assert!(
        overload.ok.len() as f64 >= 0.1 * capacity * offer_secs,
        "goodput collapsed under overload: {} answered in {offer_secs:.1} s at capacity {capacity:.0}/s",
        overload.ok.len()
    );
    assert!(
        ref_p99 < Duration::from_millis(100),
        "refusals are immediate: p99 {ref_p99:?}"
    );
    assert!(
        ok_p99 < Duration::from_secs(2) && ok_max < Duration::from_secs(5),
        "admitted requests are answered with bounded latency: p99 {ok_p99:?}, max {ok_max:?}"
    );
    assert!(
        recovered_after < Duration::from_secs(1),
        "recovered {recovered_after:?} after the load stopped"
    );
    // Memory: a queue that grew with the offered load would hold over a thousand requests
    // here, a few hundred KiB each once parsed and preprocessed (several hundred MiB); the
    // bound is generous and still far below that.
    let bound_kib = 64 * 1024;
    assert!(
        rss_peak < rss_before + bound_kib && rss_after < rss_before + bound_kib,
        "VmRSS grew from {:.1} MiB to peak {:.1} / after {:.1} MiB",
        mib(rss_before),
        mib(rss_peak),
        mib(rss_after)
    );

    // The server's books agree with the clients' and it holds no work.
    all.merge(overload);
    all.merge(recovery);
    for (i, d) in after.into_iter().enumerate() {
        all.add(i % 4 == 3, Outcome::Ok(d));
    }
    let text = assert_idle(server.http, "after the overload").await;
    let count = |transport, route, outcome| {
        metric(&text, &requests_series(transport, route, outcome)).unwrap_or(0.0) as usize
    };
    assert_eq!(count("http", "/v1/complete", "ok"), all.http_ok);
    assert_eq!(
        count("http", "/v1/complete", "overloaded"),
        all.http_refused
    );
    assert_eq!(count("grpc", "Complete", "ok"), all.grpc_ok);
    assert_eq!(count("grpc", "Complete", "overloaded"), all.grpc_refused);
    assert!(all.failed.is_empty(), "{:?}", all.failed);
}

// ---------------------------------------------------------------------------------------------
// Drain

/// What one request of the drain load came to.
#[derive(Debug)]
enum DrainOutcome {
    /// Answered (at this instant).
    Answered(Instant),
    /// 503 `shutting_down` / UNAVAILABLE: not admitted.
    Refused,
    /// Anything else: an admitted request lost its answer, or a wrong answer.
    Lost(String),
}

/// Poses per request of the drain load.
const DRAIN_POSES: usize = 512;

/// Runs `call` in a closed loop until the signal has been sent or its first outcome other
/// than an answer; every outcome.
async fn drain_caller<F: Future<Output = DrainOutcome>>(
    signalled: Arc<AtomicBool>,
    mut call: impl FnMut() -> F,
) -> Vec<DrainOutcome> {
    let mut out = Vec::new();
    while !signalled.load(Ordering::Acquire) {
        let o = call().await;
        let stop = !matches!(o, DrainOutcome::Answered(_));
        out.push(o);
        if stop {
            break;
        }
    }
    out
}

/// One `POST /v1/complete` of the drain load.
async fn drain_http_call(client: &Client, url: &str, body: Bytes) -> DrainOutcome {
    let r = client
        .post(url)
        .header("content-type", "application/json")
        .body(body)
        .send()
        .await;
    let r = match r {
        Err(e) => return DrainOutcome::Lost(format!("HTTP: {e}")),
        Ok(r) => r,
    };
    let status = r.status();
    match r.json::<Value>().await {
        Err(e) => DrainOutcome::Lost(format!("HTTP {status} body: {e}")),
        Ok(v)
            if status == StatusCode::OK
                && v["poses"].as_array().map(Vec::len) == Some(DRAIN_POSES) =>
        {
            DrainOutcome::Answered(Instant::now())
        }
        Ok(v)
            if status == StatusCode::SERVICE_UNAVAILABLE
                && v["error"]["code"] == "shutting_down" =>
        {
            DrainOutcome::Refused
        }
        Ok(v) => DrainOutcome::Lost(format!("HTTP {status}: {v:.200}")),
    }
}

/// One unary `Complete` of the drain load.
async fn drain_grpc_call(c: &mut PoseCompletionClient<Channel>) -> DrainOutcome {
    match c.complete(pb_copies(DRAIN_POSES, BOTH)).await {
        Ok(r) if r.get_ref().poses.len() == DRAIN_POSES => DrainOutcome::Answered(Instant::now()),
        Ok(r) => DrainOutcome::Lost(format!("{} poses", r.get_ref().poses.len())),
        Err(s) if s.code() == Code::Unavailable => DrainOutcome::Refused,
        Err(s) => DrainOutcome::Lost(format!("gRPC: {s:?}")),
    }
}

/// What the stream of the drain load saw: frames sent, the answers (frame id, result or
/// error code, when) and how the stream ended.
type StreamSeen = (
    u64,
    Vec<(u64, Result<(), i32>, Instant)>,
    Result<(), tonic::Status>,
);

/// A stream with two frames in flight at all times, until the signal.
async fn drain_stream(
    mut c: PoseCompletionClient<Channel>,
    signalled: Arc<AtomicBool>,
) -> StreamSeen {
    let (tx, rx) = mpsc::channel(4);
    let mut answers = c
        .complete_stream(ReceiverStream::new(rx))
        .await
        .expect("stream")
        .into_inner();
    let frame = |id| CompleteStreamRequest {
        frame_id: id,
        request: Some(pb_copies(DRAIN_POSES / 4, BOTH)),
    };
    let mut sent = 0u64;
    for _ in 0..2 {
        tx.send(frame(sent)).await.unwrap();
        sent += 1;
    }
    let mut got: Vec<(u64, Result<(), i32>, Instant)> = Vec::new();
    let end = loop {
        match answers.message().await {
            Ok(Some(a)) => {
                let r = match a.result {
                    Some(FrameResult::Response(r)) if r.poses.len() == DRAIN_POSES / 4 => Ok(()),
                    Some(FrameResult::Error(e)) => Err(e.code),
                    other => panic!("frame {}: {other:?}", a.frame_id),
                };
                got.push((a.frame_id, r, Instant::now()));
                if !signalled.load(Ordering::Acquire) && tx.send(frame(sent)).await.is_ok() {
                    sent += 1;
                }
            }
            Ok(None) => break Ok(()),
            Err(s) => break Err(s),
        }
    };
    drop(tx);
    (sent, got, end)
}

/// What the readiness probe saw.
#[derive(Debug, PartialEq, Clone, Copy)]
enum Probe {
    Ready,
    Draining,
    Closed,
    Other,
}

/// What was seen from outside while the server drained.
struct DrainProbes {
    /// Each readiness probe and when (after the signal).
    probes: Vec<(Probe, Duration)>,
    /// New requests refused with 503 while draining.
    posts_refused: usize,
    /// gRPC health checks answered NOT_SERVING while draining.
    health_not_serving: usize,
}

/// From the signal until the HTTP listener closes: readiness on fresh connections and, while
/// draining, a new request and gRPC health.
async fn probe_drain(
    server: &Spawned,
    health: &mut HealthClient<Channel>,
    killed: Instant,
    drain_timeout: Duration,
) -> DrainProbes {
    let probe_client = fresh_connection_client();
    let url = format!("http://{}/v1/complete", server.http);
    let small = json_body(1, BOTH);
    let mut seen = DrainProbes {
        probes: Vec::new(),
        posts_refused: 0,
        health_not_serving: 0,
    };
    loop {
        let p = match probe_client
            .get(format!("http://{}/readyz", server.http))
            .send()
            .await
        {
            Ok(r) if r.status() == StatusCode::OK => Probe::Ready,
            Ok(r) if r.status() == StatusCode::SERVICE_UNAVAILABLE => Probe::Draining,
            Ok(r) => panic!("/readyz answered {}", r.status()),
            Err(e) if e.is_connect() => Probe::Closed,
            Err(_) => Probe::Other,
        };
        seen.probes.push((p, killed.elapsed()));
        if p == Probe::Closed {
            return seen;
        }
        if p == Probe::Draining {
            if let Ok(r) = probe_client
                .post(&url)
                .header("content-type", "application/json")
                .body(small.clone())
                .send()
                .await
                && r.status() == StatusCode::SERVICE_UNAVAILABLE
            {
                seen.posts_refused += 1;
            }
            if let Ok(r) = health
                .check(HealthCheckRequest {
                    service: sdr_gain::grpc::SERVICE_NAME.into(),
                })
                .await
                && r.get_ref().status == 2
            {
                seen.health_not_serving += 1;
            }
        }
        assert!(
            killed.elapsed() < drain_timeout + Duration::from_secs(5),
            "the HTTP listener is still open {:?} after SIGTERM",
            killed.elapsed()
        );
    }
}

/// The unary callers' outcomes, counted.
#[derive(Default)]
struct UnaryTally {
    answered: usize,
    answered_after_signal: usize,
    refused: usize,
    lost: Vec<String>,
}

async fn tally_unary(workers: Vec<JoinHandle<Vec<DrainOutcome>>>, killed: Instant) -> UnaryTally {
    let mut t = UnaryTally::default();
    for w in workers {
        for o in w.await.unwrap() {
            match o {
                DrainOutcome::Answered(at) => {
                    t.answered += 1;
                    if at > killed {
                        t.answered_after_signal += 1;
                    }
                }
                DrainOutcome::Refused => t.refused += 1,
                DrainOutcome::Lost(e) => t.lost.push(e),
            }
        }
    }
    t
}

/// The stream: every frame read is answered in order (with its result, or UNAVAILABLE when
/// read after the drain began), then the stream ends with UNAVAILABLE.
fn assert_stream_drained((sent, frames, end): &StreamSeen) {
    for (i, (id, r, _)) in frames.iter().enumerate() {
        assert_eq!(*id, i as u64, "stream answers in order, none skipped");
        assert!(
            r.is_ok() || *r == Err(Code::Unavailable as i32),
            "frame {id}: {r:?}"
        );
    }
    assert!(
        frames.len() as u64 + 2 >= *sent,
        "only the (at most two) frames in flight may go unread: {} of {sent} answered",
        frames.len()
    );
    match end {
        Err(s) => assert_eq!(s.code(), Code::Unavailable, "{s:?}"),
        Ok(()) => panic!("the stream ends with UNAVAILABLE, not OK"),
    }
}

/// Readiness goes false before the listener closes, and never comes back; new work and gRPC
/// health see the drain.
fn assert_readiness_drained(seen: &DrainProbes) {
    let probes = &seen.probes;
    let first_draining = probes.iter().find(|p| p.0 == Probe::Draining).map(|p| p.1);
    let first_closed = probes.iter().find(|p| p.0 == Probe::Closed).map(|p| p.1);
    let (Some(d), Some(c)) = (first_draining, first_closed) else {
        panic!("readiness never seen draining before the listener closed: {probes:?}")
    };
    assert!(d < c, "{probes:?}");
    let flipped = probes.iter().position(|p| p.0 != Probe::Ready).unwrap();
    assert!(
        probes[flipped..].iter().all(|p| p.0 != Probe::Ready),
        "ready again after draining began: {probes:?}"
    );
    assert_eq!(probes[flipped].0, Probe::Draining, "{probes:?}");
    assert!(
        seen.posts_refused >= 1,
        "new work was refused with 503 while draining"
    );
    assert!(
        seen.health_not_serving >= 1,
        "gRPC health was NOT_SERVING while draining"
    );
}

/// SIGTERM while HTTP, gRPC unary and gRPC stream callers keep the queue full: every admitted
/// request is answered, readiness (HTTP and gRPC health) goes false while the listener still
/// accepts, new work is refused with 503 / UNAVAILABLE, and the process exits 0 well within
/// the drain timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_under_load_answers_admitted_work_then_exits_zero() {
    let _serial = SERIAL.lock().await;
    const DRAIN_TIMEOUT: Duration = Duration::from_secs(5);
    // One pose per session run: a request is ~1000 session runs, so work is really queued
    // and in flight when the signal comes.
    let mut server = Spawned::start(&[
        "--max-batch",
        "1",
        "--drain-timeout-ms",
        &DRAIN_TIMEOUT.as_millis().to_string(),
    ]);
    let url = format!("http://{}/v1/complete", server.http);
    let signalled = Arc::new(AtomicBool::new(false));
    let body = Bytes::from(json_body(DRAIN_POSES, BOTH));

    // Four HTTP callers and two gRPC unary callers, closed loop; each stops at its first
    // refusal or once the signal has been sent.
    let mut workers: Vec<JoinHandle<Vec<DrainOutcome>>> = Vec::new();
    for _ in 0..4 {
        let (client, url, body) = (http_client(), url.clone(), body.clone());
        workers.push(tokio::spawn(drain_caller(signalled.clone(), move || {
            let (client, url, body) = (client.clone(), url.clone(), body.clone());
            async move { drain_http_call(&client, &url, body).await }
        })));
    }
    for _ in 0..2 {
        let c = grpc_client(server.grpc).await;
        workers.push(tokio::spawn(drain_caller(signalled.clone(), move || {
            let mut c = c.clone();
            async move { drain_grpc_call(&mut c).await }
        })));
    }
    let stream_worker = tokio::spawn(drain_stream(
        grpc_client(server.grpc).await,
        signalled.clone(),
    ));
    // gRPC health on one channel, for the probe.
    let mut health = HealthClient::new(channel(server.grpc).await);

    // Let the load run, then signal while at least four requests' poses are admitted.
    tokio::time::sleep(Duration::from_millis(500)).await;
    metrics_until(
        server.http,
        Duration::from_secs(10),
        "queued work before the signal",
        |t| metric_of(t, QUEUE_DEPTH) >= (4 * DRAIN_POSES) as f64,
    )
    .await;
    let rss = server.rss_kib();
    signalled.store(true, Ordering::Release);
    let killed = Instant::now();
    server.sigterm();

    let seen = probe_drain(&server, &mut health, killed, DRAIN_TIMEOUT).await;
    let status = server
        .wait_exit(DRAIN_TIMEOUT + Duration::from_secs(5))
        .await;
    let exited = killed.elapsed();
    let unary = tally_unary(workers, killed).await;
    let stream = stream_worker.await.unwrap();

    let probes = &seen.probes;
    let first_draining = probes.iter().find(|p| p.0 == Probe::Draining).map(|p| p.1);
    let first_closed = probes.iter().find(|p| p.0 == Probe::Closed).map(|p| p.1);
    let drained_in_ms = server
        .logs()
        .iter()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .find(|v| v["message"] == "stopped")
        .and_then(|v| v["drained_in_ms"].as_u64());
    println!(
        "SIGTERM with ≥ {} poses queued (server VmRSS {:.1} MiB): unary {} answered \
         ({} of them after the signal), {} refused; stream {} of \
         {} frames answered, ended with {:?}",
        4 * DRAIN_POSES,
        mib(rss),
        unary.answered,
        unary.answered_after_signal,
        unary.refused,
        stream.1.len(),
        stream.0,
        stream.2.as_ref().map_err(|s| s.code())
    );
    println!(
        "readiness 503 first seen {:.1} ms after SIGTERM, listener closed at {:.1} ms; \
         {} readiness probes ({} draining), {} new requests refused with 503, gRPC \
         health NOT_SERVING {}×; exit {status:?} {:.1} ms after SIGTERM \
         (server: drained in {drained_in_ms:?} ms; drain timeout {DRAIN_TIMEOUT:?})",
        first_draining.map(ms).unwrap_or(f64::NAN),
        first_closed.map(ms).unwrap_or(f64::NAN),
        probes.len(),
        probes.iter().filter(|p| p.0 == Probe::Draining).count(),
        seen.posts_refused,
        seen.health_not_serving,
        ms(exited)
    );

    assert!(
        unary.lost.is_empty(),
        "admitted requests lost: {:?}",
        unary.lost
    );
    assert!(
        unary.answered_after_signal >= 1,
        "work admitted before the signal was answered after it"
    );
    assert_stream_drained(&stream);
    assert_readiness_drained(&seen);
    let status = status.unwrap_or_else(|| panic!("still running {exited:?} after SIGTERM"));
    assert_eq!(status.code(), Some(0), "exit status {status}");
    assert!(exited < DRAIN_TIMEOUT, "exited {exited:?} after SIGTERM");
    assert!(
        !server
            .logs()
            .iter()
            .any(|l| l.contains("drain timeout reached")),
        "the drain finished before its timeout"
    );
}

/// SIGTERM as soon as the server says it is serving (its "serving" log line) starts the
/// drain: the signal handlers are in place before the listeners answer, so the process exits
/// 0 instead of dying of the signal.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_right_after_serving_drains_and_exits_zero() {
    let _serial = SERIAL.lock().await;
    for _ in 0..5 {
        let mut server = Spawned::start(&["--drain-timeout-ms", "1000"]);
        server.sigterm();
        let status = server
            .wait_exit(Duration::from_secs(6))
            .await
            .expect("exits after SIGTERM");
        assert_eq!(status.code(), Some(0), "exit status {status}");
    }
}

/// A connection stuck half-way through its request body cannot be finished by a graceful
/// drain: the process still exits 0 at the drain timeout (cutting it), and an idle stream is
/// ended with UNAVAILABLE at once rather than holding the drain.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stuck_client_cannot_hold_the_exit_past_the_drain_timeout() {
    let _serial = SERIAL.lock().await;
    const DRAIN_TIMEOUT: Duration = Duration::from_millis(1000);
    let mut server =
        Spawned::start(&["--drain-timeout-ms", &DRAIN_TIMEOUT.as_millis().to_string()]);
    // Half a body, then silence, on an open connection.
    let mut stuck = tokio::net::TcpStream::connect(server.http).await.unwrap();
    let body = json_body(4, BODY);
    let req = raw_request(&body);
    stuck
        .write_all(&req[..req.len() - body.len() / 2])
        .await
        .unwrap();
    // An open stream with nothing sent.
    let mut c = grpc_client(server.grpc).await;
    let (tx, rx) = mpsc::channel::<CompleteStreamRequest>(1);
    let mut idle_stream = c
        .complete_stream(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    // The server is otherwise fine.
    let r = http_client()
        .post(format!("http://{}/v1/complete", server.http))
        .header("content-type", "application/json")
        .body(json_body(1, BODY))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);

    let killed = Instant::now();
    server.sigterm();
    let end = tokio::time::timeout(DRAIN_TIMEOUT, idle_stream.message())
        .await
        .expect("the idle stream is ended while draining");
    let stream_ended = killed.elapsed();
    assert_eq!(
        end.expect_err("ends with a status").code(),
        Code::Unavailable
    );
    let status = server
        .wait_exit(DRAIN_TIMEOUT + Duration::from_secs(5))
        .await;
    let exited = killed.elapsed();
    // The stuck connection was cut: EOF or reset, not left open.
    let mut buf = [0u8; 1024];
    let cut = tokio::time::timeout(Duration::from_secs(2), stuck.read(&mut buf)).await;
    println!(
        "stuck client: idle stream ended {:.1} ms after SIGTERM; exit {status:?} {:.1} ms after \
         SIGTERM (drain timeout {DRAIN_TIMEOUT:?}); stuck connection then reads {cut:?}",
        ms(stream_ended),
        ms(exited)
    );
    let status = status.unwrap_or_else(|| panic!("still running {exited:?} after SIGTERM"));
    assert_eq!(status.code(), Some(0), "exit status {status}");
    // run() returns at the drain timeout; allow process teardown on a loaded machine.
    assert!(
        exited < DRAIN_TIMEOUT + Duration::from_secs(1),
        "exited {exited:?} after SIGTERM, drain timeout {DRAIN_TIMEOUT:?}"
    );
    assert!(
        matches!(cut, Ok(Ok(0)) | Ok(Err(_))),
        "the stuck connection is closed: {cut:?}"
    );
    assert!(
        server
            .logs()
            .iter()
            .any(|l| l.contains("drain timeout reached")),
        "the server says it cut connections at the drain timeout"
    );
    drop(tx);
}

// ---------------------------------------------------------------------------------------------
// Slow and vanished clients

/// A client that pipelines requests and never reads the answers: the server stops reading
/// from it once its answers cannot be written (it does not compute without bound for it),
/// holds no inference work for it, and everyone else is served promptly.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_that_stops_reading_blocks_nobody() {
    let _serial = SERIAL.lock().await;
    let server = start(TestConfig {
        max_poses: 1024,
        max_body_bytes: 4 * 1024 * 1024,
        ..TestConfig::default()
    })
    .await;
    const POSES: usize = 512;
    const PIPELINED: usize = 128;
    let req = raw_request(&json_body(POSES, BOTH));
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.set_recv_buffer_size(4096).unwrap();
    let slow = socket.connect(server.http).await.unwrap();
    let (slow_read, mut slow_write) = slow.into_split();
    let writer = tokio::spawn(async move {
        for _ in 0..PIPELINED {
            if slow_write.write_all(&req).await.is_err() {
                break;
            }
        }
        slow_write
    });

    let ok = requests_series("http", "/v1/complete", "ok");
    metrics_until(
        server.http,
        Duration::from_secs(10),
        "the first answer",
        |t| metric(t, &ok).unwrap_or(0.0) >= 1.0,
    )
    .await;
    let processed = metric_settles(
        server.http,
        &ok,
        Duration::from_millis(500),
        Duration::from_secs(20),
    )
    .await as usize;
    println!(
        "non-reading client: {PIPELINED} requests pipelined ({POSES} poses each), the server \
         computed {processed} and then waited"
    );
    assert!(
        processed < PIPELINED,
        "the server stops reading a client that does not read its answers"
    );
    assert_idle(server.http, "while the non-reading client is connected").await;

    // Everyone else is served promptly meanwhile, over HTTP and gRPC.
    let client = http_client();
    let url = server.url("/v1/complete");
    let mut lat = Vec::new();
    for _ in 0..20 {
        let t = Instant::now();
        let r = client
            .post(&url)
            .header("content-type", "application/json")
            .body(json_body(8, BOTH))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK);
        r.bytes().await.unwrap();
        lat.push(t.elapsed());
    }
    let mut grpc = grpc_client(server.grpc).await;
    let t = Instant::now();
    grpc.complete(pb_copies(8, BOTH)).await.expect("gRPC ok");
    let grpc_lat = t.elapsed();
    let worst = quantile(&mut lat, 1.0);
    println!(
        "meanwhile: 20 HTTP requests, max {:.2} ms; gRPC {:.2} ms",
        ms(worst),
        ms(grpc_lat)
    );
    assert!(worst < Duration::from_secs(2) && grpc_lat < Duration::from_secs(2));

    // It goes away without reading: nothing is left behind.
    writer.abort();
    drop(slow_read);
    let _ = writer.await;
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert_idle(server.http, "after the non-reading client left").await;
    let r = client
        .post(&url)
        .header("content-type", "application/json")
        .body(json_body(1, BOTH))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    server.stop().await.unwrap();
}

/// A stream whose caller keeps sending frames but never reads the answers: the server reads
/// and computes a bounded number of frames ahead, holds no queued work for it, serves others
/// promptly, and cleans up when the caller goes away.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_that_stops_reading_is_bounded() {
    let _serial = SERIAL.lock().await;
    let server = start(TestConfig::default()).await;
    const FRAMES: usize = 5000;
    let yielded = Arc::new(AtomicUsize::new(0));
    let frames = {
        let yielded = yielded.clone();
        tokio_stream::iter((0..FRAMES as u64).map(move |i| {
            yielded.fetch_add(1, Ordering::Relaxed);
            CompleteStreamRequest {
                frame_id: i,
                request: Some(pb_copies(8, BOTH)),
            }
        }))
    };
    let mut c = grpc_client(server.grpc).await;
    let answers = c
        .complete_stream(frames)
        .await
        .expect("stream")
        .into_inner();
    let series = requests_series("grpc", "CompleteStream", "ok");
    metrics_until(
        server.http,
        Duration::from_secs(10),
        "the first frame",
        |t| metric(t, &series).unwrap_or(0.0) >= 1.0,
    )
    .await;
    let computed = metric_settles(
        server.http,
        &series,
        Duration::from_millis(500),
        Duration::from_secs(20),
    )
    .await as usize;
    let sent = yielded.load(Ordering::Relaxed);
    println!(
        "non-reading stream: {FRAMES} frames offered, {sent} taken by the client's transport, \
         {computed} computed by the server, then it waited"
    );
    assert!(
        computed < FRAMES / 2,
        "the server computes a bounded number of frames ahead of the reader"
    );
    assert_idle(server.http, "while the stream is stalled").await;

    let mut other = grpc_client(server.grpc).await;
    let t = Instant::now();
    other.complete(pb_copies(8, BOTH)).await.expect("ok");
    let lat = t.elapsed();
    println!("meanwhile another caller: {:.2} ms", ms(lat));
    assert!(lat < Duration::from_secs(2));

    drop(answers);
    drop(c);
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_idle(server.http, "after the stream was dropped").await;
    let after = metric_settles(
        server.http,
        &series,
        Duration::from_millis(300),
        Duration::from_secs(10),
    )
    .await as usize;
    println!("after the stream was dropped: {after} frames computed in all");
    assert!(after < FRAMES / 2, "{after}");
    other.complete(pb_copies(1, BOTH)).await.expect("ok");
    server.stop().await.unwrap();
}

/// How long the inference thread of [`held_queue`] holds each batch open.
const WINDOW: Duration = Duration::from_millis(1000);

/// A server whose inference thread holds each batch open for [`WINDOW`] (so that work queued
/// behind a first large request certainly waits), with room for large requests.
fn held_queue() -> TestConfig {
    TestConfig {
        batcher: BatcherConfig {
            max_batch: 4096,
            max_wait: WINDOW,
            queue_capacity: 8192,
            ..BatcherConfig::default()
        },
        max_poses: 1024,
        max_body_bytes: 4 * 1024 * 1024,
        // two parts, so that "the head model never ran" is an exact check
        model: common::paper_model_dir(),
        ..TestConfig::default()
    }
}

/// Callers that vanish while their work waits in the queue: a raw HTTP client that closes its
/// connection after sending, one that closes half-way through its body, a gRPC call that is
/// cancelled, and a stream abandoned after half of its frames were answered. None of their
/// queued poses reaches the model, their queue capacity is released, and the server goes on.
///
/// The inference thread holds each batch open for 1 s (`max_wait`) behind a large body-only
/// request, so the victims' head-only work is certainly still queued when they vanish.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn vanished_clients_leave_no_work_behind() {
    let _serial = SERIAL.lock().await;
    let server = start(held_queue()).await;
    let url = server.url("/v1/complete");
    let admitted = |t: &str| metric_of(t, PREPROCESSED) as usize;

    // The stream's first half: two body-only frames, both answered.
    let mut sc = grpc_client(server.grpc).await;
    let (stream_tx, rx) = mpsc::channel(8);
    let mut stream_rx = sc
        .complete_stream(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    for i in 0..2 {
        stream_tx
            .send(CompleteStreamRequest {
                frame_id: i,
                request: Some(pb_copies(4, BODY)),
            })
            .await
            .unwrap();
    }
    for i in 0..2 {
        let a = stream_rx.message().await.unwrap().expect("answer");
        assert_eq!(a.frame_id, i);
        assert!(matches!(a.result, Some(FrameResult::Response(_))), "{a:?}");
    }

    // The blocker: 512 body-only poses, opening a batch the inference thread holds for 1 s.
    let blocker = {
        let (client, url) = (http_client(), url.clone());
        tokio::spawn(async move {
            let r = client
                .post(&url)
                .header("content-type", "application/json")
                .body(json_body(512, BODY))
                .send()
                .await
                .unwrap();
            (r.status(), Instant::now())
        })
    };
    let opened = Instant::now();
    metrics_until(
        server.http,
        Duration::from_secs(5),
        "the blocker queued",
        |t| admitted(t) == 3 && metric_of(t, QUEUE_DEPTH) == 512.0,
    )
    .await;

    // Victim 1: raw HTTP, the whole request sent, then the connection closed.
    let mut v1 = tokio::net::TcpStream::connect(server.http).await.unwrap();
    v1.write_all(&raw_request(&json_body(64, HEAD)))
        .await
        .unwrap();
    metrics_until(
        server.http,
        Duration::from_secs(5),
        "victim 1 queued",
        |t| admitted(t) == 4,
    )
    .await;
    drop(v1);
    // Victim 2: raw HTTP, closed half-way through the body (never admitted).
    let mut v2 = tokio::net::TcpStream::connect(server.http).await.unwrap();
    let req = raw_request(&json_body(64, HEAD));
    v2.write_all(&req[..req.len() / 2]).await.unwrap();
    tokio::time::sleep(Duration::from_millis(20)).await;
    drop(v2);
    // Victim 3: a gRPC call, cancelled by its caller.
    let v3 = {
        let mut c = grpc_client(server.grpc).await;
        tokio::spawn(async move { c.complete(pb_copies(64, HEAD)).await })
    };
    metrics_until(
        server.http,
        Duration::from_secs(5),
        "victim 3 queued",
        |t| admitted(t) == 5,
    )
    .await;
    v3.abort();
    // Victim 4: the stream's second half, three head-only frames, then the caller is gone.
    for i in 2..5 {
        stream_tx
            .send(CompleteStreamRequest {
                frame_id: i,
                request: Some(pb_copies(64, HEAD)),
            })
            .await
            .unwrap();
    }
    metrics_until(
        server.http,
        Duration::from_secs(5),
        "victim 4 queued",
        |t| admitted(t) == 8,
    )
    .await;
    drop(stream_tx);
    drop(stream_rx);
    drop(sc);
    let vanished = opened.elapsed();
    assert!(
        !blocker.is_finished(),
        "the test needs the batch still held when the victims vanish ({vanished:?} after it \
         opened); this machine is too slow for a {WINDOW:?} window"
    );

    let (status, answered_at) = blocker.await.unwrap();
    assert_eq!(status, StatusCode::OK);
    println!(
        "victims vanished {:.1} ms into the {WINDOW:?} batch window; the blocker was answered \
         at {:.1} ms",
        ms(vanished),
        ms(answered_at - opened)
    );
    let text = assert_idle(server.http, "after the victims vanished").await;
    let cancelled = metric_of(&text, CANCELLED);
    println!(
        "cancelled jobs {cancelled}; head rows run {}; body rows run {}",
        metric_of(&text, HEAD_ROWS),
        metric_of(&text, BODY_ROWS)
    );
    assert_eq!(
        metric_of(&text, HEAD_RUNS),
        0.0,
        "no victim's pose reached the model"
    );
    assert_eq!(metric_of(&text, HEAD_IMPUTED), 0.0);
    assert_eq!(
        metric_of(&text, BODY_ROWS),
        (2 * 4 + 512) as f64,
        "exactly the answered body poses were run"
    );
    assert_eq!(
        cancelled, 5.0,
        "one HTTP job, one gRPC job and three stream frames dropped from the queue"
    );

    // The server goes on: a request with one head-only and one body-only pose is answered,
    // and the head model runs for it (the metric that stayed 0 above does move).
    let r = http_client()
        .post(&url)
        .header("content-type", "application/json")
        .body(serde_json::to_vec(&json!({"poses": [pose_json(HEAD), pose_json(BODY)]})).unwrap())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    let text = assert_idle(server.http, "after a normal request").await;
    assert_eq!(metric_of(&text, HEAD_ROWS), 1.0);
    server.stop().await.unwrap();
}

// ---------------------------------------------------------------------------------------------
// Deadlines

/// gRPC deadlines shorter than the queue wait: answered DEADLINE_EXCEEDED at the deadline, not
/// after the wait, and their poses never reach the model; a queued call with a long enough
/// deadline is answered normally.
///
/// The inference thread holds its batch open for 1 s behind a large body-only call, so the
/// head-only deadline calls certainly wait in the queue longer than they allow.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadline_shorter_than_queue_wait_is_exceeded_and_not_run() {
    let _serial = SERIAL.lock().await;
    let server = start(held_queue()).await;
    let ch = channel(server.grpc).await;
    let admitted = |t: &str| metric_of(t, PREPROCESSED) as usize;

    let call = |poses: usize, missing: &'static [usize], timeout: Option<Duration>| {
        let mut c = PoseCompletionClient::new(ch.clone());
        tokio::spawn(async move {
            let mut req = tonic::Request::new(pb_copies(poses, missing));
            if let Some(t) = timeout {
                req.set_timeout(t);
            }
            let t = Instant::now();
            let r = c.complete(req).await;
            (r.map(|r| r.into_inner().poses.len()), t.elapsed())
        })
    };
    let blocker = call(256, BODY, None);
    metrics_until(
        server.http,
        Duration::from_secs(5),
        "the blocker queued",
        |t| admitted(t) == 1 && metric_of(t, QUEUE_DEPTH) == 256.0,
    )
    .await;
    let raw = |poses: usize, timeout_ms: u64| {
        let addr = server.grpc;
        tokio::spawn(async move {
            raw_grpc_complete(
                addr,
                &pb_copies(poses, HEAD),
                Duration::from_millis(timeout_ms),
            )
            .await
        })
    };
    let short1 = raw(32, 200);
    let short2 = raw(64, 300);
    let patient = call(16, BODY, Some(Duration::from_secs(20)));
    metrics_until(server.http, Duration::from_secs(5), "all queued", |t| {
        admitted(t) == 4
    })
    .await;

    let a1 = short1.await.unwrap();
    let a2 = short2.await.unwrap();
    let (rb, tb) = blocker.await.unwrap();
    let (rp, tp) = patient.await.unwrap();
    println!(
        "deadlines 200 ms and 300 ms answered by the server after {:.1} ms and {:.1} ms \
         (status {} {:?}, {} {:?}); queued calls without (or with a long) deadline answered \
         after {:.1} ms and {:.1} ms",
        ms(a1.elapsed),
        ms(a2.elapsed),
        a1.status,
        a1.message,
        a2.status,
        a2.message,
        ms(tb),
        ms(tp)
    );
    for a in [&a1, &a2] {
        assert_eq!(a.status, Code::DeadlineExceeded as i32, "{a:?}");
        assert!(
            a.elapsed < Duration::from_millis(800) && a.elapsed < tb,
            "answered at its deadline ({:?}), not after the queue wait ({tb:?})",
            a.elapsed
        );
    }
    assert_eq!(*rb.as_ref().expect("blocker answered"), 256);
    assert_eq!(*rp.as_ref().expect("long deadline answered"), 16);

    let text = assert_idle(server.http, "after the deadlines").await;
    println!(
        "head rows run {}, body rows run {}, cancelled jobs {}",
        metric_of(&text, HEAD_ROWS),
        metric_of(&text, BODY_ROWS),
        metric_of(&text, CANCELLED)
    );
    assert_eq!(
        metric(
            &text,
            &requests_series("grpc", "Complete", "deadline_exceeded")
        ),
        Some(2.0)
    );
    assert_eq!(
        metric_of(&text, HEAD_RUNS),
        0.0,
        "expired calls never reach the model"
    );
    assert_eq!(metric_of(&text, HEAD_IMPUTED), 0.0);
    assert_eq!(metric_of(&text, BODY_ROWS), (256 + 16) as f64);
    assert_eq!(
        metric_of(&text, CANCELLED),
        2.0,
        "both expired jobs dropped"
    );

    // The head model does run for a call that allows the time.
    let a = raw(1, 20_000).await.unwrap();
    assert_eq!(a.status, 0, "{a:?}");
    assert_eq!(a.response.expect("response").poses.len(), 1);
    let text = assert_idle(server.http, "after a head-only call").await;
    assert_eq!(metric_of(&text, HEAD_ROWS), 1.0);
    server.stop().await.unwrap();
}
