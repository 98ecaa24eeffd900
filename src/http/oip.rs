//! The Open Inference Protocol's REST routes (`/v2/...`): health, server and model metadata,
//! model readiness and `infer`, with the binary tensor data extension (a JSON header of
//! `Inference-Header-Content-Length` bytes, then each binary tensor's bytes in order). The
//! meaning is `crate::oip`'s; here only the JSON and binary forms. Every failure goes through
//! [`fail_oip`] (`{"error": "..."}`).

use std::collections::BTreeMap;

use axum::{
    body::Bytes,
    extract::{Path, State, rejection::BytesRejection, rejection::PathRejection},
    http::{HeaderMap, HeaderValue, StatusCode, header},
    response::{IntoResponse, Response},
};
use serde::Deserialize;
use serde_json::{Map, Value, json};

use super::{AppState, Outcome, fail_oip, handlers::body, json};
use crate::{
    error::Error,
    json::{parse_json, unique_keys},
    oip::{
        self, InferAnswer, InferRequest, Param,
        tensor::{InputData, InputTensor, OutputData},
    },
};

/// The header of the binary tensor data extension: the length of the JSON part.
const HEADER_LENGTH: &str = "inference-header-content-length";

/// The model (and version) of a `/v2/models/{name}[/versions/{version}]...` route.
#[derive(Debug, Deserialize)]
pub(super) struct ModelPath {
    /// Model name.
    name: String,
    /// Version, on the `/versions/{version}` routes.
    version: Option<String>,
}

fn model_path(path: Result<Path<ModelPath>, PathRejection>) -> Result<ModelPath, Error> {
    path.map(|Path(p)| p)
        .map_err(|e| Error::invalid("path", e.body_text()))
}

pub(super) async fn live() -> Response {
    json(&json!({"live": true}))
}

/// 503 with `ready: false` while draining, as `/readyz`.
fn not_ready(body: Value) -> Response {
    let mut response = (StatusCode::SERVICE_UNAVAILABLE, axum::Json(body)).into_response();
    // Not an error body, but counted like every request refused while draining.
    response
        .extensions_mut()
        .insert(Outcome::of(&Error::ShuttingDown));
    response
}

pub(super) async fn ready(State(state): State<AppState>) -> Response {
    if state.core.is_ready() {
        json(&json!({"ready": true}))
    } else {
        not_ready(json!({"ready": false}))
    }
}

pub(super) async fn server_metadata() -> Response {
    json(&oip::server_metadata())
}

pub(super) async fn model_metadata(
    State(state): State<AppState>,
    path: Result<Path<ModelPath>, PathRejection>,
) -> Response {
    let result = model_path(path)
        .and_then(|p| oip::model_metadata(&state.core.info(), &p.name, p.version.as_deref()));
    match result {
        Ok(m) => json(&m),
        Err(e) => fail_oip(e),
    }
}

pub(super) async fn model_ready(
    State(state): State<AppState>,
    path: Result<Path<ModelPath>, PathRejection>,
) -> Response {
    let result = model_path(path).and_then(|p| {
        oip::check_model(&state.core.info(), &p.name, p.version.as_deref())?;
        Ok(p.name)
    });
    match result {
        Ok(name) if state.core.is_ready() => json(&json!({"name": name, "ready": true})),
        Ok(name) => not_ready(json!({"name": name, "ready": false})),
        Err(e) => fail_oip(e),
    }
}

/// The JSON part of an inference request.
#[derive(Debug, Deserialize)]
struct RestRequest {
    /// Echoed in the answer.
    #[serde(default)]
    id: String,
    /// Request parameters. Every parameters map names each key once: of two `layout`s (or an
    /// input's two `binary_data_size`s) the last is not silently the one.
    #[serde(default, deserialize_with = "unique_keys")]
    parameters: Map<String, Value>,
    /// Input tensors.
    inputs: Vec<RestInput>,
    /// Requested outputs (absent: all).
    #[serde(default)]
    outputs: Vec<RestOutput>,
}

