//! The server's resident memory, read from `/proc/<pid>/status` (`VmRSS`, in KiB): at the
//! start, every second while the run lasts, and at the end.

use std::{
    sync::{Arc, Mutex},
    time::Duration,
};

use serde::Serialize;

/// Reads the resident set size of process `pid` in KiB.
pub fn read_kib(pid: u32) -> Result<u64, String> {
    let path = format!("/proc/{pid}/status");
    let text = std::fs::read_to_string(&path).map_err(|e| format!("cannot read {path}: {e}"))?;
    parse_vmrss_kib(&text).ok_or_else(|| format!("{path} has no VmRSS line"))
}

/// The `VmRSS:   12345 kB` value of a `/proc/<pid>/status` text.
pub fn parse_vmrss_kib(status: &str) -> Option<u64> {
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let mut words = line["VmRSS:".len()..].split_whitespace();
    let value: u64 = words.next()?.parse().ok()?;
    match words.next() {
        Some("kB") | None => Some(value),
        Some(_) => None,
    }
}

/// KiB to MiB, rounded to 0.1.
pub fn mib(kib: u64) -> f64 {
    (kib as f64 / 1024.0 * 10.0).round() / 10.0
}

/// Samples taken so far.
#[derive(Clone, Debug, Default)]
pub struct Samples {
    /// The first sample (before the load starts).
    pub start_kib: Option<u64>,
    /// The largest sample.
    pub max_kib: u64,
    /// The latest sample.
    pub last_kib: Option<u64>,
    /// How many samples were taken.
    pub count: u64,
    /// Why sampling stopped early (the process went away), if it did.
    pub lost: Option<String>,
}

impl Samples {
    /// Adds one sample (or notes why there is none).
    pub fn add(&mut self, sample: Result<u64, String>) {
        match sample {
            Ok(kib) => {
                self.start_kib.get_or_insert(kib);
                self.max_kib = self.max_kib.max(kib);
                self.last_kib = Some(kib);
                self.count += 1;
            }
            Err(e) => {
                self.lost.get_or_insert(e);
            }
        }
    }
}

/// Start/max/end resident memory for the report (MiB).
#[derive(Clone, Debug, Serialize)]
pub struct RssReport {
    /// The server's process id.
    pub pid: u32,
    /// Before the load (MiB).
    pub start: Option<f64>,
    /// Largest sample (MiB).
    pub max: f64,
    /// After the last answers (MiB).
    pub end: Option<f64>,
    /// End minus start (MiB): memory the run left behind.
    pub growth: Option<f64>,
    /// Samples taken (one a second plus start and end).
    pub samples: u64,
    /// Why sampling stopped early, if it did.
    pub lost: Option<String>,
}

impl RssReport {
    /// The report of `samples`.
    pub fn of(pid: u32, samples: &Samples) -> RssReport {
        let start = samples.start_kib.map(mib);
        let end = samples.last_kib.map(mib);
        RssReport {
            pid,
            start,
            max: mib(samples.max_kib),
            end,
            growth: match (samples.start_kib, samples.last_kib) {
                (Some(s), Some(e)) => Some(((mib(e) - mib(s)) * 10.0).round() / 10.0),
                _ => None,
            },
            samples: samples.count,
            lost: samples.lost.clone(),
        }
    }
}

/// Samples `pid` once a second into `samples` until the task is aborted.
pub async fn sample_every_second(pid: u32, samples: Arc<Mutex<Samples>>) {
    let mut tick = tokio::time::interval(Duration::from_secs(1));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tick.tick().await; // the first tick is immediate; the start sample is already taken
    loop {
        tick.tick().await;
        let sample = read_kib(pid);
        let gone = sample.is_err();
        samples
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .add(sample);
        if gone {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_vmrss() {
        let text = "Name:\tsdr-gain\nVmPeak:\t  200000 kB\nVmRSS:\t   41234 kB\nThreads:\t5\n";
        assert_eq!(parse_vmrss_kib(text), Some(41234));
        assert_eq!(parse_vmrss_kib("Name:\tx\n"), None);
        assert_eq!(parse_vmrss_kib("VmRSS:\tlots kB\n"), None);
        assert_eq!(mib(41234), 40.3);
    }

    #[test]
    fn reads_our_own_rss() {
        let kib = read_kib(std::process::id()).unwrap();
        assert!(kib > 100, "{kib} KiB");
        assert!(
            read_kib(u32::MAX)
                .unwrap_err()
                .contains("/proc/4294967295/status")
        );
    }

    #[test]
    fn samples_track_start_max_end() {
        let mut s = Samples::default();
        s.add(Ok(1024));
        s.add(Ok(4096));
        s.add(Ok(2048));
        s.add(Err("gone".into()));
        let r = RssReport::of(7, &s);
        assert_eq!((r.start, r.max, r.end), (Some(1.0), 4.0, Some(2.0)));
        assert_eq!(r.growth, Some(1.0));
        assert_eq!(r.samples, 3);
        assert_eq!(r.lost.as_deref(), Some("gone"));
    }
}
