//! The result of a run: the JSON report (`--json`) and the table printed at the end.

use std::{collections::BTreeMap, fmt::Write as _};

use serde::Serialize;

use crate::{
    cli::Protocol,
    record::{Latency, Window},
    rss::RssReport,
};

/// The whole report.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// `--label`, if given.
    pub label: Option<String>,
    /// What was run.
    pub settings: SettingsReport,
    /// Counts.
    pub requests: Requests,
    /// Rates over the measured time.
    pub achieved: Achieved,
    /// Latency of the successful requests (µs), from each request's start (open loop: its
    /// due time) to the end of its answer.
    pub latency_us: Latency,
    /// Latency of every answered request, failures included (µs).
    pub latency_all_us: Latency,
    /// Open loop: how well the generator kept its schedule.
    pub schedule: Option<ScheduleReport>,
    /// Concurrency the run reached.
    pub concurrency: Concurrency,
    /// Server resident memory (with `--pid`), in MiB (2^20 bytes).
    pub rss_mib: Option<RssReport>,
    /// Soak windows (with `--report-interval`).
    pub windows: Vec<Window>,
    /// Soak: last window against the first (two windows or more).
    pub drift: Option<Drift>,
}

/// The settings of the run.
#[derive(Clone, Debug, Serialize)]
pub struct SettingsReport {
    /// `http`, `grpc` or `grpc-stream`.
    pub protocol: Protocol,
    /// `open` or `closed`.
    pub mode: &'static str,
    /// Open loop: requests per second.
    pub rate: Option<f64>,
    /// Closed loop: connections; open loop: the connection limit (http) or the connections
    /// the schedule is spread over (grpc).
    pub connections: usize,
    /// Closed loop: requests in flight per connection.
    pub depth: Option<usize>,
    /// Poses in every request.
    pub poses_per_request: usize,
    /// Measured seconds.
    pub duration_s: f64,
    /// Warm-up seconds (not recorded).
    pub warmup_s: f64,
    /// Request timeout (ms).
    pub timeout_ms: u128,
    /// Async runtime worker threads of the generator.
    pub threads: usize,
    /// Open loop: what kept the schedule (`timerfd`, or `tokio` with millisecond
    /// resolution where there is no timerfd).
    pub schedule_timer: Option<&'static str>,
    /// Where the requests went.
    pub target: String,
    /// The poses file.
    pub poses_file: String,
    /// `golden` or `requests`.
    pub poses_format: &'static str,
    /// Poses read from it.
    pub poses_loaded: usize,
    /// Distinct pre-encoded request bodies the run cycles through.
    pub distinct_requests: usize,
    /// Mean encoded body size (bytes).
    pub request_bytes_mean: f64,
    /// Soak window length (s).
    pub report_interval_s: Option<f64>,
    /// Requests sent to be refused at their layout (`--refused`; a 422 is a success).
    pub refused: bool,
}

/// Request counts (measured requests only).
#[derive(Clone, Debug, Serialize)]
pub struct Requests {
    /// Open loop: requests the schedule had due in the measured time.
    pub scheduled: Option<u64>,
    /// Requests sent (ok + errors).
    pub sent: u64,
    /// Successful requests.
    pub ok: u64,
    /// Failed requests.
    pub errors: u64,
    /// Failed requests by kind (`http_422`, `grpc_INVALID_ARGUMENT`, `connect`, ...).
    pub errors_by_kind: BTreeMap<String, u64>,
    /// The first error message per kind.
    pub error_examples: BTreeMap<String, String>,
}

/// Rates over the measured time.
#[derive(Clone, Debug, Serialize)]
pub struct Achieved {
    /// The measured time (s).
    pub seconds: f64,
    /// Successful requests per second.
    pub ok_per_s: f64,
    /// Poses completed per second (successful requests × poses per request).
    pub poses_per_s: f64,
    /// Requests sent per second (ok or not).
    pub sent_per_s: f64,
}

/// How well the open loop kept its schedule.
#[derive(Clone, Debug, Serialize)]
pub struct ScheduleReport {
    /// Delay from each request's due time to the moment its task started sending (µs):
    /// the generator's own contribution to the latencies.
    pub lag_us: Latency,
    /// Requests started more than 1 ms late.
    pub late_over_1ms: u64,
    /// Whether the generator fell behind: more than 1 % of the requests started over 1 ms
    /// late (the latencies then include the generator's own delay).
    pub fell_behind: bool,
}

