//! Errors. [`Error`] is what a request can fail with; its mapping to HTTP status, gRPC code,
//! wire code and metrics outcome lives here and nowhere else. [`StartupError`] is what stops
//! the process before it serves (model, library, configuration, sockets).

use std::path::PathBuf;

use axum::{
    Json,
    http::StatusCode,
    response::{IntoResponse, Response},
};
use serde::Serialize;

/// Why a request failed.
#[derive(Debug, Clone, thiserror::Error)]
pub enum Error {
    /// A field of the request breaks a rule. `field` is a path such as `poses[2].keypoints[5]`.
    #[error("{field}: {rule}")]
    InvalidArgument {
        /// Path of the offending field.
        field: String,
        /// The rule it breaks, in words.
        rule: String,
    },
    /// The body is not well-formed JSON (or not UTF-8).
    #[error("invalid JSON: {0}")]
    InvalidJson(String),
    /// The body is larger than the configured limit.
    #[error("request body is larger than the limit of {limit} bytes")]
    PayloadTooLarge {
        /// The configured limit in bytes.
        limit: usize,
    },
    /// The body is not declared as JSON.
    #[error("content type must be application/json (charset utf-8 if given), got {0}")]
    UnsupportedMediaType(String),
    /// Admission over capacity: answered at once rather than queued without bound.
    #[error("server at capacity ({capacity} poses admitted and not yet answered); retry later")]
    Overloaded {
        /// The configured queue capacity in poses.
        capacity: usize,
    },
    /// The server is draining: it answers what it admitted and refuses new work.
    #[error("server is shutting down; retry on another instance")]
    ShuttingDown,
    /// The request's deadline passed (or cannot be met) before it was answered.
    #[error("deadline exceeded before the request could be answered")]
    DeadlineExceeded,
    /// The route needs a token (`--auth-tokens-file` / `SDR_GAIN_AUTH_TOKENS`) and the
    /// request brought none or a wrong one; the message says which, never the token.
    #[error("unauthenticated: {0}")]
    Unauthenticated(String),
    /// No such route.
    #[error("no route {0}")]
    NotFound(String),
    /// The Open Inference Protocol names a model (or version) this server does not serve;
    /// the message says which one it serves.
    #[error("{0}")]
    ModelNotFound(String),
    /// The model or the server failed; the message says where.
    #[error("internal error: {0}")]
    Internal(String),
}

impl Error {
    /// Shorthand for [`Error::InvalidArgument`].
    pub fn invalid(field: impl Into<String>, rule: impl Into<String>) -> Self {
        Error::InvalidArgument {
            field: field.into(),
            rule: rule.into(),
        }
    }

    /// HTTP status for this error.
    pub fn http_status(&self) -> StatusCode {
        match self {
            Error::InvalidArgument { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            Error::InvalidJson(_) => StatusCode::BAD_REQUEST,
            Error::PayloadTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            Error::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            Error::Overloaded { .. } => StatusCode::TOO_MANY_REQUESTS,
            Error::ShuttingDown => StatusCode::SERVICE_UNAVAILABLE,
            Error::DeadlineExceeded => StatusCode::GATEWAY_TIMEOUT,
            Error::Unauthenticated(_) => StatusCode::UNAUTHORIZED,
            Error::NotFound(_) | Error::ModelNotFound(_) => StatusCode::NOT_FOUND,
            Error::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// HTTP status for this error on the Open Inference Protocol's routes (`/v2`): a bad
    /// request is 400 there (the protocol has no 415 or 422); the rest as [`Error::http_status`].
    pub fn oip_http_status(&self) -> StatusCode {
        match self {
            Error::InvalidArgument { .. }
            | Error::InvalidJson(_)
            | Error::UnsupportedMediaType(_) => StatusCode::BAD_REQUEST,
            other => other.http_status(),
        }
    }

    /// gRPC status code for this error.
    pub fn grpc_code(&self) -> tonic::Code {
        match self {
            Error::InvalidArgument { .. } | Error::InvalidJson(_) => tonic::Code::InvalidArgument,
            Error::UnsupportedMediaType(_) => tonic::Code::InvalidArgument,
            // What tonic's decoder answers for an over-limit message, so both agree.
            Error::PayloadTooLarge { .. } => tonic::Code::OutOfRange,
            Error::Overloaded { .. } => tonic::Code::ResourceExhausted,
            Error::ShuttingDown => tonic::Code::Unavailable,
            Error::DeadlineExceeded => tonic::Code::DeadlineExceeded,
            Error::Unauthenticated(_) => tonic::Code::Unauthenticated,
            Error::NotFound(_) => tonic::Code::Unimplemented,
            Error::ModelNotFound(_) => tonic::Code::NotFound,
            Error::Internal(_) => tonic::Code::Internal,
        }
    }

    /// Stable machine-readable code, the `error.code` of HTTP bodies and `reason` in gRPC.
    pub fn code(&self) -> &'static str {
        match self {
            Error::InvalidArgument { .. } => "invalid_argument",
            Error::InvalidJson(_) => "invalid_json",
            Error::PayloadTooLarge { .. } => "payload_too_large",
            Error::UnsupportedMediaType(_) => "unsupported_media_type",
            Error::Overloaded { .. } => "overloaded",
            Error::ShuttingDown => "shutting_down",
            Error::DeadlineExceeded => "deadline_exceeded",
            Error::Unauthenticated(_) => "unauthenticated",
            Error::NotFound(_) => "not_found",
            Error::ModelNotFound(_) => "model_not_found",
            Error::Internal(_) => "internal",
        }
    }

    /// Outcome label of the request metrics (low cardinality).
    pub fn outcome(&self) -> &'static str {
        match self {
            Error::InvalidArgument { .. }
            | Error::InvalidJson(_)
            | Error::PayloadTooLarge { .. }
            | Error::UnsupportedMediaType(_)
            | Error::NotFound(_)
            | Error::ModelNotFound(_) => "invalid",
            Error::Overloaded { .. } => "overloaded",
            Error::ShuttingDown => "shutting_down",
            Error::DeadlineExceeded => "deadline_exceeded",
            Error::Unauthenticated(_) => "unauthenticated",
            Error::Internal(_) => "internal",
        }
    }

    /// Whether this is the server's fault (logged at error level) rather than the caller's.
    pub fn is_server_fault(&self) -> bool {
        matches!(self, Error::Internal(_))
    }
}

/// JSON error body: `{"error": {"code": "...", "message": "..."}}`.
#[derive(Debug, Serialize)]
pub struct ErrorBody {
    /// The error.
    pub error: ErrorDetail,
}

/// The inside of [`ErrorBody`].
#[derive(Debug, Serialize)]
pub struct ErrorDetail {
    /// [`Error::code`].
    pub code: &'static str,
    /// The error's message, naming the field and the rule where there is one.
    pub message: String,
}

impl From<&Error> for ErrorBody {
    fn from(e: &Error) -> Self {
        ErrorBody {
            error: ErrorDetail {
                code: e.code(),
                message: e.to_string(),
            },
        }
    }
}

/// JSON error body of the Open Inference Protocol's routes: `{"error": "..."}`.
#[derive(Debug, Serialize)]
pub struct OipErrorBody {
    /// The error's message, naming the field and the rule where there is one.
    pub error: String,
}

impl Error {
    /// The response of this error on the Open Inference Protocol's routes: its status
    /// ([`Error::oip_http_status`]), `{"error": "..."}`, and the headers of every error answer.
    pub fn into_oip_response(self) -> Response {
        let body = OipErrorBody {
            error: self.to_string(),
        };
        let response = (self.oip_http_status(), Json(body)).into_response();
        self.with_headers(response)
    }

