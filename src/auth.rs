//! Optional authentication: API tokens from a file (`--auth-tokens-file`, one per line, `#`
//! comments) and/or the environment (`SDR_GAIN_AUTH_TOKENS`, comma-separated). When any is
//! configured, every route needs one, sent as `authorization: Bearer <token>` or
//! `x-api-key: <token>` (HTTP header or gRPC metadata); health and metrics stay open unless
//! `--auth-health` / `--auth-metrics` say otherwise (probes and scrapers often carry no
//! secrets), and the demo page (`GET /demo`) is always open: it holds no data, and its calls
//! to the API carry the token typed into it. A presented token is hashed and compared with every configured token's hash
//! without an early exit, so the time taken says nothing about how much of it matched, or
//! which token it was close to.

use std::{path::Path, sync::Arc};

use sha2::{Digest, Sha256};

use crate::error::{Error, StartupError};

/// What a route serves, for the exemptions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RouteKind {
    /// The API (completion, models, documents) and gRPC reflection.
    Api,
    /// Liveness and readiness (HTTP /healthz, /readyz; gRPC `grpc.health.v1`).
    Health,
    /// Prometheus `/metrics`.
    Metrics,
    /// A page that holds no data (`GET /demo`): a browser cannot send a token with a
    /// navigation, and the API calls the page makes need one like any other.
    Open,
}

/// The authentication policy of a server (cheap to clone).
#[derive(Clone, Debug, Default)]
pub struct Auth {
    /// SHA-256 of each accepted token; `None`: authentication off.
    tokens: Option<Arc<[[u8; 32]]>>,
    /// Health routes need a token too.
    health: bool,
    /// Metrics need a token too.
    metrics: bool,
}

impl Auth {
    /// No authentication.
    pub fn off() -> Auth {
        Auth::default()
    }

    /// A policy accepting `tokens` (none: authentication off); `health` / `metrics`: those
    /// routes need a token too.
    pub fn new<I, S>(tokens: I, health: bool, metrics: bool) -> Auth
    where
        I: IntoIterator<Item = S>,
        S: AsRef<str>,
    {
        let digests: Vec<[u8; 32]> = tokens.into_iter().map(|t| digest(t.as_ref())).collect();
        Auth {
            tokens: (!digests.is_empty()).then(|| digests.into()),
            health,
            metrics,
        }
    }

    /// The tokens of `file` (if given) and `env` (comma-separated, if given). A file that
    /// cannot be read, or one that is given but holds no token, stops the start.
    pub fn load(
        file: Option<&Path>,
        env: Option<&str>,
        health: bool,
        metrics: bool,
    ) -> Result<Auth, StartupError> {
        let mut tokens: Vec<String> = Vec::new();
        if let Some(path) = file {
            let text = std::fs::read_to_string(path).map_err(|source| StartupError::Io {
                context: format!("cannot read the auth tokens file {}", path.display()),
                source,
            })?;
            let before = tokens.len();
            tokens.extend(
                text.lines()
                    .map(str::trim)
                    .filter(|l| !l.is_empty() && !l.starts_with('#'))
                    .map(String::from),
            );
            if tokens.len() == before {
                return Err(StartupError::Config(format!(
                    "the auth tokens file {} holds no token (one per line; # starts a comment)",
                    path.display()
                )));
            }
        }
        if let Some(list) = env {
            tokens.extend(
                list.split(',')
                    .map(str::trim)
                    .filter(|t| !t.is_empty())
                    .map(String::from),
            );
        }
        if let Some(short) = tokens.iter().find(|t| t.len() < MIN_TOKEN_LEN) {
            return Err(StartupError::Config(format!(
                "auth tokens must be at least {MIN_TOKEN_LEN} characters; one has {}",
                short.len()
            )));
        }
        Ok(Auth::new(tokens, health, metrics))
    }

    /// Whether authentication is on.
    pub fn enabled(&self) -> bool {
        self.tokens.is_some()
    }

    /// Checks a request to a `kind` route with these headers / metadata.
    pub fn check(&self, kind: RouteKind, headers: &http::HeaderMap) -> Result<(), Error> {
        let Some(tokens) = &self.tokens else {
            return Ok(());
        };
        let exempt = match kind {
            RouteKind::Api => false,
            RouteKind::Health => !self.health,
            RouteKind::Metrics => !self.metrics,
            RouteKind::Open => true,
        };
        if exempt {
            return Ok(());
        }
        let presented = presented(headers)?;
        let d = digest(presented);
        // every token compared, every byte: no early exit
        let mut matched = 0u8;
        for t in tokens.iter() {
            let diff = t
                .iter()
                .zip(d.iter())
                .fold(0u8, |acc, (a, b)| acc | (a ^ b));
            matched |= u8::from(diff == 0);
        }
        if matched == 1 {
            Ok(())
        } else {
            Err(Error::Unauthenticated("the token is not accepted".into()))
        }
    }
}

