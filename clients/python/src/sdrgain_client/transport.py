"""The four ways to one server: HTTP or gRPC, blocking or asyncio. Each sends a `Frame` and
returns a `Completion`, or raises the typed error of `errors`."""

from __future__ import annotations

import asyncio
import json
import os
from collections import deque
from collections.abc import AsyncIterator, Iterator
from typing import Any, Final, TypeAlias
from urllib.parse import urlsplit

import grpc
import grpc.aio
import httpx
from grpc_health.v1 import health_pb2, health_pb2_grpc

from . import codec
from ._pb.sdrgain.v1 import sdrgain_pb2 as pb
from ._pb.sdrgain.v1 import sdrgain_pb2_grpc as pb_grpc
from .errors import (
    DeadlineExceededError,
    InputError,
    SdrGainError,
    ServerError,
    UnauthenticatedError,
    UnavailableError,
    error_for,
)
from .inputs import Frame
from .result import Completion

SERVICE: Final = "sdrgain.v1.PoseCompletion"
REQUEST_ID: Final = "x-request-id"
TOKEN_ENV: Final = "SDR_GAIN_TOKEN"
"""The environment variable with the API token, when the client is given none."""

# gRPC status → the server's wire code (src/error.rs maps them the other way).
_GRPC_CODES: Final[dict[grpc.StatusCode, str]] = {
    grpc.StatusCode.INVALID_ARGUMENT: "invalid_argument",
    grpc.StatusCode.OUT_OF_RANGE: "payload_too_large",
    grpc.StatusCode.RESOURCE_EXHAUSTED: "overloaded",
    grpc.StatusCode.UNAVAILABLE: "unavailable",
    grpc.StatusCode.DEADLINE_EXCEEDED: "deadline_exceeded",
    grpc.StatusCode.UNAUTHENTICATED: "unauthenticated",
}
_GRPC_OPTIONS: Final = [("grpc.max_receive_message_length", -1)]


def resolve_token(token: str | None) -> str | None:
    """The API token: `token`, else the ``SDR_GAIN_TOKEN`` environment variable; an empty one
    (or only spaces): none. Surrounding whitespace is dropped (a token read from a file keeps
    its newline). A token that cannot go in a header is an InputError that does not show it."""
    source = "token"
    if token is None:
        token, source = os.environ.get(TOKEN_ENV), TOKEN_ENV
    if token is None:
        return None
    if not isinstance(token, str):
        raise InputError(f"token: must be a str or None, not {type(token).__name__}")
    token = token.strip()
    if not token:
        return None
    if not all("!" <= c <= "~" for c in token):
        raise InputError(
            f"{source}: must be printable ASCII without spaces (the token is not shown)"
        )
    return token


class Endpoint:
    """A parsed server address: ``http://host:8080``, ``https://…``, ``grpc://host:50051``
    (plaintext) or ``grpcs://…`` (TLS), and the API token sent to it (`resolve_token`: the
    `token` argument, else ``SDR_GAIN_TOKEN``), as ``authorization: Bearer <token>`` on every
    request and call. The token is kept out of the repr."""

    def __init__(self, url: str, token: str | None = None) -> None:
        parts = urlsplit(url)
        if parts.scheme not in ("http", "https", "grpc", "grpcs") or not parts.netloc:
            raise InputError(
                f"url: needs a scheme and a host, e.g. http://localhost:8080 or "
                f"grpc://localhost:50051; got {url!r}"
            )
        self.url = url.rstrip("/")
        self.grpc = parts.scheme in ("grpc", "grpcs")
        self.tls = parts.scheme in ("https", "grpcs")
        self.target = parts.netloc
        self._token = resolve_token(token)

    @property
    def has_token(self) -> bool:
        """Whether a token is sent."""
        return self._token is not None

    def auth(self) -> tuple[tuple[str, str], ...]:
        """The ``authorization`` header / metadata pair; none without a token."""
        return () if self._token is None else (("authorization", f"Bearer {self._token}"),)

    def metadata(self, request_id: str) -> tuple[tuple[str, str], ...]:
        """The gRPC metadata of a call: its ``x-request-id`` and the token."""
        return ((REQUEST_ID, request_id), *self.auth())

    def __repr__(self) -> str:
        return f"Endpoint({self.url!r}, token={'<set>' if self.has_token else None})"


def _http_error(resp: httpx.Response, request_id: str | None) -> SdrGainError:
    try:
        parsed = codec.error_body(resp.json())
    except ValueError:
        parsed = None
    code, message = parsed or (f"http_{resp.status_code}", resp.text[:500])
    return error_for(code, message, status=resp.status_code, request_id=request_id)


def _grpc_error(e: grpc.RpcError, request_id: str) -> SdrGainError:
    status = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
    details = (e.details() if hasattr(e, "details") else None) or str(status)
    code = _GRPC_CODES.get(status, status.name.lower())
    return error_for(code, details, status=status.name, request_id=_echoed(e, request_id))


