//! The gRPC edge: a tower layer in front of every gRPC service. It gives each call a request
//! id (the caller's `x-request-id` when sane, else a fresh one) that the handler logs with and
//! the answer echoes, as HTTP does; and it accounts for unary calls (`Complete`, the Open
//! Inference Protocol's methods) refused before their handler ran (a message that cannot
//! be decoded, one over the size limit, a missing one):
//! those are the caller's fault, so they are answered INVALID_ARGUMENT where tonic would say
//! INTERNAL (which `proto/` reserves for model failures) and counted under
//! `outcome="invalid"`. (`CompleteStream` reads its messages inside the handler: `stream`
//! accounts for those.) With authentication on, it refuses calls without an accepted token
//! (UNAUTHENTICATED) before any service sees them; `grpc.health.v1` and the protocol's
//! `ServerLive` / `ServerReady` count as health routes.

use std::{
    future::Future,
    pin::Pin,
    sync::{
        Arc,
        atomic::{AtomicBool, Ordering},
    },
    task::{Context, Poll},
    time::Instant,
};

use http::{HeaderValue, Request, Response};
use tonic::Code;

use crate::{
    auth::{Auth, RouteKind},
    metrics::RouteMetrics,
    request_id,
};

/// The path of the unary `Complete` method.
const COMPLETE_PATH: &str = "/sdrgain.v1.PoseCompletion/Complete";

/// The path of `CompleteStream`.
const STREAM_PATH: &str = "/sdrgain.v1.PoseCompletion/CompleteStream";

/// The prefix of the health service's methods.
const HEALTH_PREFIX: &str = "/grpc.health.v1.Health/";

/// Set by a unary handler (`Complete`, the Open Inference Protocol's) when it runs; an answer without it was
/// made by tonic before the handler (the request message was refused).
#[derive(Clone, Debug, Default)]
pub struct Reached(Arc<AtomicBool>);

impl Reached {
    /// Marks the call `extensions` belong to as having reached its handler.
    pub fn mark(extensions: &http::Extensions) {
        if let Some(r) = extensions.get::<Reached>() {
            r.0.store(true, Ordering::Relaxed);
        }
    }
}

/// The layer ([`tonic::transport::Server::layer`]).
#[derive(Clone)]
pub struct EdgeLayer {
    /// Metrics of the unary calls by path (`Complete`, the Open Inference Protocol's), for
    /// calls refused before the handler.
    unary: Arc<[(&'static str, RouteMetrics)]>,
    /// Metrics of `CompleteStream`, for streams refused unauthenticated.
    stream: RouteMetrics,
    /// The authentication policy.
    auth: Auth,
}

impl EdgeLayer {
    /// A layer recording refused calls in `unary` (`Complete`) / `stream`, checking tokens
    /// with `auth`.
    pub fn new(unary: RouteMetrics, stream: RouteMetrics, auth: Auth) -> EdgeLayer {
        EdgeLayer {
            unary: Arc::from([(COMPLETE_PATH, unary)]),
            stream,
            auth,
        }
    }

    /// Also accounts for the unary method at `path` (`/package.Service/Method`) in `metrics`.
    pub fn with_unary(mut self, path: &'static str, metrics: RouteMetrics) -> EdgeLayer {
        let mut all = self.unary.to_vec();
        all.push((path, metrics));
        self.unary = Arc::from(all);
        self
    }

    /// The path and metrics of the unary method at `path`, if it is accounted for.
    fn unary(&self, path: &str) -> Option<&(&'static str, RouteMetrics)> {
        self.unary.iter().find(|(p, _)| *p == path)
    }
}

impl<S> tower_layer::Layer<S> for EdgeLayer {
    type Service = Edge<S>;

    fn layer(&self, inner: S) -> Edge<S> {
        Edge {
            inner,
            layer: self.clone(),
        }
    }
}

/// The service the layer wraps around the gRPC routes.
#[derive(Clone)]
pub struct Edge<S> {
    /// The gRPC routes.
    inner: S,
    /// Metrics and policy.
    layer: EdgeLayer,
}

impl<S, B, RB> tower_service::Service<Request<B>> for Edge<S>
where
    S: tower_service::Service<Request<B>, Response = Response<RB>> + Clone + Send + 'static,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    B: Send + 'static,
    RB: Default + Send + 'static,
{
    type Response = Response<RB>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Response<RB>, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: Request<B>) -> Self::Future {
        let started = Instant::now();
        let sent = req
            .headers()
            .get(request_id::HEADER)
            .and_then(|v| v.to_str().ok());
        let id = request_id::from_caller(sent);
        let echo = HeaderValue::from_str(&id).ok();
        if sent != Some(&*id)
            && let Some(v) = &echo
        {
            // the handler reads the id from the metadata: give it the one we echo
            req.headers_mut().insert(request_id::HEADER, v.clone());
        }
        let path = req.uri().path();
        let kind = if path.starts_with(HEALTH_PREFIX) || super::oip::HEALTH_PATHS.contains(&path) {
            RouteKind::Health
        } else {
            RouteKind::Api
        };
        if let Err(e) = self.layer.auth.check(kind, req.headers()) {
            let route = match path {
                STREAM_PATH => Some(&self.layer.stream),
                _ => self.layer.unary(path).map(|(_, m)| m),
            };
            tracing::warn!(request_id = %id, path, error = %e, "call refused");
            if let Some(m) = route {
                m.record(started.elapsed(), e.outcome());
            }
            let mut response = tonic::Status::from(e).into_http::<RB>();
            if let Some(v) = echo {
                response.headers_mut().insert(request_id::HEADER, v);
            }
            return Box::pin(std::future::ready(Ok(response)));
        }
        let unary = self.layer.unary(path).cloned();
        let reached = unary.as_ref().map(|_| Reached::default());
        if let Some(r) = &reached {
            req.extensions_mut().insert(r.clone());
        }
        // the clone that was made ready is the one that serves (tower's usual swap)
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        Box::pin(async move {
            let mut response = inner.call(req).await?;
            if let Some(v) = echo {
                response.headers_mut().insert(request_id::HEADER, v);
            }
            if let (Some(r), Some((method, metrics))) = (reached, unary)
                && !r.0.load(Ordering::Relaxed)
            {
                refused(&mut response, &metrics, started, &id, method);
            }
            Ok(response)
        })
    }
}

/// A unary call tonic answered before the handler: its (trailers-only) status is the
/// caller's fault, so INTERNAL becomes INVALID_ARGUMENT; logged and counted as invalid.
fn refused<RB>(
    response: &mut Response<RB>,
    metrics: &RouteMetrics,
    started: Instant,
    id: &str,
    method: &str,
) {
    let headers = response.headers_mut();
    let code = headers
        .get("grpc-status")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<i32>().ok())
        .map_or(Code::Unknown, Code::from_i32);
    // OK: not a refusal; CANCELLED / UNKNOWN: the caller went away (h2/io errors), nobody
    // reads the answer and nothing is counted
    if matches!(code, Code::Ok | Code::Cancelled | Code::Unknown) {
        return;
    }
    if code == Code::Internal {
        headers.insert(
            "grpc-status",
            HeaderValue::from(Code::InvalidArgument as i32),
        );
    }
    let message = headers
        .get("grpc-message")
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    tracing::warn!(request_id = %id, method, grpc = ?code, message, "request message refused");
    metrics.record(started.elapsed(), "invalid");
}
