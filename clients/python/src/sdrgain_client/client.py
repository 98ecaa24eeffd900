"""`Client` (blocking) and `AsyncClient` (asyncio): one server, over HTTP or gRPC by the URL."""

from __future__ import annotations

import asyncio
import time
import uuid
from collections.abc import AsyncIterable, AsyncIterator, Iterable, Iterator
from types import TracebackType
from typing import Any

from .errors import InputError, SdrGainError, UnavailableError
from .inputs import Frame, check_layout_arg, to_frame
from .layouts import KEYPOINT_NAMES
from .result import Completion, empty
from .transport import (
    AsyncGrpcTransport,
    AsyncHttpTransport,
    Endpoint,
    GrpcTransport,
    HttpTransport,
    Item,
)


class _Settings:
    """What both clients share: the endpoint, defaults, and making a frame."""

    def __init__(
        self,
        url: str,
        timeout: float | None,
        layout: str | None,
        min_confidence: float,
        token: str | None,
    ) -> None:
        self.endpoint = Endpoint(url, token)
        self.timeout = timeout
        self.layout = check_layout_arg(layout) if layout is not None else None
        self.min_confidence = min_confidence

    def frame(
        self,
        poses: Any,
        confidences: Any,
        layout: str | None,
        min_confidence: float | None,
        boxes: Any = None,
    ) -> Frame:
        return to_frame(
            poses,
            confidences=confidences,
            boxes=boxes,
            layout=layout if layout is not None else self.layout,
            min_confidence=self.min_confidence if min_confidence is None else min_confidence,
        )

    def item(
        self, poses: Any, layout: str | None, min_confidence: float | None, request_id: str
    ) -> Item:
        """One frame of a stream: the Frame to send, or its answer already."""
        try:
            frame = self.frame(poses, None, layout, min_confidence)
        except InputError as e:
            return e
        answered = _no_poses(frame, request_id)
        return frame if answered is None else answered

    def repr(self, cls: str) -> str:
        """The client's repr: its URL, and whether it sends a token (never the token)."""
        return f"{cls}({self.endpoint.url!r}, token={'<set>' if self.endpoint.has_token else None})"


def _no_poses(frame: Frame, request_id: str) -> Completion | None:
    """A frame without poses is answered here (the server needs at least one)."""
    if frame.keypoints.shape[0]:
        return None
    return empty(frame.layout, len(KEYPOINT_NAMES[frame.layout]), request_id)


