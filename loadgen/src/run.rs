//! One run: sets up the timeline, the recorder, the memory sampler and the soak windows,
//! drives the chosen protocol in the chosen loop, waits for the last answers and assembles
//! the report.

use std::{
    sync::{
        Arc, Mutex,
        atomic::{AtomicU64, Ordering},
    },
    time::{Duration, Instant},
};

use bytes::Bytes;
use tokio::{sync::mpsc, task::JoinHandle};
use tonic::transport::Channel;

use crate::{
    cli::{Mode, Protocol, Settings},
    encode::Bodies,
    grpc_client::{self, UnaryTarget},
    http_client::HttpTarget,
    poses::PoseSet,
    record::{self, Recorder, Shared as RecShared},
    report::{
        Achieved, Concurrency, Drift, Report, Requests, ScheduleReport, SettingsReport, window_line,
    },
    rss::{self, RssReport, Samples},
    schedule::{self, Schedule, Timeline},
    stream::{self, Feed, StreamConn},
    unary::{self, InFlight},
};

/// Time between setting up and the first request, so every task is running when the
/// schedule starts.
const LEAD: Duration = Duration::from_millis(20);

/// What a run needs besides the settings.
pub struct Inputs {
    /// The poses (for the report).
    pub poses: PoseSet,
    /// The pre-encoded bodies.
    pub bodies: Bodies,
}

/// What the drivers of a run share.
struct Shared {
    /// The run's phases.
    tl: Timeline,
    /// The open-loop schedule (none in the closed loop).
    schedule: Option<Schedule>,
    /// The pre-encoded bodies.
    bodies: Arc<[Bytes]>,
    /// Answers and errors.
    rec: RecShared,
    /// Requests in flight.
    flight: Arc<InFlight>,
    /// Connections opened.
    opened: Arc<AtomicU64>,
}

impl Shared {
    /// Starts the open-loop ticker feeding `lanes` (one per driver).
    fn start_ticker(
        &self,
        lanes: Vec<mpsc::UnboundedSender<schedule::Tick>>,
    ) -> Result<(), String> {
        let sch = self
            .schedule
            .ok_or("internal: no schedule in the closed loop")?;
        schedule::spawn_ticker(sch, self.tl.measure_end, lanes)
            .map(drop)
            .map_err(|e| format!("cannot start the schedule timer: {e}"))
    }
}

/// Runs the load and returns its report.
pub async fn run(settings: Settings, inputs: Inputs) -> Result<Report, String> {
    let s = &settings;
    let tl = Timeline::new(Instant::now() + LEAD, s.warmup, s.duration, s.timeout);
    let shared = Shared {
        tl,
        schedule: match s.mode {
            Mode::Open { rate, .. } => Some(Schedule::new(tl.t0, rate)),
            Mode::Closed { .. } => None,
        },
        bodies: inputs.bodies.list.clone().into(),
        rec: Arc::new(Mutex::new(Recorder::new(tl, s.report_interval.is_some()))),
        flight: Arc::new(InFlight::default()),
        opened: Arc::new(AtomicU64::new(0)),
    };
    let monitors = Monitors::start(s, &shared);
    drive(s, &shared).await?;
    let rss = monitors.finish(s, &shared).await;
    Ok(report(s, &inputs, &shared, rss))
}

/// The memory sampler and the soak-window reporter of a run.
struct Monitors {
    /// VmRSS samples of the server.
    samples: Arc<Mutex<Samples>>,
    /// The sampler task (with `--pid`).
    sampler: Option<JoinHandle<()>>,
    /// The window reporter task (with `--report-interval`).
    reporter: Option<JoinHandle<()>>,
}

impl Monitors {
    /// Starts sampling the server's memory (`--pid`) and closing soak windows
    /// (`--report-interval`).
    fn start(s: &Settings, shared: &Shared) -> Monitors {
        let samples = Arc::new(Mutex::new(Samples::default()));
        let sampler = s.pid.map(|pid| {
            lock(&samples).add(rss::read_kib(pid));
            tokio::spawn(rss::sample_every_second(pid, samples.clone()))
        });
        let reporter = s.report_interval.map(|interval| {
            println!(
                "sdr-gain-load: soak windows every {} s after {} s of warm-up (requests counted when answered)",
                interval.as_secs_f64(),
                s.warmup.as_secs_f64()
            );
            tokio::spawn(windows(shared.rec.clone(), shared.tl, interval, s.pid))
        });
        Monitors {
            samples,
            sampler,
            reporter,
        }
    }