/// An input tensor in JSON.
#[derive(Debug, Deserialize)]
struct RestInput {
    name: String,
    datatype: String,
    shape: Vec<i64>,
    #[serde(default, deserialize_with = "unique_keys")]
    parameters: Map<String, Value>,
    /// Flat or nested, row-major; absent when the tensor is binary.
    #[serde(default)]
    data: Option<Value>,
}

/// A requested output in JSON.
#[derive(Debug, Deserialize)]
struct RestOutput {
    name: String,
    #[serde(default, deserialize_with = "unique_keys")]
    parameters: Map<String, Value>,
}

/// A JSON parameter value as a protocol parameter.
fn param(v: &Value) -> Param {
    match v {
        Value::Bool(b) => Param::Bool(*b),
        Value::String(s) => Param::Str(s.clone()),
        Value::Number(n) => match (n.as_i64(), n.as_u64(), n.as_f64()) {
            (Some(i), _, _) => Param::Int(i),
            (_, Some(u), _) => Param::Uint(u),
            (_, _, Some(f)) => Param::Double(f),
            _ => Param::Other,
        },
        _ => Param::Other,
    }
}

fn is_true(parameters: &Map<String, Value>, name: &str) -> bool {
    parameters.get(name) == Some(&Value::Bool(true))
}

/// JSON `data` (flat or nested arrays of numbers), row-major, as FP32.
fn fp32_data(data: &Value, at: &str) -> Result<Vec<f32>, Error> {
    fn walk(v: &Value, out: &mut Vec<f32>, at: &str) -> Result<(), Error> {
        match v {
            Value::Array(items) => items.iter().try_for_each(|i| walk(i, out, at)),
            Value::Number(n) => match n.as_f64() {
                // Where the FP32 tensor would hold inf: name the value sent instead.
                Some(f) if (f as f32).is_infinite() => Err(Error::invalid(
                    format!("{at}[{}]", out.len()),
                    format!("must fit in FP32 (at most 3.4e38 in magnitude), got {f:e}"),
                )),
                Some(f) => {
                    out.push(f as f32);
                    Ok(())
                }
                None => Err(Error::invalid(at, "must hold numbers only")),
            },
            other => Err(Error::invalid(
                format!("{at}[{}]", out.len()),
                format!("must be a number, got {}", oip::shown(&other)),
            )),
        }
    }
    let mut out = Vec::new();
    walk(data, &mut out, at)?;
    Ok(out)
}

/// The request from the body: the JSON part (all of it, or `json_length` bytes), then the
/// binary tensors in input order. Returns which outputs are asked for in binary.
fn parse_request(
    bytes: &[u8],
    json_length: Option<usize>,
) -> Result<(InferRequest, BTreeMap<String, bool>, bool), Error> {
    let (head, mut binary) = match json_length {
        None => (bytes, &[][..]),
        Some(n) if n <= bytes.len() => bytes.split_at(n),
        Some(n) => {
            return Err(Error::invalid(
                "Inference-Header-Content-Length",
                format!("is {n}, more than the body's {} bytes", bytes.len()),
            ));
        }
    };
    let rest: RestRequest = parse_json(head)?;
    let mut inputs = Vec::with_capacity(rest.inputs.len());
    for (i, t) in rest.inputs.into_iter().enumerate() {
        let at = format!("inputs[{i}]");
        let data = match t.parameters.get("binary_data_size") {
            Some(size) => {
                let n = size.as_u64().and_then(|n| usize::try_from(n).ok());
                let Some(n) = n.filter(|&n| n <= binary.len()) else {
                    return Err(Error::invalid(
                        format!("{at}.parameters.binary_data_size"),
                        format!(
                            "must be a byte count within the {} binary bytes left, got {}",
                            binary.len(),
                            oip::shown(&size)
                        ),
                    ));
                };
                let (chunk, left) = binary.split_at(n);
                binary = left;
                InputData::Raw(chunk.to_vec(), format!("{at} (binary data)"))
            }
            // another datatype is refused by name before its data is read
            None if t.datatype != "FP32" => InputData::None,
            None => match &t.data {
                Some(d) => InputData::Fp32(fp32_data(d, &format!("{at}.data"))?),
                None => InputData::None,
            },
        };
        inputs.push(InputTensor {
            name: t.name,
            datatype: t.datatype,
            shape: t.shape,
            data,
        });
    }
    if !binary.is_empty() {
        return Err(Error::invalid(
            "body",
            format!(
                "{} binary bytes after the inputs' binary_data_size",
                binary.len()
            ),
        ));
    }
    let binary_outputs: BTreeMap<String, bool> = rest
        .outputs
        .iter()
        .map(|o| (o.name.clone(), is_true(&o.parameters, "binary_data")))
        .collect();
    let all_binary = is_true(&rest.parameters, "binary_data_output");
    let req = InferRequest {
        id: rest.id,
        parameters: rest
            .parameters
            .iter()
            .map(|(k, v)| (k.clone(), param(v)))
            .collect(),
        inputs,
        outputs: rest.outputs.into_iter().map(|o| o.name).collect(),
    };
    Ok((req, binary_outputs, all_binary))
}

