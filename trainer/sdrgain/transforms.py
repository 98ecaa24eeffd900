"""Separation, rotation, dimensionality reduction and normalization, with exact inverses.

This module is the normative implementation of docs/CONTRACT.md sections 2-4; the Rust server
implements the same steps and is checked against fixtures written by `fixtures.py`.
All arithmetic is float64; only the model boundary is float32.

Shapes: N poses, a part of n keypoints.  `xy` [N, n, 2] pixels, `obs` [N, n] bool.
The reduced vector of a part is [x_1..x_n, y_1..y_n] (length d = 2n).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import layouts

# Part status codes (CONTRACT.md section 4), shared with the server.
OK = 0  # some keypoints missing, enough observed: the generator completes it
COMPLETE = 1  # nothing missing: nothing to do
TOO_FEW_OBSERVED = 2  # fewer than min_observed keypoints observed: left incomplete
DEGENERATE = 3  # observed extent below min_extent_px: left incomplete
STATUS_NAMES = {OK: "imputed", COMPLETE: "complete", TOO_FEW_OBSERVED: "too_few_observed",
                DEGENERATE: "degenerate_extent"}


@dataclass
class PartParams:
    """Per-part constants from the manifest."""

    name: str
    indices: tuple[int, ...]  # OpenPose-18 indices, in vector order
    anchors: tuple[int, int]  # positions inside the part: rotation centre, other end
    span: float  # normalization: observed extent maps to 1/span of [0, 1]
    min_observed: int
    min_extent_px: float
    rotate: bool = True  # False: no rotation (theta 0, centre 0), whatever the anchors

    @property
    def n(self) -> int:
        return len(self.indices)

    @property
    def d(self) -> int:
        return 2 * len(self.indices)


def default_parts(span_head: float = 6.0, span_body: float = 6.0, min_obs_head: int = 2,
                  min_obs_body: int = 3, min_extent_px: float = 1.0) -> dict[str, PartParams]:
    return {
        "head": PartParams("head", layouts.HEAD, layouts.HEAD_ANCHORS, span_head, min_obs_head,
                           min_extent_px),
        "body": PartParams("body", layouts.BODY, layouts.BODY_ANCHORS, span_body, min_obs_body,
                           min_extent_px),
    }


@dataclass
class Frame:
    """The per-pose quantities that the inverse needs (one row per pose)."""

    theta: np.ndarray  # [N] rotation angle (rad); 0 when an anchor is missing
    centre: np.ndarray  # [N, 2] rotation centre (the right anchor); 0 when an anchor is missing
    origin: np.ndarray  # [N, 2] normalization origin per axis (rotated pixels)
    scale: np.ndarray  # [N, 2] normalization scale per axis (rotated pixels per unit)
    status: np.ndarray  # [N] int status code


def rotation(xy: np.ndarray, obs: np.ndarray, anchors: tuple[int, int]):
    """Angle and centre per pose. theta = arctan(dy/dx), the acute angle (CONTRACT 3.1)."""
    r, l = anchors
    ok = obs[:, r] & obs[:, l]
    d = xy[:, l, :] - xy[:, r, :]
    ok &= (d[:, 0] != 0) | (d[:, 1] != 0)
    theta = np.arctan2(d[:, 1], d[:, 0])
    # fold atan2's (-pi, pi] onto arctan's (-pi/2, pi/2]: back-facing people stay upright
    theta = np.where(theta > np.pi / 2, theta - np.pi, theta)
    theta = np.where(theta <= -np.pi / 2, theta + np.pi, theta)
    theta = np.where(ok, theta, 0.0)
    centre = np.where(ok[:, None], xy[:, r, :], 0.0)
    return theta, centre


def rotate(xy: np.ndarray, theta: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Rotate by -theta about centre; the result is relative to centre."""
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    px = xy[..., 0] - centre[:, None, 0]
    py = xy[..., 1] - centre[:, None, 1]
    return np.stack([c * px + s * py, -s * px + c * py], axis=-1)