    /// After the load: closes the last soak window, takes the last memory sample and stops
    /// sampling; the memory report (with `--pid`).
    async fn finish(self, s: &Settings, shared: &Shared) -> Option<RssReport> {
        if let Some(r) = self.reporter {
            let _ = r.await;
        }
        let end_rss = s.pid.map(rss::read_kib);
        if let Some(interval) = s.report_interval {
            let mut r = record::lock(&shared.rec);
            let at = r
                .window_started()
                .map_or(shared.tl.measure_end, |w| w.max(shared.tl.measure_end));
            r.finish_windows(
                at,
                interval / 2,
                end_rss.as_ref().and_then(|x| x.clone().ok()).map(rss::mib),
            );
        }
        if let Some(task) = self.sampler {
            task.abort();
        }
        if let Some(sample) = end_rss {
            lock(&self.samples).add(sample);
        }
        s.pid.map(|pid| RssReport::of(pid, &lock(&self.samples)))
    }
}

/// Drives the chosen protocol in the chosen loop until the run is over.
async fn drive(s: &Settings, shared: &Shared) -> Result<(), String> {
    let connections = connections(s.mode);
    match s.protocol {
        Protocol::Http => {
            let url = s.http.clone().ok_or("internal: no HTTP target")?;
            let target = HttpTarget::new(
                url,
                shared.bodies.clone(),
                connections,
                s.timeout,
                shared.opened.clone(),
                if s.refused {
                    hyper::StatusCode::UNPROCESSABLE_ENTITY
                } else {
                    hyper::StatusCode::OK
                },
            )?;
            drive_unary(Arc::new(target), s, shared).await
        }
        Protocol::Grpc => {
            let channels = grpc_channels(s, shared)?;
            let target = UnaryTarget::new(channels, shared.bodies.clone())?;
            drive_unary(Arc::new(target), s, shared).await
        }
        Protocol::GrpcStream => drive_streams(grpc_channels(s, shared)?, s, shared).await,
    }
}

/// One gRPC channel per connection of the run.
fn grpc_channels(s: &Settings, shared: &Shared) -> Result<Vec<Channel>, String> {
    let (addr, authority) = s.grpc.clone().ok_or("internal: no gRPC target")?;
    grpc_client::channels(
        addr,
        &authority,
        connections(s.mode),
        s.timeout,
        shared.opened.clone(),
    )
}

/// Open or closed loop for a one-answer-per-request protocol.
async fn drive_unary<T: unary::Unary>(
    target: Arc<T>,
    s: &Settings,
    shared: &Shared,
) -> Result<(), String> {
    let (rec, flight, tl) = (shared.rec.clone(), shared.flight.clone(), shared.tl);
    match s.mode {
        Mode::Open { .. } => {
            let (tx, rx) = mpsc::unbounded_channel();
            shared.start_ticker(vec![tx])?;
            unary::open_loop(target, rx, rec, s.timeout, flight, tl).await;
        }
        Mode::Closed { connections, depth } => {
            unary::closed_loop(target, connections, depth, rec, s.timeout, flight, tl).await;
        }
    }
    Ok(())
}

/// One pipelined stream per channel, fed by the schedule (open loop) or kept `depth` deep
/// (closed loop).
async fn drive_streams(
    channels: Vec<Channel>,
    s: &Settings,
    shared: &Shared,
) -> Result<(), String> {
    let mut lanes = Vec::new();
    let mut tasks = Vec::new();
    for (i, channel) in channels.into_iter().enumerate() {
        let feed = match s.mode {
            Mode::Open { .. } => {
                let (tx, rx) = mpsc::unbounded_channel();
                lanes.push(tx);
                Feed::Open(rx)
            }
            Mode::Closed { depth, .. } => Feed::Closed(depth),
        };
        let conn = StreamConn {
            channel,
            bodies: shared.bodies.clone(),
            first_body: i,
            body_stride: connections(s.mode),
            rec: shared.rec.clone(),
            timeline: shared.tl,
            timeout: s.timeout,
            flight: shared.flight.clone(),
        };
        tasks.push(tokio::spawn(stream::run(conn, feed)));
    }
    if matches!(s.mode, Mode::Open { .. }) {
        shared.start_ticker(lanes)?;
    }
    for t in tasks {
        if let Err(e) = t.await {
            eprintln!("sdr-gain-load: a stream task failed: {e}");
        }
    }
    Ok(())
}

