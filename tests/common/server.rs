//! The real server in-process: the shipped model, real ONNX Runtime, listeners on 127.0.0.1
//! port 0. Shared by the service's tests and the load generator's (`loadgen/tests`).

use std::{
    net::SocketAddr,
    path::{Path, PathBuf},
    sync::Once,
    time::Duration,
};

use sdr_gain::{
    Core, CoreConfig, Metrics, Model, ModelOptions, Provider,
    auth::Auth,
    batcher::BatcherConfig,
    server::{self, GrpcLimits, HttpLimits, Listeners, ServerOptions},
    tls::TlsFiles,
};
use tokio::{net::TcpListener, sync::oneshot, task::JoinHandle};

/// The repository root: the service package's folder (the load generator's package is
/// `loadgen/` below it).
pub fn repo_root() -> PathBuf {
    let package = Path::new(env!("CARGO_MANIFEST_DIR"));
    package
        .ancestors()
        .find(|d| d.join("models").is_dir())
        .unwrap_or(package)
        .to_path_buf()
}

/// The shipped default model (one whole-pose part, with uncertainty radii).
pub fn model_dir() -> PathBuf {
    repo_root().join(SHIPPED[0].0)
}

/// The shipped paper-architecture model (two parts, head and body, without radii): the tests
/// that need work of one part only run on it.
pub fn paper_model_dir() -> PathBuf {
    repo_root().join(SHIPPED[2].0)
}

/// Every shipped model directory with the golden fixture file the trainer wrote for it
/// (relative to the repository root): the default model, its `wide` profile (the same recipe
/// 256 wide: a little more accurate, beyond the default's serving budget) and the paper's
/// architecture.
pub const SHIPPED: [(&str, &str); 3] = [
    ("models/sdr-gain-coco", "tests/fixtures/golden.json"),
    (
        "models/sdr-gain-coco-wide",
        "tests/fixtures/golden-wide.json",
    ),
    ("models/sdr-gain-paper", "tests/fixtures/golden-paper.json"),
];

/// The golden fixture file of a shipped model directory (its last path components name it),
/// or `None` for a model that is not shipped.
pub fn fixture_of(model_dir: &Path) -> Option<PathBuf> {
    SHIPPED
        .iter()
        .find(|(dir, _)| model_dir.ends_with(dir))
        .map(|(_, file)| repo_root().join(file))
}

/// Runs this test process from the repository root, as the server is run: ONNX Runtime is
/// then found the way the server finds it (`./.venv`, or `ORT_DYLIB_PATH`). A test starts
/// in its package's folder, which for the load generator's tests is `loadgen/`.
fn at_repo_root() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let root = repo_root();
        if let Err(e) = std::env::set_current_dir(&root) {
            panic!("cannot change to {}: {e}", root.display());
        }
    });
}

/// Loads the real default model (ONNX Runtime found the way the server finds it).
pub fn load_model() -> Model {
    load_model_from(model_dir())
}

/// Loads a real model from `dir`.
pub fn load_model_from(dir: PathBuf) -> Model {
    at_repo_root();
    let opts = ModelOptions {
        dir,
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
    /// Also serve HTTP on this Unix socket.
    pub http_uds: Option<PathBuf>,
    /// Also serve gRPC on this Unix socket.
    pub grpc_uds: Option<PathBuf>,
    /// The model directory (default: the shipped default model).
    pub model: PathBuf,
    /// Open connections per listener.
    pub max_connections: usize,
    /// Open connections per listener from one IP address.
    pub max_connections_per_peer: usize,
    /// HTTP/1 limits.
    pub http: HttpLimits,
    /// gRPC HTTP/2 limits.
    pub grpc: GrpcLimits,
    /// Authentication (default: off).
    pub auth: Auth,
    /// TLS for HTTP and gRPC (default: plain).
    pub tls: Option<TlsFiles>,
}

impl Default for TestConfig {
    fn default() -> Self {
        TestConfig {
            batcher: BatcherConfig::default(),
            max_poses: 64,
            max_body_bytes: 256 * 1024,
            drain_timeout: Duration::from_secs(10),
            metrics_port: false,
            http_uds: None,
            grpc_uds: None,
            model: model_dir(),
            max_connections: ServerOptions::default().max_connections,
            max_connections_per_peer: ServerOptions::default().max_connections_per_peer,
            http: ServerOptions::default().http,
            grpc: ServerOptions::default().grpc,
            auth: Auth::off(),
            tls: None,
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
        load_model_from(cfg.model.clone()),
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
        http_uds: None,
        grpc_uds: None,
    }
    .with_unix(cfg.http_uds.as_deref(), cfg.grpc_uds.as_deref())
    .expect("bind the Unix sockets");
    let (tx, rx) = oneshot::channel::<()>();
    let options = ServerOptions {
        max_body_bytes: cfg.max_body_bytes,
        drain_timeout: cfg.drain_timeout,
        max_connections: cfg.max_connections,
        max_connections_per_peer: cfg.max_connections_per_peer,
        http: cfg.http,
        grpc: cfg.grpc,
        auth: cfg.auth.clone(),
        tls: cfg.tls.clone(),
        reload: Some(ModelOptions {
            dir: cfg.model.clone(),
            provider: Provider::Cpu,
            ort_library: None,
            intra_op_threads: 1,
        }),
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
