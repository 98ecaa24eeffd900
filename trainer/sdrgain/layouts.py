"""Keypoint layouts and their mapping onto the canonical OpenPose-18 layout.

Everything inside the pipeline works in OpenPose-18 order (docs/CONTRACT.md, section 1).
A pose is an array of shape [..., K, 2] of pixel coordinates plus a boolean array [..., K]
that says which keypoints are observed.
"""

from __future__ import annotations

import numpy as np

OPENPOSE18 = (
    "nose", "neck", "r_shoulder", "r_elbow", "r_wrist", "l_shoulder", "l_elbow", "l_wrist",
    "r_hip", "r_knee", "r_ankle", "l_hip", "l_knee", "l_ankle", "r_eye", "l_eye", "r_ear", "l_ear",
)
COCO17 = (
    "nose", "l_eye", "r_eye", "l_ear", "r_ear", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow",
    "l_wrist", "r_wrist", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle",
)
BODY25 = (
    "nose", "neck", "r_shoulder", "r_elbow", "r_wrist", "l_shoulder", "l_elbow", "l_wrist",
    "mid_hip", "r_hip", "r_knee", "r_ankle", "l_hip", "l_knee", "l_ankle", "r_eye", "l_eye",
    "r_ear", "l_ear", "l_big_toe", "l_small_toe", "l_heel", "r_big_toe", "r_small_toe", "r_heel",
)
LAYOUTS = {"openpose18": OPENPOSE18, "coco17": COCO17, "body25": BODY25}

OP18_INDEX = {name: i for i, name in enumerate(OPENPOSE18)}

# Parts in OpenPose-18 indices; the order inside a part is the order of its value vector.
HEAD = (0, 14, 15, 16, 17)  # nose, r_eye, l_eye, r_ear, l_ear
BODY = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13)  # neck .. l_ankle
# Rotation anchors per part, as positions inside the part: (centre = right, other = left).
HEAD_ANCHORS = (HEAD.index(16), HEAD.index(17))  # r_ear -> l_ear
BODY_ANCHORS = (BODY.index(2), BODY.index(5))  # r_shoulder -> l_shoulder
PARTS = {"head": (HEAD, HEAD_ANCHORS), "body": (BODY, BODY_ANCHORS)}
# Left/right swap of OpenPose-18 (a mirrored person's r_* keypoint is the original's l_*).
MIRROR = tuple(OP18_INDEX[n.replace("r_", "\0").replace("l_", "r_").replace("\0", "l_")] for n in OPENPOSE18)


def source_index(layout: str) -> list[int | None]:
    """For each OpenPose-18 keypoint, its index in `layout` (None: derived, i.e. the COCO neck)."""
    names = LAYOUTS[layout]
    pos = {n: i for i, n in enumerate(names)}
    return [pos.get(n) for n in OPENPOSE18]


def to_openpose18(xy: np.ndarray, observed: np.ndarray, layout: str) -> tuple[np.ndarray, np.ndarray]:
    """Convert [..., K_layout, 2] / [..., K_layout] to OpenPose-18.

    COCO-17 has no neck: it is the midpoint of the shoulders, observed only when both are.
    BODY_25's extra points (mid-hip, feet) are not part of the model and are dropped here;
    callers that answer in BODY_25 keep them untouched.
    """
    xy = np.asarray(xy, dtype=np.float64)
    observed = np.asarray(observed, dtype=bool)
    if xy.shape[-2] != len(LAYOUTS[layout]):
        raise ValueError(f"{layout} needs {len(LAYOUTS[layout])} keypoints, got {xy.shape[-2]}")
    src = source_index(layout)
    out_xy = np.zeros(xy.shape[:-2] + (18, 2))
    out_obs = np.zeros(observed.shape[:-1] + (18,), dtype=bool)
    for i, s in enumerate(src):
        if s is not None:
            out_xy[..., i, :] = xy[..., s, :]
            out_obs[..., i] = observed[..., s]
    if src[OP18_INDEX["neck"]] is None:
        pos = {n: i for i, n in enumerate(LAYOUTS[layout])}
        rs, ls = pos["r_shoulder"], pos["l_shoulder"]
        both = observed[..., rs] & observed[..., ls]
        mid = 0.5 * (xy[..., rs, :] + xy[..., ls, :])
        n = OP18_INDEX["neck"]
        out_xy[..., n, :] = np.where(both[..., None], mid, 0.0)
        out_obs[..., n] = both
    return out_xy, out_obs
