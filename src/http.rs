//! HTTP front end (axum): the JSON API, health, readiness, metrics and the OpenAPI document.

use std::{collections::HashMap, sync::Arc, time::Instant};

use axum::{
    Router,
    body::Bytes,
    extract::{DefaultBodyLimit, MatchedPath, Query, Request, State, rejection::BytesRejection},
    http::{HeaderMap, HeaderValue, StatusCode, header},
    middleware::{self, Next},
    response::{IntoResponse, Response},
    routing::{get, post},
};
use serde::{Deserialize, Serialize, de::DeserializeOwned};
use serde_json::Value;
use tracing::Instrument;

use crate::{
    core::{CompleteRequest, CompleteResponse, Core, Pose},
    error::Error,
    layout::{Keypoint, Layout},
    metrics::RouteMetrics,
    server::request_id,
};

/// The OpenAPI description served at `/openapi.json` (kept in the repository).
pub const OPENAPI_JSON: &str = include_str!("../docs/openapi.json");

/// Routes whose latency and outcomes are recorded.
const ROUTES: [&str; 8] = [
    "/v1/complete",
    "/v1/openpose",
    "/v1/models",
    "/healthz",
    "/readyz",
    "/metrics",
    "/openapi.json",
    "/",
];

/// Shared state of the HTTP handlers.
#[derive(Clone)]
struct AppState {
    /// The inference core.
    core: Core,
    /// Body size limit (also enforced by `DefaultBodyLimit`).
    max_body_bytes: usize,
    /// Per-route request metrics, resolved once.
    routes: Arc<HashMap<&'static str, RouteMetrics>>,
}

/// The API router: `/v1/complete`, `/v1/openpose`, `/v1/models`, `/healthz`, `/readyz`,
/// `/metrics`, `/openapi.json`.
pub fn router(core: Core, max_body_bytes: usize) -> Router {
    let routes: HashMap<&'static str, RouteMetrics> = ROUTES
        .iter()
        .map(|r| (*r, core.metrics().route("http", r)))
        .collect();
    let state = AppState {
        core,
        max_body_bytes,
        routes: Arc::new(routes),
    };
    Router::new()
        .route("/v1/complete", post(complete))
        .route("/v1/openpose", post(openpose))
        .route("/v1/models", get(models))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi))
        .route("/", get(index))
        .route_layer(middleware::from_fn_with_state(state.clone(), track))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(max_body_bytes))
        .layer(middleware::from_fn(with_request_id))
        .with_state(state)
}

/// A router with only `/metrics`, for a separate metrics port.
pub fn metrics_router(core: Core) -> Router {
    let state = AppState {
        core,
        max_body_bytes: 0,
        routes: Arc::new(HashMap::new()),
    };
    Router::new()
        .route("/metrics", get(metrics))
        .fallback(not_found)
        .with_state(state)
}

/// Takes `x-request-id` from the request (if sane) or makes one, runs the request in a span
/// carrying it, and echoes it in the response.
async fn with_request_id(req: Request, next: Next) -> Response {
    let id: Arc<str> = req
        .headers()
        .get("x-request-id")
        .and_then(|v| v.to_str().ok())
        .filter(|v| !v.is_empty() && v.len() <= 128)
        .map(Arc::from)
        .unwrap_or_else(|| request_id().into());
    let span = tracing::info_span!("http", request_id = %id, method = %req.method(), path = %req.uri().path());
    let mut response = next.run(req).instrument(span).await;
    if let Ok(v) = HeaderValue::from_str(&id) {
        response.headers_mut().insert("x-request-id", v);
    }
    response
}

/// Records latency and outcome per matched route.
async fn track(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let started = Instant::now();
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_owned());
    let response = next.run(req).await;
    if let Some(m) = route.as_deref().and_then(|r| state.routes.get(r)) {
        m.record(started.elapsed(), outcome_of(response.status()));
    }
    response
}

/// Metrics outcome label for an HTTP status (the inverse of [`Error::http_status`]).
fn outcome_of(status: StatusCode) -> &'static str {
    match status.as_u16() {
        200..=299 => "ok",
        429 => "overloaded",
        503 => "shutting_down",
        504 => "deadline_exceeded",
        400..=499 => "invalid",
        _ => "internal",
    }
}

/// Logs one line for a failed request (with its cause) and renders the error body.
fn fail(e: Error) -> Response {
    if e.is_server_fault() {
        tracing::error!(code = e.code(), error = %e, "request failed");
    } else {
        tracing::warn!(code = e.code(), status = e.http_status().as_u16(), error = %e, "request rejected");
    }
    e.into_response()
}

/// A 200 JSON response.
fn json<T: Serialize>(value: &T) -> Response {
    match serde_json::to_vec(value) {
        Ok(body) => ([(header::CONTENT_TYPE, "application/json")], body).into_response(),
        Err(e) => fail(Error::Internal(format!("cannot encode the response: {e}"))),
    }
}

