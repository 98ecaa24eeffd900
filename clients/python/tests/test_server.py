"""The client against the real server (conftest.py: `sdr-gain serve` built from this
repository, on port 0, with the shipped models): every transport (HTTP, gRPC) in both modes
(blocking, asyncio), the trainer's golden completions of both models, the detector adapters
end to end, and every error the server answers as its typed exception.

The ultralytics, supervision and MMPose inputs are small duck-typed stand-ins with the
attributes those packages' result objects have (tests/stand_ins.py): the packages themselves
(each with torch, hundreds of MB) are not installed. Nothing else is a stand-in: every call
goes to the real server."""

from __future__ import annotations

import asyncio
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
from conftest import HELD_S, LIMIT_POSES, Golden, Server
from numpy.typing import NDArray
from stand_ins import (
    MmposeDataSampleStandIn,
    SupervisionKeyPointsStandIn,
    UltralyticsResultsStandIn,
)

from sdrgain_client import (
    AsyncClient,
    Client,
    Completion,
    DeadlineExceededError,
    InputError,
    InvalidArgumentError,
    OverloadedError,
    PayloadTooLargeError,
    SdrGainError,
    UnavailableError,
    to_frame,
)

TRANSPORTS = ["http", "grpc"]
MODES = ["sync", "async"]
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "complete.py"

Complete = Callable[..., Completion]


def completer(url: str, mode: str, **client: Any) -> Complete:
    """One `complete()` call through a fresh Client or AsyncClient (in its own event loop)."""

    def sync(poses: Any, **kw: Any) -> Completion:
        with Client(url, **client) as c:
            return c.complete(poses, **kw)

    def asynchronous(poses: Any, **kw: Any) -> Completion:
        async def go() -> Completion:
            async with AsyncClient(url, **client) as c:
                return await c.complete(poses, **kw)

        return asyncio.run(go())

    return sync if mode == "sync" else asynchronous


@pytest.fixture(params=[(t, m) for t in TRANSPORTS for m in MODES], ids=lambda p: "-".join(p))
def complete(request: pytest.FixtureRequest, server: Server) -> Complete:
    transport, mode = request.param
    return completer(server.url(transport), mode)


def check_golden(done: Completion, golden: Golden) -> None:
    """`done` is the trainer's completion of the golden cases, as arrays."""
    assert done.model == golden.model
    assert done.layout == "openpose18"
    assert done.keypoints.shape == golden.keypoints.shape
    np.testing.assert_array_equal(done.imputed, golden.imputed)
    # the trainer writes null for every keypoint that stayed missing: `missing` here
    np.testing.assert_array_equal(done.missing, np.isnan(golden.completed[..., 0]))
    known = ~done.missing
    np.testing.assert_allclose(
        done.xy[known], golden.completed[known], atol=golden.tolerance_px, rtol=0
    )
    np.testing.assert_array_equal(done.radius_levels, golden.radius_levels)
    assert done.radius.shape == golden.radius.shape
    np.testing.assert_allclose(done.radius, golden.radius, atol=golden.tolerance_px, rtol=0)
    assert list(done.parts) == golden.statuses
    sent = ~np.isnan(golden.keypoints[..., 0])
    observed = sent & (golden.keypoints[..., 2] > 0)
    # observed keypoints exactly as sent, confidences included
    np.testing.assert_array_equal(done.keypoints[observed], golden.keypoints[observed])
    # what stayed missing: sent as null (NaN here) or with c <= 0, and not imputed
    stayed = (~sent | (golden.keypoints[..., 2] <= 0)) & ~golden.imputed
    np.testing.assert_array_equal(done.missing, stayed)
    assert np.isnan(done.keypoints[~sent & ~golden.imputed]).all()


