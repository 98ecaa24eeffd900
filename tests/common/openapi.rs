//! Answers checked against the OpenAPI document (`docs/openapi.json`): the route and its
//! status are documented, the content type is the documented one, and the body matches the
//! documented schema.
//!
//! The schema check reads the keywords the document uses (and fails on any other, so a rule
//! is never skipped silently). It is stricter than JSON Schema where the document is silent:
//! an object whose schema names its `properties` may carry only those, unless the schema says
//! `additionalProperties`, so that every field the server sends is documented.

use std::{collections::BTreeSet, sync::Mutex};

use serde_json::Value;

use super::server::repo_root;

/// Keywords that describe and do not constrain.
const ANNOTATIONS: [&str; 5] = ["description", "default", "example", "title", "format"];

/// The document, and the answers checked against it so far.
pub struct OpenApi {
    /// `docs/openapi.json`.
    doc: Value,
    /// (method, path, status) of every answer checked.
    checked: Mutex<BTreeSet<(String, String, String)>>,
}

impl OpenApi {
    /// Reads `docs/openapi.json` of the repository.
    pub fn load() -> OpenApi {
        let path = repo_root().join("docs/openapi.json");
        let text = std::fs::read_to_string(&path).expect("read docs/openapi.json");
        OpenApi {
            doc: serde_json::from_str(&text).expect("docs/openapi.json is JSON"),
            checked: Mutex::new(BTreeSet::new()),
        }
    }

    /// The document.
    pub fn doc(&self) -> &Value {
        &self.doc
    }

    /// Every documented (method, path, status), methods upper case.
    pub fn documented(&self) -> BTreeSet<(String, String, String)> {
        let mut all = BTreeSet::new();
        for (path, item) in self.doc["paths"].as_object().expect("paths") {
            for (method, op) in item.as_object().expect("path item") {
                for status in op["responses"].as_object().expect("responses").keys() {
                    all.insert((method.to_uppercase(), path.clone(), status.clone()));
                }
            }
        }
        all
    }

    /// What [`OpenApi::check`] has seen so far.
    pub fn checked(&self) -> BTreeSet<(String, String, String)> {
        self.checked.lock().unwrap().clone()
    }

    /// Checks one answer of `method path` against the document; panics naming what differs.
    pub fn check(
        &self,
        method: &str,
        path: &str,
        status: u16,
        content_type: Option<&str>,
        body: &[u8],
    ) {
        let what = format!("{method} {path} → {status}");
        let op = &self.doc["paths"][path][method.to_lowercase()];
        assert!(
            op.is_object(),
            "{what}: the route is not in docs/openapi.json"
        );
        let response = &op["responses"][status.to_string()];
        assert!(
            response.is_object(),
            "{what}: status not documented (documented: {:?})",
            op["responses"]
                .as_object()
                .map(|r| r.keys().collect::<Vec<_>>())
        );
        let mime = content_type
            .and_then(|c| c.split(';').next())
            .map(|m| m.trim().to_ascii_lowercase())
            .unwrap_or_else(|| panic!("{what}: no content type"));
        let media = &response["content"][&mime];
        assert!(
            media.is_object(),
            "{what}: content type {mime} not documented ({})",
            response["content"]
        );
        let value = if mime == "application/json" || mime.ends_with("+json") {
            serde_json::from_slice(body).unwrap_or_else(|e| panic!("{what}: not JSON ({e})"))
        } else {
            Value::from(std::str::from_utf8(body).expect("text body is UTF-8"))
        };
        if let Err(e) = self.validate(&media["schema"], &value, "body") {
            let text = String::from_utf8_lossy(body);
            panic!("{what}: {e}\nbody: {:.600}", text);
        }
        self.checked.lock().unwrap().insert((
            method.to_uppercase(),
            path.to_string(),
            status.to_string(),
        ));
    }

    /// Checks a reqwest answer (status, content type, body) of `method path`, and returns
    /// its status and body.
    pub async fn check_response(
        &self,
        method: &str,
        path: &str,
        r: reqwest::Response,
    ) -> (u16, Vec<u8>) {
        let status = r.status().as_u16();
        let content_type = r
            .headers()
            .get("content-type")
            .map(|v| v.to_str().unwrap().to_string());
        let body = r.bytes().await.expect("body").to_vec();
        self.check(method, path, status, content_type.as_deref(), &body);
        (status, body)
    }

    /// `#/components/schemas/Name`.
    fn resolve(&self, reference: &str) -> Result<&Value, String> {
        let name = reference
            .strip_prefix("#/components/schemas/")
            .ok_or_else(|| format!("unsupported $ref {reference}"))?;
        let schema = &self.doc["components"]["schemas"][name];
        if schema.is_object() {
            Ok(schema)
        } else {
            Err(format!("$ref {reference} names no schema"))
        }
    }

