//! Reading the server's own Prometheus metrics.

use std::{
    net::SocketAddr,
    time::{Duration, Instant},
};

use super::clients::http_client;

/// GET /metrics of the server at `addr` (the Prometheus text).
pub async fn scrape(addr: SocketAddr) -> String {
    let r = http_client()
        .get(format!("http://{addr}/metrics"))
        .send()
        .await
        .expect("GET /metrics");
    assert!(r.status().is_success(), "GET /metrics: {}", r.status());
    r.text().await.expect("metrics text")
}

/// The value of one series in Prometheus text, named exactly as rendered (labels in
/// alphabetical order), e.g. `sdr_gain_queue_depth` or
/// `sdr_gain_batch_size_poses_count{part="head"}`; `None` if the series is absent (a labelled
/// counter that was never incremented).
pub fn metric(text: &str, series: &str) -> Option<f64> {
    text.lines().find_map(|line| {
        let value = line.strip_prefix(series)?.strip_prefix(' ')?;
        Some(
            value
                .trim()
                .parse()
                .unwrap_or_else(|e| panic!("{line:?}: {e}")),
        )
    })
}

/// Like [`metric`], for a series that must be there.
pub fn metric_of(text: &str, series: &str) -> f64 {
    metric(text, series).unwrap_or_else(|| panic!("no series {series} in\n{text}"))
}

/// Polls the metrics at `addr` until `done` holds (the text is returned) or `timeout`.
pub async fn metrics_until(
    addr: SocketAddr,
    timeout: Duration,
    what: &str,
    done: impl Fn(&str) -> bool,
) -> String {
    let until = Instant::now() + timeout;
    loop {
        let text = scrape(addr).await;
        if done(&text) {
            return text;
        }
        assert!(
            Instant::now() < until,
            "timed out after {timeout:?} waiting for {what}:\n{text}"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// Polls `series` until it has not changed for `quiet` (the value), within `timeout`.
pub async fn metric_settles(
    addr: SocketAddr,
    series: &str,
    quiet: Duration,
    timeout: Duration,
) -> f64 {
    let until = Instant::now() + timeout;
    let mut last = metric(&scrape(addr).await, series).unwrap_or(0.0);
    let mut since = Instant::now();
    loop {
        tokio::time::sleep(Duration::from_millis(50)).await;
        let now = metric(&scrape(addr).await, series).unwrap_or(0.0);
        if now != last {
            last = now;
            since = Instant::now();
        } else if since.elapsed() >= quiet {
            return now;
        }
        assert!(
            Instant::now() < until,
            "{series} still changing after {timeout:?} (now {now})"
        );
    }
}