/// The report of a finished run.
fn report(s: &Settings, inputs: &Inputs, shared: &Shared, rss_report: Option<RssReport>) -> Report {
    let tl = shared.tl;
    let totals = record::lock(&shared.rec).totals();
    let errors: u64 = totals.errors.values().sum();
    let sent = totals.ok + errors;
    let seconds = s.duration.as_secs_f64();
    let k = inputs.bodies.poses_per_request;
    let drift = Drift::of(&totals.windows, rss_report.as_ref().and_then(|r| r.growth));
    let (rate, connections, depth) = match s.mode {
        Mode::Open { rate, connections } => (Some(rate), connections, None),
        Mode::Closed { connections, depth } => (None, connections, Some(depth)),
    };
    let target = match (&s.http, &s.grpc) {
        (Some(u), _) => format!("http://{}{}", u.authority, u.path),
        (None, Some((_, authority))) => format!("grpc://{authority}"),
        (None, None) => String::new(),
    };
    Report {
        label: s.label.clone(),
        settings: SettingsReport {
            protocol: s.protocol,
            mode: if rate.is_some() { "open" } else { "closed" },
            rate,
            connections,
            depth,
            poses_per_request: k,
            duration_s: seconds,
            warmup_s: s.warmup.as_secs_f64(),
            timeout_ms: s.timeout.as_millis(),
            threads: s.threads,
            schedule_timer: rate.map(|_| crate::timer::KIND),
            target,
            poses_file: s.poses.display().to_string(),
            poses_format: inputs.poses.format,
            poses_loaded: inputs.poses.poses.len(),
            distinct_requests: inputs.bodies.list.len(),
            request_bytes_mean: inputs.bodies.mean_bytes().round(),
            report_interval_s: s.report_interval.map(|d| d.as_secs_f64()),
            refused: s.refused,
        },
        requests: Requests {
            scheduled: shared
                .schedule
                .map(|sch| sch.count_before(tl.measure_end) - sch.count_before(tl.measure_start)),
            sent,
            ok: totals.ok,
            errors,
            errors_by_kind: totals.errors,
            error_examples: totals.examples,
        },
        achieved: Achieved {
            seconds,
            ok_per_s: round1(totals.ok as f64 / seconds),
            poses_per_s: round1(totals.ok as f64 * k as f64 / seconds),
            sent_per_s: round1(sent as f64 / seconds),
        },
        latency_us: totals.latency,
        latency_all_us: totals.all_latency,
        schedule: shared.schedule.map(|_| ScheduleReport {
            fell_behind: totals.late * 100 > totals.lag.count,
            lag_us: totals.lag,
            late_over_1ms: totals.late,
        }),
        concurrency: Concurrency {
            peak_in_flight: shared.flight.peak(),
            connections_opened: shared.opened.load(Ordering::Relaxed),
        },
        rss_mib: rss_report,
        windows: totals.windows,
        drift,
    }
}

fn round1(v: f64) -> f64 {
    (v * 10.0).round() / 10.0
}

fn lock(samples: &Mutex<Samples>) -> std::sync::MutexGuard<'_, Samples> {
    samples.lock().unwrap_or_else(|p| p.into_inner())
}

/// Soak mode: closes a window every `interval` of the measurement and prints it.
async fn windows(rec: RecShared, tl: Timeline, interval: Duration, pid: Option<u32>) {
    let mut k = 1u32;
    loop {
        let at = tl.measure_start + interval * k;
        if at > tl.measure_end + Duration::from_millis(1) {
            return;
        }
        tokio::time::sleep_until(tokio::time::Instant::from_std(at)).await;
        let rss = pid.and_then(|p| rss::read_kib(p).ok()).map(rss::mib);
        let window = record::lock(&rec).close_window(at, rss);
        if let Some(w) = window {
            println!("{}", window_line(&w));
        }
        k += 1;
    }
}

/// The connections of either loop (in the open loop, HTTP's cap and gRPC's spread).
fn connections(mode: Mode) -> usize {
    match mode {
        Mode::Open { connections, .. } | Mode::Closed { connections, .. } => connections,
    }
}