def _echoed(call: Any, sent: str) -> str:
    """The ``x-request-id`` the server answered with (its own when it did not take ours: empty
    or over 128 bytes), from a call's or an error's metadata; `sent` if it has none."""
    for metadata in ("initial_metadata", "trailing_metadata"):
        try:
            pairs = getattr(call, metadata)()
        except Exception:  # an error raised before any answer came: no metadata
            continue
        found = _echoed_pairs(pairs, "")
        if found:
            return found
    return sent


def _transport_error(e: Exception, url: str, request_id: str | None) -> SdrGainError:
    if isinstance(e, httpx.TimeoutException):
        return DeadlineExceededError(f"no answer from {url} in time ({e})", request_id=request_id)
    return UnavailableError(f"cannot reach {url}: {e}", request_id=request_id)


def _http_ready(resp: httpx.Response) -> bool:
    """/readyz answered 200; a 401 (``--auth-health`` and no or a wrong token) raises."""
    if resp.status_code == 401:
        raise _http_error(resp, resp.headers.get(REQUEST_ID))
    return resp.status_code == 200


def _grpc_unready(e: grpc.RpcError) -> bool:
    """A failed health check: not ready, unless the server refused the token (raised)."""
    if hasattr(e, "code") and e.code() == grpc.StatusCode.UNAUTHENTICATED:
        details = (e.details() if hasattr(e, "details") else None) or "unauthenticated"
        raise UnauthenticatedError(details, status=e.code().name) from None
    return False


def _http_answer(frame: Frame, resp: httpx.Response, request_id: str) -> Completion:
    rid = resp.headers.get(REQUEST_ID, request_id)
    if resp.status_code != 200:
        raise _http_error(resp, rid)
    try:
        body = resp.json()
    except json.JSONDecodeError as e:
        raise ServerError(f"the answer is not JSON: {e}", request_id=rid) from None
    return codec.from_http(frame, body, rid)


def _headers(request_id: str) -> dict[str, str]:
    return {REQUEST_ID: request_id, "content-type": "application/json"}


Item: TypeAlias = "Frame | Completion | SdrGainError"
"""One frame of a stream, prepared by the client: a Frame to send, or its answer already
(a frame without poses, or one that could not be made into a request)."""
Answer: TypeAlias = "Completion | SdrGainError"


class _InOrder:
    """The frames of a stream in the order they came: each sent one waits for its answer,
    answers made here wait for those before them."""

    def __init__(self) -> None:
        self.pending: deque[tuple[int, Item]] = deque()
        self.failure: list[BaseException] = []  # raised by the caller's iterator

    def requests(self, items: Iterator[Item]) -> Iterator[pb.CompleteStreamRequest]:
        try:
            for i, item in enumerate(items):
                self.pending.append((i, item))  # before sending: its answer finds it
                if isinstance(item, Frame):
                    yield pb.CompleteStreamRequest(frame_id=i, request=codec.pb_request(item))
        except Exception as e:  # the caller's, not gRPC's: raised again to the caller
            self.failure.append(e)

    def local(self) -> Iterator[Answer]:
        """The answers made here at the head of the line."""
        while self.pending and not isinstance(self.pending[0][1], Frame):
            item = self.pending.popleft()[1]
            assert not isinstance(item, Frame)
            yield item

    def answer(self, resp: pb.CompleteStreamResponse, request_id: str) -> Answer:
        """The answer to the oldest frame sent, from its response."""
        if not self.pending:
            raise ServerError(f"stream: answer to frame {resp.frame_id}, none was sent")
        i, frame = self.pending.popleft()
        if resp.frame_id != i or not isinstance(frame, Frame):
            raise ServerError(f"stream: answer to frame {resp.frame_id}, frame {i} was next")
        if resp.WhichOneof("result") == "error":
            code, message = resp.error.reason, resp.error.message
            status = grpc.StatusCode.UNKNOWN.name
            for candidate in grpc.StatusCode:
                if candidate.value[0] == resp.error.code:
                    status = candidate.name
            return error_for(code, message, status=status, request_id=request_id)
        return codec.from_pb(frame, resp.response, request_id)

    def rest(self) -> Iterator[Answer]:
        """What is left once the server has answered everything sent."""
        if self.failure:
            raise self.failure[0]
        yield from self.local()
        if self.pending:
            raise ServerError(f"stream: ended with {len(self.pending)} frames unanswered")


