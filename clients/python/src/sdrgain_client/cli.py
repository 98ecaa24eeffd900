"""The ``sdr-gain-client`` command.

    sdr-gain-client render request.json -o out.png [--image frame.png] [--url URL]

``render`` completes a request (the JSON of ``POST /v1/complete``) or an OpenPose per-frame
document on the server and writes a PNG of the completed skeletons (`sdrgain_client.render`);
given an answer of ``POST /v1/complete`` instead (poses with ``imputed``), it draws that
without calling anyone. Exit status 0 when written, 1 when the input or the server refused
(the message names the field), 2 for a bad command line. A server with authentication on
takes its token from ``SDR_GAIN_TOKEN`` (never an argument: it would show in the process
list).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .client import Client
from .codec import from_http
from .errors import InputError, SdrGainError
from .inputs import Frame, check_layout_arg
from .result import Completion


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"each side 16 to 8192 pixels, got {text!r}")
    return w, h


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sdr-gain-client", description="Client of the sdr-gain pose completion service."
    )
    commands = parser.add_subparsers(dest="command", required=True)
    render = commands.add_parser(
        "render",
        help="draw a completion as a PNG",
        description=(
            "Completes INPUT on the server and draws it: observed keypoints solid, imputed "
            "ones in a second colour with their 90 %% circle, dashed bones to them, a legend "
            "with the part statuses. INPUT is a POST /v1/complete request, an OpenPose "
            "per-frame document, or an answer of POST /v1/complete (drawn as it is, offline); "
            "'-' reads standard input. The token of a server with authentication on: "
            "SDR_GAIN_TOKEN."
        ),
    )
    render.add_argument("input", help="the JSON file ('-': standard input)")
    render.add_argument("-o", "--output", required=True, type=Path, help="the PNG to write")
    render.add_argument(
        "--image", type=Path,
        help="draw over this image (the keypoints are its pixels); default: a blank canvas",
    )  # fmt: skip
    render.add_argument(
        "--size", type=_size, default=(640, 640), metavar="WxH",
        help="the blank canvas's size, the poses fitted in (default 640x640; not with --image)",
    )  # fmt: skip
    render.add_argument(
        "--url", default=os.environ.get("SDR_GAIN_URL", "http://localhost:8080"),
        help="the server: http(s):// or grpc(s):// (default: SDR_GAIN_URL, else "
        "http://localhost:8080)",
    )  # fmt: skip
    render.add_argument(
        "--layout", help="layout of an OpenPose document (default: by its keypoint count)"
    )
    render.add_argument(
        "--min-confidence", type=float,
        help="a keypoint at or under it is missing (default: the request's min_confidence, "
        "else 0)",
    )  # fmt: skip
    render.add_argument(
        "--timeout", type=float, default=10.0, help="seconds for the call (default 10)"
    )
    return parser


def _read(path: str) -> Any:
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not UTF-8 text: {e}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not JSON: {e}") from None


def _is_answer(doc: Any) -> bool:
    poses = doc.get("poses") if isinstance(doc, dict) else None
    return (
        isinstance(poses, list)
        and bool(poses)
        and all(isinstance(p, dict) and "imputed" in p for p in poses)
    )


def _keypoints(poses: Any) -> NDArray[np.float64]:
    """The ``poses[].keypoints`` of a request or an answer as (N, K, 3), NaN for null."""
    if not isinstance(poses, list):
        raise InputError("poses: must be a list of poses")
    rows = []
    for i, pose in enumerate(poses):
        kps = pose.get("keypoints") if isinstance(pose, dict) else None
        if not isinstance(kps, list):
            raise InputError(f"poses[{i}].keypoints: must be a list of [x, y, c] or null")
        rows.append([[np.nan, np.nan, 0.0] if kp is None else kp for kp in kps])
    try:
        return np.array(rows, dtype=np.float64)
    except ValueError:
        raise InputError("poses: every pose needs the same number of [x, y, c]") from None


def completion(doc: Any, args: argparse.Namespace) -> Completion:
    """What INPUT says: its answer drawn as it is, or its completion by the server."""
    if _is_answer(doc):
        keypoints = _keypoints(doc["poses"])
        layout = check_layout_arg(str(doc.get("layout", "openpose18")))
        frame = Frame(keypoints, np.isnan(keypoints[..., 0]), layout, args.min_confidence or 0.0)
        return from_http(frame, doc, None)
    with Client(args.url, timeout=args.timeout) as client:
        if isinstance(doc, dict) and "people" in doc:
            return client.complete(doc, layout=args.layout, min_confidence=args.min_confidence)
        if not isinstance(doc, dict) or "poses" not in doc:
            raise InputError(
                "input: expected a POST /v1/complete request (poses), an answer of it, or an "
                "OpenPose document (people)"
            )
        min_confidence = args.min_confidence
        if min_confidence is None:
            given = doc.get("min_confidence", 0.0)
            if isinstance(given, bool) or not isinstance(given, int | float):
                raise InputError(f"min_confidence: must be a number in [0, 1], got {given!r}")
            min_confidence = float(given)
        return client.complete(
            _keypoints(doc["poses"]), layout=doc.get("layout"), min_confidence=min_confidence
        )


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command; returns its exit status."""
    args = _parser().parse_args(argv)
    try:
        from .render import render  # Pillow is needed only here

        done = completion(_read(args.input), args)
        picture = render(done, image=args.image, size=args.size)
        picture.save(args.output, format="PNG")
    except (SdrGainError, OSError) as e:
        print(f"sdr-gain-client: {e}", file=sys.stderr)
        return 1
    except ImportError as e:
        print(f"sdr-gain-client: {e}: pip install 'sdr-gain-client[render]'", file=sys.stderr)
        return 1
    imputed = int(done.imputed.sum())
    print(f"{args.output}: {len(done)} poses, {imputed} keypoints imputed ({done.model})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