    /// Adds the headers an error answer carries (`WWW-Authenticate`, `Retry-After`).
    fn with_headers(&self, mut response: Response) -> Response {
        if matches!(self, Error::Unauthenticated(_)) {
            // RFC 6750: the scheme the route wants
            response.headers_mut().insert(
                axum::http::header::WWW_AUTHENTICATE,
                axum::http::HeaderValue::from_static("Bearer"),
            );
        }
        if matches!(self, Error::Overloaded { .. } | Error::ShuttingDown) {
            // Tells well-behaved clients when to come back.
            response.headers_mut().insert(
                axum::http::header::RETRY_AFTER,
                axum::http::HeaderValue::from_static("1"),
            );
        }
        response
    }
}

impl IntoResponse for Error {
    fn into_response(self) -> Response {
        let response = (self.http_status(), Json(ErrorBody::from(&self))).into_response();
        self.with_headers(response)
    }
}

impl From<Error> for tonic::Status {
    fn from(e: Error) -> Self {
        tonic::Status::new(e.grpc_code(), e.to_string())
    }
}

/// Why the process could not start serving. Each message says what and where.
#[derive(Debug, thiserror::Error)]
pub enum StartupError {
    /// The ONNX Runtime shared library was not found.
    #[error(
        "ONNX Runtime shared library not found (looked in: {}). Install it with `scripts/setup` \
         (or `pip install onnxruntime==1.31.1` into ./.venv), or point --ort-library / \
         SDR_GAIN_ORT_LIBRARY / ORT_DYLIB_PATH at libonnxruntime.so.1.31.1",
        searched.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    )]
    OrtLibraryNotFound {
        /// Every place that was searched.
        searched: Vec<PathBuf>,
    },
    /// The library exists but could not be loaded.
    #[error("cannot load ONNX Runtime from {path}: {reason}")]
    OrtLoad {
        /// The library path.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// The manifest is missing, malformed or breaks the contract.
    #[error("model manifest {path}: {reason}")]
    Manifest {
        /// The manifest path.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// An ONNX file is missing, corrupt, or does not match the manifest.
    #[error("model file {path}: {reason}")]
    ModelFile {
        /// The ONNX file path.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The execution provider asked for cannot be used.
    #[error("execution provider {provider}: {reason}")]
    Provider {
        /// The provider asked for.
        provider: String,
        /// Why it cannot be used.
        reason: String,
    },
    /// Inconsistent configuration.
    #[error("configuration: {0}")]
    Config(String),
    /// The `complete` command's request was rejected (the message names the field and rule).
    #[error("request rejected ({code}): {message}")]
    Rejected {
        /// The error code, as the HTTP API reports it.
        code: &'static str,
        /// What is wrong.
        message: String,
    },
    /// A socket could not be bound or served.
    #[error("{context}: {source}")]
    Io {
        /// What was being done.
        context: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
}