/// Concurrency reached.
#[derive(Clone, Debug, Serialize)]
pub struct Concurrency {
    /// Most requests (or stream frames) in flight at once.
    pub peak_in_flight: u64,
    /// TCP connections opened.
    pub connections_opened: u64,
}

/// Soak summary: the last window against the first.
#[derive(Clone, Debug, Serialize)]
pub struct Drift {
    /// Windows recorded.
    pub windows: usize,
    /// First window's p50 (µs).
    pub first_p50_us: f64,
    /// Last window's p50 (µs).
    pub last_p50_us: f64,
    /// Change of p50, last against first (%).
    pub p50_change_pct: Option<f64>,
    /// First window's p99 (µs).
    pub first_p99_us: f64,
    /// Last window's p99 (µs).
    pub last_p99_us: f64,
    /// Change of p99, last against first (%).
    pub p99_change_pct: Option<f64>,
    /// End RSS minus start RSS (MiB).
    pub rss_growth_mib: Option<f64>,
    /// Last window's RSS minus the first window's (MiB): growth under steady load, without
    /// the connections and buffers the first seconds set up.
    pub rss_growth_over_windows_mib: Option<f64>,
}

fn change_pct(first: f64, last: f64) -> Option<f64> {
    (first > 0.0).then(|| ((last - first) / first * 1000.0).round() / 10.0)
}

impl Drift {
    /// The drift over `windows`, with the run's RSS growth; `None` under two windows.
    pub fn of(windows: &[Window], rss_growth_mib: Option<f64>) -> Option<Drift> {
        let (first, last) = match windows {
            [first, .., last] => (first, last),
            _ => return None,
        };
        Some(Drift {
            windows: windows.len(),
            first_p50_us: first.p50_us,
            last_p50_us: last.p50_us,
            p50_change_pct: change_pct(first.p50_us, last.p50_us),
            first_p99_us: first.p99_us,
            last_p99_us: last.p99_us,
            p99_change_pct: change_pct(first.p99_us, last.p99_us),
            rss_growth_mib,
            rss_growth_over_windows_mib: match (first.rss_mib, last.rss_mib) {
                (Some(a), Some(b)) => Some(((b - a) * 10.0).round() / 10.0),
                _ => None,
            },
        })
    }
}

/// One soak window as a printed line.
pub fn window_line(w: &Window) -> String {
    let mut line = format!(
        "  window t={:>7.1}s  ok/s {:>10.1}  p50 {:>9.1} µs  p99 {:>9.1} µs  max {:>10.1} µs  errors {}",
        w.t_s, w.ok_per_s, w.p50_us, w.p99_us, w.max_us, w.errors
    );
    if let Some(rss) = w.rss_mib {
        let _ = write!(line, "  rss {rss:.1} MiB");
    }
    line
}

