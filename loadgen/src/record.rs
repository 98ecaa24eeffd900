//! Recording outcomes: latency histograms (HdrHistogram, nanoseconds, 3 significant digits),
//! error counts by kind, the open loop's own send lag, and the soak mode's per-interval
//! windows. Only requests that started (or were due) inside the measurement are recorded.

use std::{
    collections::BTreeMap,
    sync::{Arc, Mutex, MutexGuard},
    time::{Duration, Instant},
};

use hdrhistogram::Histogram;
use serde::Serialize;

use crate::{failure::Failure, schedule::Timeline};

/// Highest latency the histograms resolve (larger values are recorded as this): one hour.
const MAX_TRACKED_NS: u64 = 3_600_000_000_000;

/// A send this much after its due time counts as late (the generator fell behind).
pub const LATE: Duration = Duration::from_millis(1);

/// The recorder shared by every task of a run.
pub type Shared = Arc<Mutex<Recorder>>;

/// Locks the recorder; a panicked holder (a bug) does not stop the others from recording.
pub fn lock(shared: &Shared) -> MutexGuard<'_, Recorder> {
    shared
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// An empty latency histogram in nanoseconds.
pub fn histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, MAX_TRACKED_NS, 3).expect("constant histogram bounds are valid")
}

fn nanos(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

/// Everything recorded in one run.
pub struct Recorder {
    /// The run's phases (which requests are measured).
    timeline: Timeline,
    /// Latency of every answered request, ok or not (ns).
    latency: Histogram<u64>,
    /// Latency of the successful requests only (ns): the percentiles that are reported.
    ok_latency: Histogram<u64>,
    /// Open loop: how late each request was actually started relative to its due time (ns).
    lag: Histogram<u64>,
    /// Open loop: requests started more than [`LATE`] after their due time.
    late: u64,
    /// Successful requests.
    ok: u64,
    /// Failed requests by kind.
    errors: BTreeMap<String, u64>,
    /// The first detail seen per error kind.
    examples: BTreeMap<String, String>,
    /// The window being filled (soak mode), if windows are on.
    window: Option<WindowAcc>,
    /// Closed windows, oldest first.
    windows: Vec<Window>,
    /// What the last closed window was made of (a short tail is merged into it).
    last_acc: Option<WindowAcc>,
}

/// The window being filled.
struct WindowAcc {
    /// Start of the window.
    started: Instant,
    /// Latency of the successful requests that completed in it (ns).
    latency: Histogram<u64>,
    /// Successful requests completed in it.
    ok: u64,
    /// Failed requests completed in it.
    errors: u64,
}

impl WindowAcc {
    fn new(started: Instant) -> WindowAcc {
        WindowAcc {
            started,
            latency: histogram(),
            ok: 0,
            errors: 0,
        }
    }
}

/// One closed window of the soak mode (requests counted by completion time).
#[derive(Clone, Debug, Serialize)]
pub struct Window {
    /// Seconds from the start of the measurement to the end of the window.
    pub t_s: f64,
    /// Length of the window (seconds).
    pub seconds: f64,
    /// Successful requests completed in the window.
    pub ok: u64,
    /// Failed requests completed in the window.
    pub errors: u64,
    /// Successful requests per second.
    pub ok_per_s: f64,
    /// Median latency of the window's successful requests (µs).
    pub p50_us: f64,
    /// 99th percentile latency (µs).
    pub p99_us: f64,
    /// Largest latency (µs).
    pub max_us: f64,
    /// Server resident memory at the end of the window (MiB), with `--pid`.
    pub rss_mib: Option<f64>,
}

/// Latency percentiles in microseconds (0 when nothing was recorded).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Latency {
    /// Values recorded.
    pub count: u64,
    /// Smallest.
    pub min: f64,
    /// Arithmetic mean.
    pub mean: f64,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Largest.
    pub max: f64,
}

/// Nanoseconds to microseconds with 0.1 µs resolution (the histogram keeps 3 digits anyway).
fn micros(ns: f64) -> f64 {
    (ns / 100.0).round() / 10.0
}

impl Latency {
    /// Percentiles of a nanosecond histogram. HdrHistogram reports each quantile as the
    /// highest value equivalent to it (within 0.1 %), so they never understate.
    pub fn of(h: &Histogram<u64>) -> Latency {
        if h.is_empty() {
            return Latency::default();
        }
        let q = |q: f64| micros(h.value_at_quantile(q) as f64);
        Latency {
            count: h.len(),
            min: micros(h.min() as f64),
            mean: micros(h.mean()),
            p50: q(0.5),
            p90: q(0.9),
            p99: q(0.99),
            p999: q(0.999),
            max: micros(h.max() as f64),
        }
    }
}

/// What the report needs from the recorder at the end.
pub struct Totals {
    /// Successful requests.
    pub ok: u64,
    /// Failed requests by kind.
    pub errors: BTreeMap<String, u64>,
    /// The first detail per error kind.
    pub examples: BTreeMap<String, String>,
    /// Latency of the successful requests.
    pub latency: Latency,
    /// Latency of every answered request (errors included).
    pub all_latency: Latency,
    /// Open loop: send lag behind the schedule.
    pub lag: Latency,
    /// Open loop: requests sent more than [`LATE`] after their due time.
    pub late: u64,
    /// Soak windows.
    pub windows: Vec<Window>,
}

