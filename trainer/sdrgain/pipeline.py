"""The whole completion of OpenPose-18 poses, as the server runs it (CONTRACT.md sections 2-6).

A *runner* maps (values float32 [N, d], mask float32 [N, d]) -> float32 [N, d], or to a pair
(imputed [N, d], radius [N, L·n]) for a model with an uncertainty output (L radius levels, in
normalized units); it is a PyTorch module in evaluation and an onnxruntime session for the
fixtures, so both go through the same code. A runner whose `takes_box` attribute is true is
also given the part's box rows (float32 [N, 5], transforms.box_rows) as a third argument.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import transforms as T

Runner = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class PartResult:
    frame: T.Frame
    rotated: np.ndarray  # [N, d]
    mask: np.ndarray  # [N, d]
    normalized: np.ndarray  # [N, d]
    output: np.ndarray | None  # [N, d] model output (float32), rows where status != OK are NaN
    radius: np.ndarray | None = None  # [N, L·n] the model's radii (normalized units; the runner's dtype), the same rows
    box: np.ndarray | None = None  # [N, 5] the box rows (float64), for a runner that takes it


@dataclass
class Completion:
    xy: np.ndarray  # [N, 18, 2] completed pose (0 where still missing)
    imputed: np.ndarray  # [N, 18] bool
    observed: np.ndarray  # [N, 18] bool after completion
    parts: dict[str, PartResult]
    radius: np.ndarray | None = None  # [N, 18, L] pixels, NaN where not imputed (None: no such output)


def complete(xy: np.ndarray, obs: np.ndarray, runners: dict[str, Runner],
             parts: dict[str, T.PartParams], mode: str = "observed", box: np.ndarray | None = None) -> Completion:
    """box: [N, 4] person boxes [x_min, y_min, x_max, y_max] (a NaN row: none), or None; only
    runners that take a box see it."""
    xy = np.asarray(xy, dtype=np.float64)
    obs = np.asarray(obs, dtype=bool)
    out_xy = np.where(obs[..., None], xy, 0.0)
    imputed = np.zeros(obs.shape, dtype=bool)
    radius = None
    results = {}
    for name, p in parts.items():
        cols = list(p.indices)
        pxy, pobs = xy[:, cols], obs[:, cols]
        normalized, mask, frame, rotated = T.forward(pxy, pobs, p, mode)
        rows = np.flatnonzero(frame.status == T.OK)
        output = part_radius = box_in = None
        run = runners[name]
        extra = ()
        if getattr(run, "takes_box", False):
            box_in = T.box_rows(box, frame)
            extra = (box_in[rows].astype(np.float32),)
        if len(rows):
            raw = run(normalized[rows].astype(np.float32), mask[rows].astype(np.float32), *extra)
            if isinstance(raw, tuple):
                raw, rad = raw
                part_radius = np.full((len(xy), rad.shape[1]), np.nan, dtype=rad.dtype)
                part_radius[rows] = rad
            output = np.full(normalized.shape, np.nan, dtype=np.float32)
            output[rows] = raw
            sub = T.Frame(frame.theta[rows], frame.centre[rows], frame.origin[rows],
                          frame.scale[rows], frame.status[rows])
            back = T.inverse(raw.astype(np.float64), sub)
            merged, filled, _ = T.merge(pxy[rows], pobs[rows], back, sub.status)
            at = np.ix_(rows, cols)
            out_xy[at] = np.where(filled[..., None], merged, out_xy[at])
            imputed[at] = filled
            if part_radius is not None:
                levels = part_radius.shape[1] // p.n
                if radius is None:
                    radius = np.full(obs.shape + (levels,), np.nan)
                px = part_radius[rows].reshape(len(rows), levels, p.n).transpose(0, 2, 1) * sub.scale[:, :1, None]
                radius[at] = np.where(filled[..., None], px, radius[at])
        results[name] = PartResult(frame, rotated, mask, normalized, output, part_radius, box_in)
    return Completion(out_xy, imputed, obs | imputed, results, radius)
