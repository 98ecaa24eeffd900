//! Shared helpers of the integration tests: the real model, a real server on port 0.
#![allow(dead_code)]

pub mod process;

use std::{net::SocketAddr, path::PathBuf, time::Duration};

use sdr_gain::{
    Core, CoreConfig, Metrics, Model, ModelOptions, Provider,
    batcher::BatcherConfig,
    server::{self, Listeners, ServerOptions},
};
use tokio::{net::TcpListener, sync::oneshot, task::JoinHandle};

/// The shipped model, relative to the crate root.
pub fn model_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/sdr-gain-coco")
}

/// Loads the real model (ONNX Runtime found the way the server finds it).
pub fn load_model() -> Model {
    let opts = ModelOptions {
        dir: model_dir(),
        provider: Provider::Cpu,
        ort_library: None,
        intra_op_threads: 1,
    };
    match Model::load(&opts) {
        Ok(m) => m,
        Err(e) => panic!("cannot load the model (run scripts/setup?): {e}"),
    }
}

/// Settings of a test server.
#[derive(Clone, Debug)]
pub struct TestConfig {
    /// Batcher settings.
    pub batcher: BatcherConfig,
    /// Most poses per request.
    pub max_poses: usize,
    /// Body limit.
    pub max_body_bytes: usize,
    /// Drain timeout.
    pub drain_timeout: Duration,
    /// Also serve /metrics on its own port.
    pub metrics_port: bool,
}

impl Default for TestConfig {
    fn default() -> Self {
        TestConfig {
            batcher: BatcherConfig::default(),
            max_poses: 64,
            max_body_bytes: 256 * 1024,
            drain_timeout: Duration::from_secs(10),
            metrics_port: false,
        }
    }
}

/// A running server.
pub struct TestServer {
    /// HTTP address.
    pub http: SocketAddr,
    /// gRPC address.
    pub grpc: SocketAddr,
    /// Separate metrics address, if any.
    pub metrics: Option<SocketAddr>,
    /// The core (for in-process checks).
    pub core: Core,
    /// Resolves the server's shutdown future.
    shutdown: Option<oneshot::Sender<()>>,
    /// The server task.
    pub task: Option<JoinHandle<Result<(), sdr_gain::StartupError>>>,
}

impl TestServer {
    /// Base URL of the HTTP API.
    pub fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.http, path)
    }

    /// Starts draining (as SIGTERM would).
    pub fn begin_shutdown(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
    }

    /// Shuts down and waits for `run` to return.
    pub async fn stop(mut self) -> Result<(), sdr_gain::StartupError> {
        self.begin_shutdown();
        let task = self.task.take().expect("running");
        tokio::time::timeout(Duration::from_secs(30), task)
            .await
            .expect("server stops")
            .expect("server task")
    }
}

/// Starts the real server on 127.0.0.1 port 0 with the real model.
pub async fn start(cfg: TestConfig) -> TestServer {
    let core = Core::new(
        load_model(),
        CoreConfig {
            batcher: cfg.batcher.clone(),
            max_poses_per_request: cfg.max_poses,
        },
        Metrics::new(),
    )
    .expect("core starts");
    let http = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let grpc = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let (http_addr, grpc_addr) = (http.local_addr().unwrap(), grpc.local_addr().unwrap());
    let metrics = if cfg.metrics_port {
        Some(TcpListener::bind("127.0.0.1:0").await.unwrap())
    } else {
        None
    };
    let metrics_addr = metrics.as_ref().map(|l| l.local_addr().unwrap());
    let listeners = Listeners {
        http,
        grpc,
        metrics,
    };
    let (tx, rx) = oneshot::channel::<()>();
    let options = ServerOptions {
        max_body_bytes: cfg.max_body_bytes,
        drain_timeout: cfg.drain_timeout,
    };
    let task = tokio::spawn(server::run(core.clone(), listeners, options, async move {
        let _ = rx.await;
    }));
    TestServer {
        http: http_addr,
        grpc: grpc_addr,
        metrics: metrics_addr,
        core,
        shutdown: Some(tx),
        task: Some(task),
    }
}

/// A complete standing person in OpenPose-18 order (pixels), taken from a COCO pose.
pub const PERSON18: [[f64; 3]; 18] = [
    [169.0, 345.0, 0.9],
    [149.5, 393.5, 0.9],
    [128.0, 398.0, 0.9],
    [121.0, 457.0, 0.8],
    [115.0, 505.0, 0.7],
    [171.0, 389.0, 0.9],
    [185.0, 431.0, 0.8],
    [190.0, 470.0, 0.7],
    [133.0, 509.0, 0.9],
    [130.0, 565.0, 0.8],
    [128.0, 615.0, 0.8],
    [160.0, 506.0, 0.9],
    [164.0, 560.0, 0.8],
    [166.0, 610.0, 0.7],
    [162.0, 341.0, 0.9],
    [174.0, 339.0, 0.9],
    [150.0, 348.0, 0.8],
    [184.0, 346.0, 0.8],
];

/// PERSON18 with the given OpenPose-18 keypoints missing (null).
pub fn person18_missing(missing: &[usize]) -> Vec<Option<[f64; 3]>> {
    PERSON18
        .iter()
        .enumerate()
        .map(|(i, k)| if missing.contains(&i) { None } else { Some(*k) })
        .collect()
}

/// JSON for `person18_missing`.
pub fn pose_json(missing: &[usize]) -> serde_json::Value {
    serde_json::json!({ "keypoints": person18_missing(missing) })
}

/// A config whose inference threads hold the first job for `wait` (to keep work in flight).
pub fn holding(wait: Duration, queue_capacity: usize) -> TestConfig {
    TestConfig {
        batcher: BatcherConfig {
            max_batch: 512,
            max_wait: wait,
            queue_capacity,
            ..BatcherConfig::default()
        },
        max_poses: queue_capacity.min(64),
        ..TestConfig::default()
    }
}

/// GET /metrics of the server at `addr` (the Prometheus text).
pub async fn scrape(addr: SocketAddr) -> String {
    let r = reqwest::Client::builder()
        .no_proxy()
        .timeout(Duration::from_secs(10))
        .build()
        .unwrap()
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
