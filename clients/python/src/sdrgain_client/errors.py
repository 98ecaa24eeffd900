"""Errors: what the server answered (one class per wire code), or why no request was sent.

Every error carries `code` (the server's stable wire code, e.g. ``invalid_argument``: over
HTTP the body's ``error.code``; over gRPC, which carries no reason with a unary error, the
one of the status: INVALID_ARGUMENT ``invalid_argument``, OUT_OF_RANGE ``payload_too_large``,
RESOURCE_EXHAUSTED ``overloaded``, UNAVAILABLE ``unavailable`` (HTTP says ``shutting_down``),
DEADLINE_EXCEEDED ``deadline_exceeded``, UNAUTHENTICATED ``unauthenticated``, any other its
name in lower case), `message`,
`field` and `rule` (the path of the offending field and the rule it breaks, when the server
or the client names one, e.g. ``poses[0].keypoints[3][0]`` and ``x must be in [0, 1e6]``),
`status` (the HTTP status or the gRPC code's name) and `request_id` (in the server's logs).

    SdrGainError
    ├── InputError            the input cannot be made into a request (never sent); ValueError
    ├── InvalidArgumentError  HTTP 422 / INVALID_ARGUMENT: a field breaks a rule; ValueError
    ├── PayloadTooLargeError  HTTP 413 / OUT_OF_RANGE: larger than the server's --max-body-bytes
    ├── OverloadedError       HTTP 429 / RESOURCE_EXHAUSTED: at capacity, retry later
    ├── UnavailableError      HTTP 503 / UNAVAILABLE: shutting down, or not reachable
    ├── DeadlineExceededError HTTP 504 / DEADLINE_EXCEEDED
    ├── UnauthenticatedError  HTTP 401 / UNAUTHENTICATED: no token, or one the server refuses
    └── ServerError           anything else (internal, a protocol error)
"""

from __future__ import annotations

from typing import Final


class SdrGainError(Exception):
    """Base of every error of this client."""

    code: str
    """The server's wire code (``invalid_argument``, ``overloaded``, …)."""
    message: str
    """The message, as the server wrote it (it names the field and the rule)."""
    field: str | None
    """Path of the offending field (``poses[0].keypoints[3]``), when one is named."""
    rule: str | None
    """The rule that field breaks, in words, when a field is named."""
    status: str | int | None
    """HTTP status (int) or gRPC status code name (str) of the answer; None if none came."""
    request_id: str | None
    """The request id (sent as ``x-request-id``; in the server's logs)."""

    default_code: str = "internal"

    def __init__(
        self,
        message: str,
        *,
        code: str | None = None,
        status: str | int | None = None,
        request_id: str | None = None,
    ) -> None:
        super().__init__(message)
        self.code = code or self.default_code
        self.message = message
        self.status = status
        self.request_id = request_id
        self.field, self.rule = _field_and_rule(message) if self.names_field else (None, None)

    #: Whether the message has the server's ``field: rule`` form.
    names_field: bool = False

    def __str__(self) -> str:
        where = f" (request {self.request_id})" if self.request_id else ""
        return f"{self.code}: {self.message}{where}"


class InputError(SdrGainError, ValueError):
    """The input could not be made into a request; nothing was sent. Names the argument or
    element (``keypoints``, ``confidences``, ``poses[2].keypoints[5]``)."""

    default_code = "invalid_input"
    names_field = True


class InvalidArgumentError(SdrGainError, ValueError):
    """The server rejected a field (HTTP 422, gRPC INVALID_ARGUMENT): `field` and `rule` say
    which and why."""

    default_code = "invalid_argument"
    names_field = True


class PayloadTooLargeError(SdrGainError):
    """The request is larger than the server's limit (HTTP 413, gRPC OUT_OF_RANGE): send
    fewer poses per call."""

    default_code = "payload_too_large"


class OverloadedError(SdrGainError):
    """The server is at capacity (HTTP 429, gRPC RESOURCE_EXHAUSTED); retry later."""

    default_code = "overloaded"


class UnavailableError(SdrGainError):
    """The server is shutting down or cannot be reached (HTTP 503, gRPC UNAVAILABLE, a
    refused connection); retry, on another instance if there is one."""

    default_code = "unavailable"


class DeadlineExceededError(SdrGainError):
    """The deadline (the call's `timeout`) passed before the answer came."""

    default_code = "deadline_exceeded"


class UnauthenticatedError(SdrGainError):
    """The server needs a token and got none, or one it does not accept (HTTP 401, gRPC
    UNAUTHENTICATED): pass ``token=`` to the client or set ``SDR_GAIN_TOKEN``. Neither the
    message nor anything else of the error holds the token."""

    default_code = "unauthenticated"


class ServerError(SdrGainError):
    """Any other failure: the server's internal errors, or an answer this client does not
    understand."""

    default_code = "internal"


_BY_CODE: Final[dict[str, type[SdrGainError]]] = {
    "invalid_argument": InvalidArgumentError,
    "payload_too_large": PayloadTooLargeError,
    "overloaded": OverloadedError,
    "shutting_down": UnavailableError,
    "unavailable": UnavailableError,
    "deadline_exceeded": DeadlineExceededError,
    "unauthenticated": UnauthenticatedError,
}


def error_for(
    code: str, message: str, *, status: str | int | None, request_id: str | None
) -> SdrGainError:
    """The error for the server's wire `code` (unknown codes: ServerError)."""
    cls = _BY_CODE.get(code, ServerError)
    return cls(message, code=code, status=status, request_id=request_id)


def _field_and_rule(message: str) -> tuple[str | None, str | None]:
    """``poses[0].keypoints: needs 18 keypoints`` → (``poses[0].keypoints``, ``needs …``)."""
    field, sep, rule = message.partition(": ")
    if not sep or not field or " " in field:
        return None, None
    return field, rule
