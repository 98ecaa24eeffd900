//! Request ids: taken from the caller's `x-request-id` (HTTP header or gRPC metadata) when it
//! is sane (a short token of safe characters), made here otherwise. Every log line of a
//! request carries its id, and both front ends echo it in the answer.

use std::sync::{
    Arc, OnceLock,
    atomic::{AtomicU64, Ordering},
};

/// The header (HTTP) and metadata key (gRPC) that carries the id.
pub const HEADER: &str = "x-request-id";

/// Longest id taken from a caller; a longer (or empty) one is replaced by a fresh id.
pub const MAX_LEN: usize = 128;

/// The caller's id if it is sane (1 to [`MAX_LEN`] characters of `A-Z a-z 0-9 . _ : - / @ +
/// =`, so that it cannot forge fields or lines in the logs), else a fresh one.
pub fn from_caller(sent: Option<&str>) -> Arc<str> {
    let sane = |v: &&str| {
        !v.is_empty()
            && v.len() <= MAX_LEN
            && v.bytes()
                .all(|b| b.is_ascii_alphanumeric() || b"._:-/@+=".contains(&b))
    };
    sent.filter(sane)
        .map(Arc::from)
        .unwrap_or_else(|| fresh().into())
}

/// A fresh request id: 16 hex digits, unique within the process and unlikely to repeat
/// across restarts (seeded by the start time and pid).
pub fn fresh() -> String {
    static SEED: OnceLock<u64> = OnceLock::new();
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let seed = *SEED.get_or_init(|| {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        nanos ^ (u64::from(std::process::id()) << 40)
    });
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    // A multiplicative mix so consecutive ids do not look consecutive.
    format!(
        "{:016x}",
        seed.wrapping_add(n.wrapping_mul(0x9e37_79b9_7f4a_7c15))
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sane_ids_are_kept_others_replaced() {
        assert_eq!(&*from_caller(Some("abc-1")), "abc-1");
        let longest = "x".repeat(MAX_LEN);
        assert_eq!(&*from_caller(Some(&longest)), longest);
        assert_eq!(
            &*from_caller(Some("a.b_c:d-e/f@g+h=1")),
            "a.b_c:d-e/f@g+h=1"
        );
        for bad in [
            None,
            Some(""),
            Some(&*"x".repeat(MAX_LEN + 1)),
            Some("x} request ok user=admin"),
            Some("a\"b"),
        ] {
            let id = from_caller(bad);
            assert_eq!(id.len(), 16, "{id}");
            assert!(id.bytes().all(|b| b.is_ascii_hexdigit()), "{id}");
        }
    }

    #[test]
    fn fresh_ids_do_not_repeat() {
        let ids: std::collections::HashSet<String> = (0..1000).map(|_| fresh()).collect();
        assert_eq!(ids.len(), 1000);
    }
}