/// The answer: JSON, with the outputs asked for in binary appended after it.
fn render(
    answer: InferAnswer,
    binary_outputs: &BTreeMap<String, bool>,
    all_binary: bool,
) -> Response {
    let mut tail = Vec::new();
    let outputs: Vec<Value> = answer
        .outputs
        .into_iter()
        .map(|t| {
            let mut o = json!({
                "name": t.name,
                "datatype": t.data.datatype(),
                "shape": t.shape,
            });
            if all_binary || binary_outputs.get(&t.name) == Some(&true) {
                let raw = t.data.to_raw();
                o["parameters"] = json!({"binary_data_size": raw.len()});
                tail.extend(raw);
            } else {
                o["data"] = match t.data {
                    OutputData::Fp32(v) => json!(v),
                    OutputData::Bool(v) => json!(v),
                    OutputData::Bytes(v) => json!(v),
                };
            }
            o
        })
        .collect();
    let mut body = json!({
        "model_name": answer.model_name,
        "model_version": answer.model_version,
        "outputs": outputs,
    });
    if !answer.id.is_empty() {
        body["id"] = Value::from(answer.id);
    }
    if tail.is_empty() {
        return json(&body);
    }
    let mut bytes = match serde_json::to_vec(&body) {
        Ok(b) => b,
        Err(e) => return fail_oip(Error::Internal(format!("cannot encode the answer: {e}"))),
    };
    let json_length = bytes.len();
    bytes.extend(tail);
    let mut response =
        ([(header::CONTENT_TYPE, "application/octet-stream")], bytes).into_response();
    response
        .headers_mut()
        .insert(HEADER_LENGTH, HeaderValue::from(json_length));
    response
}

