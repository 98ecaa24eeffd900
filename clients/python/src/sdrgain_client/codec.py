"""Frames to the wire and answers back: HTTP JSON (POST /v1/complete) and protobuf
(sdrgain.v1.PoseCompletion/Complete). Both decode into the same `Completion`."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._pb.sdrgain.v1 import sdrgain_pb2 as pb
from .errors import ServerError
from .inputs import Frame
from .layouts import LAYOUTS, Layout
from .result import PART_STATUSES, Completion, PartStatus

_PB_LAYOUT: dict[Layout, pb.Layout] = {
    "openpose18": pb.LAYOUT_OPENPOSE18,
    "coco17": pb.LAYOUT_COCO17,
    "body25": pb.LAYOUT_BODY25,
}
_PB_STATUS: dict[int, PartStatus] = {
    pb.PART_STATUS_IMPUTED: "imputed",
    pb.PART_STATUS_COMPLETE: "complete",
    pb.PART_STATUS_TOO_FEW_OBSERVED: "too_few_observed",
    pb.PART_STATUS_DEGENERATE_EXTENT: "degenerate_extent",
}


def _boxes(frame: Frame) -> list[list[float] | None]:
    """Each pose's box [x_min, y_min, x_max, y_max], or None (no boxes, or a row of NaN)."""
    n = frame.keypoints.shape[0]
    if frame.boxes is None:
        return [None] * n
    return [None if np.isnan(b).any() else [float(v) for v in b] for b in frame.boxes]


def http_body(frame: Frame) -> dict[str, Any]:
    """The JSON body of POST /v1/complete (a keypoint marked missing is null; a pose with a
    box carries it as `bbox`)."""
    rows = frame.keypoints.tolist()
    poses: list[dict[str, Any]] = []
    for pose, miss, box in zip(rows, frame.missing.tolist(), _boxes(frame), strict=True):
        body: dict[str, Any] = {
            "keypoints": [None if m else kp for kp, m in zip(pose, miss, strict=True)]
        }
        if box is not None:
            body["bbox"] = box
        poses.append(body)
    return {"layout": frame.layout, "min_confidence": frame.min_confidence, "poses": poses}


def pb_request(frame: Frame) -> pb.CompleteRequest:
    """The protobuf request (a keypoint marked missing is sent as 0, 0, 0; a pose with a box
    carries it as `bbox`)."""
    poses = []
    for pose, box in zip(frame.keypoints.tolist(), _boxes(frame), strict=True):
        keypoints = [pb.Keypoint(x=x, y=y, c=c) for x, y, c in pose]
        if box is None:
            poses.append(pb.Pose(keypoints=keypoints))
        else:
            x_min, y_min, x_max, y_max = box
            bbox = pb.BoundingBox(x_min=x_min, y_min=y_min, x_max=x_max, y_max=y_max)
            poses.append(pb.Pose(keypoints=keypoints, bbox=bbox))
    return pb.CompleteRequest(
        layout=_PB_LAYOUT[frame.layout], min_confidence=frame.min_confidence, poses=poses
    )


def from_http(frame: Frame, body: Any, request_id: str | None) -> Completion:
    """The Completion of a POST /v1/complete answer."""
    try:
        poses = body["poses"]
        levels = [float(v) for v in body.get("radius_levels", [])]
        keypoints = np.array(
            [[_xyc(kp) for kp in pose["keypoints"]] for pose in poses], dtype=np.float64
        ).reshape(len(poses), -1, 3)
        imputed = np.array([pose["imputed"] for pose in poses], dtype=bool)
        radius = np.array(
            [[_radii(r, len(levels)) for r in pose.get("radius", [])] for pose in poses],
            dtype=np.float64,
        )
        parts = tuple(
            {name: _status(p["status"]) for name, p in pose["parts"].items()} for pose in poses
        )
        return _finish(frame, body["model"], body["layout"], keypoints, imputed, radius,
                       levels, parts, request_id)  # fmt: skip
    except (KeyError, TypeError, ValueError) as e:
        raise ServerError(
            f"unexpected answer from the server: {e!r}", request_id=request_id
        ) from None


