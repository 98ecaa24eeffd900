"""The real server for the client's tests: `target/release/sdr-gain serve` on loopback port 0
with the shipped model, its addresses read from its own "serving" log line (as the Rust
tests' `tests/common/process.rs` does). `SDR_GAIN_BIN` names another binary."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

ROOT = Path(__file__).resolve().parents[3]


@dataclass
class Server:
    """A running `sdr-gain serve`."""

    process: subprocess.Popen[str]
    http: str
    grpc: str
    logs: list[str]

    def url(self, transport: str) -> str:
        return self.http if transport == "http" else self.grpc

    def logged(self, text: str, within_s: float = 5.0) -> bool:
        """Whether a log line with `text` comes within `within_s` (the lines are read by a
        thread, a little after the server writes them)."""
        deadline = time.monotonic() + within_s
        while not any(text in line for line in list(self.logs)):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True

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


def start_server(*args: str, env: dict[str, str] | None = None) -> Server:
    """`sdr-gain serve` with `args`; `env`: its environment's only SDR_GAIN_* variables."""
    binary = Path(os.environ.get("SDR_GAIN_BIN", ROOT / "target" / "release" / "sdr-gain"))
    if not binary.is_file():
        pytest.fail(
            f"{binary} is missing: build it (cargo build --release --bin sdr-gain) "
            "or set SDR_GAIN_BIN",
            pytrace=False,
        )
    environ = {k: v for k, v in os.environ.items() if not k.startswith("SDR_GAIN_")}
    environ.update(env or {})
    process = subprocess.Popen(
        [str(binary), "serve", "--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0",
         "--log-format", "json", *args],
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
    return Server(process, f"http://{http}", f"grpc://{grpc}", logs)


@pytest.fixture(scope="session")
def server() -> Iterator[Server]:
    """The server with the shipped model and default limits."""
    s = start_server()
    yield s
    s.stop()
    assert s.process.returncode == 0, "\n".join(s.logs[-20:])


# The limited server: each batch is held open for 1 s (so a full queue stays full, and a
# short deadline passes), 16 poses admitted at most, bodies of at most 6000 bytes.
HELD_S = 1.0
LIMIT_POSES = 16
LIMIT_BYTES = 6000


@pytest.fixture(scope="session")
def limited() -> Iterator[Server]:
    s = start_server(
        "--max-wait-us", str(int(HELD_S * 1e6)), "--max-batch", "4096",
        "--queue-capacity", str(LIMIT_POSES), "--max-poses-per-request", str(LIMIT_POSES),
        "--max-body-bytes", str(LIMIT_BYTES),
    )  # fmt: skip
    yield s
    s.stop()


# The tokens of the authenticated servers (SDR_GAIN_AUTH_TOKENS; at least 16 characters).
TOKEN = "client-test-token-0123456789abcdef"
OTHER_TOKEN = "second-accepted-token-fedcba9876"


@pytest.fixture(scope="session")
def authed() -> Iterator[Server]:
    """The server with authentication on (two tokens; health open, the default)."""
    s = start_server(env={"SDR_GAIN_AUTH_TOKENS": f"{TOKEN},{OTHER_TOKEN}"})
    yield s
    s.stop()


@pytest.fixture(scope="session")
def authed_health() -> Iterator[Server]:
    """The server with authentication on for health too (``--auth-health``)."""
    s = start_server("--auth-health", env={"SDR_GAIN_AUTH_TOKENS": TOKEN})
    yield s
    s.stop()


@pytest.fixture(scope="session")
def paper() -> Iterator[Server]:
    """The server with the paper's architecture (models/sdr-gain-paper: parts head and body,
    no radii)."""
    s = start_server("--model-dir", "models/sdr-gain-paper")
    yield s
    s.stop()


@dataclass(frozen=True)
class Golden:
    """The trainer's golden cases (tests/fixtures/golden*.json): openpose18 poses with the
    completion the exported model must give."""

    keypoints: NDArray[np.float64]  # (N, 18, 3), NaN rows for null
    completed: NDArray[np.float64]  # (N, 18, 2), NaN where the answer is null
    imputed: NDArray[np.bool_]
    radius: NDArray[np.float64]  # (N, 18, L), NaN where null; L = 0 without radii
    radius_levels: NDArray[np.float64]
    statuses: list[dict[str, str]]  # per case: part → status
    model: str
    tolerance_px: float
    boxes: NDArray[np.float64]  # (N, 4) the person box sent with each case, NaN rows for none


def _rows(values: list[Any], width: int) -> list[list[float]]:
    return [[np.nan] * width if v is None else [float(x) for x in v] for v in values]


def load_golden(path: Path) -> Golden:
    doc = json.loads(path.read_text())
    cases = doc["cases"]
    assert {c["layout"] for c in cases} == {"openpose18"}
    assert {c["min_confidence"] for c in cases} == {0.0}
    levels = doc.get("radius_levels", [])
    k = len(cases[0]["keypoints"])
    return Golden(
        keypoints=np.array([_rows(c["keypoints"], 3) for c in cases]),
        completed=np.array([_rows(c["completed"], 2) for c in cases]),
        imputed=np.array([c["imputed"] for c in cases]),
        radius=np.array([_rows(c["radius"], len(levels)) if levels else [[]] * k for c in cases]),
        radius_levels=np.array(levels, dtype=np.float64),
        statuses=[{name: p["status"] for name, p in c["parts"].items()} for c in cases],
        model=doc["model"],
        tolerance_px=doc["tolerance"]["pixels"],
        boxes=np.array(_rows([c.get("bbox") for c in cases], 4)),
    )


@pytest.fixture(scope="session")
def golden() -> Golden:
    """The default model's cases (tests/fixtures/golden.json)."""
    return load_golden(ROOT / "tests" / "fixtures" / "golden.json")


@pytest.fixture(scope="session")
def golden_paper() -> Golden:
    """The paper model's cases (tests/fixtures/golden-paper.json)."""
    return load_golden(ROOT / "tests" / "fixtures" / "golden-paper.json")
