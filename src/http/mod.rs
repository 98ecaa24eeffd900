//! HTTP front end (axum): the JSON API, health, readiness, metrics and the OpenAPI document.
//!
//! `handlers` answers the routes, `oip` the Open Inference Protocol's (`/v2`), [`openpose`]
//! adapts OpenPose documents, [`openapi`] serves the API description, [`demo`] the demo
//! page, [`serve`] is the accept loop with the connection limits. Here: the router, the
//! request-id and metrics middleware, and the failure paths (`fail`, and `fail_oip` for the
//! `/v2` routes' error shape) that every error response goes through.

pub mod demo;
mod handlers;
mod oip;
pub mod openapi;
pub mod openpose;
pub mod serve;

use std::{collections::HashMap, sync::Arc, time::Instant};

use axum::{
    Router,
    extract::{DefaultBodyLimit, MatchedPath, Request, State},
    http::{HeaderValue, header},
    middleware::{self, Next},
    response::{IntoResponse, Response},
    routing::{get, post},
};
use serde::Serialize;
use tracing::{Instrument, field::Empty};

use crate::{
    auth::{Auth, RouteKind},
    core::Core,
    error::Error,
    metrics::RouteMetrics,
    reload::Reloader,
    request_id, telemetry,
};

/// Every route of the API (each one is in `docs/openapi.json`); their latency and outcomes
/// are recorded.
pub const ROUTES: [&str; 19] = [
    "/v1/complete",
    "/v1/openpose",
    "/v1/models",
    "/v1/admin/reload",
    "/healthz",
    "/readyz",
    "/metrics",
    "/openapi.json",
    "/demo",
    "/",
    "/v2/health/live",
    "/v2/health/ready",
    "/v2",
    "/v2/models/{name}",
    "/v2/models/{name}/versions/{version}",
    "/v2/models/{name}/ready",
    "/v2/models/{name}/versions/{version}/ready",
    "/v2/models/{name}/infer",
    "/v2/models/{name}/versions/{version}/infer",
];

/// The prefix of the Open Inference Protocol's routes, whose errors are `{"error": "..."}`.
const OIP_PREFIX: &str = "/v2";

/// Shared state of the HTTP handlers.
#[derive(Clone)]
struct AppState {
    /// The inference core.
    core: Core,
    /// Body size limit (also enforced by `DefaultBodyLimit`).
    max_body_bytes: usize,
    /// Per-route request metrics, resolved once.
    routes: Arc<HashMap<&'static str, RouteMetrics>>,
    /// Who may call which route.
    auth: Auth,
    /// Reloads the model (`POST /v1/admin/reload`, served only with authentication on).
    reloader: Option<Reloader>,
}

/// The API router: `/v1/complete`, `/v1/openpose`, `/v1/models`, `/healthz`, `/readyz`,
/// `/metrics`, `/openapi.json`, `/demo`.
pub fn router(core: Core, max_body_bytes: usize, auth: Auth, reloader: Option<Reloader>) -> Router {
    let routes: HashMap<&'static str, RouteMetrics> = ROUTES
        .iter()
        .map(|r| (*r, core.metrics().route("http", r)))
        .collect();
    // an admin route without authentication would let anyone swap the model
    let reloader = reloader.filter(|_| auth.enabled());
    let state = AppState {
        core,
        max_body_bytes,
        routes: Arc::new(routes),
        auth,
        reloader,
    };
    let mut router = Router::new();
    if state.reloader.is_some() {
        router = router.route("/v1/admin/reload", post(handlers::reload));
    }
    router
        .route("/v1/complete", post(handlers::complete))
        .route("/v1/openpose", post(handlers::openpose))
        .route("/v1/models", get(handlers::models))
        .route("/healthz", get(handlers::healthz))
        .route("/readyz", get(handlers::readyz))
        .route("/metrics", get(handlers::metrics))
        .route("/openapi.json", get(handlers::openapi_json))
        .route("/demo", get(demo::page))
        .route("/", get(handlers::index))
        .route("/v2/health/live", get(oip::live))
        .route("/v2/health/ready", get(oip::ready))
        .route("/v2", get(oip::server_metadata))
        .route("/v2/models/{name}", get(oip::model_metadata))
        .route(
            "/v2/models/{name}/versions/{version}",
            get(oip::model_metadata),
        )
        .route("/v2/models/{name}/ready", get(oip::model_ready))
        .route(
            "/v2/models/{name}/versions/{version}/ready",
            get(oip::model_ready),
        )
        .route("/v2/models/{name}/infer", post(oip::infer))
        .route(
            "/v2/models/{name}/versions/{version}/infer",
            post(oip::infer),
        )
        // auth inside track: a refused request is recorded on its route
        .route_layer(middleware::from_fn_with_state(state.clone(), authenticate))
        .route_layer(middleware::from_fn_with_state(state.clone(), track))
        .fallback(handlers::not_found)
        .method_not_allowed_fallback(handlers::method_not_allowed)
        .layer(DefaultBodyLimit::max(max_body_bytes))
        .layer(middleware::from_fn(with_request_id))
        .with_state(state)
}