class HttpTransport:
    """POST /v1/complete with httpx (one connection pool per client)."""

    def __init__(self, endpoint: Endpoint, timeout: float | None) -> None:
        self.endpoint = endpoint
        self.client = httpx.Client(
            base_url=endpoint.url, timeout=timeout, headers=dict(endpoint.auth())
        )

    def complete(self, frame: Frame, request_id: str, timeout: float | None) -> Completion:
        body = json.dumps(codec.http_body(frame))
        try:
            resp = self.client.post(
                "/v1/complete", content=body, headers=_headers(request_id),
                **_timeout(timeout),
            )  # fmt: skip
        except httpx.TransportError as e:
            raise _transport_error(e, self.endpoint.url, request_id) from e
        return _http_answer(frame, resp, request_id)

    def stream(
        self, items: Iterator[Item], request_id: str, timeout: float | None
    ) -> Iterator[Answer]:
        """One POST per frame, in order; an UnavailableError or UnauthenticatedError (every
        frame would get it) ends the stream."""
        for i, item in enumerate(items):
            if not isinstance(item, Frame):
                yield item
                continue
            try:
                yield self.complete(item, f"{request_id}-{i}", timeout)
            except (UnavailableError, UnauthenticatedError):
                raise
            except SdrGainError as e:
                yield e

    def ready(self, timeout: float | None) -> bool:
        try:
            resp = self.client.get("/readyz", **_timeout(timeout))
        except httpx.TransportError:
            return False
        return _http_ready(resp)

    def close(self) -> None:
        self.client.close()


class AsyncHttpTransport:
    """POST /v1/complete with httpx's AsyncClient."""

    def __init__(self, endpoint: Endpoint, timeout: float | None) -> None:
        self.endpoint = endpoint
        self.client = httpx.AsyncClient(
            base_url=endpoint.url, timeout=timeout, headers=dict(endpoint.auth())
        )

    async def complete(self, frame: Frame, request_id: str, timeout: float | None) -> Completion:
        body = json.dumps(codec.http_body(frame))
        try:
            resp = await self.client.post(
                "/v1/complete", content=body, headers=_headers(request_id),
                **_timeout(timeout),
            )  # fmt: skip
        except httpx.TransportError as e:
            raise _transport_error(e, self.endpoint.url, request_id) from e
        return _http_answer(frame, resp, request_id)

    async def stream(
        self, items: AsyncIterator[Item], request_id: str, timeout: float | None
    ) -> AsyncIterator[Answer]:
        """One POST per frame, in order; an UnavailableError or UnauthenticatedError (every
        frame would get it) ends the stream."""
        i = 0
        async for item in items:
            if not isinstance(item, Frame):
                yield item
            else:
                try:
                    yield await self.complete(item, f"{request_id}-{i}", timeout)
                except (UnavailableError, UnauthenticatedError):
                    raise
                except SdrGainError as e:
                    yield e
            i += 1

    async def ready(self, timeout: float | None) -> bool:
        try:
            resp = await self.client.get("/readyz", **_timeout(timeout))
        except httpx.TransportError:
            return False
        return _http_ready(resp)

    async def close(self) -> None:
        await self.client.aclose()


def _timeout(timeout: float | None) -> dict[str, Any]:
    """httpx's per-call timeout, only when one is given (else the client's)."""
    return {} if timeout is None else {"timeout": timeout}


class GrpcTransport:
    """sdrgain.v1.PoseCompletion/Complete over one grpc channel."""

    def __init__(self, endpoint: Endpoint, timeout: float | None) -> None:
        self.endpoint = endpoint
        self.timeout = timeout
        if endpoint.tls:
            creds = grpc.ssl_channel_credentials()
            self.channel = grpc.secure_channel(endpoint.target, creds, _GRPC_OPTIONS)
        else:
            self.channel = grpc.insecure_channel(endpoint.target, _GRPC_OPTIONS)
        self.stub = pb_grpc.PoseCompletionStub(self.channel)
        self.health = health_pb2_grpc.HealthStub(self.channel)

    def complete(self, frame: Frame, request_id: str, timeout: float | None) -> Completion:
        try:
            resp, call = self.stub.Complete.with_call(
                codec.pb_request(frame),
                timeout=timeout if timeout is not None else self.timeout,
                metadata=self.endpoint.metadata(request_id),
            )
        except grpc.RpcError as e:
            raise _grpc_error(e, request_id) from None
        return codec.from_pb(frame, resp, _echoed(call, request_id))

    def stream(
        self, items: Iterator[Item], request_id: str, timeout: float | None
    ) -> Iterator[Answer]:
        """sdrgain.v1.PoseCompletion/CompleteStream: one answer per frame, in order."""
        order = _InOrder()
        call = self.stub.CompleteStream(
            order.requests(items), timeout=timeout, metadata=self.endpoint.metadata(request_id)
        )
        try:
            echoed: str | None = None
            for resp in call:
                if echoed is None:
                    echoed = _echoed_pairs(call.initial_metadata(), request_id)
                yield from order.local()
                yield order.answer(resp, echoed)
            yield from order.rest()
        except grpc.RpcError as e:
            if order.failure:
                raise order.failure[0] from None
            raise _grpc_error(e, request_id) from None
        finally:
            call.cancel()  # a no-op once the stream has ended; else the caller stopped early

    def ready(self, timeout: float | None) -> bool:
        try:
            resp = self.health.Check(
                health_pb2.HealthCheckRequest(service=SERVICE),
                timeout=timeout if timeout is not None else self.timeout,
                metadata=self.endpoint.auth(),
            )
        except grpc.RpcError as e:
            return _grpc_unready(e)
        return bool(resp.status == health_pb2.HealthCheckResponse.SERVING)

    def close(self) -> None:
        self.channel.close()


