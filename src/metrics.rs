//! Prometheus metrics, all prefixed `sdr_gain_`. Each server has its own registry (tests run
//! several in one process). Hot-path handles are resolved once, so recording costs a few
//! atomic adds, no label hashing.

use std::time::Duration;

use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge,
    IntGaugeVec, Opts, Registry, TextEncoder,
};

use crate::transforms::Status;

/// Latency buckets in seconds: 1-2-5 steps from 1 µs to 1 s (the targets are µs). Written
/// out so the `le` labels print exactly.
pub fn latency_buckets() -> Vec<f64> {
    vec![
        0.000001, 0.000002, 0.000005, 0.00001, 0.00002, 0.00005, 0.0001, 0.0002, 0.0005, 0.001,
        0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0,
    ]
}

/// Batch size buckets (rows per session run): powers of two up to 4096.
fn batch_buckets() -> Vec<f64> {
    (0..=12).map(|i| f64::from(1u32 << i)).collect()
}

/// Transports, for the request metrics.
pub const TRANSPORTS: [&str; 3] = ["http", "grpc", "cli"];

/// Processing stages, for `sdr_gain_stage_duration_seconds`.
#[derive(Clone, Copy, Debug)]
pub enum Stage {
    /// Admission until an inference thread took the job into a batch.
    QueueWait,
    /// Validation, layout conversion and forward transforms of a request.
    Preprocess,
    /// One batch's session runs (all parts).
    Inference,
    /// Inverse transforms, merge and layout conversion of a request.
    Postprocess,
}

/// All metrics of one server.
#[derive(Clone)]
pub struct Metrics {
    /// The registry everything below is registered in.
    registry: Registry,
    /// Request latency by transport and route.
    request_duration: HistogramVec,
    /// Requests by transport, route and outcome.
    requests: IntCounterVec,
    /// Stage histograms, resolved: queue wait, preprocess, inference, postprocess.
    stages: [Histogram; 4],
    /// Rows per session run, by part.
    batch_size: HistogramVec,
    /// Poses admitted to the batcher and not yet answered.
    pub queue_depth: IntGauge,
    /// Requests being processed.
    pub in_flight: IntGauge,
    /// Poses by outcome.
    poses: IntCounterVec,
    /// Parts by name and status.
    parts: IntCounterVec,
    /// Keypoints imputed, by part.
    keypoints_imputed: IntCounterVec,
    /// Missing keypoints left missing because the model's output for them was unusable, by
    /// part.
    model_outputs_unusable: IntCounterVec,
    /// Jobs dropped because their caller went away before inference.
    pub cancelled: IntCounter,
    /// Jobs run on the receiving thread (nothing else admitted) instead of an inference thread.
    pub inline_jobs: IntCounter,
    /// Runs of the inline sessions on made-up rows to keep them warm (`--keep-warm-us`).
    pub keep_warm_runs: IntCounter,
    /// 1 while ready, 0 while starting or draining.
    pub ready: IntGauge,
    /// Open connections, by transport.
    connections: IntGaugeVec,
    /// Connections closed at once because the listener was at its limit, by transport.
    connections_refused: IntCounterVec,
    /// Build and model information (value 1).
    info: IntGaugeVec,
    /// Model reloads by outcome (ok, refused).
    reloads: IntCounterVec,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Metrics")
    }
}

/// A registration failure is a programming error (duplicate name); fail start-up loudly.
fn reg<T: prometheus::core::Collector + Clone + 'static>(registry: &Registry, c: T) -> T {
    if let Err(e) = registry.register(Box::new(c.clone())) {
        panic!("metric registration failed (duplicate name? this is a bug): {e}");
    }
    c
}