/// Accepts `application/json` (or `application/*+json`), with charset utf-8 if any.
fn check_json_content_type(headers: &HeaderMap) -> Result<(), Error> {
    let Some(value) = headers.get(header::CONTENT_TYPE) else {
        return Err(Error::UnsupportedMediaType("none".into()));
    };
    let text = value
        .to_str()
        .map_err(|_| Error::UnsupportedMediaType("a non-ASCII value".into()))?;
    let mut parts = text.split(';').map(str::trim);
    let mime = parts.next().unwrap_or("").to_ascii_lowercase();
    let json_type =
        mime == "application/json" || (mime.starts_with("application/") && mime.ends_with("+json"));
    let charset_ok = parts.all(|p| match p.split_once('=') {
        Some((k, v)) if k.trim().eq_ignore_ascii_case("charset") => {
            v.trim().trim_matches('"').eq_ignore_ascii_case("utf-8")
        }
        _ => true,
    });
    if json_type && charset_ok {
        Ok(())
    } else {
        Err(Error::UnsupportedMediaType(format!("{text:?}")))
    }
}

/// The body, or 413 over the limit.
fn body(body: Result<Bytes, BytesRejection>, limit: usize) -> Result<Bytes, Error> {
    body.map_err(|rejection| {
        if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
            Error::PayloadTooLarge { limit }
        } else {
            Error::InvalidJson(format!("cannot read the body: {}", rejection.body_text()))
        }
    })
}

/// Parses JSON, naming the path of the offending field: syntax errors (including bad UTF-8
/// and numbers too large for f64) are `invalid_json` (400), type and rule errors are
/// `invalid_argument` (422).
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, Error> {
    let de = &mut serde_json::Deserializer::from_slice(bytes);
    let value: T = serde_path_to_error::deserialize(&mut *de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let field = if path == "." {
            "body".to_string()
        } else {
            path
        };
        match inner.classify() {
            serde_json::error::Category::Data => Error::invalid(field, inner.to_string()),
            _ => Error::InvalidJson(format!("{field}: {inner}")),
        }
    })?;
    de.end()
        .map_err(|e| Error::InvalidJson(format!("body: {e}")))?;
    Ok(value)
}

async fn complete(
    State(state): State<AppState>,
    headers: HeaderMap,
    raw: Result<Bytes, BytesRejection>,
) -> Response {
    let result = async {
        check_json_content_type(&headers)?;
        let bytes = body(raw, state.max_body_bytes)?;
        let req: CompleteRequest = parse_json(&bytes)?;
        state.core.complete(&req).await
    }
    .await;
    match result {
        Ok(response) => json(&response),
        Err(e) => fail(e),
    }
}

/// Query of `POST /v1/openpose`.
#[derive(Debug, Deserialize)]
struct OpenPoseQuery {
    /// Layout of `pose_keypoints_2d` (default openpose18; OpenPose's default model is body25).
    layout: Option<String>,
    /// Missing-keypoint threshold (default 0).
    min_confidence: Option<String>,
}

async fn openpose(
    State(state): State<AppState>,
    query: Result<Query<OpenPoseQuery>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
    raw: Result<Bytes, BytesRejection>,
) -> Response {
    let result = async {
        let Query(q) = query.map_err(|e| Error::invalid("query", e.body_text()))?;
        let layout = match q.layout.as_deref() {
            None | Some("") => Layout::Openpose18,
            Some(name) => Layout::parse(name).ok_or_else(|| {
                Error::invalid(
                    "layout",
                    format!("unknown layout {name:?}; expected openpose18, coco17 or body25"),
                )
            })?,
        };
        let min_confidence = match q.min_confidence.as_deref() {
            None | Some("") => 0.0,
            Some(s) => s.parse::<f64>().map_err(|_| {
                Error::invalid("min_confidence", format!("must be a number, got {s:?}"))
            })?,
        };
        check_json_content_type(&headers)?;
        let bytes = body(raw, state.max_body_bytes)?;
        let mut doc: Value = parse_json(&bytes)?;
        complete_openpose(&state.core, &mut doc, layout, min_confidence).await?;
        Ok::<Value, Error>(doc)
    }
    .await;
    match result {
        Ok(doc) => json(&doc),
        Err(e) => fail(e),
    }
}

