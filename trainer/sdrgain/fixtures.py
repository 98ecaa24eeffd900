"""Golden fixtures for the Rust server: real test poses, their masks, every intermediate vector,
the ONNX model's point estimate and (for a model with radii) the exp of its log radii, the
completed pose and the uncertainty radii in pixels, all through `pipeline.complete` (the code path that training and
evaluation use) with onnxruntime as the runner."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import masks as M
from . import pipeline as PL
from . import transforms as T
from .export import load_parts, ort_runner

TOLERANCE = {"intermediate": 1e-5, "pixels": 1e-3}


def _floats(a) -> list:
    return [float(v) for v in np.asarray(a).ravel()]


def build_cases(xy: np.ndarray, labelled: np.ndarray, patterns: np.ndarray, n: int, seed: int = 0):
    """(xy, observed, person index) for n cases: complete and incomplete real poses under every
    mask kind, plus edge cases (missing anchors, too few observed, degenerate extent, nothing
    missing)."""
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(xy), size=n, replace=len(xy) < n)
    xy, labelled = xy[pick].copy(), labelled[pick].copy()
    kinds = list(M.KINDS)
    obs = labelled.copy()
    for i in range(n):
        kind = kinds[i % len(kinds)]
        obs[i] &= M.make(kind, rng, 1, 0.3, patterns)[0]
    # edge cases at fixed positions (as many as there are cases)
    def as_labelled(i):
        obs[i] = labelled[i]

    def no_anchors(i):  # both anchor pairs missing: no rotation
        obs[i, [16, 17, 2, 5]] = False

    def head_one(i):  # head: one observed keypoint -> too_few_observed for the head part
        obs[i, [0, 14, 15, 16]] = False
        obs[i, 17] = True

    def nothing_missing(i):
        obs[i, :] = True

    def head_on_one_spot(i):  # head: observed points coincide -> degenerate_extent for the head part
        xy[i, [0, 14, 15]] = xy[i, 16]
        obs[i, [0, 14, 15, 16]] = True
        obs[i, 17] = False

    def two_observed(i):  # two observed keypoints in all: too_few_observed for any part
        obs[i, :] = False
        obs[i, [2, 5]] = True

    def three_on_one_spot(i):  # three observed keypoints on one spot: degenerate_extent for any part
        obs[i, :] = False
        obs[i, [2, 3, 4]] = True
        xy[i, [3, 4]] = xy[i, 2]

    def head_alone(i):  # the head alone: a whole-pose model places the body from it
        obs[i, :] = False
        obs[i, [0, 14, 15, 16, 17]] = True

    def head_hidden(i):  # the head fully hidden
        obs[i, [0, 14, 15, 16, 17]] = False

    edges = [as_labelled, no_anchors, head_one, nothing_missing, head_on_one_spot, two_observed, three_on_one_spot,
             head_alone, head_hidden]
    for i, edge in enumerate(edges[:n]):
        edge(i)
    return xy, obs, pick


def write(model_dir: Path, out: Path, xy: np.ndarray, labelled: np.ndarray, patterns: np.ndarray,
          n: int = 300, seed: int = 0, box: np.ndarray | None = None) -> int:
    """For a model that takes a box (and `box`, the persons' boxes [P, 4]), two cases in three
    carry their person's box (`bbox`) and every part its box row."""
    manifest_path = model_dir / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    parts = load_parts(manifest)
    runners = {p["name"]: ort_runner(model_dir / p["file"]) for p in manifest["parts"]}
    cxy, cobs, pick = build_cases(xy, labelled, patterns, n, seed)
    takes_box = any(getattr(r, "takes_box", False) for r in runners.values())
    cbox = None
    if takes_box and box is not None:
        cbox = np.asarray(box, np.float64)[pick].copy()
        cbox[::3] = np.nan  # every third case without a box
    result = PL.complete(cxy, cobs, runners, parts, box=cbox)
    cases = []
    for i in range(n):
        kps = []
        for j in range(18):
            if cobs[i, j]:
                kps.append([float(cxy[i, j, 0]), float(cxy[i, j, 1]), 1.0])
            elif j % 2:
                kps.append(None)  # both spellings of "missing" are exercised
            else:
                kps.append([0.0, 0.0, 0.0])
        case_parts = {}
        for name, r in result.parts.items():
            status = int(r.frame.status[i])
            case_parts[name] = {
                "status": T.STATUS_NAMES[status],
                "theta": float(r.frame.theta[i]),
                "centre": _floats(r.frame.centre[i]),
                "origin": _floats(r.frame.origin[i]),
                "scale": _floats(r.frame.scale[i]),
                "rotated": _floats(r.rotated[i]),
                "mask": _floats(r.mask[i]),
                "normalized": _floats(r.normalized[i]),
                "model_output": _floats(r.output[i]) if status == T.OK else None,
            }
            if r.radius is not None:
                case_parts[name]["model_radius"] = _floats(r.radius[i]) if status == T.OK else None
            if r.box is not None and status == T.OK:
                case_parts[name]["box"] = _floats(r.box[i])
        completed = [[float(result.xy[i, j, 0]), float(result.xy[i, j, 1])] if result.observed[i, j] else None
                     for j in range(18)]
        case = {"id": i, "layout": "openpose18", "min_confidence": 0.0, "keypoints": kps,
                "parts": case_parts, "completed": completed, "imputed": [bool(v) for v in result.imputed[i]]}
        if cbox is not None and np.isfinite(cbox[i]).all():
            case["bbox"] = _floats(cbox[i])
        if result.radius is not None:
            case["radius"] = [_floats(result.radius[i, j]) if result.imputed[i, j] else None for j in range(18)]
        cases.append(case)
    doc = {"manifest": f"models/{model_dir.name}/manifest.json", "model": f"{manifest['model']['name']}@{manifest['model']['version']}",
           "tolerance": TOLERANCE, "cases": cases}
    levels = next((p.get("radius_levels") for p in manifest["parts"] if p.get("radius_levels")), None)
    if levels:
        doc["radius_levels"] = levels
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc) + "\n")
    return len(cases)
