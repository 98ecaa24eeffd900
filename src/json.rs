//! JSON request bodies: one parser for every place that reads the service's JSON (the HTTP
//! front end, the `complete` command, the load generator's poses file, the fuzz targets), so
//! that each rejects the same input with the same error, naming the offending field.

use serde::de::DeserializeOwned;

use crate::error::Error;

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
