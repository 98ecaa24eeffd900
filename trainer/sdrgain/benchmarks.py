"""The test (and validation) benchmarks: which keypoints are hidden, which are scored, and the
metric, shared by `evaluate` (test split) and `validate` (validation persons).

- `occluded` (the headline): every person with at least one COCO keypoint labelled but not
  visible (v = 1); the input is the person's visible (v = 2) keypoints, the v = 1 ones are
  scored. Real occlusions with a known truth.
- `keypoint`, `legs`, `arm`, `real`: synthetic masks (masks.py) on the complete persons
  (every keypoint labelled); every hidden COCO keypoint is scored.
- `occluded_box` (with `box=True`): the `occluded` rows with each person's COCO box given too,
  for methods that use a box (the others answer it as `occluded`). Only real occlusions get a
  box: COCO draws it around the visible person, so under a synthetic mask it would frame the
  keypoints hidden by the mask, which no detector's box does for a truly hidden one.

The neck is never scored: it is not a COCO keypoint but the shoulders' midpoint (it is
hidden with a shoulder, masks.neck_rule). Metric: distance between completed and true
keypoint over the person's bbox diagonal (of its labelled keypoints); PCK@t the share within t.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import masks as M
from .data import Poses
from .layouts import OP18_INDEX

KINDS = ("occluded", "keypoint", "legs", "arm", "real")
SYNTHETIC = KINDS[1:]
BOX_KINDS = ("occluded_box",)
LABEL = {"occluded": "real occlusions (COCO v = 1)", "occluded_box": "real occlusions, box given",
         "keypoint": "random keypoints (p 0.2)",
         "legs": "legs (knees + ankles)", "arm": "one arm (elbow + wrist)", "real": "real COCO patterns"}
P_M = 0.2
PCK = (0.05, 0.1)
NECK = OP18_INDEX["neck"]
HEAD_KEYPOINTS = (0, 14, 15, 16, 17)
BODY_KEYPOINTS = tuple(i for i in range(18) if i not in HEAD_KEYPOINTS and i != NECK)


@dataclass
class Bench:
    """One benchmark: N rows (a person under one mask)."""

    kind: str
    xy: np.ndarray  # [N, 18, 2] true positions (0 where unlabelled)
    observed: np.ndarray  # [N, 18] the input's observed keypoints
    scored: np.ndarray  # [N, 18] hidden keypoints with a known truth, scored
    diag: np.ndarray  # [N] bbox diagonal of the labelled keypoints
    group: np.ndarray  # [N] image id (the bootstrap's resampling unit)
    box: np.ndarray | None = None  # [N, 4] person box given with the input; None: no box

    def __len__(self) -> int:
        return len(self.xy)


def _diag(p: Poses) -> np.ndarray:
    return p.bbox_diag()


def build(poses: Poses, seed: int, repeat: int = 1, patterns: np.ndarray | None = None,
          box: bool = False) -> dict[str, Bench]:
    """Every benchmark of KINDS over `poses` (the test split, or validation persons); synthetic
    kinds draw `repeat` masks per complete person; `real` patterns from `patterns` (default:
    the labelled patterns of `poses` itself); with `box` (and boxes in `poses`) BOX_KINDS too."""
    rng = np.random.default_rng(seed)
    group = poses.image if poses.image is not None else np.arange(len(poses))
    out = {}
    occ = poses.occluded()
    occ[:, NECK] = False
    vis = M.neck_rule(poses.visible())
    diag = _diag(poses)
    rows = np.flatnonzero(occ.any(axis=1) & (diag > 0))
    out["occluded"] = Bench("occluded", poses.xy[rows], vis[rows], occ[rows] & ~vis[rows], diag[rows], group[rows])
    if box and poses.box is not None:
        o = out["occluded"]  # the same arrays: a method without a box answers both alike
        out["occluded_box"] = Bench("occluded_box", o.xy, o.observed, o.scored, o.diag, o.group, poses.box[rows])
    comp = np.flatnonzero(poses.complete())
    comp = np.tile(comp, repeat)
    n = len(comp)
    if patterns is None:
        patterns = M.real_patterns(poses.obs)
    for kind in SYNTHETIC:
        obs = M.make(kind, rng, n, P_M, patterns)
        scored = ~obs
        scored[:, NECK] = False
        out[kind] = Bench(kind, poses.xy[comp], obs, scored, diag[comp], group[comp])
    return out


def errors(pred_xy: np.ndarray, bench: Bench) -> np.ndarray:
    """[N, 18] pixel error over bbox diagonal (NaN where the prediction is NaN)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.hypot(*(np.asarray(pred_xy) - bench.xy).transpose(2, 0, 1)) / bench.diag[:, None]


def summary(err: np.ndarray, sel: np.ndarray) -> dict:
    """Mean error and PCK over the selected keypoints."""
    e = err[sel]
    out = {"n": int(e.size), "mean_err": float(e.mean()) if e.size else float("nan")}
    for t in PCK:
        out[f"pck@{t}"] = float((e <= t).mean()) if e.size else float("nan")
    return out


def by_part(err: np.ndarray, sel: np.ndarray) -> dict:
    """Mean error of the head's and the body's scored keypoints."""
    out = {}
    for name, cols in (("head", HEAD_KEYPOINTS), ("body", BODY_KEYPOINTS)):
        m = np.zeros(18, dtype=bool)
        m[list(cols)] = True
        s = sel & m[None, :]
        out[name] = {"n": int(s.sum()), "mean_err": float(err[s].mean()) if s.any() else float("nan")}
    return out
