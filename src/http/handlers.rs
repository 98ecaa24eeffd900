//! The route handlers of the HTTP API: `/v1/complete`, `/v1/openpose`, `/v1/models`,
//! health, readiness, metrics, the OpenAPI document, the index and the fallbacks (the demo
//! page: `super::demo`). Every
//! failure goes through [`fail`].

use axum::{
    body::Bytes,
    extract::{
        Query, Request, State,
        rejection::{BytesRejection, QueryRejection},
    },
    http::{HeaderMap, StatusCode, header},
    response::{IntoResponse, Response},
};
use serde::Serialize;
use serde_json::Value;

use super::{
    AppState, Outcome, fail, fail_for, json, openapi,
    openpose::{OpenPoseQuery, complete_openpose},
};
use crate::{
    core::CompleteRequest,
    error::Error,
    json::{Document, parse_json},
};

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
pub(super) fn body(body: Result<Bytes, BytesRejection>, limit: usize) -> Result<Bytes, Error> {
    body.map_err(|rejection| {
        if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
            Error::PayloadTooLarge { limit }
        } else {
            Error::InvalidJson(format!("cannot read the body: {}", rejection.body_text()))
        }
    })
}

pub(super) async fn complete(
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
        Ok(response) => crate::stage_span!("encode").in_scope(|| json(&response)),
        Err(e) => fail(e),
    }
}

pub(super) async fn openpose(
    State(state): State<AppState>,
    query: Result<Query<OpenPoseQuery>, QueryRejection>,
    headers: HeaderMap,
    raw: Result<Bytes, BytesRejection>,
) -> Response {
    let result = async {
        let Query(q) = query.map_err(|e| Error::invalid("query", e.body_text()))?;
        let (layout, min_confidence) = q.settings()?;
        check_json_content_type(&headers)?;
        let bytes = body(raw, state.max_body_bytes)?;
        let Document(mut doc) = parse_json(&bytes)?;
        complete_openpose(&state.core, &mut doc, layout, min_confidence).await?;
        Ok::<Value, Error>(doc)
    }
    .await;
    match result {
        Ok(doc) => json(&doc),
        Err(e) => fail(e),
    }
}

pub(super) async fn models(State(state): State<AppState>) -> Response {
    #[derive(Serialize)]
    struct Models<'a> {
        models: [&'a crate::core::ModelInfo; 1],
        max_body_bytes: usize,
    }
    let info = state.core.info();
    json(&Models {
        models: [&info],
        max_body_bytes: state.max_body_bytes,
    })
}

/// `POST /v1/admin/reload`: body empty (the configured model directory) or
/// `{"model_dir": "..."}`.
pub(super) async fn reload(
    State(state): State<AppState>,
    raw: Result<Bytes, BytesRejection>,
) -> Response {
    #[derive(serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct ReloadRequest {
        model_dir: Option<std::path::PathBuf>,
    }
    let result = async {
        let Some(reloader) = &state.reloader else {
            return Err(Error::NotFound("POST /v1/admin/reload".into()));
        };
        let bytes = body(raw, state.max_body_bytes)?;
        let dir = if bytes.iter().all(u8::is_ascii_whitespace) {
            None
        } else {
            parse_json::<ReloadRequest>(&bytes)?.model_dir
        };
        reloader
            .reload(dir)
            .await
            .map_err(|e| Error::invalid("model_dir", e.to_string()))
    }
    .await;
    match result {
        Ok(info) => json(&serde_json::json!({ "model": info.id, "info": info })),
        Err(e) => fail(e),
    }
}

pub(super) async fn healthz() -> Response {
    json(&serde_json::json!({"status": "ok"}))
}

pub(super) async fn readyz(State(state): State<AppState>) -> Response {
    if state.core.is_ready() {
        json(&serde_json::json!({"status": "ready", "model": state.core.info().id}))
    } else {
        let mut draining = (
            StatusCode::SERVICE_UNAVAILABLE,
            [(header::CONTENT_TYPE, "application/json")],
            r#"{"status":"draining"}"#,
        )
            .into_response();
        // Not an error body, but counted like every request refused while draining.
        draining
            .extensions_mut()
            .insert(Outcome::of(&Error::ShuttingDown));
        draining
    }
}

pub(super) async fn metrics(State(state): State<AppState>) -> Response {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        state.core.metrics().render(),
    )
        .into_response()
}

pub(super) async fn openapi_json() -> Response {
    (
        [(header::CONTENT_TYPE, "application/json")],
        openapi::document(),
    )
        .into_response()
}

pub(super) async fn index(State(state): State<AppState>) -> Response {
    json(&serde_json::json!({
        "service": "sdr-gain",
        "version": env!("CARGO_PKG_VERSION"),
        "model": state.core.info().id,
        "endpoints": ["POST /v1/complete", "POST /v1/openpose", "GET /v1/models", "GET /healthz",
                      "GET /readyz", "GET /metrics", "GET /openapi.json", "GET /demo", "GET /v2",
                      "POST /v2/models/{name}/infer"],
    }))
}

pub(super) async fn not_found(req: Request) -> Response {
    let path = req.uri().path();
    fail_for(path, Error::NotFound(format!("{} {path}", req.method())))
}

pub(super) async fn method_not_allowed(req: Request) -> Response {
    let path = req.uri().path();
    let e = Error::NotFound(format!("{} {path}", req.method()));
    let mut r = fail_for(path, e);
    *r.status_mut() = StatusCode::METHOD_NOT_ALLOWED;
    r
}

#[cfg(test)]
mod tests {
    use axum::http::HeaderValue;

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
}