impl Recorder {
    /// A recorder for `timeline`; `windows` turns on the per-interval windows.
    pub fn new(timeline: Timeline, windows: bool) -> Recorder {
        Recorder {
            timeline,
            latency: histogram(),
            ok_latency: histogram(),
            lag: histogram(),
            late: 0,
            ok: 0,
            errors: BTreeMap::new(),
            examples: BTreeMap::new(),
            window: windows.then(|| WindowAcc::new(timeline.measure_start)),
            windows: Vec::new(),
            last_acc: None,
        }
    }

    /// Records one request that started (open loop: was due) at `start` and ended at `end`.
    /// Warm-up requests and requests started after the measurement are ignored.
    pub fn record(&mut self, start: Instant, end: Instant, result: Result<(), Failure>) {
        if !self.timeline.measures(start) {
            return;
        }
        let ns = nanos(end.saturating_duration_since(start));
        self.latency.saturating_record(ns);
        match result {
            Ok(()) => {
                self.ok += 1;
                self.ok_latency.saturating_record(ns);
                if let Some(w) = &mut self.window {
                    w.ok += 1;
                    w.latency.saturating_record(ns);
                }
            }
            Err(f) => {
                if let Some(w) = &mut self.window {
                    w.errors += 1;
                }
                *self.errors.entry(f.kind.clone()).or_default() += 1;
                self.examples.entry(f.kind).or_insert(f.detail);
            }
        }
    }

    /// Open loop: records that the request due at `due` was actually started at `started`.
    pub fn record_lag(&mut self, due: Instant, started: Instant) {
        if !self.timeline.measures(due) {
            return;
        }
        let lag = started.saturating_duration_since(due);
        self.lag.saturating_record(nanos(lag));
        if lag > LATE {
            self.late += 1;
        }
    }

    /// Closes the current window at `at` and opens the next one (no-op without windows).
    pub fn close_window(&mut self, at: Instant, rss_mib: Option<f64>) -> Option<Window> {
        let acc = self.window.replace(WindowAcc::new(at))?;
        let window = self.make_window(&acc, at, rss_mib);
        self.windows.push(window.clone());
        self.last_acc = Some(acc);
        Some(window)
    }

    /// Ends the windows at `at`: what the current window holds becomes a window of its own
    /// when it is at least `min_len` long, else it is added to the last closed window
    /// (which then ends at `at`). Without a closed window it always becomes one.
    pub fn finish_windows(&mut self, at: Instant, min_len: Duration, rss_mib: Option<f64>) {
        let Some(tail) = self.window.take() else {
            return;
        };
        let long_enough = at.saturating_duration_since(tail.started) >= min_len;
        match self.last_acc.take() {
            Some(mut last) if !long_enough => {
                // The histogram bounds are the same, so adding cannot fail.
                let _ = last.latency.add(&tail.latency);
                last.ok += tail.ok;
                last.errors += tail.errors;
                let merged = self.make_window(&last, at, rss_mib);
                self.windows.pop();
                self.windows.push(merged);
            }
            _ => {
                let w = self.make_window(&tail, at, rss_mib);
                self.windows.push(w);
            }
        }
    }

    fn make_window(&self, acc: &WindowAcc, at: Instant, rss_mib: Option<f64>) -> Window {
        let seconds = at.saturating_duration_since(acc.started).as_secs_f64();
        let lat = Latency::of(&acc.latency);
        Window {
            t_s: at
                .saturating_duration_since(self.timeline.measure_start)
                .as_secs_f64(),
            seconds,
            ok: acc.ok,
            errors: acc.errors,
            ok_per_s: if seconds > 0.0 {
                acc.ok as f64 / seconds
            } else {
                0.0
            },
            p50_us: lat.p50,
            p99_us: lat.p99,
            max_us: lat.max,
            rss_mib,
        }
    }

    /// Start of the window being filled, if any.
    pub fn window_started(&self) -> Option<Instant> {
        self.window.as_ref().map(|w| w.started)
    }

