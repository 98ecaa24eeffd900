"""The real server for the off-the-shelf Open Inference Protocol clients: `target/release/
sdr-gain serve` on loopback port 0 with the shipped model, its addresses read from its own
"serving" log line (as clients/python/tests/conftest.py does); and the service's own answer,
`POST /v1/complete`, that every client's answer is checked against. Imports neither
tritonclient nor kserve: the two register protobuf types of the same names (package
`inference`), so each test module runs in a process of its own (scripts/test-oip)."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import threading
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[3]

# A standing person in OpenPose-18 order (pixels; the server's self-check probe,
# src/core.rs PROBE_POSE), FP32 as the tensors carry it.
PERSON18 = np.array(
    [
        [169.0, 345.0, 0.9], [149.5, 393.5, 0.9], [128.0, 398.0, 0.9], [121.0, 457.0, 0.8],
        [115.0, 505.0, 0.7], [171.0, 389.0, 0.9], [185.0, 431.0, 0.8], [190.0, 470.0, 0.7],
        [133.0, 509.0, 0.9], [130.0, 565.0, 0.8], [128.0, 615.0, 0.8], [160.0, 506.0, 0.9],
        [164.0, 560.0, 0.8], [166.0, 610.0, 0.7], [162.0, 341.0, 0.9], [174.0, 339.0, 0.9],
        [150.0, 348.0, 0.8], [184.0, 346.0, 0.8],
    ],
    dtype=np.float32,
)  # fmt: skip


def poses() -> np.ndarray:
    """Two poses, (2, 18, 3) FP32: one missing the right elbow, one the right wrist and the
    left ankle (sent as OpenPose sends them: 0, 0, 0)."""
    out = np.stack([PERSON18, PERSON18])
    out[0, 3] = 0
    out[1, [4, 13]] = 0
    return out


@dataclass
class Server:
    """A running `sdr-gain serve`."""

    process: subprocess.Popen[str]
    http: str  # host:port
    grpc: str  # host:port
    logs: list[str]
    model: str
    version: str

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def _addr(value: Any) -> str | None:
    """``Some(127.0.0.1:1234)`` (how the "serving" line prints an address) → host:port."""
    if isinstance(value, str) and value.startswith("Some(") and value.endswith(")"):
        return value[5:-1]
    return None


def _get(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=30) as r:
        return json.loads(r.read())


@pytest.fixture(scope="session")
def server() -> Iterator[Server]:
    binary = Path(os.environ.get("SDR_GAIN_BIN", ROOT / "target" / "release" / "sdr-gain"))
    if not binary.is_file():
        pytest.fail(f"{binary} is missing: run scripts/test-oip (it builds it)", pytrace=False)
    environ = {k: v for k, v in os.environ.items() if not k.startswith("SDR_GAIN_")}
    process = subprocess.Popen(
        [str(binary), "serve", "--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0",
         "--log-format", "json", "--max-poses-per-request", "64"],
        cwd=ROOT, env=environ, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    logs: list[str] = []
    found: queue.Queue[tuple[str, str]] = queue.Queue()

    def read() -> None:  # for the whole life of the process: a full pipe would block it
        assert process.stderr is not None
        for line in process.stderr:
            logs.append(line.rstrip("\n"))
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                continue
            http, grpc = _addr(entry.get("http")), _addr(entry.get("grpc"))
            if entry.get("message") == "serving" and http and grpc:
                found.put((http, grpc))

    threading.Thread(target=read, daemon=True).start()
    try:
        http, grpc = found.get(timeout=60)
    except queue.Empty:
        process.kill()
        process.wait()
        pytest.fail("sdr-gain did not start serving in 60 s:\n" + "\n".join(logs), pytrace=False)
    model = _get(f"http://{http}/v1/models")["models"][0]
    s = Server(process, http, grpc, logs, model["name"], model["version"])
    yield s
    s.stop()
    assert s.process.returncode == 0, "\n".join(s.logs[-20:])


@dataclass(frozen=True)
class Expected:
    """`/v1/complete`'s answer as the protocol's outputs carry it."""

    keypoints: np.ndarray  # (N, K, 3) FP32
    imputed: np.ndarray  # (N, K) bool
    part_status: list[list[str]]  # (N, P)
    radius: dict[str, np.ndarray]  # RADIUS_50, RADIUS_90: (N, K) FP32, 0 where not imputed


def expected(
    server: Server, keypoints: np.ndarray, layout: str = "openpose18", min_confidence: float = 0
) -> Expected:
    """What `/v1/complete` answers for the same poses and settings."""
    body = {
        "layout": layout,
        "min_confidence": min_confidence,
        "poses": [{"keypoints": p.astype(np.float64).tolist()} for p in keypoints],
    }
    req = urllib.request.Request(
        f"http://{server.http}/v1/complete",
        data=json.dumps(body).encode(),
        headers={"content-type": "application/json"},
    )
    with urllib.request.urlopen(req, timeout=30) as r:
        answer = json.loads(r.read())
    ps = answer["poses"]
    levels = answer["radius_levels"]
    radius = {
        f"RADIUS_{round(level * 100)}": np.array(
            [[r[i] if r is not None else 0.0 for r in p["radius"]] for p in ps], dtype=np.float32
        )
        for i, level in enumerate(levels)
    }
    return Expected(
        keypoints=np.array([p["keypoints"] for p in ps], dtype=np.float32),
        imputed=np.array([p["imputed"] for p in ps], dtype=bool),
        part_status=[[part["status"] for part in p["parts"].values()] for p in ps],
        radius=radius,
    )


def check(want: Expected, outputs: dict[str, np.ndarray], sent: np.ndarray) -> None:
    """The protocol's outputs (numpy, by name) are `/v1/complete`'s answer, observed
    keypoints exactly as sent."""
    np.testing.assert_array_equal(outputs["KEYPOINTS"], want.keypoints)
    np.testing.assert_array_equal(outputs["IMPUTED"], want.imputed)
    assert want.imputed.any()
    observed = ~want.imputed
    np.testing.assert_array_equal(outputs["KEYPOINTS"][observed], sent[observed])
    status = [
        [s.decode() if isinstance(s, bytes) else s for s in row] for row in outputs["PART_STATUS"]
    ]
    assert status == want.part_status
    for name, r in want.radius.items():
        np.testing.assert_array_equal(outputs[name], r)
