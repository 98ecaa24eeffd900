//! Optional OpenTelemetry traces (`--otlp-endpoint`): every API request is a server span
//! (the HTTP route or the gRPC method) with a child span per stage — `preprocess` (validation,
//! admission, transforms), `queue_wait`, `inference` (inline or on an inference thread; a
//! batched run is one child span per job, each covering the whole batch run), `postprocess`
//! and `encode` — exported over OTLP/gRPC by a batch processor. A W3C `traceparent` (and
//! `tracestate`) in the HTTP headers or the gRPC metadata makes the server span a child of
//! the caller's; an absent or invalid one starts a new trace.
//!
//! Off by default. Off, no exporter exists and the stage spans are not even created
//! ([`enabled`] is one relaxed load; [`stage_span!`] gives `Span::none()`), so a request
//! costs what it did without tracing.

use std::{
    sync::atomic::{AtomicBool, Ordering},
    time::Duration,
};

use opentelemetry::{
    propagation::{Extractor, TextMapPropagator},
    trace::{TraceContextExt as _, TracerProvider as _},
};
use opentelemetry_otlp::{SpanExporter, WithExportConfig};
use opentelemetry_sdk::{
    Resource,
    propagation::TraceContextPropagator,
    trace::{Sampler, SdkTracerProvider},
};
use tracing::Span;
use tracing_opentelemetry::OpenTelemetrySpanExt;
use tracing_subscriber::{
    Layer,
    filter::{LevelFilter, Targets},
    registry::LookupSpan,
};

use crate::error::StartupError;

/// Set once the exporter runs; read on every request.
static ENABLED: AtomicBool = AtomicBool::new(false);

/// Whether traces are exported (spans beyond the request's are made only then).
#[inline]
pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// A stage span (`tracing::info_span!` arguments) when traces are exported, else
/// `Span::none()` (no subscriber call, no allocation).
#[macro_export]
macro_rules! stage_span {
    ($($arg:tt)*) => {
        if $crate::telemetry::enabled() {
            ::tracing::info_span!($($arg)*)
        } else {
            ::tracing::Span::none()
        }
    };
}

/// The target of spans that are logged but never exported (health probes, scrapes).
pub const UNTRACED: &str = "sdr_gain::untraced";

/// The tracer name (the instrumentation scope of every span).
const SCOPE: &str = "sdr-gain";

/// How long shutdown waits for the last spans to be exported.
pub const FLUSH_TIMEOUT: Duration = Duration::from_secs(5);

/// Trace export settings (`serve` flags).
#[derive(Clone, Debug)]
pub struct TelemetryOptions {
    /// OTLP/gRPC collector endpoint (e.g. `http://localhost:4317`); `None`: traces off.
    pub endpoint: Option<String>,
    /// `service.name` of the exported resource.
    pub service_name: String,
    /// Fraction of new traces sampled (a caller's sampled flag is followed).
    pub sample_ratio: f64,
}

/// The running exporter; [`Telemetry::shutdown`] flushes it.
#[derive(Debug)]
pub struct Telemetry {
    /// Owns the batch processor and its exporter.
    provider: SdkTracerProvider,
}

impl Telemetry {
    /// Starts the exporter when an endpoint is configured (`None` otherwise). Must be called
    /// inside a Tokio runtime that outlives it: the gRPC channel's connection task runs there.
    pub fn start(options: &TelemetryOptions) -> Result<Option<Telemetry>, StartupError> {
        let Some(endpoint) = options.endpoint.as_deref() else {
            return Ok(None);
        };
        let bad =
            |why: String| StartupError::Config(format!("--otlp-endpoint {endpoint:?}: {why}"));
        let uri: http::Uri = endpoint.parse().map_err(|e| bad(format!("{e}")))?;
        // plain OTLP/gRPC only: the exporter is built without TLS (a collector beside the
        // service, or a TLS-terminating sidecar)
        if uri.scheme_str() == Some("https") {
            return Err(bad(
                "https is not supported (built without TLS): use http:// to a local collector"
                    .into(),
            ));
        }
        if uri.scheme_str() != Some("http") || uri.host().is_none() {
            return Err(bad("expected http://host:port".into()));
        }
        let exporter = SpanExporter::builder()
            .with_tonic()
            .with_endpoint(endpoint)
            .with_timeout(Duration::from_secs(10))
            .build()
            .map_err(|e| bad(e.to_string()))?;
        let provider = SdkTracerProvider::builder()
            .with_batch_exporter(exporter)
            .with_sampler(Sampler::ParentBased(Box::new(Sampler::TraceIdRatioBased(
                options.sample_ratio,
            ))))
            .with_resource(
                Resource::builder()
                    .with_service_name(options.service_name.clone())
                    .build(),
            )
            .build();
        ENABLED.store(true, Ordering::Relaxed);
        Ok(Some(Telemetry { provider }))
    }

