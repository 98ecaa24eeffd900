"""The client's token against the real server with authentication on (conftest.py: `authed`,
`sdr-gain serve` with ``SDR_GAIN_AUTH_TOKENS``; `authed_health`, with ``--auth-health`` too):
no token and a wrong one are an UnauthenticatedError over every transport (HTTP, gRPC) in both
modes (blocking, asyncio), for calls and streams; the right one (the argument, or
``SDR_GAIN_TOKEN``) completes; the token shows in no error, traceback or repr."""

from __future__ import annotations

import asyncio
import traceback
from typing import Any

import numpy as np
import pytest
from conftest import OTHER_TOKEN, TOKEN, Golden, Server

from sdrgain_client import (
    AsyncClient,
    Client,
    Completion,
    InputError,
    SdrGainError,
    UnauthenticatedError,
)

TRANSPORTS = ["http", "grpc"]
MODES = ["sync", "async"]
WRONG = "a-wrong-token-of-good-length-0000"
STATUS = {"http": 401, "grpc": "UNAUTHENTICATED"}


@pytest.fixture(autouse=True)
def _no_token_in_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each test sets SDR_GAIN_TOKEN itself, if it needs it."""
    monkeypatch.delenv("SDR_GAIN_TOKEN", raising=False)


def complete(url: str, mode: str, poses: Any, **client: Any) -> Completion:
    """One `complete()` through a fresh Client or AsyncClient (in its own event loop)."""
    if mode == "sync":
        with Client(url, **client) as c:
            return c.complete(poses)

    async def go() -> Completion:
        async with AsyncClient(url, **client) as c:
            return await c.complete(poses)

    return asyncio.run(go())


def stream(url: str, mode: str, frames: list[Any], **client: Any) -> list[Any]:
    """Every answer of one `complete_stream()` through a fresh Client or AsyncClient."""
    if mode == "sync":
        with Client(url, **client) as c:
            return list(c.complete_stream(frames))

    async def go() -> list[Any]:
        async with AsyncClient(url, **client) as c:
            return [answer async for answer in c.complete_stream(frames)]

    return asyncio.run(go())


def check_refused(e: UnauthenticatedError, transport: str, *hidden: str) -> None:
    """The error of a refused call: typed, coded, and without the token anywhere."""
    assert isinstance(e, SdrGainError)
    assert e.code == "unauthenticated"
    assert e.status == STATUS[transport]
    assert e.message
    shown = "".join([str(e), repr(e), e.message, *traceback.format_exception(e), *map(str, e.args)])
    for secret in hidden:
        assert secret not in shown


def check_completed(done: Completion, golden: Golden) -> None:
    assert done.model == golden.model
    assert done.keypoints.shape == golden.keypoints.shape
    np.testing.assert_array_equal(done.imputed, golden.imputed)


PAIRS = [(t, m) for t in TRANSPORTS for m in MODES]
both = pytest.mark.parametrize(("transport", "mode"), PAIRS, ids=[f"{t}-{m}" for t, m in PAIRS])


@both
def test_without_a_token_the_call_is_refused(authed: Server, transport: str, mode: str) -> None:
    with pytest.raises(UnauthenticatedError) as refused:
        complete(authed.url(transport), mode, np.zeros((1, 17, 3)))
    check_refused(refused.value, transport)


@both
def test_a_wrong_token_is_refused_and_shown_nowhere(
    authed: Server, transport: str, mode: str
) -> None:
    with pytest.raises(UnauthenticatedError) as refused:
        complete(authed.url(transport), mode, np.zeros((1, 17, 3)), token=WRONG)
    check_refused(refused.value, transport, WRONG, TOKEN)
    assert not any(WRONG in line or TOKEN in line for line in authed.logs)


@both
def test_the_token_completes(authed: Server, golden: Golden, transport: str, mode: str) -> None:
    url = authed.url(transport)
    check_completed(complete(url, mode, golden.keypoints, token=TOKEN), golden)
    check_completed(complete(url, mode, golden.keypoints, token=OTHER_TOKEN), golden)


@both
def test_the_token_from_the_environment(
    authed: Server, golden: Golden, monkeypatch: pytest.MonkeyPatch, transport: str, mode: str
) -> None:
    url = authed.url(transport)
    monkeypatch.setenv("SDR_GAIN_TOKEN", f"{TOKEN}\n")  # as `$(cat file)` or a file gives it
    check_completed(complete(url, mode, golden.keypoints), golden)
    with pytest.raises(UnauthenticatedError):  # "": no token, whatever the environment says
        complete(url, mode, golden.keypoints, token="")
    with pytest.raises(UnauthenticatedError):  # the argument wins
        complete(url, mode, golden.keypoints, token=WRONG)
    monkeypatch.setenv("SDR_GAIN_TOKEN", WRONG)
    with pytest.raises(UnauthenticatedError) as refused:
        complete(url, mode, golden.keypoints)
    check_refused(refused.value, transport, WRONG)
    check_completed(complete(url, mode, golden.keypoints, token=TOKEN), golden)


@both
def test_streams_send_the_token(authed: Server, golden: Golden, transport: str, mode: str) -> None:
    url = authed.url(transport)
    frames: list[Any] = [golden.keypoints[i : i + 5] for i in range(0, 20, 5)]
    answers = stream(url, mode, frames, token=TOKEN)
    assert [type(a) for a in answers] == [Completion] * len(frames)
    assert sum(len(a) for a in answers) == 20
    for token in (None, WRONG) * 3:  # every frame would be refused: the stream fails
        with pytest.raises(UnauthenticatedError) as refused:
            stream(url, mode, frames, token=token)
        check_refused(refused.value, transport, WRONG)


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_health_is_open_by_default(authed: Server, transport: str) -> None:
    with Client(authed.url(transport)) as c:
        c.wait_ready(timeout=5)
        assert c.ready()
    with Client(authed.url(transport), token=TOKEN) as c:  # sent to health too: harmless
        assert c.ready()


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_health_with_auth_health_needs_the_token(authed_health: Server, transport: str) -> None:
    url = authed_health.url(transport)
    with Client(url, token=TOKEN) as c:
        c.wait_ready(timeout=5)
        assert c.ready()
    for token in (None, WRONG):
        with Client(url, token=token) as c:
            with pytest.raises(UnauthenticatedError) as refused:
                c.ready()
            check_refused(refused.value, transport, WRONG)
            with pytest.raises(UnauthenticatedError):  # not "not ready in 5 s"
                c.wait_ready(timeout=5)

    async def go(token: str | None) -> bool:
        async with AsyncClient(url, token=token) as c:
            await c.wait_ready(timeout=5)
            return await c.ready()

    assert asyncio.run(go(TOKEN))
    with pytest.raises(UnauthenticatedError):
        asyncio.run(go(WRONG))


@pytest.mark.parametrize("make", [Client, AsyncClient])
@pytest.mark.parametrize("url", ["http://localhost:8080", "grpc://localhost:50051"])
def test_the_token_is_in_no_repr(make: type[Client] | type[AsyncClient], url: str) -> None:
    client = make(url, token=TOKEN)
    assert repr(client) == f"{make.__name__}({url!r}, token=<set>)"
    assert TOKEN not in repr(client._transport) + repr(client._settings.endpoint)
    assert repr(make(url)) == f"{make.__name__}({url!r}, token=None)"
    if isinstance(client, Client):
        client.close()


@pytest.mark.parametrize("token", ["two words-0123456789", "new\nline-0123456789", "é-0123456789"])
def test_a_token_that_cannot_be_a_header_is_refused_unshown(
    monkeypatch: pytest.MonkeyPatch, token: str
) -> None:
    with pytest.raises(InputError) as bad:
        Client("http://localhost:8080", token=token)
    assert bad.value.field == "token" and token not in str(bad.value)
    monkeypatch.setenv("SDR_GAIN_TOKEN", token)
    with pytest.raises(InputError) as bad:
        Client("grpc://localhost:50051")
    assert bad.value.field == "SDR_GAIN_TOKEN" and token not in str(bad.value)