def _echoed_pairs(pairs: Any, sent: str) -> str:
    """The ``x-request-id`` among metadata pairs; `sent` if there is none."""
    for key, value in pairs or ():
        if key == REQUEST_ID:
            return str(value)
    return sent


async def _refused(call: Any) -> bool:
    """Whether the server ended a stream at its start (a missing or refused token: it answers
    the call's headers with its status at once), asked before the first frame is written, once
    the server's headers came (the server sends them at once, before any frame): grpc.aio
    replaces the server's status with INTERNAL "Internal error from Core" when a write fails
    because the call has just ended (grpc/grpc#36066), so no write may race that status.
    Costs one round trip at the start of a stream."""
    await call.initial_metadata()
    await asyncio.sleep(0)  # the status comes with the headers: let its callback run
    return bool(call.done())


class AsyncGrpcTransport:
    """The same over grpc.aio; the channel is made on first use, inside the running loop."""

    def __init__(self, endpoint: Endpoint, timeout: float | None) -> None:
        self.endpoint = endpoint
        self.timeout = timeout
        self.channel: grpc.aio.Channel | None = None

    def _stubs(self) -> tuple[Any, Any]:
        if self.channel is None:
            if self.endpoint.tls:
                creds = grpc.ssl_channel_credentials()
                self.channel = grpc.aio.secure_channel(self.endpoint.target, creds, _GRPC_OPTIONS)
            else:
                self.channel = grpc.aio.insecure_channel(self.endpoint.target, _GRPC_OPTIONS)
        return pb_grpc.PoseCompletionStub(self.channel), health_pb2_grpc.HealthStub(self.channel)

    async def complete(self, frame: Frame, request_id: str, timeout: float | None) -> Completion:
        stub, _ = self._stubs()
        try:
            call = stub.Complete(
                codec.pb_request(frame),
                timeout=timeout if timeout is not None else self.timeout,
                metadata=self.endpoint.metadata(request_id),
            )
            resp = await call
            echoed = _echoed_pairs(await call.initial_metadata(), request_id)
        except grpc.RpcError as e:
            raise _grpc_error(e, request_id) from None
        return codec.from_pb(frame, resp, echoed)

    async def stream(
        self, items: AsyncIterator[Item], request_id: str, timeout: float | None
    ) -> AsyncIterator[Answer]:
        """sdrgain.v1.PoseCompletion/CompleteStream over grpc.aio; see GrpcTransport.stream."""
        stub, _ = self._stubs()
        order = _InOrder()

        async def requests() -> AsyncIterator[pb.CompleteStreamRequest]:
            try:
                i, started = 0, False
                async for item in items:
                    if isinstance(item, Frame) and not started:
                        started = True
                        if await _refused(call):
                            return
                    order.pending.append((i, item))
                    if isinstance(item, Frame):
                        yield pb.CompleteStreamRequest(frame_id=i, request=codec.pb_request(item))
                    i += 1
            except Exception as e:  # the caller's: raised again to the caller
                order.failure.append(e)

        call = stub.CompleteStream(
            requests(), timeout=timeout, metadata=self.endpoint.metadata(request_id)
        )
        try:
            echoed: str | None = None
            async for resp in call:
                if echoed is None:
                    echoed = _echoed_pairs(await call.initial_metadata(), request_id)
                for local in order.local():
                    yield local
                yield order.answer(resp, echoed)
            for rest in order.rest():
                yield rest
        except grpc.RpcError as e:
            if order.failure:
                raise order.failure[0] from None
            raise _grpc_error(e, request_id) from None
        finally:
            call.cancel()

    async def ready(self, timeout: float | None) -> bool:
        _, health = self._stubs()
        try:
            resp = await health.Check(
                health_pb2.HealthCheckRequest(service=SERVICE),
                timeout=timeout if timeout is not None else self.timeout,
                metadata=self.endpoint.auth(),
            )
        except grpc.RpcError as e:
            return _grpc_unready(e)
        return bool(resp.status == health_pb2.HealthCheckResponse.SERVING)

    async def close(self) -> None:
        if self.channel is not None:
            await self.channel.close()
            self.channel = None