    /// The totals for the report.
    pub fn totals(&self) -> Totals {
        Totals {
            ok: self.ok,
            errors: self.errors.clone(),
            examples: self.examples.clone(),
            latency: Latency::of(&self.ok_latency),
            all_latency: Latency::of(&self.latency),
            lag: Latency::of(&self.lag),
            late: self.late,
            windows: self.windows.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn timeline() -> Timeline {
        Timeline::new(
            Instant::now(),
            Duration::from_secs(1),
            Duration::from_secs(10),
            Duration::from_secs(1),
        )
    }

    #[test]
    fn percentiles_of_a_known_distribution() {
        let mut h = histogram();
        // 1..=1000 µs, once each.
        for us in 1..=1000u64 {
            h.record(us * 1000).unwrap();
        }
        let l = Latency::of(&h);
        assert_eq!(l.count, 1000);
        assert_eq!(l.min, 1.0);
        // Within HdrHistogram's 3 significant digits of the exact quantiles.
        for (got, exact) in [
            (l.p50, 500.0),
            (l.p90, 900.0),
            (l.p99, 990.0),
            (l.p999, 999.0),
        ] {
            assert!(
                got >= exact && got <= exact * 1.001 + 0.1,
                "{got} vs {exact}"
            );
        }
        assert!((l.max - 1000.0).abs() <= 1.0);
        assert!((l.mean - 500.5).abs() < 1.0);
        assert!(l.p50 <= l.p90 && l.p90 <= l.p99 && l.p99 <= l.p999 && l.p999 <= l.max);
    }

    #[test]
    fn a_stall_shows_in_the_tail() {
        let mut h = histogram();
        for _ in 0..990 {
            h.record(100_000).unwrap(); // 100 µs
        }
        for _ in 0..10 {
            h.record(50_000_000).unwrap(); // 50 ms
        }
        let l = Latency::of(&h);
        assert!((l.p50 - 100.0).abs() < 0.2);
        assert!(
            (l.p99 - 100.0).abs() < 0.2,
            "the 990th value is still 100 µs"
        );
        assert!(l.p999 >= 49_900.0, "p99.9 sees the stall: {}", l.p999);
    }

    #[test]
    fn empty_histogram_is_all_zero() {
        assert_eq!(Latency::of(&histogram()), Latency::default());
    }

    #[test]
    fn only_the_measurement_is_recorded_and_errors_are_by_kind() {
        let tl = timeline();
        let mut r = Recorder::new(tl, false);
        let in_run = tl.measure_start + Duration::from_millis(10);
        r.record(tl.t0, tl.t0 + Duration::from_micros(5), Ok(()));
        r.record(tl.measure_end, tl.measure_end, Ok(()));
        r.record(in_run, in_run + Duration::from_micros(200), Ok(()));
        r.record(in_run, in_run, Err(Failure::http_status(422, "x")));
        r.record(in_run, in_run, Err(Failure::http_status(422, "y")));
        r.record(in_run, in_run, Err(Failure::connect("refused")));
        r.record_lag(in_run, in_run + Duration::from_millis(2));
        r.record_lag(in_run, in_run + Duration::from_micros(20));
        r.record_lag(tl.t0, tl.t0 + Duration::from_secs(1));
        let t = r.totals();
        assert_eq!(t.ok, 1);
        assert_eq!(t.latency.count, 1);
        assert!((t.latency.p50 - 200.0).abs() < 0.5);
        assert_eq!(t.all_latency.count, 4);
        assert_eq!(t.errors.get("http_422"), Some(&2));
        assert_eq!(t.errors.get("connect"), Some(&1));
        assert_eq!(
            t.examples.get("http_422").map(String::as_str),
            Some("HTTP 422 x")
        );
        assert_eq!(t.late, 1);
        assert_eq!(t.lag.count, 2);
    }

    #[test]
    fn windows_split_by_completion_and_the_tail_merges() {
        let tl = timeline();
        let mut r = Recorder::new(tl, true);
        let s = tl.measure_start;
        r.record(s, s + Duration::from_micros(100), Ok(()));
        let w1 = r
            .close_window(s + Duration::from_secs(1), Some(10.0))
            .unwrap();
        assert_eq!((w1.ok, w1.errors), (1, 0));
        assert!((w1.seconds - 1.0).abs() < 1e-9 && (w1.t_s - 1.0).abs() < 1e-9);
        assert!((w1.p50_us - 100.0).abs() < 0.2);
        let s2 = s + Duration::from_millis(1500);
        r.record(s2, s2 + Duration::from_micros(300), Ok(()));
        r.record(s2, s2, Err(Failure::timeout(Duration::from_secs(1))));
        let w2 = r
            .close_window(s + Duration::from_secs(2), Some(11.0))
            .unwrap();
        assert_eq!((w2.ok, w2.errors), (1, 1));
        assert!((w2.ok_per_s - 1.0).abs() < 1e-9);
        r.record(s2, s + Duration::from_millis(2100), Ok(()));
        r.finish_windows(
            s + Duration::from_millis(2200),
            Duration::from_millis(500),
            Some(12.0),
        );
        let t = r.totals();
        assert_eq!(t.windows.len(), 2, "a 0.2 s tail joins the last window");
        let last = &t.windows[1];
        assert_eq!((last.ok, last.errors), (2, 1));
        assert!((last.seconds - 1.2).abs() < 1e-6);
        assert!((last.ok_per_s - 2.0 / 1.2).abs() < 1e-6);
        assert_eq!(last.rss_mib, Some(12.0));
        assert!(last.max_us >= 599.0);

        let mut r = Recorder::new(tl, true);
        r.close_window(s + Duration::from_secs(1), None);
        r.record(s, s + Duration::from_millis(1800), Ok(()));
        r.finish_windows(
            s + Duration::from_millis(1800),
            Duration::from_millis(500),
            None,
        );
        let t = r.totals();
        assert_eq!(t.windows.len(), 2, "a 0.8 s tail is a window of its own");
        assert_eq!(t.windows[1].ok, 1);
    }
}
