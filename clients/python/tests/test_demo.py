"""The service's demo page (``GET /demo``) in headless Chromium against the real server
(conftest.py: `server`), driven over the DevTools protocol (a minimal client over
websocket-client: no browser is downloaded, the system's ``chromium`` is used). The page
loads with no Content-Security-Policy violation, its layouts and bones are the client's, the
sample pose is completed and drawn (imputed joints in the imputed colour, observed in the
observed one, part statuses listed), a click on a joint hides it and completes again, an
OpenPose document goes to ``/v1/openpose``, a dropped file is read, and malformed JSON or a
wrong keypoint count shows the server's message naming the field. The screenshot is kept in
``target/test-artifacts/demo.png``. Run by scripts/test-demo (``-m browser``)."""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import socket
import subprocess
import tempfile
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import websocket
from conftest import ROOT, TOKEN, Server

from sdrgain_client.layouts import BONES, KEYPOINT_NAMES
from sdrgain_client.render import IMPUTED, OBSERVED

pytestmark = pytest.mark.browser

ARTIFACTS = ROOT / "target" / "test-artifacts"
WIDTH, HEIGHT = 1280, 900


class Page:
    """One Chromium tab over the DevTools protocol: commands answered in order, events kept."""

    def __init__(self, ws_url: str) -> None:
        # no Origin header: Chromium refuses DevTools connections from other origins; our own
        # socket, so that a proxy of the environment is never asked for loopback
        host, port = ws_url.split("/")[2].rsplit(":", 1)
        sock = socket.create_connection((host, int(port)), timeout=30)
        self.ws = websocket.create_connection(ws_url, timeout=30, suppress_origin=True, socket=sock)
        self.next_id = 0
        self.events: list[dict[str, Any]] = []

    def send(self, method: str, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self.ws.recv())
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise AssertionError(f"{method}: {message['error']}")
                result: dict[str, Any] = message.get("result", {})
                return result
            self.events.append(message)

    def eval(self, expression: str) -> Any:
        """The value of a JavaScript expression (awaited if a promise)."""
        r = self.send("Runtime.evaluate", expression=expression, awaitPromise=True,
                      returnByValue=True)  # fmt: skip
        if "exceptionDetails" in r:
            raise AssertionError(f"{expression}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait(self, expression: str, within_s: float = 15.0) -> Any:
        deadline = time.monotonic() + within_s
        while not (value := self.eval(expression)):
            if time.monotonic() > deadline:
                state = self.eval("JSON.stringify(document.body.dataset)")
                raise AssertionError(f"not within {within_s} s: {expression}; page: {state}")
            time.sleep(0.05)
        return value

    def click(self, x: float, y: float) -> None:
        """A real mouse click at (x, y) of the viewport."""
        for kind in ("mousePressed", "mouseReleased"):
            self.send("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left",
                      clickCount=1)  # fmt: skip

    def click_element(self, selector: str) -> None:
        box = self.eval(
            f"(() => {{ const r = document.querySelector({json.dumps(selector)})"
            ".getBoundingClientRect(); return [r.left + r.width / 2, r.top + r.height / 2]; })()"
        )
        self.click(*box)

    def screenshot(self, path: Path) -> None:
        data = self.send("Page.captureScreenshot", format="png")["data"]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(data))


def _chromium() -> str:
    for name in ("chromium", "chromium-browser"):
        if found := shutil.which(name):
            return found
    pytest.fail("chromium is not installed (scripts/test-demo installs it)", pytrace=False)