    /// Whether `value` at `at` matches `schema`.
    fn validate(&self, schema: &Value, value: &Value, at: &str) -> Result<(), String> {
        let Some(rules) = schema.as_object() else {
            return Err(format!("{at}: schema is not an object: {schema}"));
        };
        if value.is_null() && rules.get("nullable") == Some(&Value::Bool(true)) {
            return Ok(());
        }
        for (keyword, rule) in rules {
            match keyword.as_str() {
                "$ref" => {
                    self.validate(self.resolve(rule.as_str().unwrap_or_default())?, value, at)?
                }
                "allOf" => {
                    for s in rule.as_array().into_iter().flatten() {
                        self.validate(s, value, at)?;
                    }
                }
                "oneOf" => {
                    let options = rule.as_array().map(Vec::as_slice).unwrap_or_default();
                    let matching = options
                        .iter()
                        .filter(|s| self.validate(s, value, at).is_ok())
                        .count();
                    if matching != 1 {
                        return Err(format!(
                            "{at}: {value:.200} matches {matching} of the {} oneOf schemas",
                            options.len()
                        ));
                    }
                }
                "type" => check_type(rule.as_str().unwrap_or_default(), value, at)?,
                "nullable" => {}
                "enum" => {
                    let allowed = rule.as_array().map(Vec::as_slice).unwrap_or_default();
                    if !allowed.contains(value) {
                        return Err(format!("{at}: {value} is not one of {rule}"));
                    }
                }
                "minimum" | "maximum" => {
                    let (Some(v), Some(bound)) = (value.as_f64(), rule.as_f64()) else {
                        continue;
                    };
                    if (keyword == "minimum" && v < bound) || (keyword == "maximum" && v > bound) {
                        return Err(format!("{at}: {v} is outside the {keyword} {bound}"));
                    }
                }
                "minItems" | "maxItems" => {
                    let (Some(items), Some(bound)) = (value.as_array(), rule.as_u64()) else {
                        continue;
                    };
                    let n = items.len() as u64;
                    if (keyword == "minItems" && n < bound) || (keyword == "maxItems" && n > bound)
                    {
                        return Err(format!("{at}: {n} items, {keyword} is {bound}"));
                    }
                }
                "items" => {
                    for (i, item) in value.as_array().into_iter().flatten().enumerate() {
                        self.validate(rule, item, &format!("{at}[{i}]"))?;
                    }
                }
                "required" => {
                    let Some(object) = value.as_object() else {
                        continue;
                    };
                    for name in rule
                        .as_array()
                        .into_iter()
                        .flatten()
                        .filter_map(Value::as_str)
                    {
                        if !object.contains_key(name) {
                            return Err(format!("{at}: required field {name} is missing"));
                        }
                    }
                }
                "properties" | "additionalProperties" => self.check_properties(rules, value, at)?,
                other if ANNOTATIONS.contains(&other) => {}
                other => return Err(format!("{at}: schema keyword {other} is not checked")),
            }
        }
        Ok(())
    }

    /// The fields of an object against `properties` and `additionalProperties` (absent with
    /// `properties` given: no other field may be there).
    fn check_properties(
        &self,
        rules: &serde_json::Map<String, Value>,
        value: &Value,
        at: &str,
    ) -> Result<(), String> {
        let Some(object) = value.as_object() else {
            return Ok(());
        };
        let named = rules.get("properties").and_then(Value::as_object);
        for (name, field) in object {
            let at = format!("{at}.{name}");
            match (
                named.and_then(|n| n.get(name)),
                rules.get("additionalProperties"),
            ) {
                (Some(schema), _) => self.validate(schema, field, &at)?,
                (None, Some(Value::Bool(true))) => {}
                (None, Some(Value::Bool(false)) | None) => {
                    return Err(format!("{at}: field not in the document"));
                }
                (None, Some(schema)) => self.validate(schema, field, &at)?,
            }
        }
        Ok(())
    }
}

/// JSON type check (`integer`: a whole number).
fn check_type(kind: &str, value: &Value, at: &str) -> Result<(), String> {
    let ok = match kind {
        "object" => value.is_object(),
        "array" => value.is_array(),
        "string" => value.is_string(),
        "boolean" => value.is_boolean(),
        "number" => value.is_number(),
        "integer" => value.is_i64() || value.is_u64(),
        "null" => value.is_null(),
        other => return Err(format!("{at}: unknown type {other}")),
    };
    if ok {
        Ok(())
    } else {
        Err(format!("{at}: {value:.200} is not of type {kind}"))
    }
}