impl Metrics {
    /// Creates and registers every metric.
    pub fn new() -> Metrics {
        let registry = Registry::new_custom(Some("sdr_gain".into()), None)
            .unwrap_or_else(|e| panic!("metric registry (this is a bug): {e}"));
        let hist = |name: &str, help: &str, labels: &[&str], buckets: Vec<f64>| {
            let opts = HistogramOpts::new(name, help).buckets(buckets);
            HistogramVec::new(opts, labels)
                .unwrap_or_else(|e| panic!("metric {name} (this is a bug): {e}"))
        };
        let counter = |name: &str, help: &str, labels: &[&str]| {
            IntCounterVec::new(Opts::new(name, help), labels)
                .unwrap_or_else(|e| panic!("metric {name} (this is a bug): {e}"))
        };
        let gauge = |name: &str, help: &str| {
            IntGauge::new(name, help)
                .unwrap_or_else(|e| panic!("metric {name} (this is a bug): {e}"))
        };
        let request_duration = reg(
            &registry,
            hist(
                "request_duration_seconds",
                "Request latency from receipt to answer, by transport and route.",
                &["transport", "route"],
                latency_buckets(),
            ),
        );
        let requests = reg(
            &registry,
            counter(
                "requests_total",
                "Requests by transport, route and outcome (ok, invalid, overloaded, \
                 shutting_down, deadline_exceeded, unauthenticated, internal).",
                &["transport", "route", "outcome"],
            ),
        );
        let stage = reg(
            &registry,
            hist(
                "stage_duration_seconds",
                "Time per processing stage: queue_wait and postprocess per request, \
                 preprocess per request, inference per batch.",
                &["stage"],
                latency_buckets(),
            ),
        );
        let stages = ["queue_wait", "preprocess", "inference", "postprocess"]
            .map(|s| stage.with_label_values(&[s]));
        let batch_size = reg(
            &registry,
            hist(
                // Unit suffix per Prometheus naming (like `_bytes`): the unit is poses.
                "batch_size_poses",
                "Rows (poses) per ONNX Runtime session run, by part.",
                &["part"],
                batch_buckets(),
            ),
        );
        let queue_depth = reg(
            &registry,
            gauge(
                "queue_depth",
                "Poses admitted to the batcher and not yet answered.",
            ),
        );
        let in_flight = reg(
            &registry,
            gauge("in_flight_requests", "Requests being processed."),
        );
        let poses = reg(
            &registry,
            counter(
                "poses_total",
                "Poses answered, by outcome: imputed (at least one keypoint filled, every part \
                 completed), unchanged (nothing missing), incomplete (a part could not be \
                 completed, or a keypoint's model output was unusable).",
                &["outcome"],
            ),
        );
        let parts = reg(
            &registry,
            counter(
                "parts_total",
                "Pose parts answered, by part and status.",
                &["part", "status"],
            ),
        );
        let keypoints_imputed = reg(
            &registry,
            counter(
                "keypoints_imputed_total",
                "Keypoints filled in by the model, by part.",
                &["part"],
            ),
        );
        let model_outputs_unusable = reg(
            &registry,
            counter(
                "model_outputs_unusable_total",
                "Missing keypoints left missing because the model's output for them was \
                 unusable (a position or radius not finite, or a radius negative), by part: a \
                 defective model.",
                &["part"],
            ),
        );
        let cancelled = reg(
            &registry,
            IntCounter::new(
                "cancelled_jobs_total",
                "Queued jobs dropped because their caller went away.",
            )
            .unwrap_or_else(|e| panic!("metric cancelled_jobs_total (this is a bug): {e}")),
        );
        let inline_jobs = reg(
            &registry,
            IntCounter::new(
                "inline_jobs_total",
                "Jobs run on the receiving thread because nothing else was admitted.",
            )
            .unwrap_or_else(|e| panic!("metric inline_jobs_total (this is a bug): {e}")),
        );
        let keep_warm_runs = reg(
            &registry,
            IntCounter::new(
                "keep_warm_runs_total",
                "Runs of the inline sessions on made-up rows after an idle spell (--keep-warm-us).",
            )
            .unwrap_or_else(|e| panic!("metric keep_warm_runs_total (this is a bug): {e}")),
        );
        let ready = reg(
            &registry,
            gauge(
                "ready",
                "1 when ready to serve, 0 while starting or draining.",
            ),
        );
        let connections = reg(
            &registry,
            IntGaugeVec::new(
                Opts::new("open_connections", "Open client connections, by transport."),
                &["transport"],
            )
            .unwrap_or_else(|e| panic!("metric open_connections (this is a bug): {e}")),
        );
        let connections_refused = reg(
            &registry,
            counter(
                "connections_refused_total",
                "Connections closed as soon as accepted, by transport and the limit that was \
                 reached: listener (--max-connections open) or peer \
                 (--max-connections-per-peer open from the address).",
                &["transport", "limit"],
            ),
        );
        let reloads = reg(
            &registry,
            counter(
                "model_reloads_total",
                "Model reloads (SIGHUP or POST /v1/admin/reload) by outcome: ok, refused (the \
                 old model kept serving).",
                &["outcome"],
            ),
        );
        let info = reg(
            &registry,
            IntGaugeVec::new(
                Opts::new(
                    "build_info",
                    "Build and model information; the value is always 1.",
                ),
                &["version", "model", "model_version", "provider"],
            )
            .unwrap_or_else(|e| panic!("metric build_info (this is a bug): {e}")),
        );
        Metrics {
            registry,
            request_duration,
            requests,
            stages,
            batch_size,
            queue_depth,
            in_flight,
            poses,
            parts,
            keypoints_imputed,
            model_outputs_unusable,
            cancelled,
            inline_jobs,
            keep_warm_runs,
            ready,
            connections,
            connections_refused,
            info,
            reloads,
        }
    }