class Client:
    """A blocking client of one sdr-gain server.

    ``Client("http://localhost:8080")`` speaks HTTP/JSON, ``Client("grpc://localhost:50051")``
    gRPC (``https://`` and ``grpcs://`` with TLS). `layout` and `min_confidence` are the
    defaults of every call; `timeout` (seconds) bounds each call (gRPC: its deadline).
    `token` is the API token of a server with authentication on, sent as
    ``authorization: Bearer <token>`` with every request and call (health checks included);
    None (the default) takes the ``SDR_GAIN_TOKEN`` environment variable, ``""`` sends none.
    A missing or refused token raises UnauthenticatedError. The token is in no repr and no
    error message. Thread-safe; close it, or use it as a context manager.
    """

    def __init__(
        self,
        url: str = "http://localhost:8080",
        *,
        timeout: float | None = 10.0,
        layout: str | None = None,
        min_confidence: float = 0.0,
        token: str | None = None,
    ) -> None:
        self._settings = _Settings(url, timeout, layout, min_confidence, token)
        endpoint = self._settings.endpoint
        self._transport: HttpTransport | GrpcTransport = (
            GrpcTransport(endpoint, timeout) if endpoint.grpc else HttpTransport(endpoint, timeout)
        )

    def complete(
        self,
        poses: Any,
        *,
        confidences: Any = None,
        boxes: Any = None,
        layout: str | None = None,
        min_confidence: float | None = None,
        timeout: float | None = None,
        request_id: str | None = None,
    ) -> Completion:
        """Completes one frame of poses (any input of `sdrgain_client.inputs`), each with its
        person box when `boxes` (N, 4) are given (x_min, y_min, x_max, y_max; a row of NaN:
        none), for a model that reads them.

        Raises InputError (nothing sent) or the server's error as its typed exception.
        """
        frame = self._settings.frame(poses, confidences, layout, min_confidence, boxes)
        rid = request_id or uuid.uuid4().hex
        if (none := _no_poses(frame, rid)) is not None:
            return none
        return self._transport.complete(frame, rid, timeout)

    def complete_stream(
        self,
        frames: Iterable[Any],
        *,
        layout: str | None = None,
        min_confidence: float | None = None,
        timeout: float | None = None,
        request_id: str | None = None,
    ) -> Iterator[Completion | SdrGainError]:
        """Completes a sequence of frames (a camera's): exactly one answer per frame, in
        order, as they come — its Completion, or the error of that frame (an InputError, the
        server's InvalidArgumentError, OverloadedError, …), after which the stream goes on.

        Each frame is any input of `complete` (without ``confidences``); a detector's result
        brings its person boxes, and a `Frame` (``to_frame(poses, boxes=...)``) is sent as it
        is, with its boxes. Over gRPC it is one
        pipelined ``CompleteStream`` call; over HTTP one POST per frame. `timeout` bounds the
        whole stream (default: none). A failure of the stream itself (the server shutting
        down, unreachable, a missing or refused token) is raised, as is what `frames` raises.
        """
        rid = request_id or uuid.uuid4().hex
        settings = self._settings
        items = (settings.item(f, layout, min_confidence, rid) for f in frames)
        return self._transport.stream(items, rid, timeout)

    def ready(self, timeout: float | None = None) -> bool:
        """Whether the server is ready (HTTP /readyz 200; gRPC health SERVING).
        UnauthenticatedError if the server needs a token for health (``--auth-health``) and
        did not take this client's."""
        return self._transport.ready(timeout)

    def wait_ready(self, timeout: float = 30.0, interval: float = 0.1) -> None:
        """Blocks until the server is ready; UnavailableError after `timeout` seconds."""
        deadline = time.monotonic() + timeout
        while not self.ready(timeout=min(interval * 10, timeout)):
            if time.monotonic() > deadline:
                raise UnavailableError(f"{self._settings.endpoint.url} not ready in {timeout} s")
            time.sleep(interval)

    def close(self) -> None:
        self._transport.close()

    def __repr__(self) -> str:
        return self._settings.repr("Client")

    def __enter__(self) -> Client:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class AsyncClient:
    """The asyncio client: the same as `Client` (`token` included), with coroutines. Use it
    inside one event loop (``async with AsyncClient(url) as client``)."""

    def __init__(
        self,
        url: str = "http://localhost:8080",
        *,
        timeout: float | None = 10.0,
        layout: str | None = None,
        min_confidence: float = 0.0,
        token: str | None = None,
    ) -> None:
        self._settings = _Settings(url, timeout, layout, min_confidence, token)
        endpoint = self._settings.endpoint
        self._transport: AsyncHttpTransport | AsyncGrpcTransport = (
            AsyncGrpcTransport(endpoint, timeout)
            if endpoint.grpc
            else AsyncHttpTransport(endpoint, timeout)
        )

    async def complete(
        self,
        poses: Any,
        *,
        confidences: Any = None,
        boxes: Any = None,
        layout: str | None = None,
        min_confidence: float | None = None,
        timeout: float | None = None,
        request_id: str | None = None,
    ) -> Completion:
        """Completes one frame of poses; see `Client.complete`."""
        frame = self._settings.frame(poses, confidences, layout, min_confidence, boxes)
        rid = request_id or uuid.uuid4().hex
        if (none := _no_poses(frame, rid)) is not None:
            return none
        return await self._transport.complete(frame, rid, timeout)

    def complete_stream(
        self,
        frames: Iterable[Any] | AsyncIterable[Any],
        *,
        layout: str | None = None,
        min_confidence: float | None = None,
        timeout: float | None = None,
        request_id: str | None = None,
    ) -> AsyncIterator[Completion | SdrGainError]:
        """Completes a sequence (or an async iterable) of frames; see `Client.complete_stream`.
        ``async for done in client.complete_stream(frames): ...``"""
        rid = request_id or uuid.uuid4().hex
        settings = self._settings

        async def items() -> AsyncIterator[Item]:
            if isinstance(frames, AsyncIterable):
                async for f in frames:
                    yield settings.item(f, layout, min_confidence, rid)
            else:
                for f in frames:
                    yield settings.item(f, layout, min_confidence, rid)

        return self._transport.stream(items(), rid, timeout)

    async def ready(self, timeout: float | None = None) -> bool:
        """Whether the server is ready (HTTP /readyz 200; gRPC health SERVING).
        UnauthenticatedError if the server needs a token for health (``--auth-health``) and
        did not take this client's."""
        return await self._transport.ready(timeout)

    async def wait_ready(self, timeout: float = 30.0, interval: float = 0.1) -> None:
        """Waits until the server is ready; UnavailableError after `timeout` seconds."""
        deadline = time.monotonic() + timeout
        while not await self.ready(timeout=min(interval * 10, timeout)):
            if time.monotonic() > deadline:
                raise UnavailableError(f"{self._settings.endpoint.url} not ready in {timeout} s")
            await asyncio.sleep(interval)

    async def close(self) -> None:
        await self._transport.close()

    def __repr__(self) -> str:
        return self._settings.repr("AsyncClient")

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()