/// The printed table.
pub fn table(r: &Report) -> String {
    let s = &r.settings;
    let mut out = String::new();
    let load = match (s.mode, s.rate, s.depth) {
        ("open", Some(rate), _) => format!("open loop {rate} req/s"),
        (_, _, Some(d)) if d > 1 => {
            format!("closed loop {} connections × depth {d}", s.connections)
        }
        _ => format!("closed loop {} connections", s.connections),
    };
    let _ = writeln!(
        out,
        "sdr-gain-load{}: {}{} {load}, {} pose(s)/request, {} s (+{} s warm-up), {} thread(s) → {}",
        r.label
            .as_deref()
            .map(|l| format!(" [{l}]"))
            .unwrap_or_default(),
        s.protocol.name(),
        if s.refused {
            " (refused at the layout: 422 expected)"
        } else {
            ""
        },
        s.poses_per_request,
        s.duration_s,
        s.warmup_s,
        s.threads,
        s.target,
    );
    let q = &r.requests;
    let mut counts = format!("sent {}  ok {}  errors {}", q.sent, q.ok, q.errors);
    if let Some(n) = q.scheduled {
        let _ = write!(counts, "  (scheduled {n})");
    }
    row(&mut out, "requests", &counts);
    for (kind, n) in &q.errors_by_kind {
        let example = q.error_examples.get(kind).map(String::as_str).unwrap_or("");
        row(&mut out, "  error", &format!("{kind} × {n}: {example}"));
    }
    let a = &r.achieved;
    row(
        &mut out,
        "achieved",
        &format!(
            "{:.1} ok/s  {:.1} poses/s  over {:.2} s",
            a.ok_per_s, a.poses_per_s, a.seconds
        ),
    );
    let l = &r.latency_us;
    row(
        &mut out,
        "latency µs",
        &format!(
            "p50 {:.1}  p90 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}  (mean {:.1}, n {})",
            l.p50, l.p90, l.p99, l.p999, l.max, l.mean, l.count
        ),
    );
    if let Some(sch) = &r.schedule {
        row(
            &mut out,
            "send lag µs",
            &format!(
                "p50 {:.1}  p99 {:.1}  max {:.1}  late >1 ms: {}{}",
                sch.lag_us.p50,
                sch.lag_us.p99,
                sch.lag_us.max,
                sch.late_over_1ms,
                if sch.fell_behind {
                    "  GENERATOR FELL BEHIND: latencies include its own delay"
                } else {
                    ""
                }
            ),
        );
    }
    row(
        &mut out,
        "concurrency",
        &format!(
            "peak in flight {}  connections opened {}",
            r.concurrency.peak_in_flight, r.concurrency.connections_opened
        ),
    );
    if let Some(m) = &r.rss_mib {
        let opt = |v: Option<f64>| v.map_or("?".to_string(), |v| format!("{v:.1}"));
        let mut text = format!(
            "start {}  max {:.1}  end {}  growth {}  (pid {}, {} samples)",
            opt(m.start),
            m.max,
            opt(m.end),
            opt(m.growth),
            m.pid,
            m.samples
        );
        if let Some(lost) = &m.lost {
            let _ = write!(text, "  sampling stopped: {lost}");
        }
        row(&mut out, "rss MiB", &text);
    }
    if let Some(d) = &r.drift {
        let pct = |v: Option<f64>| v.map_or("?".to_string(), |v| format!("{v:+.1} %"));
        row(
            &mut out,
            "drift",
            &format!(
                "p50 {:.1} → {:.1} µs ({})  p99 {:.1} → {:.1} µs ({})  over {} windows",
                d.first_p50_us,
                d.last_p50_us,
                pct(d.p50_change_pct),
                d.first_p99_us,
                d.last_p99_us,
                pct(d.p99_change_pct),
                d.windows
            ),
        );
        if let Some(g) = d.rss_growth_over_windows_mib {
            row(
                &mut out,
                "rss drift",
                &format!("{g:+.1} MiB from the first window to the last"),
            );
        }
    }
    out
}

fn row(out: &mut String, name: &str, text: &str) {
    let _ = writeln!(out, "  {name:<12} {text}");
}

#[cfg(test)]
mod tests {
    use super::*;

    fn window(p50: f64, p99: f64, rss: Option<f64>) -> Window {
        Window {
            t_s: 1.0,
            seconds: 1.0,
            ok: 10,
            errors: 0,
            ok_per_s: 10.0,
            p50_us: p50,
            p99_us: p99,
            max_us: p99,
            rss_mib: rss,
        }
    }

    #[test]
    fn drift_compares_the_last_window_with_the_first() {
        assert!(Drift::of(&[window(1.0, 2.0, None)], None).is_none());
        let d = Drift::of(
            &[
                window(100.0, 400.0, Some(40.0)),
                window(500.0, 500.0, Some(41.0)),
                window(110.0, 300.0, Some(40.5)),
            ],
            Some(2.5),
        )
        .unwrap();
        assert_eq!(d.windows, 3);
        assert_eq!((d.first_p50_us, d.last_p50_us), (100.0, 110.0));
        assert_eq!(d.p50_change_pct, Some(10.0));
        assert_eq!(d.p99_change_pct, Some(-25.0));
        assert_eq!(d.rss_growth_over_windows_mib, Some(0.5));
        assert_eq!(d.rss_growth_mib, Some(2.5));
        assert_eq!(change_pct(0.0, 5.0), None);
    }
}