/// A router with only `/metrics`, for a separate metrics port.
pub fn metrics_router(core: Core, auth: Auth) -> Router {
    let state = AppState {
        core,
        max_body_bytes: 0,
        routes: Arc::new(HashMap::new()),
        auth,
        reloader: None,
    };
    Router::new()
        .route("/metrics", get(handlers::metrics))
        .route_layer(middleware::from_fn_with_state(state.clone(), authenticate))
        .fallback(handlers::not_found)
        .with_state(state)
}

/// Takes `x-request-id` from the request (if sane) or makes one, runs the request in a span
/// carrying it, and echoes it in the response. With traces on, the span is the request's
/// server span (a child of the caller's `traceparent`, if any) and gets its outcome; the
/// empty fields cost nothing otherwise.
async fn with_request_id(req: Request, next: Next) -> Response {
    let sent = req
        .headers()
        .get(request_id::HEADER)
        .and_then(|v| v.to_str().ok());
    let id = request_id::from_caller(sent);
    macro_rules! request_span {
        ($target:expr) => {
            tracing::info_span!(
                target: $target,
                "http",
                request_id = %id,
                method = %req.method(),
                path = %req.uri().path(),
                otel.name = Empty,
                otel.kind = Empty,
                otel.status_code = Empty,
                http.route = Empty,
                http.response.status_code = Empty,
                outcome = Empty,
                model = Empty,
                poses = Empty,
            )
        };
    }
    // probes and scrapes (every few seconds, per replica) are logged as before but not traced
    let probe = matches!(req.uri().path(), "/healthz" | "/readyz" | "/metrics");
    let span = match probe {
        false => request_span!("sdr_gain::http"),
        true => request_span!(telemetry::UNTRACED),
    };
    let traced = telemetry::enabled() && !probe;
    if traced {
        telemetry::adopt_caller(&span, req.headers());
        span.record("otel.kind", "server");
        span.record("otel.name", req.method().as_str());
    }
    let mut response = next.run(req).instrument(span.clone()).await;
    if traced {
        let status = response.status();
        span.record("http.response.status_code", status.as_u16());
        span.record("outcome", Outcome::in_response(&response));
        if status.is_server_error() {
            span.record("otel.status_code", "error");
        }
        // the caller can find the server's span (and trace) without tracing of its own
        if let Some(v) = telemetry::traceparent(&span).and_then(|t| HeaderValue::from_str(&t).ok())
        {
            response.headers_mut().insert(telemetry::TRACEPARENT, v);
        }
    }
    if let Ok(v) = HeaderValue::from_str(&id) {
        response.headers_mut().insert(request_id::HEADER, v);
    }
    response
}

/// The metrics outcome label of a response, set where the response is made: by [`fail`],
/// from the typed error. A response without one was answered (`ok`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Outcome(&'static str);

impl Outcome {
    /// The outcome of a request that failed with `e`.
    fn of(e: &Error) -> Outcome {
        Outcome(e.outcome())
    }