/// Completes an OpenPose per-frame document in place: each person's `pose_keypoints_2d`
/// (flat x, y, c) is completed and `pose_keypoints_2d_imputed` added; every other field is
/// kept. Keypoint values that were not imputed are left exactly as they were in the JSON.
pub async fn complete_openpose(
    core: &Core,
    doc: &mut Value,
    layout: Layout,
    min_confidence: f64,
) -> Result<(), Error> {
    let Some(req) = openpose_request(doc, layout, min_confidence)? else {
        // A frame without people is a normal OpenPose output: nothing to complete.
        return Ok(());
    };
    let response = core.complete(&req).await.map_err(|e| match e {
        // Name the OpenPose field, not the internal one.
        Error::InvalidArgument { field, rule } => Error::InvalidArgument {
            field: openpose_field(&field),
            rule,
        },
        other => other,
    })?;
    merge_openpose(doc, response);
    Ok(())
}

/// Reads the poses of an OpenPose per-frame document (`people[].pose_keypoints_2d`, flat
/// x, y, c in `layout`) into a request, or `None` for a frame without people. Only the shape
/// is checked here (an object with a `people` array, `3 × layout.len()` numbers per person);
/// the values are checked by [`crate::core::validate`]. The first half of
/// [`complete_openpose`], public for the fuzz targets.
pub fn openpose_request(
    doc: &Value,
    layout: Layout,
    min_confidence: f64,
) -> Result<Option<CompleteRequest>, Error> {
    let Some(obj) = doc.as_object() else {
        return Err(Error::invalid(
            "body",
            "must be an OpenPose JSON object with a `people` array",
        ));
    };
    let Some(people) = obj.get("people").and_then(Value::as_array) else {
        return Err(Error::invalid(
            "people",
            "must be an array of people (OpenPose per-frame JSON)",
        ));
    };
    let k = layout.len();
    let mut poses = Vec::with_capacity(people.len());
    for (i, person) in people.iter().enumerate() {
        let field = format!("people[{i}].pose_keypoints_2d");
        let flat = person
            .get("pose_keypoints_2d")
            .and_then(Value::as_array)
            .ok_or_else(|| Error::invalid(&field, "must be an array of numbers x, y, c, ..."))?;
        if flat.len() != 3 * k {
            return Err(Error::invalid(
                &field,
                format!(
                    "layout {layout} needs {} numbers ({k} keypoints × 3), got {}",
                    3 * k,
                    flat.len()
                ),
            ));
        }
        let mut keypoints: Vec<Keypoint> = Vec::with_capacity(k);
        for j in 0..k {
            let mut v = [0.0; 3];
            for (a, slot) in v.iter_mut().enumerate() {
                *slot = flat[3 * j + a].as_f64().ok_or_else(|| {
                    Error::invalid(format!("{field}[{}]", 3 * j + a), "must be a number")
                })?;
            }
            keypoints.push(Some(v));
        }
        poses.push(Pose { keypoints });
    }
    if poses.is_empty() {
        return Ok(None);
    }
    Ok(Some(CompleteRequest {
        layout,
        min_confidence,
        poses,
    }))
}

/// Writes the answer to [`openpose_request`]'s request back into the document: imputed
/// keypoints' x and y into `pose_keypoints_2d` and `pose_keypoints_2d_imputed` per person;
/// nothing else is touched. The second half of [`complete_openpose`], public for the fuzz
/// targets.
pub fn merge_openpose(doc: &mut Value, response: CompleteResponse) {
    let Some(people) = doc.get_mut("people").and_then(Value::as_array_mut) else {
        return;
    };
    for (person, done) in people.iter_mut().zip(response.poses) {
        if let Some(flat) = person
            .get_mut("pose_keypoints_2d")
            .and_then(Value::as_array_mut)
        {
            for (j, (kp, &imputed)) in done.keypoints.iter().zip(&done.imputed).enumerate() {
                if imputed
                    && let Some([x, y, _]) = kp
                    && let Some([fx, fy]) = flat.get_mut(3 * j..3 * j + 2)
                {
                    *fx = Value::from(*x);
                    *fy = Value::from(*y);
                }
            }
        }
        if let Some(p) = person.as_object_mut() {
            p.insert(
                "pose_keypoints_2d_imputed".into(),
                Value::from(done.imputed),
            );
        }
    }
}

/// Maps `poses[i].keypoints[j][a]` to `people[i].pose_keypoints_2d[3j + a]`.
fn openpose_field(field: &str) -> String {
    let nums: Vec<usize> = field
        .split(|c: char| !c.is_ascii_digit())
        .filter(|s| !s.is_empty())
        .filter_map(|s| s.parse().ok())
        .collect();
    match (field.starts_with("poses"), nums.as_slice()) {
        (true, [i]) => format!("people[{i}].pose_keypoints_2d"),
        (true, [i, j, a]) => format!("people[{i}].pose_keypoints_2d[{}]", 3 * j + a),
        (true, [i, j]) => format!("people[{i}].pose_keypoints_2d[{}]", 3 * j),
        _ if field == "poses" => "people".into(),
        _ => field.into(),
    }
}