def unrotate(rxy: np.ndarray, theta: np.ndarray, centre: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    x, y = rxy[..., 0], rxy[..., 1]
    return np.stack([centre[:, None, 0] + c * x - s * y, centre[:, None, 1] + s * x + c * y], axis=-1)


def reduce(rxy: np.ndarray) -> np.ndarray:
    """[N, n, 2] -> [N, 2n] as [x_1..x_n, y_1..y_n]."""
    return np.concatenate([rxy[..., 0], rxy[..., 1]], axis=-1)


def expand(v: np.ndarray) -> np.ndarray:
    n = v.shape[-1] // 2
    return np.stack([v[..., :n], v[..., n:]], axis=-1)


def observed_stats(rxy: np.ndarray, obs: np.ndarray, p: PartParams):
    """Served normalization ("observed"): statistics from observed keypoints only.

    Centre of the observed bounding box, one isotropic scale span * max(extent_x, extent_y),
    so a hidden keypoint up to (span - 1) / 2 extents outside the observed box still lies in [0, 1].
    """
    big = np.where(obs[..., None], rxy, np.inf)
    small = np.where(obs[..., None], rxy, -np.inf)
    lo, hi = big.min(axis=1), small.max(axis=1)
    count = obs.sum(axis=1)
    with np.errstate(invalid="ignore"):
        extent = np.max(hi - lo, axis=1)
    status = np.full(len(rxy), OK)
    status[count == p.n] = COMPLETE
    enough = count >= p.min_observed
    degenerate = enough & ~(extent >= p.min_extent_px)
    status[degenerate] = DEGENERATE
    status[~enough] = TOO_FEW_OBSERVED
    usable = (status == OK) | (status == COMPLETE)
    k = np.where(usable, p.span * np.where(usable, extent, 1.0), 1.0)
    with np.errstate(invalid="ignore"):
        mid = np.where(usable[:, None], 0.5 * (lo + hi), 0.0)
    origin = mid - 0.5 * k[:, None]
    scale = np.repeat(k[:, None], 2, axis=1)
    return origin, scale, status


def full_pose_stats(rxy: np.ndarray, eps: float = 1e-6, joint: bool = False):
    """The paper's protocol: per-axis min-max over the whole (complete) pose. Leaks hidden values.

    joint=True (the "without DR" ablation only): one min and one max over x and y together, the
    same origin and scale for both axes.
    """
    lo, hi = rxy.min(axis=1), rxy.max(axis=1)
    if joint:
        lo = np.repeat(lo.min(axis=1, keepdims=True), 2, axis=1)
        hi = np.repeat(hi.max(axis=1, keepdims=True), 2, axis=1)
    return lo, np.maximum(hi - lo, eps)


def forward(xy: np.ndarray, obs: np.ndarray, p: PartParams, mode: str = "observed"):
    """Pose part -> (normalized vector [N, d], mask [N, d], Frame, intermediates).

    mode "observed" is the served pipeline; "paper" rotates about the true anchors and
    normalizes with the complete pose (requires every keypoint, leaks; evaluation only);
    "paper-joint" is "paper" with one min-max over x and y together (the "without DR" ablation).
    Missing entries of the normalized vector are 0.
    """
    xy = np.asarray(xy, dtype=np.float64)
    obs = np.asarray(obs, dtype=bool)
    if not p.rotate:
        obs_for_angle = np.zeros_like(obs)  # "missing anchors": theta 0, centre 0
    else:
        obs_for_angle = obs if mode == "observed" else np.ones_like(obs)
    theta, centre = rotation(xy, obs_for_angle, p.anchors)
    rxy = rotate(xy, theta, centre)
    if mode == "observed":
        origin, scale, status = observed_stats(rxy, obs, p)
    elif mode in ("paper", "paper-joint"):
        origin, scale = full_pose_stats(rxy, joint=mode == "paper-joint")
        status = np.where(obs.all(axis=1), COMPLETE, OK)
    else:
        raise ValueError(f"unknown normalization mode {mode!r}")
    norm = (rxy - origin[:, None, :]) / scale[:, None, :]
    mask = np.concatenate([obs, obs], axis=1).astype(np.float64)
    rotated = reduce(np.where(obs[..., None], rxy, 0.0))
    normalized = reduce(norm) * mask
    frame = Frame(theta, centre, origin, scale, status)
    return normalized, mask, frame, rotated


def normalize_with(xy: np.ndarray, frame: Frame) -> np.ndarray:
    """Every keypoint of the part (hidden ones too) in the frame's normalized space: the truth
    that training and evaluation compare against."""
    rxy = rotate(np.asarray(xy, dtype=np.float64), frame.theta, frame.centre)
    return reduce((rxy - frame.origin[:, None, :]) / frame.scale[:, None, :])


BOX_WIDTH = 5  # the box row that ends a model's `features` when it reads the box (CONTRACT.md section 5)


def box_rows(box: np.ndarray | None, frame: Frame) -> np.ndarray:
    """The box rows [N, 5] of a part (the end of its `features`, export.pack): the person box
    [x_min, y_min, x_max, y_max] (pixels; a row of NaN, or `box` None: no box) with its two
    corners through the keypoints' own
    rotation and normalization (`frame`), as [x_min', y_min', x_max', y_max', 1]; zeros where
    there is no box."""
    n = len(frame.theta)
    if box is None:
        return np.zeros((n, BOX_WIDTH))
    box = np.asarray(box, dtype=np.float64)
    has = np.isfinite(box).all(axis=1)
    corners = normalize_with(np.nan_to_num(box).reshape(n, 2, 2), frame)  # [x0, x1, y0, y1]
    rows = np.concatenate([corners[:, [0, 2, 1, 3]], np.ones((n, 1))], axis=1)
    return np.where(has[:, None], rows, 0.0)


def inverse(values: np.ndarray, frame: Frame) -> np.ndarray:
    """Normalized vector [N, d] -> image coordinates [N, n, 2] (every keypoint)."""
    rxy = expand(values) * frame.scale[:, None, :] + frame.origin[:, None, :]
    return unrotate(rxy, frame.theta, frame.centre)


def merge(xy: np.ndarray, obs: np.ndarray, imputed_xy: np.ndarray, status: np.ndarray):
    """Observed keypoints exactly as given; missing ones from the model where the part was
    completed (status OK); otherwise left missing. Returns (xy, imputed flags, observed-after)."""
    can = (status == OK)[:, None] & ~obs
    out = np.where(can[..., None], imputed_xy, np.where(obs[..., None], xy, 0.0))
    return out, can, obs | can