    /// The outcome a response carries.
    fn in_response(response: &Response) -> &'static str {
        response.extensions().get::<Outcome>().map_or("ok", |o| o.0)
    }
}

/// Records latency and outcome per matched route.
async fn track(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let started = Instant::now();
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_owned());
    if telemetry::enabled()
        && let Some(r) = &route
    {
        // the request span (with_request_id's) names the route once it is known
        let span = tracing::Span::current();
        span.record("http.route", r.as_str());
        telemetry::rename(&span, format!("{} {r}", req.method()));
    }
    let response = next.run(req).await;
    if let Some(m) = route.as_deref().and_then(|r| state.routes.get(r)) {
        m.record(started.elapsed(), Outcome::in_response(&response));
    }
    response
}

/// Refuses a request without an accepted token (when authentication is on); health and
/// metrics routes by the policy's exemptions; the demo page never.
async fn authenticate(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or("", MatchedPath::as_str);
    let kind = match route {
        "/healthz" | "/readyz" | "/v2/health/live" | "/v2/health/ready" => RouteKind::Health,
        "/metrics" => RouteKind::Metrics,
        "/demo" => RouteKind::Open,
        _ => RouteKind::Api,
    };
    match state.auth.check(kind, req.headers()) {
        Ok(()) => next.run(req).await,
        Err(e) => fail_for(route, e),
    }
}

/// Whether `path` is one of the Open Inference Protocol's.
fn is_oip(path: &str) -> bool {
    path == OIP_PREFIX || path.starts_with("/v2/")
}

/// [`fail`] or [`fail_oip`], by the shape of errors that `path` answers.
fn fail_for(path: &str, e: Error) -> Response {
    if is_oip(path) { fail_oip(e) } else { fail(e) }
}

/// The failure path of the HTTP front end: logs one line for the failed request (with its
/// cause), renders the error body and marks the response with the error's outcome.
fn fail(e: Error) -> Response {
    let status = e.http_status();
    failed(e, status, Error::into_response)
}

/// The failure path of the Open Inference Protocol's routes: as [`fail`], with the
/// protocol's status and `{"error": "..."}` body.
fn fail_oip(e: Error) -> Response {
    let status = e.oip_http_status();
    failed(e, status, Error::into_oip_response)
}

/// Logs one line for the failed request, renders it and marks the response with the
/// error's outcome.
fn failed(
    e: Error,
    status: axum::http::StatusCode,
    render: impl FnOnce(Error) -> Response,
) -> Response {
    if e.is_server_fault() {
        tracing::error!(code = e.code(), error = %e, "request failed");
    } else {
        tracing::warn!(code = e.code(), status = status.as_u16(), error = %e, "request rejected");
    }
    let outcome = Outcome::of(&e);
    let mut response = render(e);
    response.extensions_mut().insert(outcome);
    response
}

/// A 200 JSON response.
fn json<T: Serialize>(value: &T) -> Response {
    match serde_json::to_vec(value) {
        Ok(body) => ([(header::CONTENT_TYPE, "application/json")], body).into_response(),
        Err(e) => fail(Error::Internal(format!("cannot encode the response: {e}"))),
    }
}

#[cfg(test)]
mod tests {
    use axum::http::StatusCode;

    use super::*;

    #[test]
    fn outcomes() {
        assert_eq!(Outcome::in_response(&json(&"fine")), "ok");
        for (e, status, outcome) in [
            (
                Error::PayloadTooLarge { limit: 1 },
                StatusCode::PAYLOAD_TOO_LARGE,
                "invalid",
            ),
            (
                Error::Overloaded { capacity: 1 },
                StatusCode::TOO_MANY_REQUESTS,
                "overloaded",
            ),
            (
                Error::ShuttingDown,
                StatusCode::SERVICE_UNAVAILABLE,
                "shutting_down",
            ),
            (
                Error::Internal("x".into()),
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
            ),
        ] {
            let response = fail(e);
            assert_eq!(response.status(), status);
            assert_eq!(Outcome::in_response(&response), outcome, "{status}");
        }
    }
}