def test_golden_cases_complete_as_the_trainer_says(complete: Complete, golden: Golden) -> None:
    done = complete(golden.keypoints, boxes=golden.boxes)  # two cases in three carry their box
    check_golden(done, golden)
    stayed = done.missing
    assert stayed.any() and (~np.isnan(golden.keypoints[..., 0]) & stayed).any()  # both kinds
    assert {s["pose"] for s in golden.statuses} >= {"imputed", "complete"}
    np.testing.assert_array_equal(done.radius_at(0.9), golden.radius[..., 1])
    imputed = done.radius[done.imputed]
    assert np.isfinite(imputed).all() and (imputed[:, 0] <= imputed[:, 1]).all()
    assert np.isnan(done.radius[~done.imputed]).all()


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("mode", MODES)
def test_the_paper_model_two_parts_no_radii(
    paper: Server, golden_paper: Golden, transport: str, mode: str
) -> None:
    done = completer(paper.url(transport), mode)(golden_paper.keypoints)
    check_golden(done, golden_paper)
    assert {name for p in done.parts for name in p} == {"head", "body"}
    assert done.radius.shape == (*done.imputed.shape, 0) and done.radius_levels.size == 0
    with pytest.raises(ValueError, match="no radii"):
        done.radius_at(0.9)


def test_http_and_grpc_give_the_same_arrays(server: Server, golden: Golden) -> None:
    with Client(server.http) as h, Client(server.grpc) as g:
        a, b = h.complete(golden.keypoints), g.complete(golden.keypoints)
    for field in ("keypoints", "imputed", "missing", "radius", "radius_levels"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert (a.model, a.layout, a.parts) == (b.model, b.layout, b.parts)


def _coco_pose() -> np.ndarray:
    """A standing person in COCO-17 order, x, y, confidence (the README's gRPC example)."""
    return np.array(
        [[320, 110, .9], [328, 102, .8], [312, 102, .85], [338, 106, .7], [302, 106, .6],
         [352, 150, .9], [288, 150, .9], [362, 200, .8], [278, 200, .8], [366, 245, .7],
         [274, 245, .7], [342, 250, .9], [298, 250, .9], [340, 320, .8], [296, 320, .8],
         [338, 390, .7], [294, 390, .7]]
    )  # fmt: skip


HIDDEN = [9, 15]  # l_wrist, l_ankle


def _two_people() -> np.ndarray:
    return np.stack([_coco_pose(), _coco_pose() + np.array([200, 10, 0])])


def test_detector_outputs_complete_like_the_same_numpy_array(complete: Complete) -> None:
    poses = _two_people()
    reference = poses.copy()
    reference[:, HIDDEN, :2] = np.nan
    want = complete(reference, min_confidence=0.3)
    assert want.layout == "coco17"  # from K = 17
    assert want.imputed[:, HIDDEN].all() and want.imputed.sum() == 4
    assert want.parts == ({"pose": "imputed"}, {"pose": "imputed"})
    # the detectors that give person boxes send them: the default model reads them
    xyxy = np.concatenate([poses[..., :2].min(1) - 15, poses[..., :2].max(1) + 15], axis=1)
    want_box = complete(reference, boxes=xyxy, min_confidence=0.3)
    assert not np.allclose(want_box.xy, want.xy)

    # what ultralytics gives: points under its threshold written as (0, 0), conf kept
    zeroed = poses.copy()
    zeroed[:, HIDDEN, :2] = 0
    low = poses[..., 2].copy()
    low[:, HIDDEN] = 0.1
    z_xy, z_c = zeroed[..., :2], zeroed[..., 2]
    inputs: dict[str, tuple[Any, dict[str, Any], Completion]] = {
        "ultralytics": (UltralyticsResultsStandIn(z_xy, z_c, xyxy), {}, want_box),
        "ultralytics without boxes": (UltralyticsResultsStandIn(z_xy, z_c), {}, want),
        "supervision": (SupervisionKeyPointsStandIn(z_xy, z_c), {}, want),
        # MMPose predicts every keypoint; the hidden ones come with low scores
        "mmpose": (
            [MmposeDataSampleStandIn(poses[i : i + 1, :, :2], low[i : i + 1], xyxy[i : i + 1])
             for i in range(2)],
            {},
            want_box,
        ),
        # what MMPoseInferencer yields for one image
        "mmpose inferencer": (
            {"predictions": [[
                {"keypoints": poses[i, :, :2].tolist(), "keypoint_scores": low[i].tolist(),
                 "bbox": [xyxy[i].tolist()], "bbox_score": 0.9}
                for i in range(2)
            ]], "visualization": []},
            {},
            want_box,
        ),
        "ultralytics list": ([UltralyticsResultsStandIn(z_xy, z_c)], {}, want),
        "xy + confidences": (reference[..., :2], {"confidences": poses[..., 2]}, want),
    }  # fmt: skip
    for name, (given, kw, expected) in inputs.items():
        got = complete(given, min_confidence=0.3, **kw)
        np.testing.assert_array_equal(got.imputed, expected.imputed, err_msg=name)
        observed = ~got.imputed
        np.testing.assert_array_equal(got.xy[observed], expected.xy[observed], err_msg=name)
        np.testing.assert_allclose(got.xy, expected.xy, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(got.radius, expected.radius, atol=1e-9, err_msg=name)


def test_openpose_document_completes(complete: Complete, golden: Golden) -> None:
    g = _golden_rows(golden, _without_box(golden)[:3])  # an OpenPose document has no boxes
    rows = np.nan_to_num(g.keypoints, nan=0.0)  # OpenPose writes missing as 0, 0, 0
    doc = {"version": 1.3, "people": [{"pose_keypoints_2d": r.ravel().tolist()} for r in rows]}
    done = complete(doc)
    assert done.layout == "openpose18"
    np.testing.assert_array_equal(done.imputed, g.imputed)
    np.testing.assert_allclose(done.xy[done.imputed], g.completed[g.imputed],
                               atol=golden.tolerance_px)  # fmt: skip


def test_a_low_confidence_keypoint_is_missing_by_the_servers_rule(complete: Complete) -> None:
    poses = _coco_pose()[None].copy()
    poses[0, 9, 2] = 0.05
    assert not complete(poses).imputed.any()  # min_confidence 0: observed
    done = complete(poses, min_confidence=0.1)
    assert done.imputed[0].nonzero()[0].tolist() == [9]
    assert done.confidence[0, 9] == 0.05  # the confidence sent
    assert np.isfinite(done.radius[0, 9]).all() and np.isnan(done.radius[0, 8]).all()


def test_body25_feet_pass_through(complete: Complete) -> None:
    pose = np.full((1, 25, 3), np.nan)
    coco_to_body25 = [0, 16, 15, 18, 17, 5, 2, 6, 3, 7, 4, 12, 9, 13, 10, 14, 11]
    pose[0, coco_to_body25] = _coco_pose()
    pose[0, 20] = [300, 400, 0.9]  # l_small_toe observed; the other feet missing
    done = complete(pose)
    assert done.layout == "body25"
    assert done.imputed[0, 1]  # the neck
    assert not done.imputed[0, 8] and not done.imputed[0, 19:].any()  # mid_hip, feet
    np.testing.assert_array_equal(done.keypoints[0, 20], [300, 400, 0.9])
    assert done.missing[0, [8, 19, 21, 22, 23, 24]].all()


@pytest.mark.parametrize(
    ("change", "field", "rule"),
    [
        (lambda p: p.__setitem__((1, 3, 0), 2e6), "poses[1].keypoints[3][0]", "[0, 1e6]"),
        (lambda p: p.__setitem__((0, 5, 1), -1.0), "poses[0].keypoints[5][1]", "[0, 1e6]"),
        (lambda p: p.__setitem__((0, 2, 2), 3e6), "poses[0].keypoints[2][2]", "c must be"),
    ],
    ids=["coordinate over 1e6", "negative coordinate", "confidence over 1e6"],
)
def test_the_servers_rule_comes_back_naming_the_field(
    complete: Complete, change: Callable[[np.ndarray], None], field: str, rule: str
) -> None:
    poses = _two_people()
    change(poses)
    with pytest.raises(InvalidArgumentError) as e:
        complete(poses)
    assert e.value.field == field, e.value
    assert e.value.code == "invalid_argument"
    assert rule in (e.value.rule or ""), e.value
    assert e.value.request_id


def test_boxes_are_sent_checked_and_read_by_the_default_model(complete: Complete) -> None:
    poses = _two_people()
    poses[:, HIDDEN, :2] = np.nan
    boxes = np.array([[50.0, 20.0, 260.0, 520.0], [np.nan] * 4])
    # the default model reads the box: the first person's completion moves, the second's (a
    # NaN row: no box) is the same as without
    with_box = complete(poses, boxes=boxes)
    without = complete(poses)
    np.testing.assert_array_equal(with_box.imputed, without.imputed)
    assert not np.allclose(with_box.xy[0][with_box.imputed[0]], without.xy[0][without.imputed[0]])
    np.testing.assert_allclose(with_box.xy[1], without.xy[1], atol=0, rtol=0)
    observed = ~with_box.imputed[0] & np.isfinite(poses[0, :, 0])
    np.testing.assert_array_equal(with_box.xy[0][observed], without.xy[0][observed])
    # the server checks them all the same, naming the field
    bad = boxes.copy()
    bad[1] = [300.0, 30.0, 250.0, 540.0]
    with pytest.raises(InvalidArgumentError) as e:
        complete(poses, boxes=bad)
    assert e.value.field == "poses[1].bbox", e.value
    assert "x_max must be greater than x_min" in (e.value.rule or ""), e.value


def test_wrong_keypoint_count_for_an_explicit_layout(complete: Complete) -> None:
    with pytest.raises(InvalidArgumentError) as e:
        complete(_two_people(), layout="openpose18")
    assert e.value.field == "poses[0].keypoints"
    assert "18" in str(e.value) and "17" in str(e.value)


def test_negative_min_confidence_names_it(complete: Complete) -> None:
    with pytest.raises(InvalidArgumentError) as e:
        complete(_two_people(), min_confidence=-1)
    assert e.value.field == "min_confidence"


def test_request_id_is_the_callers(server: Server) -> None:
    for url in (server.http, server.grpc):
        with Client(url) as c:
            assert c.complete(_two_people(), request_id="client-test-7").request_id == (
                "client-test-7"
            )
            with pytest.raises(InvalidArgumentError) as e:
                c.complete(_two_people(), layout="body25", request_id="client-test-8")
            assert e.value.request_id == "client-test-8"
    assert server.logged("client-test-8")  # the rejection's log line


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("mode", MODES)
def test_an_id_the_server_does_not_take_comes_back_as_its_own(
    server: Server, transport: str, mode: str
) -> None:
    too_long = "x" * 129  # the server takes at most 128 bytes, else makes its own id
    done = completer(server.url(transport), mode)(_two_people(), request_id=too_long)
    assert done.request_id and re.fullmatch("[0-9a-f]{16}", done.request_id), done.request_id
    with pytest.raises(InvalidArgumentError) as e:
        completer(server.url(transport), mode)(_two_people(), layout="body25", request_id=too_long)
    rid = e.value.request_id
    assert rid and re.fullmatch("[0-9a-f]{16}", rid), rid
    assert server.logged(rid)  # the id the server logged the call under


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("mode", MODES)
def test_over_the_size_limit(limited: Server, transport: str, mode: str) -> None:
    poses = np.random.default_rng(0).uniform(100, 500, (LIMIT_POSES, 25, 3))
    with pytest.raises(PayloadTooLargeError) as e:
        completer(limited.url(transport), mode)(poses)
    assert e.value.status in (413, "OUT_OF_RANGE")


def _queue_depth(server: Server) -> float:
    text = httpx.get(f"{server.http}/metrics").text
    return float(re.search(r"^sdr_gain_queue_depth (\S+)$", text, re.M).group(1))  # type: ignore[union-attr]


def _fill_the_queue(limited: Server) -> threading.Thread:
    """LIMIT_POSES poses (HTTP; the queue is the same for both) held for HELD_S seconds;
    returns once the server's queue holds them."""
    full = np.repeat(_coco_pose()[None], LIMIT_POSES, axis=0)
    full[:, 9, :2] = np.nan
    answers: list[Completion] = []

    def fill() -> None:
        with Client(limited.http) as c:
            answers.append(c.complete(full))

    t = threading.Thread(target=fill, daemon=True)
    t.start()
    deadline = time.monotonic() + HELD_S / 2
    while _queue_depth(limited) < LIMIT_POSES:
        assert time.monotonic() < deadline, "the queue never filled"
        time.sleep(0.01)
    t.answers = answers  # type: ignore[attr-defined]
    return t


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("mode", MODES)
def test_at_capacity(limited: Server, transport: str, mode: str) -> None:
    filler = _fill_the_queue(limited)
    one = _coco_pose()[None].copy()
    one[0, 9, :2] = np.nan  # so that it needs the model (a complete pose is answered at once)
    with pytest.raises(OverloadedError) as e:
        completer(limited.url(transport), mode)(one)
    assert e.value.status in (429, "RESOURCE_EXHAUSTED")
    filler.join()
    assert len(filler.answers) == 1  # type: ignore[attr-defined]  # and the admitted one is answered


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("mode", MODES)
def test_deadline(limited: Server, transport: str, mode: str) -> None:
    one = _coco_pose()[None].copy()
    one[0, 9, :2] = np.nan  # so that it needs the model, whose batch is held open
    started = time.monotonic()
    with pytest.raises(DeadlineExceededError):
        completer(limited.url(transport), mode)(one, timeout=HELD_S / 5)
    assert time.monotonic() - started < HELD_S * 0.8
    time.sleep(HELD_S)  # let the held batch go before the next test


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize("scheme", ["http", "grpc"])
@pytest.mark.parametrize("mode", MODES)
def test_nobody_listening(scheme: str, mode: str) -> None:
    url = f"{scheme}://127.0.0.1:{_closed_port()}"
    with pytest.raises(UnavailableError):
        completer(url, mode, timeout=5)(_two_people())
    with Client(url, timeout=2) as c:
        assert not c.ready()
        # a frame without people needs no call
        assert len(c.complete(np.zeros((0, 17, 3)))) == 0


@pytest.mark.parametrize("method", ["Complete", "CompleteStream"])
def test_a_message_that_cannot_be_decoded_is_an_invalid_argument(
    server: Server, method: str
) -> None:
    """Bytes that are no CompleteRequest: INVALID_ARGUMENT (the client's InvalidArgumentError),
    not INTERNAL."""
    garbage = b"\xff\xff\xff\xff"
    with grpc.insecure_channel(server.grpc.removeprefix("grpc://")) as channel:
        path = f"/sdrgain.v1.PoseCompletion/{method}"
        with pytest.raises(grpc.RpcError) as failed:
            if method == "Complete":
                channel.unary_unary(path)(garbage, timeout=10)
            else:
                list(channel.stream_stream(path)(iter([garbage]), timeout=10))
    assert failed.value.code() == grpc.StatusCode.INVALID_ARGUMENT


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_ready(server: Server, transport: str) -> None:
    with Client(server.url(transport)) as c:
        c.wait_ready(timeout=5)
        assert c.ready()

    async def go() -> bool:
        async with AsyncClient(server.url(transport)) as c:
            await c.wait_ready(timeout=5)
            return await c.ready()

    assert asyncio.run(go())


def streamer(url: str, mode: str) -> Callable[..., list[Completion | SdrGainError]]:
    """Every answer of one `complete_stream()` through a fresh Client or AsyncClient."""

    def sync(frames: Any, **kw: Any) -> list[Completion | SdrGainError]:
        with Client(url) as c:
            return list(c.complete_stream(frames, **kw))

    def asynchronous(frames: Any, **kw: Any) -> list[Completion | SdrGainError]:
        async def go() -> list[Completion | SdrGainError]:
            async with AsyncClient(url) as c:
                return [answer async for answer in c.complete_stream(frames, **kw)]

        return asyncio.run(go())

    return sync if mode == "sync" else asynchronous


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("mode", MODES)
def test_a_stream_answers_every_frame_in_order(
    server: Server, golden: Golden, transport: str, mode: str
) -> None:
    bad = _two_people()
    bad[1, 3, 0] = 2e6
    g = _golden_rows(golden, np.arange(70))
    # half the frames as arrays (their cases without a box), half as Frames with their boxes
    frames: list[Any] = [
        to_frame(g.keypoints[i : i + 7], boxes=g.boxes[i : i + 7])
        if i % 14
        else g.keypoints[i : i + 7][np.isnan(g.boxes[i : i + 7, 0])]
        for i in range(0, 70, 7)
    ]
    sent = np.concatenate([
        np.arange(i, i + 7) if i % 14 else i + np.flatnonzero(np.isnan(g.boxes[i : i + 7, 0]))
        for i in range(0, 70, 7)
    ])  # fmt: skip
    g = _golden_rows(g, sent)
    frames[2:2] = [np.zeros((0, 17, 3)), bad, np.zeros((2, 19, 3)), _two_people()]
    answers = streamer(server.url(transport), mode)(frames)
    assert len(answers) == len(frames)
    done = [a for a in answers if isinstance(a, Completion)]
    assert [type(a).__name__ for a in answers[2:6]] == [
        "Completion", "InvalidArgumentError", "InputError", "Completion"
    ]  # fmt: skip
    empty, complete = answers[2], answers[5]
    assert isinstance(empty, Completion) and isinstance(complete, Completion)
    assert len(empty) == 0 and empty.layout == "coco17"  # no poses: answered without a call
    assert complete.layout == "coco17" and complete.imputed.sum() == 0
    assert isinstance(answers[3], InvalidArgumentError)
    assert answers[3].field == "poses[1].keypoints[3][0]"
    assert isinstance(answers[4], InputError) and answers[4].field == "keypoints"
    golden_frames = [a for a in done if a.layout == "openpose18"]
    check_golden(_concat(golden_frames), g)
    assert all(a.request_id for a in done)


def _concat(parts: list[Completion]) -> Completion:
    """One Completion of the poses of several (same model and layout)."""
    return Completion(
        model=parts[0].model,
        layout=parts[0].layout,
        keypoints=np.concatenate([p.keypoints for p in parts]),
        imputed=np.concatenate([p.imputed for p in parts]),
        missing=np.concatenate([p.missing for p in parts]),
        radius=np.concatenate([p.radius for p in parts]),
        radius_levels=parts[0].radius_levels,
        parts=tuple(s for p in parts for s in p.parts),
    )


def _without_box(golden: Golden) -> NDArray[np.intp]:
    """The cases sent without a person box."""
    return np.flatnonzero(np.isnan(golden.boxes[:, 0]))


def _golden_rows(golden: Golden, rows: NDArray[np.intp]) -> Golden:
    """The cases `rows` of `golden`."""
    return Golden(
        keypoints=golden.keypoints[rows],
        completed=golden.completed[rows],
        imputed=golden.imputed[rows],
        radius=golden.radius[rows],
        radius_levels=golden.radius_levels,
        statuses=[golden.statuses[i] for i in rows],
        model=golden.model,
        tolerance_px=golden.tolerance_px,
        boxes=golden.boxes[rows],
    )


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_a_stream_of_a_generator_stopped_early_and_its_failure(
    server: Server, transport: str
) -> None:
    def camera() -> Any:
        for _ in range(3):
            yield _two_people()
        raise RuntimeError("camera unplugged")

    with Client(server.url(transport)) as c:
        answers = c.complete_stream(camera())
        got = [next(answers), next(answers)]
        assert all(isinstance(a, Completion) for a in got)
        with pytest.raises(RuntimeError, match="camera unplugged"):
            list(answers)
        first = next(iter(c.complete_stream(camera())))  # stopped after one answer
        assert isinstance(first, Completion)
        assert len(c.complete(_two_people())) == 2  # the client goes on

    async def go() -> None:
        async def frames() -> Any:
            for _ in range(2):
                yield _two_people()
                await asyncio.sleep(0)
            raise RuntimeError("camera unplugged")

        async with AsyncClient(server.url(transport)) as c:
            answers = c.complete_stream(frames())
            assert isinstance(await anext(answers), Completion)
            with pytest.raises(RuntimeError, match="camera unplugged"):
                async for _ in answers:
                    pass

    asyncio.run(go())


def test_async_calls_run_concurrently(server: Server, golden: Golden) -> None:
    async def go(url: str) -> list[Completion]:
        async with AsyncClient(url) as c:
            return list(
                await asyncio.gather(*(c.complete(golden.keypoints[i::8]) for i in range(8)))
            )

    for url in (server.http, server.grpc):
        done = asyncio.run(go(url))
        for i, d in enumerate(done):
            np.testing.assert_array_equal(d.imputed, golden.imputed[i::8])


def test_example_runs(server: Server) -> None:
    for url in (server.http, server.grpc):
        out = subprocess.run(
            [sys.executable, str(EXAMPLE), "--url", url], capture_output=True, text=True,
            timeout=60, check=False,
        )  # fmt: skip
        assert out.returncode == 0, out.stderr
        assert "l_wrist" in out.stdout and "imputed" in out.stdout, out.stdout