    /// The `tracing` layer that turns this crate's spans into OpenTelemetry spans. Filtered
    /// on its own (this crate's spans and events at info and above), independently of the
    /// log filter: `--log warn` does not turn traces off, and `--log debug` does not export
    /// the HTTP/2 stack's spans.
    pub fn layer<S>(&self) -> impl Layer<S> + Send + Sync + 'static
    where
        S: tracing::Subscriber + for<'a> LookupSpan<'a> + Send + Sync,
    {
        let targets = Targets::new()
            .with_target("sdr_gain", LevelFilter::INFO)
            .with_target(UNTRACED, LevelFilter::OFF);
        tracing_opentelemetry::layer()
            .with_tracer(self.provider.tracer(SCOPE))
            .with_tracked_inactivity(false)
            .with_filter(targets)
    }

    /// Exports the spans still buffered (waiting up to [`FLUSH_TIMEOUT`]) and stops the
    /// exporter. Blocking: call it outside the runtime's tasks, while the runtime still runs.
    pub fn shutdown(self) {
        ENABLED.store(false, Ordering::Relaxed);
        if let Err(e) = self.provider.shutdown_with_timeout(FLUSH_TIMEOUT) {
            tracing::warn!(error = %e, "the last trace spans may not have been exported");
        }
    }
}

/// Reads a W3C trace context from an HTTP header map (HTTP headers and gRPC metadata alike).
struct Headers<'a>(&'a http::HeaderMap);

impl Extractor for Headers<'_> {
    fn get(&self, key: &str) -> Option<&str> {
        self.0.get(key).and_then(|v| v.to_str().ok())
    }

    fn keys(&self) -> Vec<&str> {
        self.0.keys().map(http::HeaderName::as_str).collect()
    }
}

/// Makes `span` (a request span, not yet entered) a child of the caller's span when `headers`
/// carry a valid `traceparent`; otherwise it stays the root of a new trace. Call only when
/// [`enabled`].
pub fn adopt_caller(span: &Span, headers: &http::HeaderMap) {
    let parent = TraceContextPropagator::new().extract(&Headers(headers));
    // Not started yet, so this cannot fail; a span the layer does not see has no trace.
    let _ = span.set_parent(parent);
}

/// Renames `span`, also once it has started (an `otel.name` field recorded then would be
/// ignored): the HTTP request span learns its route only after routing. Call only when
/// [`enabled`].
pub fn rename(span: &Span, name: String) {
    span.context().span().update_name(name);
}

/// The W3C `traceparent` of `span` (the server span, for the answer), if it has a valid trace
/// context: `00-<trace id>-<span id>-<flags>`. Call only when [`enabled`].
pub fn traceparent(span: &Span) -> Option<String> {
    let cx = span.context();
    let otel = cx.span();
    let sc = otel.span_context();
    sc.is_valid().then(|| {
        format!(
            "00-{}-{}-{:02x}",
            sc.trace_id(),
            sc.span_id(),
            sc.trace_flags().to_u8()
        )
    })
}

/// The header (HTTP) and metadata key (gRPC) of the W3C trace context.
pub const TRACEPARENT: &str = "traceparent";
