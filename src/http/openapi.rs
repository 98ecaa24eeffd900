//! The OpenAPI 3 description of the HTTP API, served at `GET /openapi.json`. The document is
//! kept in the repository (`docs/openapi.json`); its `info.version` is replaced by this
//! package's version when served. The HTTP tests check it against the live answers of every
//! route (`tests/common/openapi.rs`).

use std::sync::OnceLock;

use serde_json::Value;

/// The document as kept in the repository.
pub const OPENAPI_JSON: &str = include_str!("../../docs/openapi.json");

/// The document served: [`OPENAPI_JSON`] with `info.version` set to the package version.
pub fn document() -> &'static str {
    static DOCUMENT: OnceLock<String> = OnceLock::new();
    DOCUMENT.get_or_init(|| {
        // The unit test below proves the kept document parses; were it not to, it is served
        // as it is rather than not at all.
        with_version(OPENAPI_JSON, env!("CARGO_PKG_VERSION"))
            .unwrap_or_else(|| OPENAPI_JSON.to_owned())
    })
}

/// `text` with `info.version` set to `version`, or `None` if it is not such a document.
fn with_version(text: &str, version: &str) -> Option<String> {
    let mut doc: Value = serde_json::from_str(text).ok()?;
    *doc.get_mut("info")?.get_mut("version")? = Value::from(version);
    serde_json::to_string_pretty(&doc).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn served_document_carries_the_package_version_and_is_otherwise_the_kept_one() {
        let kept: Value = serde_json::from_str(OPENAPI_JSON).expect("docs/openapi.json parses");
        let mut served: Value = serde_json::from_str(document()).expect("served document parses");
        assert_eq!(served["info"]["version"], env!("CARGO_PKG_VERSION"));
        served["info"]["version"] = kept["info"]["version"].clone();
        assert_eq!(served, kept);
        assert_eq!(with_version("[]", "1"), None);
    }
}
