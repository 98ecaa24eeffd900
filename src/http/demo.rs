//! `GET /demo`: one self-contained page (`demo.html`: inline script and style, no external
//! resource) where a user pastes or drops a request or an OpenPose document, hides joints by
//! clicking them, and sees the completion drawn. It calls the same origin's `/v1/complete` and
//! `/v1/openpose`. Its Content-Security-Policy allows no other origin, and no script or style
//! but the page's own, by their SHA-256 (computed here, once, from the page served).

use std::sync::OnceLock;

use axum::{
    http::header,
    response::{IntoResponse, Response},
};
use sha2::{Digest, Sha256};

/// The page.
pub const PAGE: &str = include_str!("demo.html");

/// The Content-Security-Policy of [`PAGE`]: only its own inline script and style run, and it
/// may fetch from, load from and be embedded by nothing but this origin.
pub fn content_security_policy() -> &'static str {
    static CSP: OnceLock<String> = OnceLock::new();
    CSP.get_or_init(|| {
        let script = inline_hashes(PAGE, "script");
        let style = inline_hashes(PAGE, "style");
        format!(
            "default-src 'self'; script-src {script}; style-src {style}; img-src 'self' data:; \
             connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
        )
    })
}

/// `'sha256-…'` of the content of every `<tag>…</tag>` of `html` (what a browser hashes for
/// CSP); `'none'` if there is none.
fn inline_hashes(html: &str, tag: &str) -> String {
    let (open, close) = (format!("<{tag}>"), format!("</{tag}>"));
    let mut hashes = Vec::new();
    let mut rest = html;
    while let Some(start) = rest.find(&open) {
        let body = &rest[start + open.len()..];
        let Some(end) = body.find(&close) else { break };
        hashes.push(format!(
            "'sha256-{}'",
            base64(&Sha256::digest(&body.as_bytes()[..end]))
        ));
        rest = &body[end + close.len()..];
    }
    if hashes.is_empty() {
        "'none'".to_owned()
    } else {
        hashes.join(" ")
    }
}

/// Standard base64 with padding (CSP hash sources), for a 32-byte digest; no dependency for it.
fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            *chunk.get(1).unwrap_or(&0),
            *chunk.get(2).unwrap_or(&0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(char::from(ALPHABET[(n >> (18 - 6 * i)) as usize & 63]));
            } else {
                out.push('=');
            }
        }
    }
    out
}

pub(super) async fn page() -> Response {
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CONTENT_SECURITY_POLICY, content_security_policy()),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
            (header::REFERRER_POLICY, "no-referrer"),
        ],
        PAGE,
    )
        .into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_of_known_values() {
        assert_eq!(base64(b""), "");
        assert_eq!(base64(b"f"), "Zg==");
        assert_eq!(base64(b"fo"), "Zm8=");
        assert_eq!(base64(b"foo"), "Zm9v");
        assert_eq!(base64(b"foobar"), "Zm9vYmFy");
        // sha256("") as CSP writes it
        assert_eq!(
            base64(&Sha256::digest(b"")),
            "47DEQpj8HBSa+/TImW+5JCeuQeRkm5NMpJWZG3hSuFU="
        );
    }

    #[test]
    fn the_page_is_self_contained_and_its_policy_names_its_own_script_and_style() {
        let csp = content_security_policy();
        assert!(csp.starts_with("default-src 'self';"), "{csp}");
        for tag in ["script", "style"] {
            assert_eq!(PAGE.matches(&format!("<{tag}>")).count(), 1, "one {tag}");
            assert!(csp.contains(&format!("{tag}-src 'sha256-")), "{csp}");
        }
        assert!(!csp.contains("unsafe"), "{csp}");
        // nothing from another origin (the browser test also sees no CSP violation)
        for needle in [
            "http://",
            "https://",
            "src=\"//",
            "href=\"//",
            "@import",
            "url(",
        ] {
            assert!(!PAGE.contains(needle), "the page has {needle:?}");
        }
        assert_eq!(inline_hashes("<p>", "script"), "'none'");
    }
}
