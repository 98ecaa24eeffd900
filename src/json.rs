//! JSON request bodies: one parser for every place that reads the service's JSON (the HTTP
//! front end, the `complete` command, the load generator's poses file, the fuzz targets), so
//! that each rejects the same input with the same error, naming the offending field.

use serde::{
    Deserialize, Deserializer,
    de::{self, DeserializeOwned, MapAccess, SeqAccess, Visitor},
};
use serde_json::{Map, Number, Value};

use crate::error::Error;

/// A JSON value of any shape (the OpenPose frame), refused as the typed bodies are when an
/// object names a key twice: serde_json's own `Value` keeps the last silently, so
/// `{"people": [A], "people": [B]}` would complete B and drop A without a word.
#[derive(Debug, Clone, PartialEq)]
pub struct Document(pub Value);

impl<'de> Deserialize<'de> for Document {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(DocumentVisitor).map(Document)
    }
}

/// An object with each key at most once, for a field of a typed body that holds free-form
/// parameters (`#[serde(deserialize_with = "unique_keys")]`).
pub fn unique_keys<'de, D: Deserializer<'de>>(d: D) -> Result<Map<String, Value>, D::Error> {
    match Document::deserialize(d)?.0 {
        Value::Object(map) => Ok(map),
        _ => Err(de::Error::custom("must be an object")),
    }
}

/// Builds what serde_json's `Value` would, but refuses a repeated key.
struct DocumentVisitor;

impl<'de> Visitor<'de> for DocumentVisitor {
    type Value = Value;

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("any JSON value")
    }
    fn visit_bool<E>(self, v: bool) -> Result<Value, E> {
        Ok(Value::Bool(v))
    }
    fn visit_i64<E>(self, v: i64) -> Result<Value, E> {
        Ok(Value::Number(v.into()))
    }
    fn visit_u64<E>(self, v: u64) -> Result<Value, E> {
        Ok(Value::Number(v.into()))
    }
    fn visit_f64<E>(self, v: f64) -> Result<Value, E> {
        // JSON text has no NaN or infinity; serde_json's Value maps them to null likewise.
        Ok(Number::from_f64(v).map_or(Value::Null, Value::Number))
    }
    fn visit_str<E>(self, v: &str) -> Result<Value, E> {
        Ok(Value::String(v.to_owned()))
    }
    fn visit_string<E>(self, v: String) -> Result<Value, E> {
        Ok(Value::String(v))
    }
    fn visit_unit<E>(self) -> Result<Value, E> {
        Ok(Value::Null)
    }
    fn visit_none<E>(self) -> Result<Value, E> {
        Ok(Value::Null)
    }
    fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Value, D::Error> {
        Document::deserialize(d).map(|Document(v)| v)
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Value, A::Error> {
        let mut items = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(4096));
        while let Some(Document(v)) = seq.next_element()? {
            items.push(v);
        }
        Ok(Value::Array(items))
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Value, A::Error> {
        let mut out = Map::new();
        while let Some(key) = map.next_key::<String>()? {
            let Document(v) = map.next_value()?;
            if out.contains_key(&key) {
                return Err(de::Error::custom(format!(
                    "the key {key:?} is given more than once"
                )));
            }
            out.insert(key, v);
        }
        Ok(Value::Object(out))
    }
}

/// Parses JSON, naming the path of the offending field: syntax errors (including bad UTF-8
/// and numbers too large for f64) are `invalid_json` (400), type and rule errors are
/// `invalid_argument` (422).
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, Error> {
    // Tracking the path wraps every value and nearly doubles the parse (`cargo bench --bench
    // pipeline`: "decode JSON request" against "..., path tracked"). So a body is parsed
    // without it first, and only one that fails is parsed again, tracked, to name where: the
    // same error as before, for the price of a second parse of a body that is refused anyway.
    if let Ok(value) = serde_json::from_slice(bytes) {
        return Ok(value);
    }
    parse_tracked(bytes)
}

/// [`parse_json`]'s second pass: the parse that tracks the path, so its error names it
/// (public for `cargo bench --bench pipeline`, which times what it costs).
pub fn parse_tracked<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, Error> {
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

#[cfg(test)]
mod tests {
    use axum::http::StatusCode;

    use super::*;
    use crate::core::CompleteRequest;

    #[test]
    fn the_untracked_first_pass_changes_no_answer() {
        let pose = r#"{"keypoints": [[1, 2, 0.5], null, [3.5, 4, 1]], "bbox": [0, 0, 9, 9]}"#;
        let bodies = [
            format!(r#"{{"layout": "coco17", "poses": [{pose}, {pose}]}}"#),
            format!(r#"{{"poses": [{pose}], "min_confidence": 0.1}}"#),
            // refused at every depth: syntax, a type, an unknown field, trailing bytes
            format!(r#"{{"poses": [{pose}, {{"keypoints": [[1, 2, "x"]]}}]}}"#),
            format!(r#"{{"poses": [{pose}, {{"keypoints": [[1, 2]], "bbox": [1, 2, 3]}}]}}"#),
            format!(r#"{{"poses": [{pose}, {{"keypoints": [], "box": null}}]}}"#),
            format!(r#"{{"poses": [{pose}]}} ,"#),
            format!(r#"{{"poses": [{pose}"#),
            r#"{"layout": 3, "poses": []}"#.to_string(),
        ];
        for body in &bodies {
            let fast = parse_json::<CompleteRequest>(body.as_bytes());
            let tracked = parse_tracked::<CompleteRequest>(body.as_bytes());
            assert_eq!(format!("{fast:?}"), format!("{tracked:?}"), "{body}");
        }
        // the refused ones name where, as the tracked parse does
        let e = parse_json::<CompleteRequest>(bodies[2].as_bytes()).unwrap_err();
        assert!(e.to_string().starts_with("poses[1].keypoints[0]"), "{e}");
    }

    #[test]
    fn a_document_is_what_serde_json_reads_but_names_each_key_once() {
        let text = br#"{"version": 1.3, "people": [{"person_id": [-1], "k": [1, 2.5, 18446744073709551615, -3, true, null, "x", {}]}], "e": []}"#;
        let Document(doc) = parse_json(text).unwrap();
        assert_eq!(doc, serde_json::from_slice::<Value>(text).unwrap());
        let e =
            parse_json::<Document>(br#"{"people": [], "version": 1, "people": [1]}"#).unwrap_err();
        assert_eq!(e.http_status(), StatusCode::UNPROCESSABLE_ENTITY, "{e}");
        assert!(
            e.to_string()
                .starts_with(r#"body: the key "people" is given more than once"#),
            "{e}"
        );
        let e = parse_json::<Document>(br#"{"people": [{"a": 1, "a": 2}]}"#).unwrap_err();
        assert!(e.to_string().starts_with("people[0]: "), "{e}");
        #[derive(Debug, serde::Deserialize)]
        struct WithParameters {
            #[serde(deserialize_with = "unique_keys")]
            parameters: Map<String, Value>,
        }
        let ok: WithParameters = parse_json(br#"{"parameters": {"layout": "coco17"}}"#).unwrap();
        assert_eq!(ok.parameters["layout"], "coco17");
        for (body, want) in [
            (
                &br#"{"parameters": {"layout": "coco17", "layout": "body25"}}"#[..],
                "the key \"layout\"",
            ),
            (br#"{"parameters": [1]}"#, "must be an object"),
        ] {
            let e = parse_json::<WithParameters>(body).unwrap_err().to_string();
            assert!(e.starts_with("parameters: ") && e.contains(want), "{e}");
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
}
