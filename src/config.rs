//! Command line and environment configuration. Every flag has an `SDR_GAIN_*` environment
//! fallback; the doc comments below are the `--help` text.

use std::{net::SocketAddr, path::PathBuf, time::Duration};

use clap::{Args, Parser, Subcommand, ValueEnum};

use crate::{
    auth::Auth,
    batcher::BatcherConfig,
    core::CoreConfig,
    error::StartupError,
    model::ModelOptions,
    model::Provider,
    server::{GrpcLimits, HttpLimits, ServerOptions},
    telemetry::TelemetryOptions,
    tls::TlsFiles,
};

/// SDR-GAIN pose completion: fills in the occluded keypoints of pedestrian poses, served over
/// HTTP/JSON and gRPC from batched ONNX Runtime inference.
#[derive(Debug, Parser)]
#[command(name = "sdr-gain", version, args_conflicts_with_subcommands = true)]
pub struct Cli {
    /// What to do (default: serve).
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Server options when no subcommand is given.
    #[command(flatten)]
    pub serve: ServeArgs,
}

impl Cli {
    /// The command, with `serve` as the default.
    pub fn into_command(self) -> Command {
        self.command
            .unwrap_or_else(|| Command::Serve(Box::new(self.serve)))
    }
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the HTTP and gRPC server (the default).
    Serve(Box<ServeArgs>),
    /// Complete a request offline, without a server: reads the same JSON as POST /v1/complete
    /// from a file (or stdin) and prints the response JSON.
    Complete(CompleteArgs),
    /// Check a running server's readiness (GET /readyz on the local HTTP port); exit 0 when
    /// ready, 1 otherwise. Meant for container HEALTHCHECKs.
    Health(HealthArgs),
}

/// Log output format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    Text,
    /// One JSON object per line.
    Json,
}

/// Model and inference options (shared by `serve` and `complete`).
#[derive(Debug, Clone, Args)]
pub struct ModelArgs {
    /// Model directory (manifest.json plus the ONNX files).
    #[arg(
        long,
        env = "SDR_GAIN_MODEL_DIR",
        default_value = "models/sdr-gain-coco"
    )]
    pub model_dir: PathBuf,

    /// Execution provider. cuda fails at start-up where it cannot load (no silent fallback).
    #[arg(long, env = "SDR_GAIN_PROVIDER", value_enum, default_value_t = Provider::Cpu)]
    pub provider: Provider,

    /// ONNX Runtime shared library. Unset: ORT_DYLIB_PATH, then
    /// ./.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.*, then next to
    /// the executable, then /usr/local/lib and /usr/lib.
    #[arg(long, env = "SDR_GAIN_ORT_LIBRARY")]
    pub ort_library: Option<PathBuf>,

    /// ONNX Runtime intra-op threads per session.
    #[arg(long, env = "SDR_GAIN_INTRA_OP_THREADS", default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..))]
    pub intra_op_threads: u16,

    /// Inference threads, each with its own sessions.
    #[arg(long, env = "SDR_GAIN_INFERENCE_THREADS", default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..))]
    pub inference_threads: u16,

    /// Most poses per batch (rows per session run).
    #[arg(long, env = "SDR_GAIN_MAX_BATCH", default_value_t = 512, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub max_batch: u32,

    /// Microseconds an inference thread waits for more work to fill a batch (0: run at once;
    /// at most 1 s).
    #[arg(long, env = "SDR_GAIN_MAX_WAIT_US", default_value_t = 0, value_parser = clap::value_parser!(u64).range(0..=1_000_000))]
    pub max_wait_us: u64,

    /// Requests of at most this many poses that arrive while nothing else is being computed
    /// run on the receiving thread instead of being handed to an inference thread, which saves
    /// two thread wake-ups (0, or a --max-wait-us window: always hand over). Anything arriving
    /// meanwhile is batched.
    #[arg(long, env = "SDR_GAIN_INLINE_MAX_POSES", default_value_t = 32, value_parser = clap::value_parser!(u32).range(0..=65536))]
    pub inline_max_poses: u32,

    /// Microseconds the sessions of those receiving-thread runs may stay idle before a
    /// keeper thread runs them on made-up rows, so that a request after a quiet spell finds
    /// them in the caches (0: off; at most 1 s). Costs one one-pose run per period while idle
    /// and delays a request by at most one such run; see docs/BENCHMARKS.md for what it buys.
    /// Needs receiving-thread runs (--inline-max-poses above 0, --max-wait-us 0).
    #[arg(long, env = "SDR_GAIN_KEEP_WARM_US", default_value_t = 0, value_parser = clap::value_parser!(u64).range(0..=1_000_000))]
    pub keep_warm_us: u64,

    /// Most poses admitted and not yet answered; beyond it requests get 429 /
    /// RESOURCE_EXHAUSTED at once.
    #[arg(long, env = "SDR_GAIN_QUEUE_CAPACITY", default_value_t = 8192, value_parser = clap::value_parser!(u32).range(1..))]
    pub queue_capacity: u32,

    /// Most poses in one request (or one stream frame).
    #[arg(long, env = "SDR_GAIN_MAX_POSES_PER_REQUEST", default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_poses_per_request: u32,

    /// Log format.
    #[arg(long, env = "SDR_GAIN_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,

    /// Log filter: a level, or `target=level` pairs separated by commas (e.g. `info`,
    /// `warn,sdr_gain=debug`; tracing-subscriber's `Targets` syntax).
    #[arg(long, env = "SDR_GAIN_LOG", default_value = "info")]
    pub log: String,
}