/// Shortest token accepted in the configuration (a guessable token is no protection).
pub const MIN_TOKEN_LEN: usize = 16;

fn digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

/// The token of `authorization: Bearer …` or `x-api-key`.
fn presented(headers: &http::HeaderMap) -> Result<&str, Error> {
    if let Some(v) = headers.get(http::header::AUTHORIZATION) {
        let v = v
            .to_str()
            .map_err(|_| Error::Unauthenticated("the authorization header is not ASCII".into()))?;
        let (scheme, token) = v.split_once(' ').unwrap_or((v, ""));
        if !scheme.eq_ignore_ascii_case("bearer") || token.trim().is_empty() {
            return Err(Error::Unauthenticated(
                "the authorization header must be `Bearer <token>`".into(),
            ));
        }
        return Ok(token.trim());
    }
    if let Some(v) = headers.get("x-api-key") {
        return v
            .to_str()
            .map(str::trim)
            .map_err(|_| Error::Unauthenticated("the x-api-key header is not ASCII".into()));
    }
    Err(Error::Unauthenticated(
        "this route needs a token: send `authorization: Bearer <token>` or `x-api-key: <token>`"
            .into(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(pairs: &[(&'static str, &str)]) -> http::HeaderMap {
        let mut h = http::HeaderMap::new();
        for (k, v) in pairs {
            h.insert(*k, v.parse().unwrap());
        }
        h
    }

    #[test]
    fn tokens_schemes_and_exemptions() {
        let good = "a-long-enough-token-1";
        let auth = Auth::new([good, "another-token-of-16"], false, true);
        assert!(auth.enabled());
        let ok = |h: &[(&'static str, &str)], kind| auth.check(kind, &headers(h));
        assert!(
            ok(
                &[("authorization", &format!("Bearer {good}"))],
                RouteKind::Api
            )
            .is_ok()
        );
        assert!(
            ok(
                &[("authorization", &format!("bearer  {good} "))],
                RouteKind::Api
            )
            .is_ok()
        );
        assert!(ok(&[("x-api-key", "another-token-of-16")], RouteKind::Api).is_ok());
        for (h, needle) in [
            (vec![], "needs a token"),
            (vec![("authorization", "Basic abc")], "Bearer <token>"),
            (vec![("authorization", "Bearer")], "Bearer <token>"),
            (
                vec![("authorization", "Bearer a-long-enough-token-2")],
                "not accepted",
            ),
            (vec![("x-api-key", "a-long-enough-token")], "not accepted"),
        ] {
            let e = ok(&h, RouteKind::Api).unwrap_err();
            assert!(e.to_string().contains(needle), "{h:?}: {e}");
            assert_eq!(e.outcome(), "unauthenticated");
        }
        // health open, metrics not (as configured)
        assert!(ok(&[], RouteKind::Health).is_ok());
        assert!(ok(&[], RouteKind::Metrics).is_err());
        assert!(ok(&[], RouteKind::Open).is_ok());
        // off: everything open
        assert!(Auth::off().check(RouteKind::Api, &headers(&[])).is_ok());
    }

    #[test]
    fn loading_checks_the_file_and_the_length() {
        let dir = std::env::temp_dir().join(format!("sdr-gain-auth-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("tokens");
        std::fs::write(&file, "# operators\nfile-token-0123456789\n\n").unwrap();
        let auth = Auth::load(Some(&file), Some("env-token-0123456789, "), false, false).unwrap();
        for t in ["file-token-0123456789", "env-token-0123456789"] {
            let h = headers(&[("x-api-key", t)]);
            assert!(auth.check(RouteKind::Api, &h).is_ok(), "{t}");
        }
        std::fs::write(&file, "# nothing\n").unwrap();
        let e = Auth::load(Some(&file), None, false, false).unwrap_err();
        assert!(e.to_string().contains("holds no token"), "{e}");
        let e = Auth::load(None, Some("short"), false, false).unwrap_err();
        assert!(e.to_string().contains("at least 16"), "{e}");
        assert!(!Auth::load(None, None, false, false).unwrap().enabled());
        let e = Auth::load(Some(&dir.join("absent")), None, false, false).unwrap_err();
        assert!(
            e.to_string().contains("cannot read the auth tokens file"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
