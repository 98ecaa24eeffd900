"""Occlusion masks over the 18 OpenPose keypoints (True = observed).

Kinds:
- `coordinate`: the paper's i.i.d. mask over single coordinates (x or y alone); only meaningful
  under the paper's protocol, see `coordinate_mask`.
- `keypoint`: each keypoint hidden i.i.d. with probability p_m (x and y together).
- `legs`: both knees and both ankles hidden (a car bonnet, a hedge).
- `arm`: elbow and wrist of one side hidden (behind the body, a bag, a pole).
- `real`: the pattern of unlabelled keypoints of a real incomplete COCO person, applied to
  a complete one.
- `occluded` (needs COCO visibility, see `data.Poses.visible`): a person's own real occlusion,
  its visible (v = 2) keypoints observed and its occluded-but-labelled (v = 1) ones hidden.

The neck is not a COCO keypoint: it is the shoulders' midpoint, so every kind hides it
whenever it hides a shoulder (`neck_rule`): COCO-17 input can never show it otherwise, and a
neck observed beside a hidden shoulder would give half of that shoulder away.
"""

from __future__ import annotations

import numpy as np

from .layouts import OP18_INDEX

NECK, R_SHOULDER, L_SHOULDER = OP18_INDEX["neck"], OP18_INDEX["r_shoulder"], OP18_INDEX["l_shoulder"]
LEGS = [OP18_INDEX[n] for n in ("r_knee", "r_ankle", "l_knee", "l_ankle")]
ARMS = ([OP18_INDEX["r_elbow"], OP18_INDEX["r_wrist"]], [OP18_INDEX["l_elbow"], OP18_INDEX["l_wrist"]])
KINDS = ("keypoint", "legs", "arm", "real")


def neck_rule(obs: np.ndarray) -> np.ndarray:
    """[..., 18] observed flags with the neck observed only where both shoulders are."""
    out = np.array(obs, dtype=bool, copy=True)
    out[..., NECK] &= out[..., R_SHOULDER] & out[..., L_SHOULDER]
    return out


def keypoint_mask(rng: np.random.Generator, n: int, p_m: float, k: int = 18) -> np.ndarray:
    """Each keypoint hidden i.i.d. with probability p_m; over OpenPose-18 the neck is not drawn
    (it is not a keypoint of its own in COCO): `make` then derives it from the shoulders."""
    m = rng.random((n, k)) >= p_m
    if k == 18:
        m[:, NECK] = True
    return m


def legs_mask(n: int) -> np.ndarray:
    obs = np.ones((n, 18), dtype=bool)
    obs[:, LEGS] = False
    return obs


def arm_mask(rng: np.random.Generator, n: int) -> np.ndarray:
    obs = np.ones((n, 18), dtype=bool)
    side = rng.integers(0, 2, n)
    for s, cols in enumerate(ARMS):
        obs[np.ix_(side == s, cols)] = False
    return obs


def real_mask(rng: np.random.Generator, n: int, patterns: np.ndarray) -> np.ndarray:
    """Draw n patterns (rows of a [P, 18] bool array of labelled keypoints)."""
    return patterns[rng.integers(0, len(patterns), n)].copy()


def real_patterns(obs: np.ndarray, min_labelled: int = 5) -> np.ndarray:
    """Occlusion patterns of incomplete persons with at least `min_labelled` keypoints."""
    count = obs.sum(axis=1)
    return obs[(count < 18) & (count >= min_labelled)]


def make(kind: str, rng: np.random.Generator, n: int, p_m: float = 0.2,
         patterns: np.ndarray | None = None) -> np.ndarray:
    """n masks of one kind, the neck rule applied."""
    if kind == "keypoint":
        return neck_rule(keypoint_mask(rng, n, p_m))
    if kind == "legs":
        return neck_rule(legs_mask(n))
    if kind == "arm":
        return neck_rule(arm_mask(rng, n))
    if kind == "real":
        if patterns is None or len(patterns) == 0:
            raise ValueError("real masks need occlusion patterns")
        return neck_rule(real_mask(rng, n, patterns))
    raise ValueError(f"unknown mask kind {kind!r}")


def mixture(rng: np.random.Generator, n: int, weights: dict[str, float], p_m: float,
            patterns: np.ndarray | None) -> np.ndarray:
    """Each row drawn from one kind, chosen with the given weights (the served model's masks)."""
    kinds = [k for k, w in weights.items() if w > 0]
    probs = np.array([weights[k] for k in kinds], dtype=np.float64)
    which = rng.choice(len(kinds), size=n, p=probs / probs.sum())
    out = np.ones((n, 18), dtype=bool)
    for i, kind in enumerate(kinds):
        rows = which == i
        if rows.any():
            out[rows] = make(kind, rng, int(rows.sum()), p_m, patterns)
    return out


def coordinate_mask(rng: np.random.Generator, n: int, d: int, p_m: float) -> np.ndarray:
    """The paper's mask over a part's d values: each coordinate hidden i.i.d. (1 = observed)."""
    return (rng.random((n, d)) >= p_m).astype(np.float64)