impl ModelArgs {
    /// How to load the model.
    pub fn model_options(&self) -> ModelOptions {
        ModelOptions {
            dir: self.model_dir.clone(),
            provider: self.provider,
            ort_library: self.ort_library.clone(),
            intra_op_threads: usize::from(self.intra_op_threads),
        }
    }

    /// Core (batching and limits) settings.
    pub fn core_config(&self) -> CoreConfig {
        CoreConfig {
            batcher: BatcherConfig {
                max_batch: self.max_batch as usize,
                max_wait: Duration::from_micros(self.max_wait_us),
                queue_capacity: self.queue_capacity as usize,
                threads: usize::from(self.inference_threads),
                inline_max_poses: self.inline_max_poses as usize,
                keep_warm: Duration::from_micros(self.keep_warm_us),
            },
            max_poses_per_request: self.max_poses_per_request as usize,
        }
    }
}

/// `serve` options.
#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// Model and inference options.
    #[command(flatten)]
    pub model: ModelArgs,

    /// HTTP listen address (JSON API, health, metrics).
    #[arg(long, env = "SDR_GAIN_HTTP_ADDR", default_value = "0.0.0.0:8080")]
    pub http_addr: SocketAddr,

    /// gRPC listen address.
    #[arg(long, env = "SDR_GAIN_GRPC_ADDR", default_value = "0.0.0.0:50051")]
    pub grpc_addr: SocketAddr,

    /// Also serve the HTTP API on this Unix domain socket (clients on the same host; no TLS,
    /// the file's permissions guard it; a stale socket file is replaced).
    #[arg(long, env = "SDR_GAIN_HTTP_UDS")]
    pub http_uds: Option<PathBuf>,

    /// Also serve gRPC on this Unix domain socket (e.g. `unix:///run/sdr-gain/grpc.sock` for
    /// a gRPC client on the same host).
    #[arg(long, env = "SDR_GAIN_GRPC_UDS")]
    pub grpc_uds: Option<PathBuf>,

    /// Separate listen address for GET /metrics (it is always on the HTTP port as well).
    #[arg(long, env = "SDR_GAIN_METRICS_ADDR")]
    pub metrics_addr: Option<SocketAddr>,

    /// Largest accepted request body in bytes (HTTP 413 beyond; a larger gRPC message gets
    /// OUT_OF_RANGE).
    #[arg(long, env = "SDR_GAIN_MAX_BODY_BYTES", default_value_t = 4 * 1024 * 1024)]
    pub max_body_bytes: usize,

    /// Milliseconds to finish admitted work after SIGTERM/SIGINT before exiting anyway.
    #[arg(long, env = "SDR_GAIN_DRAIN_TIMEOUT_MS", default_value_t = 10_000)]
    pub drain_timeout_ms: u64,

    /// Open connections per listener (HTTP, gRPC, the metrics port each); a connection past it
    /// is closed as soon as it is accepted (sdr_gain_connections_refused_total{limit="listener"}).
    #[arg(long, env = "SDR_GAIN_MAX_CONNECTIONS", default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    pub max_connections: u32,

    /// Open connections per listener from one IP address (TCP; a Unix socket's peers are only
    /// under --max-connections); past it a connection is closed as soon as it is accepted, so
    /// one client cannot take every place of --max-connections
    /// (sdr_gain_connections_refused_total{limit="peer"}). Behind a proxy or a NAT every client
    /// has its address: raise it up to --max-connections.
    #[arg(long, env = "SDR_GAIN_MAX_CONNECTIONS_PER_PEER", default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    pub max_connections_per_peer: u32,

    /// Largest request head in bytes: HTTP request line and headers (431 beyond), gRPC
    /// metadata (the HTTP/2 header list).
    #[arg(long, env = "SDR_GAIN_MAX_HEADER_BYTES", default_value_t = 16 * 1024, value_parser = clap::value_parser!(u32).range(1024..=1_048_576))]
    pub max_header_bytes: u32,

    /// Most headers in an HTTP request (431 beyond).
    #[arg(long, env = "SDR_GAIN_MAX_HEADERS", default_value_t = 64, value_parser = clap::value_parser!(u16).range(1..=1000))]
    pub max_headers: u16,

    /// Milliseconds an HTTP client has to send a request's head; a slower one is disconnected
    /// (slowloris).
    #[arg(long, env = "SDR_GAIN_HEADER_READ_TIMEOUT_MS", default_value_t = 5_000, value_parser = clap::value_parser!(u64).range(100..=600_000))]
    pub header_read_timeout_ms: u64,

    /// Milliseconds an HTTP keep-alive connection may wait for its next request before it is
    /// closed.
    #[arg(long, env = "SDR_GAIN_IDLE_TIMEOUT_MS", default_value_t = 60_000, value_parser = clap::value_parser!(u64).range(100..=3_600_000))]
    pub idle_timeout_ms: u64,

    /// Milliseconds from the end of an HTTP request's head to the end of writing its answer;
    /// a slower one (a body sent byte by byte, an answer not read) is disconnected.
    #[arg(long, env = "SDR_GAIN_REQUEST_TIMEOUT_MS", default_value_t = 30_000, value_parser = clap::value_parser!(u64).range(100..=3_600_000))]
    pub request_timeout_ms: u64,

    /// Concurrent gRPC calls (HTTP/2 streams) per connection.
    #[arg(long, env = "SDR_GAIN_GRPC_MAX_CONCURRENT_STREAMS", default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..=65_536))]
    pub grpc_max_concurrent_streams: u32,

    /// Milliseconds between HTTP/2 keep-alive pings on gRPC connections (dead peers are found
    /// and dropped).
    #[arg(long, env = "SDR_GAIN_GRPC_KEEPALIVE_INTERVAL_MS", default_value_t = 30_000, value_parser = clap::value_parser!(u64).range(1_000..=3_600_000))]
    pub grpc_keepalive_interval_ms: u64,

    /// Milliseconds a gRPC peer has to answer a keep-alive ping before it is disconnected.
    #[arg(long, env = "SDR_GAIN_GRPC_KEEPALIVE_TIMEOUT_MS", default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(100..=600_000))]
    pub grpc_keepalive_timeout_ms: u64,

    /// File of API tokens, one per line (`#` comments; each at least 16 characters): when
    /// given (or SDR_GAIN_AUTH_TOKENS, comma-separated, is set), every route needs one, as
    /// `authorization: Bearer <token>` or `x-api-key: <token>`; else 401 / UNAUTHENTICATED.
    #[arg(long, env = "SDR_GAIN_AUTH_TOKENS_FILE")]
    pub auth_tokens_file: Option<PathBuf>,

    /// With tokens configured, health routes (HTTP /healthz, /readyz; gRPC grpc.health.v1)
    /// need one too (default: open, for probes).
    #[arg(long, env = "SDR_GAIN_AUTH_HEALTH")]
    pub auth_health: bool,

    /// With tokens configured, /metrics needs one too (default: open, for scrapers).
    #[arg(long, env = "SDR_GAIN_AUTH_METRICS")]
    pub auth_metrics: bool,

    /// TLS certificate chain (PEM, leaf first) for the HTTP and gRPC listeners; with
    /// --tls-key, both speak TLS only (the metrics port stays plain). Reloaded when it changes.
    #[arg(long, env = "SDR_GAIN_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,

    /// Private key (PEM) of --tls-cert.
    #[arg(long, env = "SDR_GAIN_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,

    /// CA certificates (PEM): with it, clients must present a certificate signed by one of
    /// them and valid now (mutual TLS).
    #[arg(long, env = "SDR_GAIN_TLS_CLIENT_CA", requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,

    /// Milliseconds between checks of the TLS files for changes (new connections get the new
    /// files; open ones keep theirs).
    #[arg(long, env = "SDR_GAIN_TLS_RELOAD_INTERVAL_MS", default_value_t = 5_000, value_parser = clap::value_parser!(u64).range(100..=3_600_000))]
    pub tls_reload_interval_ms: u64,

    /// Largest gRPC answer message in bytes (the call fails with OUT_OF_RANGE beyond).
    #[arg(long, env = "SDR_GAIN_MAX_RESPONSE_BYTES", default_value_t = 64 * 1024 * 1024, value_parser = clap::value_parser!(u64).range(1024..=4_294_967_295))]
    pub max_response_bytes: u64,

    /// OpenTelemetry traces: the OTLP/gRPC collector to export them to (e.g.
    /// `http://localhost:4317`; plain http only, no TLS). A span per request with a child span per stage; a W3C
    /// `traceparent` from the caller (HTTP header or gRPC metadata) is the parent. Unset: no
    /// traces (the OTEL_EXPORTER_OTLP_* variables alone do not turn them on).
    #[arg(long, env = "SDR_GAIN_OTLP_ENDPOINT")]
    pub otlp_endpoint: Option<String>,

    /// `service.name` of the exported traces.
    #[arg(long, env = "SDR_GAIN_OTLP_SERVICE_NAME", default_value = "sdr-gain")]
    pub otlp_service_name: String,

    /// Fraction of new traces sampled, 0 to 1; a request whose caller sent a `traceparent`
    /// follows the caller's sampled flag instead.
    #[arg(long, env = "SDR_GAIN_OTLP_SAMPLE_RATIO", default_value_t = 1.0, value_parser = parse_ratio)]
    pub otlp_sample_ratio: f64,
}

