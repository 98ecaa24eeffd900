//! Why a request failed. The report groups failures by `kind`, a short stable key, so that a
//! refused request (`http_422`, `grpc_INVALID_ARGUMENT`), an overloaded server (`http_429`,
//! `grpc_RESOURCE_EXHAUSTED`), a dead server (`connect`, `transport`) and a slow one
//! (`timeout`) are told apart instead of being summed into one error count.

use std::{error::Error as StdError, fmt::Display, time::Duration};

use tonic::Code;

/// One failed request.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Failure {
    /// Report key: `http_<status>`, `grpc_<CODE_NAME>`, `connect`, `transport`, `timeout`,
    /// `stream_ended`, `out_of_order`.
    pub kind: String,
    /// Human-readable detail (the first one per kind is kept as an example).
    pub detail: String,
}

/// Kinds that mean the connection, not the server's answer, failed (the closed loop backs
/// off briefly after these instead of spinning).
const TRANSPORT_KINDS: [&str; 2] = ["connect", "transport"];

impl Failure {
    /// A non-200 HTTP answer.
    pub fn http_status(status: u16, reason: &str) -> Failure {
        Failure {
            kind: format!("http_{status}"),
            detail: format!("HTTP {status} {reason}"),
        }
    }

    /// A gRPC status sent by the server (or a per-frame error of the stream).
    pub fn grpc(code: Code, message: &str) -> Failure {
        Failure {
            kind: format!("grpc_{}", code_name(code)),
            detail: message.to_string(),
        }
    }

    /// The TCP connection could not be opened.
    pub fn connect(e: impl Display) -> Failure {
        Failure {
            kind: "connect".into(),
            detail: e.to_string(),
        }
    }

    /// The connection broke (reset, closed, protocol error) before an answer came.
    pub fn transport(e: impl Display) -> Failure {
        Failure {
            kind: "transport".into(),
            detail: e.to_string(),
        }
    }

    /// No answer within `--timeout-ms` of the request's start (its scheduled time in the
    /// open loop).
    pub fn timeout(limit: Duration) -> Failure {
        Failure {
            kind: "timeout".into(),
            detail: format!("no answer within {} ms", limit.as_millis()),
        }
    }

    /// The server ended a stream while frames were unanswered.
    pub fn stream_ended() -> Failure {
        Failure {
            kind: "stream_ended".into(),
            detail: "the server ended the stream with frames unanswered".into(),
        }
    }

    /// A stream answer that does not match the oldest unanswered frame.
    pub fn out_of_order(expected: u64, got: u64) -> Failure {
        Failure {
            kind: "out_of_order".into(),
            detail: format!("expected the answer to frame {expected}, got frame {got}"),
        }
    }

    /// Whether the connection failed (as opposed to the server answering with an error).
    pub fn is_transport(&self) -> bool {
        TRANSPORT_KINDS.contains(&self.kind.as_str())
    }
}

/// Classifies an error raised on the client side of a gRPC call (a `tonic::Status` made from
/// a transport error, or a `tonic::transport::Error`): `connect` when the source chain holds
/// the connector's [`ConnectFailed`](crate::grpc_client::ConnectFailed), `transport` for any
/// other local cause. Statuses the server sent carry no source and are `grpc_<CODE>`.
pub fn classify_grpc(status: &tonic::Status) -> Failure {
    match source_failure(status.source()) {
        Some(f) => f,
        None => Failure::grpc(status.code(), status.message()),
    }
}

/// `connect` or `transport` for a local error chain; `None` when there is no chain.
pub fn source_failure(source: Option<&(dyn StdError + 'static)>) -> Option<Failure> {
    let first = source?;
    let mut next = Some(first);
    while let Some(e) = next {
        if let Some(c) = e.downcast_ref::<crate::grpc_client::ConnectFailed>() {
            return Some(Failure::connect(c));
        }
        next = e.source();
    }
    Some(Failure::transport(chain_text(first)))
}

/// `a: b: c` for an error and its sources (tonic's own messages are often just
/// "transport error").
pub fn chain_text(e: &(dyn StdError + 'static)) -> String {
    let mut text = e.to_string();
    let mut next = e.source();
    while let Some(s) = next {
        let part = s.to_string();
        if !text.contains(&part) {
            text.push_str(": ");
            text.push_str(&part);
        }
        next = s.source();
    }
    text
}

/// The canonical upper-case name of a gRPC status code (as in the gRPC spec and
/// `google.rpc.Code`), e.g. `INVALID_ARGUMENT`.
pub fn code_name(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds() {
        assert_eq!(
            Failure::http_status(422, "Unprocessable Entity").kind,
            "http_422"
        );
        assert_eq!(
            Failure::grpc(Code::InvalidArgument, "poses: too many").kind,
            "grpc_INVALID_ARGUMENT"
        );
        assert_eq!(
            Failure::grpc(Code::from_i32(8), "").kind,
            "grpc_RESOURCE_EXHAUSTED"
        );
        assert!(Failure::connect("refused").is_transport());
        assert!(Failure::transport("reset").is_transport());
        assert!(!Failure::timeout(Duration::from_millis(5)).is_transport());
        assert!(!Failure::http_status(503, "").is_transport());
    }

    #[test]
    fn server_statuses_are_grpc_codes_and_local_errors_are_transport() {
        let sent = tonic::Status::unavailable("shutting down");
        assert_eq!(classify_grpc(&sent).kind, "grpc_UNAVAILABLE");
        let local = tonic::Status::from_error(Box::new(std::io::Error::other("broken pipe")));
        assert_eq!(classify_grpc(&local).kind, "transport");
        let refused = tonic::Status::from_error(Box::new(crate::grpc_client::ConnectFailed(
            std::io::Error::from(std::io::ErrorKind::ConnectionRefused),
        )));
        assert_eq!(classify_grpc(&refused).kind, "connect");
    }
}
