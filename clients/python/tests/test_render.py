"""`sdrgain_client.render` and ``sdr-gain-client render`` on real completions (conftest.py:
`server`): the PNG is valid and of the asked size; observed keypoints are drawn in the
observed colour where they are, imputed ones in the imputed colour with their 90 % circle;
over an image the image stays where nothing is drawn; an answer renders offline; a refused
request names the field and exits 1."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import Server
from PIL import Image

from sdrgain_client import Client, Completion
from sdrgain_client.layouts import BONES, COCO17
from sdrgain_client.render import IMPUTED, OBSERVED, joint_pixels, legend_lines, render

# The README's COCO-17 request: the right wrist (10) and the left ankle (15) are missing.
KEYPOINTS: list[list[float] | None] = [
    [320, 110, 0.9], [328, 102, 0.8], [312, 102, 0.85], [338, 106, 0.7], [302, 106, 0.6],
    [352, 150, 0.9], [288, 150, 0.9], [362, 200, 0.8], [278, 200, 0.8], [366, 245, 0.7],
    None, [342, 250, 0.9], [298, 250, 0.9], [340, 320, 0.8], [296, 320, 0.8], None,
    [294, 390, 0.7],
]  # fmt: skip
REQUEST = {"layout": "coco17", "min_confidence": 0.1, "poses": [{"keypoints": KEYPOINTS}]}
MISSING = (10, 15)
CLI = Path(sys.executable).with_name("sdr-gain-client")


def _complete(server: Server) -> Completion:
    kps = np.array([[np.nan, np.nan, 0.0] if kp is None else kp for kp in KEYPOINTS])
    with Client(server.http) as client:
        return client.complete(kps[None], layout="coco17", min_confidence=0.1)


def _near(picture: Image.Image, x: float, y: float, color: tuple[int, int, int], r: int) -> bool:
    """Whether a pixel within `r` of (x, y) has `color`."""
    rgb = np.asarray(picture.convert("RGB")).astype(int)
    xi, yi = round(x), round(y)
    box = rgb[max(0, yi - r) : yi + r + 1, max(0, xi - r) : xi + r + 1]
    return bool((np.abs(box - np.array(color)).sum(axis=-1) <= 6).any())


def _pixel(picture: Image.Image, x: float, y: float) -> tuple[int, ...]:
    value = picture.getpixel((round(x), round(y)))
    assert isinstance(value, tuple)
    return value


def test_a_real_completion_is_drawn_in_its_colours(server: Server, tmp_path: Path) -> None:
    done = _complete(server)
    assert done.imputed[0, list(MISSING)].all()
    picture = render(done, size=(500, 600))
    out = tmp_path / "done.png"
    picture.save(out)
    with Image.open(out) as png:
        assert png.format == "PNG" and png.size == (500, 600)
    at = joint_pixels(done, size=(500, 600))
    assert not np.isnan(at).any()
    assert (at >= 0).all() and (at[..., 0] < 500).all() and (at[..., 1] < 600).all()
    for j in range(len(COCO17)):
        want = IMPUTED if j in MISSING else OBSERVED
        assert _pixel(picture, *at[0, j]) == want, COCO17[j]
    # the 90 % circle of each imputed keypoint: its outline right of the keypoint
    scale = np.ptp(at[0, :, 1]) / np.ptp(done.xy[0, :, 1])
    for j in MISSING:
        r90 = done.radius_at(0.9)[0, j] * scale
        assert r90 > 8, "the circle reaches past the dot"
        assert _near(picture, at[0, j, 0] + r90, at[0, j, 1], IMPUTED, 2), COCO17[j]
    # a bone to an imputed keypoint is dashed: along it, imputed colour and gaps alternate
    a, b = next(bone for bone in BONES["coco17"] if 10 in bone)
    t = np.linspace(0.2, 0.8, 60)[:, None]
    line = at[0, a] + t * (at[0, b] - at[0, a])
    on = [_pixel(picture, x, y) == IMPUTED for x, y in line]
    assert any(on) and not all(on), on
    assert legend_lines(done) == ["person 0 - pose: imputed"]


def test_over_an_image_the_keypoints_are_its_pixels(server: Server, tmp_path: Path) -> None:
    done = _complete(server)
    background = Image.new("RGB", (700, 520), (40, 160, 60))
    picture = render(done, image=background)
    assert picture.size == (700, 520)
    assert _pixel(picture, *done.xy[0, 0]) == OBSERVED
    for j in MISSING:
        assert _pixel(picture, *done.xy[0, j]) == IMPUTED
    assert _pixel(picture, 690, 510) == (40, 160, 60)  # nothing drawn there


def _run(*args: str | Path, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(CLI), *map(str, args)], input=stdin, capture_output=True, text=True, timeout=60,
        check=False,
    )  # fmt: skip


def test_the_command_renders_a_request_over_an_image(server: Server, tmp_path: Path) -> None:
    request = tmp_path / "request.json"
    request.write_text(json.dumps(REQUEST))
    background = tmp_path / "frame.png"
    Image.new("RGB", (640, 480), (200, 200, 200)).save(background)
    out = tmp_path / "out.png"
    r = _run("render", request, "-o", out, "--image", background, "--url", server.http)
    assert r.returncode == 0, r.stderr
    assert "2 keypoints imputed" in r.stdout
    with Image.open(out) as png:
        assert png.format == "PNG" and png.size == (640, 480)
        done = _complete(server)
        for j in MISSING:
            assert _pixel(png, *done.xy[0, j]) == IMPUTED
        assert _pixel(png, *done.xy[0, 0]) == OBSERVED
        assert _pixel(png, 630, 470) == (200, 200, 200)

    # the same over gRPC, on a blank canvas of the asked size, from standard input
    grpc_out = tmp_path / "grpc.png"
    r = _run("render", "-", "-o", grpc_out, "--size", "320x400", "--url", server.grpc,
             stdin=json.dumps(REQUEST))  # fmt: skip
    assert r.returncode == 0, r.stderr
    with Image.open(grpc_out) as png:
        assert png.size == (320, 400)


def test_the_command_draws_an_answer_offline(server: Server, tmp_path: Path) -> None:
    sent = httpx.post(f"{server.http}/v1/complete", json=REQUEST, timeout=10, trust_env=False)
    answer = sent.json()
    path = tmp_path / "answer.json"
    path.write_text(json.dumps(answer))
    out = tmp_path / "answer.png"
    r = _run("render", path, "-o", out, "--url", "http://127.0.0.1:9")  # nothing listens
    assert r.returncode == 0, r.stderr
    assert "2 keypoints imputed" in r.stdout
    online = render(_complete(server))
    with Image.open(out) as png:
        assert np.array_equal(np.asarray(png.convert("RGB")), np.asarray(online))


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ({"layout": "coco17", "poses": [{"keypoints": [[1, 2, 0.5]] * 16}]}, "poses[0].keypoints"),
        ({"poses": "no"}, "poses: must be a list"),
        ({"frames": []}, "expected a POST /v1/complete request"),
        (
            {"poses": [{"keypoints": []}], "min_confidence": "abc"},
            "min_confidence: must be a number",
        ),
    ],
)
def test_the_command_names_what_is_wrong(
    server: Server, tmp_path: Path, body: object, needle: str
) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(body))
    r = _run("render", path, "-o", tmp_path / "x.png", "--url", server.http)
    assert r.returncode == 1
    assert needle in r.stderr, r.stderr
    assert not (tmp_path / "x.png").exists()
    r = _run("render", path, "--url", server.http)  # no -o
    assert r.returncode == 2 and "--output" in r.stderr


def test_a_file_that_is_not_text_is_named(server: Server, tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_bytes(b"\xff\xfe{")
    r = _run("render", path, "-o", tmp_path / "x.png", "--url", server.http)
    assert r.returncode == 1
    assert "not UTF-8 text" in r.stderr, r.stderr
