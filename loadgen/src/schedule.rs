//! The run's timeline and the open-loop schedule.
//!
//! Open loop: request `i` is due at `t0 + i/R`, whatever happened to the requests before it,
//! and its latency is counted from that due time. A stalled server (or a stalled generator)
//! therefore shows up as latency instead of silently lowering the request rate (the
//! "coordinated omission" of closed-loop measurements).
//!
//! The due times are kept by a task sleeping on a [`Timer`](crate::timer::Timer) (a timerfd
//! on Linux): the tokio timer has millisecond resolution, which alone would add up to a
//! millisecond to every measured latency. The task only hands out ticks; the request tasks
//! and stream drivers send them.

use std::time::{Duration, Instant};

use tokio::sync::mpsc::UnboundedSender;

/// The phases of one run.
#[derive(Clone, Copy, Debug)]
pub struct Timeline {
    /// Start of the warm-up (the first open-loop request is due here).
    pub t0: Instant,
    /// Start of the measurement: requests started (or due) from here on are recorded.
    pub measure_start: Instant,
    /// End of the measurement: no request is started (or due) from here on.
    pub measure_end: Instant,
    /// Requests still unanswered at this time are recorded as timeouts.
    pub drain_deadline: Instant,
}

impl Timeline {
    /// Warm-up, then measurement, then up to `timeout` to collect the last answers.
    pub fn new(t0: Instant, warmup: Duration, duration: Duration, timeout: Duration) -> Timeline {
        let measure_start = t0 + warmup;
        let measure_end = measure_start + duration;
        Timeline {
            t0,
            measure_start,
            measure_end,
            drain_deadline: measure_end + timeout,
        }
    }

    /// Whether a request that started (or was due) at `start` is measured.
    pub fn measures(&self, start: Instant) -> bool {
        start >= self.measure_start && start < self.measure_end
    }
}

/// A fixed-rate schedule: tick `i` is due at `start + i/rate`.
#[derive(Clone, Copy, Debug)]
pub struct Schedule {
    /// When tick 0 is due.
    start: Instant,
    /// Nanoseconds between ticks (fractional: 3 req/s is not a whole number of ns).
    period_ns: f64,
}

/// One due request of the open loop.
#[derive(Clone, Copy, Debug)]
pub struct Tick {
    /// Its number in the schedule (also picks the request body and the connection).
    pub index: u64,
    /// When it was due to be sent; its latency is counted from here.
    pub due: Instant,
}

impl Schedule {
    /// `rate` requests per second from `start` (`rate` is checked finite and > 0 by the
    /// command line).
    pub fn new(start: Instant, rate: f64) -> Schedule {
        Schedule {
            start,
            period_ns: 1e9 / rate,
        }
    }

    /// When tick `i` is due. Computed from `i` (not by adding periods), so rounding never
    /// accumulates into drift.
    pub fn due(&self, i: u64) -> Instant {
        self.start + Duration::from_nanos((i as f64 * self.period_ns).round() as u64)
    }

    /// How many ticks are due before `t` (ticks `0..n` have `due < t`).
    pub fn count_before(&self, t: Instant) -> u64 {
        let Some(span) = t.checked_duration_since(self.start) else {
            return 0;
        };
        let mut n = (span.as_nanos() as f64 / self.period_ns).floor() as u64;
        // Correct the float estimate at the boundary.
        while n > 0 && self.due(n - 1) >= t {
            n -= 1;
        }
        while self.due(n) < t {
            n += 1;
        }
        n
    }
}

/// Ticks sent in a row without the runtime getting a turn, when the schedule is behind.
const BURST: u32 = 64;

