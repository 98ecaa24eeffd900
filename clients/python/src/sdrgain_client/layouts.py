"""The keypoint layouts the service speaks (the server's `src/layout.rs`, the proto's `Layout`)."""

from __future__ import annotations

from typing import Final, Literal

Layout = Literal["openpose18", "coco17", "body25"]

OPENPOSE18: Final = (
    "nose", "neck", "r_shoulder", "r_elbow", "r_wrist", "l_shoulder", "l_elbow", "l_wrist",
    "r_hip", "r_knee", "r_ankle", "l_hip", "l_knee", "l_ankle", "r_eye", "l_eye", "r_ear",
    "l_ear",
)  # fmt: skip
"""OpenPose COCO-18 keypoint names, in order (the server's default layout)."""

COCO17: Final = (
    "nose", "l_eye", "r_eye", "l_ear", "r_ear", "l_shoulder", "r_shoulder", "l_elbow",
    "r_elbow", "l_wrist", "r_wrist", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle",
    "r_ankle",
)  # fmt: skip
"""COCO-17 keypoint names, in order (YOLO-pose, RTMPose, MMPose's COCO models)."""

BODY25: Final = (
    "nose", "neck", "r_shoulder", "r_elbow", "r_wrist", "l_shoulder", "l_elbow", "l_wrist",
    "mid_hip", "r_hip", "r_knee", "r_ankle", "l_hip", "l_knee", "l_ankle", "r_eye", "l_eye",
    "r_ear", "l_ear", "l_big_toe", "l_small_toe", "l_heel", "r_big_toe", "r_small_toe",
    "r_heel",
)  # fmt: skip
"""OpenPose BODY_25 keypoint names, in order (mid_hip and the feet pass through untouched)."""

KEYPOINT_NAMES: Final[dict[Layout, tuple[str, ...]]] = {
    "openpose18": OPENPOSE18,
    "coco17": COCO17,
    "body25": BODY25,
}
"""Keypoint names of every layout."""

LAYOUTS: Final[tuple[Layout, ...]] = ("openpose18", "coco17", "body25")


def check_layout(layout: str) -> Layout:
    """`layout` if it is one of [`LAYOUTS`]; else a ValueError naming the argument."""
    for known in LAYOUTS:
        if layout == known:
            return known
    raise ValueError(f"layout: unknown layout {layout!r}; one of {', '.join(LAYOUTS)}")


def layout_for(count: int) -> Layout:
    """The layout with `count` keypoints per pose (each layout has a different count)."""
    for layout, names in KEYPOINT_NAMES.items():
        if len(names) == count:
            return layout
    sizes = ", ".join(f"{name} {len(names)}" for name, names in KEYPOINT_NAMES.items())
    raise ValueError(f"keypoints: {count} keypoints per pose match no layout ({sizes})")


_LIMBS: Final = (
    ("nose", "l_eye"), ("l_eye", "l_ear"), ("nose", "r_eye"), ("r_eye", "r_ear"),
    ("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"), ("r_shoulder", "r_elbow"),
    ("r_elbow", "r_wrist"), ("l_hip", "l_knee"), ("l_knee", "l_ankle"), ("r_hip", "r_knee"),
    ("r_knee", "r_ankle"),
)  # fmt: skip
_NECK: Final = (("neck", "nose"), ("neck", "l_shoulder"), ("neck", "r_shoulder"))
_BONE_NAMES: Final[dict[Layout, tuple[tuple[str, str], ...]]] = {
    "openpose18": (*_LIMBS, *_NECK, ("neck", "l_hip"), ("neck", "r_hip")),
    "coco17": (
        *_LIMBS, ("l_shoulder", "r_shoulder"), ("l_shoulder", "l_hip"), ("r_shoulder", "r_hip"),
        ("l_hip", "r_hip"), ("l_ear", "l_shoulder"), ("r_ear", "r_shoulder"),
    ),
    "body25": (
        *_LIMBS, *_NECK, ("neck", "mid_hip"), ("mid_hip", "l_hip"), ("mid_hip", "r_hip"),
        ("l_ankle", "l_heel"), ("l_ankle", "l_big_toe"), ("l_big_toe", "l_small_toe"),
        ("r_ankle", "r_heel"), ("r_ankle", "r_big_toe"), ("r_big_toe", "r_small_toe"),
    ),
}  # fmt: skip

BONES: Final[dict[Layout, tuple[tuple[int, int], ...]]] = {
    layout: tuple((names.index(a), names.index(b)) for a, b in _BONE_NAMES[layout])
    for layout, names in KEYPOINT_NAMES.items()
}
"""The skeleton of every layout: pairs of keypoint indices joined by a bone (what
`sdrgain_client.render` and the service's demo page, ``GET /demo``, draw)."""
