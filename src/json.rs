//! JSON request bodies: one parser for every place that reads the service's JSON (the HTTP
//! front end, the `complete` command, the load generator's poses file, the fuzz targets), so
//! that each rejects the same input with the same error, naming the offending field.

use serde::de::DeserializeOwned;

use crate::error::Error;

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

#[cfg(test)]
mod tests {
    use axum::http::StatusCode;

    use super::*;
    use crate::core::CompleteRequest;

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