/// `POST /v2/models/{name}[/versions/{version}]/infer`. Any content type: the protocol names
/// none, and clients send JSON or the binary extension under various ones.
pub(super) async fn infer(
    State(state): State<AppState>,
    path: Result<Path<ModelPath>, PathRejection>,
    headers: HeaderMap,
    raw: Result<Bytes, BytesRejection>,
) -> Response {
    let result = async {
        let p = model_path(path)?;
        // a model not served is 404 whatever the body (oip::infer checks it again, for gRPC)
        oip::check_model(&state.core.info(), &p.name, p.version.as_deref())?;
        let bytes = body(raw, state.max_body_bytes)?;
        let json_length = match headers.get(HEADER_LENGTH) {
            None => None,
            Some(v) => Some(
                v.to_str()
                    .ok()
                    .and_then(|s| s.trim().parse::<usize>().ok())
                    .ok_or_else(|| {
                        Error::invalid("Inference-Header-Content-Length", "must be a byte count")
                    })?,
            ),
        };
        let (req, binary_outputs, all_binary) = parse_request(&bytes, json_length)?;
        let answer = oip::infer(&state.core, &p.name, p.version.as_deref(), &req, None).await?;
        Ok::<_, Error>((answer, binary_outputs, all_binary))
    }
    .await;
    match result {
        Ok((answer, binary_outputs, all_binary)) => render(answer, &binary_outputs, all_binary),
        Err(e) => fail_oip(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_parameter_named_twice_is_refused() {
        let input = |params: &str| {
            format!(
                r#"{{"name": "KEYPOINTS", "datatype": "FP32", "shape": [1, 1, 3], "data": [1, 2, 3]{params}}}"#
            )
        };
        for (body, at) in [
            (
                format!(
                    r#"{{"parameters": {{"layout": "coco17", "layout": "body25"}}, "inputs": [{}]}}"#,
                    input("")
                ),
                "parameters",
            ),
            (
                format!(
                    r#"{{"inputs": [{}]}}"#,
                    input(r#", "parameters": {"binary_data_size": 12, "binary_data_size": 4}"#)
                ),
                "inputs[0].parameters",
            ),
            (
                format!(
                    r#"{{"inputs": [{}], "outputs": [{{"name": "IMPUTED", "parameters": {{"binary_data": true, "binary_data": false}}}}]}}"#,
                    input("")
                ),
                "outputs[0].parameters",
            ),
        ] {
            let e = parse_request(body.as_bytes(), None)
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with(&format!("{at}: the key")) && e.contains("more than once"),
                "{e}"
            );
        }
    }

    #[test]
    fn json_and_binary_requests() {
        let body = br#"{"id": "7", "parameters": {"layout": "coco17", "min_confidence": 0.5},
            "inputs": [{"name": "KEYPOINTS", "datatype": "FP32", "shape": [1, 1, 3],
                        "data": [[[1, 2.5, 3]]]}],
            "outputs": [{"name": "IMPUTED", "parameters": {"binary_data": true}}]}"#;
        let (req, binary, all) = parse_request(body, None).unwrap();
        assert_eq!(req.id, "7");
        assert_eq!(req.inputs[0].data, InputData::Fp32(vec![1.0, 2.5, 3.0]));
        assert_eq!(req.parameters["min_confidence"], Param::Double(0.5));
        assert_eq!(req.outputs, vec!["IMPUTED"]);
        assert!(binary["IMPUTED"]);
        assert!(!all);

        let head = br#"{"inputs": [{"name": "KEYPOINTS", "datatype": "FP32", "shape": [1],
            "parameters": {"binary_data_size": 4}}], "parameters": {"binary_data_output": true}}"#;
        let mut body = head.to_vec();
        body.extend(1.5f32.to_le_bytes());
        let (req, _, all) = parse_request(&body, Some(head.len())).unwrap();
        assert!(all);
        assert!(matches!(&req.inputs[0].data, InputData::Raw(b, _) if b == &1.5f32.to_le_bytes()));
        body.push(0);
        let e = parse_request(&body, Some(head.len())).unwrap_err();
        assert!(e.to_string().starts_with("body: 1 binary bytes"), "{e}");
        let e = parse_request(&body, Some(10_000)).unwrap_err();
        assert!(
            e.to_string().starts_with("Inference-Header-Content-Length"),
            "{e}"
        );
    }

    #[test]
    fn data_must_be_numbers() {
        let body = br#"{"inputs": [{"name": "KEYPOINTS", "datatype": "FP32", "shape": [2],
            "data": [1, "x"]}]}"#;
        let e = parse_request(body, None).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("inputs[0].data[1]: must be a number"),
            "{e}"
        );
        // Past FP32's range the value sent is named, not the inf it would become.
        let body = br#"{"inputs": [{"name": "KEYPOINTS", "datatype": "FP32", "shape": [2],
            "data": [1, -1e39]}]}"#;
        let e = parse_request(body, None).unwrap_err().to_string();
        assert!(
            e.starts_with("inputs[0].data[1]: must fit in FP32") && e.ends_with("got -1e39"),
            "{e}"
        );
        // f32::MAX as printed rounds to f32::MAX, not inf
        let body = br#"{"inputs": [{"name": "KEYPOINTS", "datatype": "FP32", "shape": [2],
            "data": [3.4e38, 3.4028235e38]}]}"#;
        assert!(parse_request(body, None).is_ok());
    }
}