@pytest.fixture(scope="module")
def page(server: Server) -> Iterator[Page]:
    profile = tempfile.mkdtemp(prefix="sdr-gain-demo-")
    # --no-sandbox: CI runs as root, where Chromium's sandbox cannot start
    browser = subprocess.Popen(
        [_chromium(), "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
         "--disable-extensions", "--disable-background-networking", "--no-proxy-server",
         "--remote-debugging-port=0",
         f"--user-data-dir={profile}", f"--window-size={WIDTH},{HEIGHT}", "about:blank"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "HOME": profile},
    )  # fmt: skip
    try:
        assert browser.stderr is not None
        port = None
        deadline = time.monotonic() + 60
        seen = []
        while port is None and time.monotonic() < deadline:
            line = browser.stderr.readline()
            if not line and browser.poll() is not None:
                break
            seen.append(line)
            if m := re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line):
                port = int(m.group(1))
        assert port, "Chromium did not start:\n" + "".join(seen)
        # the rest of its output is read away, so that a full pipe never blocks it
        stderr = browser.stderr
        threading.Thread(target=lambda: [None for _ in stderr], daemon=True).start()
        direct = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with direct.open(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            targets = json.load(r)
        target = next(t for t in targets if t["type"] == "page")
        tab = Page(target["webSocketDebuggerUrl"])
        tab.send("Page.enable")
        tab.send("Runtime.enable")
        tab.send("Emulation.setDeviceMetricsOverride", width=WIDTH, height=HEIGHT,
                 deviceScaleFactor=1, mobile=False)  # fmt: skip
        yield tab
        tab.ws.close()
    finally:
        browser.terminate()
        try:
            browser.wait(timeout=10)
        except subprocess.TimeoutExpired:
            browser.kill()
            browser.wait()
        shutil.rmtree(profile, ignore_errors=True)


def _canvas_rgb(page: Page, joint: dict[str, Any]) -> tuple[int, int, int]:
    """The canvas's colour at a drawn joint's centre."""
    rgb = page.eval(
        f"Array.from(document.getElementById('canvas').getContext('2d')"
        f".getImageData({round(joint['x'])}, {round(joint['y'])}, 1, 1).data.slice(0, 3))"
    )
    return (rgb[0], rgb[1], rgb[2])


def _viewport(page: Page, joint: dict[str, Any]) -> tuple[float, float]:
    """Where a joint of the canvas is in the viewport (the canvas may be scaled by CSS)."""
    rect = page.eval(
        "(() => { const c = document.getElementById('canvas'); const r = c.getBoundingClientRect();"
        " return [r.left, r.top, r.width / c.width, r.height / c.height]; })()"
    )
    return rect[0] + joint["x"] * rect[2], rect[1] + joint["y"] * rect[3]


def _state(page: Page) -> dict[str, str]:
    state: dict[str, str] = json.loads(page.eval("JSON.stringify(document.body.dataset)"))
    return state


def _complete_text(page: Page, text: str) -> dict[str, str]:
    """Puts `text` in the text area, presses Complete, and waits for the answer."""
    page.eval(f"document.getElementById('input').value = {json.dumps(text)}")
    page.eval("document.body.dataset.state = 'sent'")
    page.click_element("#complete")
    page.wait("['done', 'error'].includes(document.body.dataset.state)")
    return _state(page)


def test_the_page_completes_draws_and_reports(page: Page, server: Server) -> None:
    page.send("Page.navigate", url=f"{server.http}/demo")
    page.wait("document.readyState === 'complete' && !!window.sdrDemo")
    page.wait("document.getElementById('model').textContent.includes('sdr-gain')")
    # the page's skeletons are the client's (one scheme for the page and the renderer)
    assert page.eval("window.sdrDemo.layouts") == {k: list(v) for k, v in KEYPOINT_NAMES.items()}
    assert page.eval("window.sdrDemo.bones") == {k: [list(b) for b in v] for k, v in BONES.items()}
    colors = page.eval("window.sdrDemo.colors")
    assert colors["observed"] == "#{:02x}{:02x}{:02x}".format(*OBSERVED)
    assert colors["imputed"] == "#{:02x}{:02x}{:02x}".format(*IMPUTED)

    # the sample pose: two keypoints missing, both completed and drawn
    page.click_element("#sample")
    page.wait("document.body.dataset.state === 'done'")
    state = _state(page)
    assert (state["imputed"], state["observed"]) == ("2", "15"), state
    joints = page.eval("window.sdrDemo.joints")
    for joint in joints:
        want = IMPUTED if joint["kind"] == "imputed" else OBSERVED
        assert _canvas_rgb(page, joint) == want, joint
    assert "pose: imputed" in page.eval("document.getElementById('statuses').textContent")
    assert page.eval("window.sdrDemo.request.url") == "/v1/complete"

    # a click on an observed joint hides it: sent as missing, completed, drawn as imputed
    wrist = next(j for j in joints if j["kind"] == "observed" and j["joint"] == 9)  # l_wrist
    page.eval("document.body.dataset.state = 'sent'")
    page.click(*_viewport(page, wrist))
    page.wait("document.body.dataset.state === 'done' && document.body.dataset.hidden === '1'")
    state = _state(page)
    assert (state["imputed"], state["observed"]) == ("3", "14"), state
    sent = json.loads(page.eval("window.sdrDemo.request.body"))
    assert sent["poses"][0]["keypoints"][9] is None
    assert any(j["kind"] == "hidden" for j in page.eval("window.sdrDemo.joints"))
    page.screenshot(ARTIFACTS / "demo.png")
    assert (ARTIFACTS / "demo.png").stat().st_size > 10_000

    # an OpenPose document (COCO-18, the right ankle 0, 0, 0) goes to /v1/openpose
    flat: list[float] = []
    for j, kp in enumerate(OPENPOSE18_PERSON):
        flat.extend([0.0, 0.0, 0.0] if j == 10 else kp)
    state = _complete_text(
        page, json.dumps({"version": 1.3, "people": [{"pose_keypoints_2d": flat}]})
    )
    assert state["state"] == "done", state
    assert page.eval("window.sdrDemo.request.url").startswith("/v1/openpose?layout=openpose18")
    assert state["imputed"] == "1", state
    assert page.eval("window.sdrDemo.response.people[0].pose_keypoints_2d_imputed[10]") is True

    # a JSON file dropped on the page is read and completed
    page.eval("document.body.dataset.state = 'sent'")
    page.eval(
        "(() => { const dt = new DataTransfer(); dt.items.add(new File(["
        + json.dumps(json.dumps(SAMPLE_BODY25_REQUEST))
        + "], 'pose.json', {type: 'application/json'}));"
        " document.getElementById('input').dispatchEvent(new DragEvent('drop',"
        " {dataTransfer: dt, bubbles: true, cancelable: true})); })()"
    )
    page.wait("document.body.dataset.state === 'done'")
    assert page.eval("JSON.parse(document.getElementById('input').value).layout") == "body25"

    # errors: the server's message, naming what is wrong
    state = _complete_text(page, '{"poses": [')
    assert state["state"] == "error", state
    assert "invalid_json" in state["error"], state
    state = _complete_text(
        page, json.dumps({"layout": "coco17", "poses": [{"keypoints": [[1, 2, 0.5]]}]})
    )
    assert state["state"] == "error", state
    assert "HTTP 422 invalid_argument: poses[0].keypoints" in state["error"], state
    assert page.eval("!document.getElementById('error').hidden")

    assert state["cspViolations"] == "0", page.eval("window.sdrDemo.cspViolations")
    thrown = [e for e in page.events if e.get("method") == "Runtime.exceptionThrown"]
    assert not thrown, thrown


def test_with_authentication_on_the_page_is_open_and_its_calls_carry_the_token(
    page: Page, authed: Server
) -> None:
    page.send("Page.navigate", url=f"{authed.http}/demo")
    page.wait("document.readyState === 'complete' && !!window.sdrDemo")
    page.wait("document.getElementById('model').textContent.includes('401 unauthenticated')")
    state = _complete_text(page, json.dumps(SAMPLE_BODY25_REQUEST))
    assert state["state"] == "error" and "HTTP 401 unauthenticated" in state["error"], state
    page.eval(
        f"(() => {{ const t = document.getElementById('token'); t.value = {json.dumps(TOKEN)};"
        " t.dispatchEvent(new Event('change')); })()"
    )
    page.wait("document.getElementById('model').textContent.includes('sdr-gain')")
    state = _complete_text(page, json.dumps(SAMPLE_BODY25_REQUEST))
    assert state["state"] == "done" and state["imputed"] == "1", state
    assert TOKEN not in page.eval("document.body.innerText")


# An openpose18 person (x, y, c), from the Rust tests' PERSON18.
OPENPOSE18_PERSON = [
    [169.0, 345.0, 0.9], [149.5, 393.5, 0.9], [128.0, 398.0, 0.9], [121.0, 457.0, 0.8],
    [118.0, 505.0, 0.7], [171.0, 389.0, 0.9], [185.0, 431.0, 0.8], [190.0, 470.0, 0.7],
    [133.0, 509.0, 0.9], [130.0, 565.0, 0.8], [128.0, 615.0, 0.7], [160.0, 506.0, 0.9],
    [164.0, 560.0, 0.8], [166.0, 610.0, 0.7], [162.0, 341.0, 0.9], [174.0, 339.0, 0.9],
    [150.0, 348.0, 0.8], [180.0, 349.0, 0.8],
]  # fmt: skip

# A body25 request: the person above with mid_hip between the hips and the feet below the
# ankles; its left knee missing.
SAMPLE_BODY25_REQUEST = {
    "layout": "body25",
    "poses": [{"keypoints": [
        *OPENPOSE18_PERSON[:8], [146.5, 507.5, 0.9], *OPENPOSE18_PERSON[8:12], None,
        *OPENPOSE18_PERSON[13:],
        [170.0, 625.0, 0.6], [176.0, 622.0, 0.6], [162.0, 618.0, 0.6],
        [120.0, 628.0, 0.6], [114.0, 625.0, 0.6], [130.0, 620.0, 0.6],
    ]}],
}  # fmt: skip