async fn models(State(state): State<AppState>) -> Response {
    #[derive(Serialize)]
    struct Models<'a> {
        models: [&'a crate::core::ModelInfo; 1],
        max_body_bytes: usize,
    }
    json(&Models {
        models: [state.core.info()],
        max_body_bytes: state.max_body_bytes,
    })
}

async fn healthz() -> Response {
    json(&serde_json::json!({"status": "ok"}))
}

async fn readyz(State(state): State<AppState>) -> Response {
    if state.core.is_ready() {
        json(&serde_json::json!({"status": "ready", "model": state.core.info().id}))
    } else {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            [(header::CONTENT_TYPE, "application/json")],
            r#"{"status":"draining"}"#,
        )
            .into_response()
    }
}

async fn metrics(State(state): State<AppState>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        state.core.metrics().render(),
    )
        .into_response()
}

async fn openapi() -> Response {
    ([(header::CONTENT_TYPE, "application/json")], OPENAPI_JSON).into_response()
}

async fn index(State(state): State<AppState>) -> Response {
    json(&serde_json::json!({
        "service": "sdr-gain",
        "version": env!("CARGO_PKG_VERSION"),
        "model": state.core.info().id,
        "endpoints": ["POST /v1/complete", "POST /v1/openpose", "GET /v1/models", "GET /healthz",
                      "GET /readyz", "GET /metrics", "GET /openapi.json"],
    }))
}

async fn not_found(req: Request) -> Response {
    fail(Error::NotFound(format!(
        "{} {}",
        req.method(),
        req.uri().path()
    )))
}

async fn method_not_allowed(req: Request) -> Response {
    let e = Error::NotFound(format!("{} {}", req.method(), req.uri().path()));
    let mut r = fail(e);
    *r.status_mut() = StatusCode::METHOD_NOT_ALLOWED;
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn content_types() {
        let mut h = HeaderMap::new();
        assert!(check_json_content_type(&h).is_err());
        for ok in [
            "application/json",
            "application/json; charset=utf-8",
            "Application/JSON;charset=\"UTF-8\"",
            "application/vnd.openpose+json",
        ] {
            h.insert(header::CONTENT_TYPE, HeaderValue::from_static(ok));
            assert!(check_json_content_type(&h).is_ok(), "{ok}");
        }
        for bad in [
            "text/plain",
            "application/x-www-form-urlencoded",
            "application/json; charset=latin-1",
        ] {
            h.insert(header::CONTENT_TYPE, HeaderValue::from_static(bad));
            let e = check_json_content_type(&h).unwrap_err();
            assert_eq!(e.http_status(), StatusCode::UNSUPPORTED_MEDIA_TYPE, "{bad}");
        }
    }

    #[test]
    fn json_errors_classified() {
        let e = parse_json::<CompleteRequest>(b"{\"poses\": [").unwrap_err();
        assert_eq!(e.http_status(), StatusCode::BAD_REQUEST, "{e}");
        let e = parse_json::<CompleteRequest>(b"{\"poses\": []} trailing").unwrap_err();
        assert_eq!(e.http_status(), StatusCode::BAD_REQUEST, "{e}");
        let e = parse_json::<CompleteRequest>(b"{\"layout\": \"\xff\xfe\", \"poses\": []}")
            .unwrap_err();
        assert_eq!(e.http_status(), StatusCode::BAD_REQUEST, "{e}");
        let e = parse_json::<CompleteRequest>(b"{\"layout\": \"xyz\", \"poses\": []}").unwrap_err();
        assert_eq!(e.http_status(), StatusCode::UNPROCESSABLE_ENTITY, "{e}");
        assert!(e.to_string().starts_with("layout:"), "{e}");
        let e = parse_json::<CompleteRequest>(b"\"text\"").unwrap_err();
        assert_eq!(e.http_status(), StatusCode::UNPROCESSABLE_ENTITY, "{e}");
        assert!(e.to_string().starts_with("body:"), "{e}");
    }

    #[test]
    fn openpose_field_names() {
        assert_eq!(
            openpose_field("poses[2].keypoints"),
            "people[2].pose_keypoints_2d"
        );
        assert_eq!(
            openpose_field("poses[1].keypoints[4][1]"),
            "people[1].pose_keypoints_2d[13]"
        );
        assert_eq!(openpose_field("poses"), "people");
        assert_eq!(openpose_field("min_confidence"), "min_confidence");
    }

    #[test]
    fn outcomes() {
        assert_eq!(outcome_of(StatusCode::OK), "ok");
        assert_eq!(outcome_of(StatusCode::PAYLOAD_TOO_LARGE), "invalid");
        assert_eq!(outcome_of(StatusCode::TOO_MANY_REQUESTS), "overloaded");
        assert_eq!(outcome_of(StatusCode::SERVICE_UNAVAILABLE), "shutting_down");
        assert_eq!(outcome_of(StatusCode::INTERNAL_SERVER_ERROR), "internal");
    }
}