    /// Counts a model reload.
    pub fn reload(&self, ok: bool) {
        self.reloads
            .with_label_values(&[if ok { "ok" } else { "refused" }])
            .inc();
    }

    /// Sets the info gauge and pre-creates the label sets that are known up front, so they
    /// show (at 0) before the first request.
    pub fn describe_model(&self, model: &str, model_version: &str, provider: &str, parts: &[&str]) {
        // one model at a time: a reloaded model replaces the earlier one's series
        self.info.reset();
        self.info
            .with_label_values(&[env!("CARGO_PKG_VERSION"), model, model_version, provider])
            .set(1);
        for part in parts {
            self.batch_size.with_label_values(&[part]);
            self.keypoints_imputed.with_label_values(&[part]);
            self.model_outputs_unusable.with_label_values(&[part]);
            for status in Status::ALL {
                self.parts.with_label_values(&[part, status.as_str()]);
            }
        }
        for outcome in ["imputed", "unchanged", "incomplete"] {
            self.poses.with_label_values(&[outcome]);
        }
        for transport in ["http", "grpc"] {
            self.connections(transport);
        }
    }

    /// The open-connections gauge and the refused-connections counters (the listener's
    /// limit, the per-peer limit) of `transport`.
    pub fn connections(&self, transport: &str) -> (IntGauge, IntCounter, IntCounter) {
        (
            self.connections.with_label_values(&[transport]),
            self.connections_refused
                .with_label_values(&[transport, "listener"]),
            self.connections_refused
                .with_label_values(&[transport, "peer"]),
        )
    }

    /// Records one stage duration.
    #[inline]
    pub fn stage(&self, stage: Stage, d: Duration) {
        self.stages[stage as usize].observe(d.as_secs_f64());
    }

    /// Records one session run's batch size.
    pub fn batch(&self, part: &str, rows: usize) {
        self.batch_size
            .with_label_values(&[part])
            .observe(rows as f64);
    }

    /// A request handle for `transport` and `route`, resolved once per route.
    pub fn route(&self, transport: &'static str, route: &'static str) -> RouteMetrics {
        RouteMetrics {
            duration: self.request_duration.with_label_values(&[transport, route]),
            requests: self.requests.clone(),
            transport,
            route,
        }
    }

    /// Records the poses of one request (aggregated, so a 512-pose request costs a handful
    /// of counter updates, not thousands).
    pub fn tally(&self, tally: &Tally) {
        for part in &tally.parts {
            for (status, n) in Status::ALL.iter().zip(part.statuses) {
                if n > 0 {
                    self.parts
                        .with_label_values(&[part.name, status.as_str()])
                        .inc_by(n);
                }
            }
            if part.imputed > 0 {
                self.keypoints_imputed
                    .with_label_values(&[part.name])
                    .inc_by(part.imputed);
            }
            if part.unusable > 0 {
                self.model_outputs_unusable
                    .with_label_values(&[part.name])
                    .inc_by(part.unusable);
            }
        }
        for (outcome, n) in ["imputed", "unchanged", "incomplete"]
            .iter()
            .zip(tally.poses)
        {
            if n > 0 {
                self.poses.with_label_values(&[outcome]).inc_by(n);
            }
        }
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        if let Err(e) = TextEncoder::new().encode(&self.registry.gather(), &mut buf) {
            tracing::error!(error = %e, "cannot encode metrics");
        }
        String::from_utf8(buf).unwrap_or_default()
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics::new()
    }
}

/// Per-request counts of pose and part outcomes.
#[derive(Debug, Clone, Default)]
pub struct Tally {
    /// Per part, manifest order.
    pub parts: Vec<PartTally>,
    /// Poses by outcome: imputed, unchanged, incomplete.
    pub poses: [u64; 3],
}