/// A number in [0, 1].
fn parse_ratio(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(r) if (0.0..=1.0).contains(&r) => Ok(r),
        _ => Err(format!("expected a number from 0 to 1, got {s:?}")),
    }
}

/// The environment variable with API tokens (comma-separated); read from the environment only,
/// never a flag, so that tokens do not show in the process list.
pub const AUTH_TOKENS_ENV: &str = "SDR_GAIN_AUTH_TOKENS";

impl ServeArgs {
    /// Trace export settings.
    pub fn telemetry_options(&self) -> TelemetryOptions {
        TelemetryOptions {
            endpoint: self.otlp_endpoint.clone().filter(|e| !e.trim().is_empty()),
            service_name: self.otlp_service_name.clone(),
            sample_ratio: self.otlp_sample_ratio,
        }
    }

    /// The server's options (reads the auth tokens).
    pub fn server_options(&self) -> Result<ServerOptions, StartupError> {
        let ms = Duration::from_millis;
        let tokens = std::env::var(AUTH_TOKENS_ENV).ok();
        let auth = Auth::load(
            self.auth_tokens_file.as_deref(),
            tokens.as_deref(),
            self.auth_health,
            self.auth_metrics,
        )?;
        Ok(ServerOptions {
            max_body_bytes: self.max_body_bytes,
            drain_timeout: ms(self.drain_timeout_ms),
            max_connections: self.max_connections as usize,
            max_connections_per_peer: self.max_connections_per_peer as usize,
            http: HttpLimits {
                max_header_bytes: self.max_header_bytes as usize,
                max_headers: usize::from(self.max_headers),
                header_read_timeout: ms(self.header_read_timeout_ms),
                idle_timeout: ms(self.idle_timeout_ms),
                request_timeout: ms(self.request_timeout_ms),
            },
            grpc: GrpcLimits {
                max_header_bytes: self.max_header_bytes,
                max_concurrent_streams: self.grpc_max_concurrent_streams,
                keepalive_interval: ms(self.grpc_keepalive_interval_ms),
                keepalive_timeout: ms(self.grpc_keepalive_timeout_ms),
                max_response_bytes: usize::try_from(self.max_response_bytes).unwrap_or(usize::MAX),
            },
            auth,
            tls: match (&self.tls_cert, &self.tls_key) {
                (Some(cert), Some(key)) => Some(TlsFiles {
                    cert: cert.clone(),
                    key: key.clone(),
                    client_ca: self.tls_client_ca.clone(),
                    reload_interval: ms(self.tls_reload_interval_ms),
                }),
                _ => None,
            },
            // SIGHUP reloads the --model-dir; POST /v1/admin/reload (with authentication on)
            // any directory, with these options
            reload: Some(self.model.model_options()),
        })
    }
}