/// Starts the schedule as a task of the current runtime: it sends every tick due before
/// `end`, at its due time, to `lanes[index % lanes.len()]`, then ends (dropping the senders,
/// which tells the receivers that the schedule is over). When it is behind it sends every
/// tick already due at once, each with its own due time.
pub fn spawn_ticker(
    schedule: Schedule,
    end: Instant,
    lanes: Vec<UnboundedSender<Tick>>,
) -> std::io::Result<tokio::task::JoinHandle<()>> {
    let timer = crate::timer::Timer::new()?;
    Ok(tokio::spawn(async move {
        let mut i = 0u64;
        let mut burst = 0u32;
        loop {
            let due = schedule.due(i);
            if due >= end || lanes.is_empty() {
                break;
            }
            if due > Instant::now() {
                burst = 0;
                if let Err(e) = timer.sleep_until(due).await {
                    eprintln!("sdr-gain-load: the schedule timer failed: {e}");
                    break;
                }
            } else {
                burst += 1;
                if burst >= BURST {
                    burst = 0;
                    tokio::task::yield_now().await;
                }
            }
            let lane = &lanes[(i % lanes.len() as u64) as usize];
            if lane.send(Tick { index: i, due }).is_err() {
                break;
            }
            i += 1;
        }
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::sync::mpsc;

    #[test]
    fn due_times_follow_the_rate_without_drift() {
        let t0 = Instant::now();
        let s = Schedule::new(t0, 2000.0);
        assert_eq!(s.due(0), t0);
        assert_eq!(s.due(1), t0 + Duration::from_micros(500));
        assert_eq!(s.due(2000), t0 + Duration::from_secs(1));
        assert_eq!(s.due(2_000_000 * 3600), t0 + Duration::from_secs(3_600_000));
        let third = Schedule::new(t0, 3.0);
        assert_eq!(third.due(3), t0 + Duration::from_secs(1));
        assert_eq!(third.due(1), t0 + Duration::from_nanos(333_333_333));
        assert_eq!(third.due(2), t0 + Duration::from_nanos(666_666_667));
    }

    #[test]
    fn count_before_is_exact_at_boundaries() {
        let t0 = Instant::now();
        let s = Schedule::new(t0, 3.0);
        assert_eq!(s.count_before(t0), 0);
        assert_eq!(s.count_before(t0 + Duration::from_nanos(1)), 1);
        assert_eq!(s.count_before(t0 + Duration::from_secs(1)), 3);
        assert_eq!(s.count_before(t0 + Duration::from_nanos(1_000_000_001)), 4);
        let fast = Schedule::new(t0, 2000.0);
        assert_eq!(fast.count_before(t0 + Duration::from_secs(10)), 20_000);
        for i in [1u64, 7, 1999, 2000, 123_457] {
            assert_eq!(fast.count_before(fast.due(i)), i);
        }
    }

    #[test]
    fn timeline_measures_only_the_measurement_phase() {
        let t0 = Instant::now();
        let tl = Timeline::new(
            t0,
            Duration::from_secs(1),
            Duration::from_secs(2),
            Duration::from_secs(5),
        );
        assert!(!tl.measures(t0));
        assert!(tl.measures(t0 + Duration::from_secs(1)));
        assert!(tl.measures(t0 + Duration::from_millis(2999)));
        assert!(!tl.measures(t0 + Duration::from_secs(3)));
        assert_eq!(tl.drain_deadline, t0 + Duration::from_secs(8));
    }

    #[tokio::test(flavor = "current_thread")]
    async fn ticker_sends_every_tick_round_robin() {
        let t0 = Instant::now() + Duration::from_millis(5);
        let s = Schedule::new(t0, 1000.0);
        let end = t0 + Duration::from_millis(100);
        let (a_tx, mut a) = mpsc::unbounded_channel();
        let (b_tx, mut b) = mpsc::unbounded_channel();
        spawn_ticker(s, end, vec![a_tx, b_tx])
            .unwrap()
            .await
            .unwrap();
        let mut seen = Vec::new();
        while let Some(t) = a.recv().await {
            assert_eq!(t.index % 2, 0);
            seen.push(t);
        }
        while let Some(t) = b.recv().await {
            assert_eq!(t.index % 2, 1);
            seen.push(t);
        }
        seen.sort_by_key(|t| t.index);
        assert_eq!(seen.len(), 100, "ticks due before end");
        for (i, t) in seen.iter().enumerate() {
            assert_eq!((t.index, t.due), (i as u64, s.due(i as u64)));
        }
    }
}