def from_pb(frame: Frame, resp: pb.CompleteResponse, request_id: str | None) -> Completion:
    """The Completion of a protobuf answer."""
    try:
        levels = list(resp.radius_levels)
        n = len(resp.poses)
        keypoints = np.array(
            [[(kp.x, kp.y, kp.c) for kp in pose.keypoints] for pose in resp.poses],
            dtype=np.float64,
        ).reshape(n, -1, 3)
        imputed = np.array([list(pose.imputed) for pose in resp.poses], dtype=bool)
        radius = np.array(
            [[_radii(list(r.pixels) or None, len(levels)) for r in p.radius] for p in resp.poses],
            dtype=np.float64,
        )
        parts = tuple(
            {part.name: _PB_STATUS.get(part.status) or _status(part.status) for part in pose.parts}
            for pose in resp.poses
        )
    except (TypeError, ValueError) as e:
        raise ServerError(
            f"unexpected answer from the server: {e!r}", request_id=request_id
        ) from None
    layout = next((k for k, v in _PB_LAYOUT.items() if v == resp.layout), str(resp.layout))
    return _finish(frame, resp.model, layout, keypoints, imputed, radius, levels, parts,
                   request_id)  # fmt: skip


def _finish(
    frame: Frame,
    model: str,
    layout: str,
    keypoints: NDArray[np.float64],
    imputed: NDArray[np.bool_],
    radius: NDArray[np.float64],
    levels: Sequence[float],
    parts: tuple[dict[str, PartStatus], ...],
    request_id: str | None,
) -> Completion:
    """Checks the answer's shapes against the frame and marks what stayed missing."""
    n, k = frame.keypoints.shape[:2]
    if layout not in LAYOUTS or layout != frame.layout:
        raise ServerError(
            f"unexpected answer: layout {layout!r}, sent {frame.layout!r}", request_id=request_id
        )
    if keypoints.shape != (n, k, 3) or imputed.shape != (n, k) or len(parts) != n:
        raise ServerError(
            f"unexpected answer: keypoints {keypoints.shape}, imputed {imputed.shape}, "
            f"{len(parts)} part results for {n} poses of {k} keypoints",
            request_id=request_id,
        )
    if not levels:
        radius = np.zeros((n, k, 0))
    elif radius.shape != (n, k, len(levels)):
        raise ServerError(
            f"unexpected answer: radius {radius.shape} for {(n, k, len(levels))}",
            request_id=request_id,
        )
    missing = frame.sent_missing & ~imputed
    keypoints = keypoints.copy()
    keypoints[frame.missing & ~imputed] = np.nan
    return Completion(
        model=model,
        layout=frame.layout,
        keypoints=keypoints,
        imputed=imputed,
        missing=missing,
        radius=radius,
        radius_levels=np.array(levels, dtype=np.float64),
        parts=parts,
        request_id=request_id,
    )


def _xyc(kp: Any) -> tuple[float, float, float]:
    if kp is None:
        return (np.nan, np.nan, np.nan)
    x, y, c = kp
    return (float(x), float(y), float(c))


def _radii(r: Any, levels: int) -> list[float]:
    if r is None:
        return [np.nan] * levels
    if not isinstance(r, (list, tuple)) or len(r) != levels:
        raise ValueError(f"radius {r!r} for {levels} levels")
    return [float(v) for v in r]


def _status(value: object) -> PartStatus:
    for status in PART_STATUSES:
        if value == status:
            return status
    raise ValueError(f"unknown part status {value!r}")


def error_body(body: Any) -> tuple[str, str] | None:
    """(code, message) of the server's ``{"error": {...}}``, or None if it is not one."""
    err = body.get("error") if isinstance(body, Mapping) else None
    if isinstance(err, Mapping) and isinstance(err.get("code"), str):
        return err["code"], str(err.get("message", ""))
    return None