/// `complete` options.
#[derive(Debug, Clone, Args)]
pub struct CompleteArgs {
    /// Model and inference options.
    #[command(flatten)]
    pub model: ModelArgs,

    /// Request JSON file; `-` or absent reads stdin.
    pub input: Option<PathBuf>,

    /// Pretty-print the response.
    #[arg(long)]
    pub pretty: bool,
}

/// `health` options.
#[derive(Debug, Clone, Args)]
pub struct HealthArgs {
    /// The server's HTTP address; an unspecified IP (0.0.0.0 or ::) means this host.
    #[arg(long, env = "SDR_GAIN_HTTP_ADDR", default_value = "0.0.0.0:8080")]
    pub http_addr: SocketAddr,

    /// Give up after this many milliseconds.
    #[arg(long, env = "SDR_GAIN_HEALTH_TIMEOUT_MS", default_value_t = 2000)]
    pub timeout_ms: u64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn cli_is_consistent() {
        <Cli as CommandFactory>::command().debug_assert();
    }

    #[test]
    fn serve_is_the_default() {
        let cli = Cli::try_parse_from(["sdr-gain", "--http-addr", "127.0.0.1:1"]).unwrap();
        match cli.into_command() {
            Command::Serve(s) => {
                assert_eq!(s.http_addr.port(), 1);
                assert_eq!(s.model.max_batch, 512);
                assert_eq!(s.model.model_dir, PathBuf::from("models/sdr-gain-coco"));
            }
            other => panic!("{other:?}"),
        }
        let cli =
            Cli::try_parse_from(["sdr-gain", "complete", "x.json", "--max-batch", "8"]).unwrap();
        assert!(matches!(cli.into_command(), Command::Complete(c) if c.model.max_batch == 8));
        assert!(Cli::try_parse_from(["sdr-gain", "--max-batch", "0"]).is_err());
        assert!(Cli::try_parse_from(["sdr-gain", "--provider", "tpu"]).is_err());
        assert!(Cli::try_parse_from(["sdr-gain", "--otlp-sample-ratio", "1.5"]).is_err());
        let cli = Cli::try_parse_from(["sdr-gain", "--otlp-sample-ratio", "0.25"]).unwrap();
        match cli.into_command() {
            Command::Serve(s) => {
                let t = s.telemetry_options();
                assert_eq!((t.endpoint, t.sample_ratio), (None, 0.25));
                assert_eq!(t.service_name, "sdr-gain");
            }
            other => panic!("{other:?}"),
        }
    }
}