/// Counts for one part.
#[derive(Debug, Clone)]
pub struct PartTally {
    /// Part name.
    pub name: &'static str,
    /// Count per status, in [`Status::ALL`] order.
    pub statuses: [u64; 4],
    /// Keypoints imputed.
    pub imputed: u64,
    /// Missing keypoints left missing because the model's output for them was unusable.
    pub unusable: u64,
}

impl Tally {
    /// An empty tally for these parts.
    pub fn new(parts: &[&'static str]) -> Tally {
        Tally {
            parts: parts
                .iter()
                .map(|name| PartTally {
                    name,
                    statuses: [0; 4],
                    imputed: 0,
                    unusable: 0,
                })
                .collect(),
            poses: [0; 3],
        }
    }

    /// Adds one pose: per part (status, keypoints imputed, keypoints left missing because
    /// the model's output for them was unusable).
    pub fn add_pose(&mut self, parts: impl Iterator<Item = (Status, u64, u64)>) {
        let mut any_imputed = false;
        let mut incomplete = false;
        for (tally, (status, imputed, unusable)) in self.parts.iter_mut().zip(parts) {
            let i = Status::ALL.iter().position(|s| *s == status).unwrap_or(0);
            tally.statuses[i] += 1;
            tally.imputed += imputed;
            tally.unusable += unusable;
            any_imputed |= imputed > 0;
            incomplete |=
                matches!(status, Status::TooFewObserved | Status::Degenerate) || unusable > 0;
        }
        let outcome = if incomplete {
            2
        } else if any_imputed {
            0
        } else {
            1
        };
        self.poses[outcome] += 1;
    }
}

/// Request metrics for one transport and route.
#[derive(Clone)]
pub struct RouteMetrics {
    /// Latency histogram for this route.
    duration: Histogram,
    /// Request counter (labelled by outcome at record time).
    requests: IntCounterVec,
    /// Transport label.
    transport: &'static str,
    /// Route label.
    route: &'static str,
}

impl RouteMetrics {
    /// Records one request's latency and outcome.
    pub fn record(&self, elapsed: Duration, outcome: &str) {
        self.duration.observe(elapsed.as_secs_f64());
        self.count(outcome);
    }

    /// Counts one request without a latency (a stream message that could not be read: it
    /// has no start of its own).
    pub fn count(&self, outcome: &str) {
        self.requests
            .with_label_values(&[self.transport, self.route, outcome])
            .inc();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_span_microseconds_to_a_second() {
        let b = latency_buckets();
        assert_eq!(b.first().copied(), Some(1e-6));
        assert!((b.last().copied().unwrap() - 1.0).abs() < 1e-12);
        assert!(b.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(b.len(), 19);
    }

    #[test]
    fn render_has_prefixed_names() {
        let m = Metrics::new();
        m.describe_model("m", "1", "cpu", &["head", "body"]);
        m.route("http", "/v1/complete")
            .record(Duration::from_micros(30), "ok");
        m.stage(Stage::Inference, Duration::from_micros(7));
        let mut t = Tally::new(&["head", "body"]);
        t.add_pose([(Status::Imputed, 2, 0), (Status::Complete, 0, 0)].into_iter());
        // A pose whose head had one keypoint without a finite answer is incomplete.
        t.add_pose([(Status::Imputed, 1, 1), (Status::Complete, 0, 0)].into_iter());
        m.tally(&t);
        let text = m.render();
        for needle in [
            "sdr_gain_request_duration_seconds_bucket{route=\"/v1/complete\",transport=\"http\",le=\"0.00005\"} 1",
            "sdr_gain_requests_total{outcome=\"ok\",route=\"/v1/complete\",transport=\"http\"} 1",
            "sdr_gain_stage_duration_seconds_count{stage=\"inference\"} 1",
            "sdr_gain_keypoints_imputed_total{part=\"head\"} 3",
            "sdr_gain_model_outputs_unusable_total{part=\"head\"} 1",
            "sdr_gain_poses_total{outcome=\"imputed\"} 1",
            "sdr_gain_poses_total{outcome=\"incomplete\"} 1",
            "sdr_gain_build_info{model=\"m\",model_version=\"1\",provider=\"cpu\"",
            "sdr_gain_parts_total{part=\"body\",status=\"complete\"} 2",
        ] {
            assert!(text.contains(needle), "missing {needle}\n{text}");
        }
    }
}
