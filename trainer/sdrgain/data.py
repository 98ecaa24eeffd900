"""Pose data: COCO person-keypoint JSON and OpenPose per-frame JSON, into OpenPose-18 arrays."""

from __future__ import annotations

import gzip
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import layouts


@dataclass
class Poses:
    """A set of persons in OpenPose-18 order."""

    xy: np.ndarray  # [P, 18, 2] float64 pixels (0 where not labelled)
    obs: np.ndarray  # [P, 18] bool: labelled / detected
    ids: np.ndarray  # [P] int64 annotation id (or running index for OpenPose files)
    source: str  # where it came from, for the record
    vis: np.ndarray | None = None  # [P, 18] bool: labelled and visible (COCO v = 2); None: unknown
    image: np.ndarray | None = None  # [P] int64 image id (the split unit); None: unknown
    box: np.ndarray | None = None  # [P, 4] float64 person box [x_min, y_min, x_max, y_max] (COCO bbox); None: unknown

    def __len__(self) -> int:
        return len(self.xy)

    def subset(self, idx) -> "Poses":
        pick = lambda a: None if a is None else a[idx]  # noqa: E731
        return Poses(self.xy[idx], self.obs[idx], self.ids[idx], self.source, pick(self.vis), pick(self.image),
                     pick(self.box))

    def visible(self) -> np.ndarray:
        """[P, 18] visible keypoints (COCO v = 2; the neck only when both shoulders are); every
        labelled keypoint where visibility is unknown."""
        return self.obs if self.vis is None else self.vis

    def occluded(self) -> np.ndarray:
        """[P, 18] labelled but not visible (COCO v = 1, and the neck of such a shoulder): real
        occlusions whose true position is known."""
        return self.obs & ~self.visible()

    def complete(self, part: tuple[int, ...] | None = None) -> np.ndarray:
        """Boolean selector of poses whose part (default: all 18 keypoints) is fully labelled."""
        cols = list(part) if part is not None else slice(None)
        return self.obs[:, cols].all(axis=1)

    def bbox_diag(self) -> np.ndarray:
        """Diagonal of the bounding box of the labelled keypoints: the pixel-error unit."""
        big = np.where(self.obs[..., None], self.xy, np.inf).min(axis=1)
        small = np.where(self.obs[..., None], self.xy, -np.inf).max(axis=1)
        return np.hypot(*(small - big).T)


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _open_json(path: str | Path):
    path = Path(path)
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", encoding="utf-8") as f:
        return json.load(f)


def load_coco(path: str | Path) -> Poses:
    """COCO `person_keypoints_*.json[.gz]`: every person annotation with >= 1 labelled keypoint.

    v = 0 is unlabelled; v = 1 (occluded but labelled) and v = 2 count as labelled, since the
    annotator placed them: they are the ground truth we learn from. v = 2 alone is `vis`: what a
    detector could have seen (the input of the real-occlusion benchmark).
    """
    doc = _open_json(path)
    names = doc["categories"][0]["keypoints"]
    coco_names = ["_".join([n.split("_")[0][0], n.split("_")[1]]) if "_" in n else n for n in names]
    if tuple(coco_names) != layouts.COCO17:
        raise ValueError(f"{path}: unexpected COCO keypoint order {names}")
    anns = [a for a in doc["annotations"] if a.get("num_keypoints", 0) > 0 and not a.get("iscrowd", 0)]
    kp = np.array([a["keypoints"] for a in anns], dtype=np.float64).reshape(-1, 17, 3)
    ids = np.array([a["id"] for a in anns], dtype=np.int64)
    image = np.array([a.get("image_id", -1) for a in anns], dtype=np.int64)
    # COCO's bbox is [x, y, width, height], drawn around the visible person
    box = np.array([a.get("bbox", [0.0, 0.0, 0.0, 0.0]) for a in anns], dtype=np.float64).reshape(-1, 4)
    box[:, 2:] += box[:, :2]
    xy, obs = layouts.to_openpose18(kp[..., :2], kp[..., 2] > 0, "coco17")
    _, vis = layouts.to_openpose18(kp[..., :2], kp[..., 2] > 1, "coco17")
    return Poses(xy, obs, ids, str(path), vis, image, box)


def load_openpose(paths, layout: str = "openpose18", min_confidence: float = 0.0) -> Poses:
    """OpenPose per-frame JSON files (`people[].pose_keypoints_2d`), COCO-18 or BODY_25 layout.

    A keypoint is observed when its confidence is > min_confidence (OpenPose writes 0,0,0 for
    keypoints it did not find).
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    k = len(layouts.LAYOUTS[layout])
    rows = []
    for path in paths:
        doc = _open_json(path)
        for person in doc.get("people", []):
            flat = person.get("pose_keypoints_2d", [])
            if len(flat) != 3 * k:
                raise ValueError(f"{path}: pose_keypoints_2d has {len(flat)} values, {layout} needs {3 * k}")
            rows.append(flat)
    kp = np.array(rows, dtype=np.float64).reshape(-1, k, 3)
    xy, obs = layouts.to_openpose18(kp[..., :2], kp[..., 2] > min_confidence, layout)
    return Poses(xy, obs, np.arange(len(kp), dtype=np.int64), ",".join(map(str, paths)))


def split(poses: Poses, seed: int = 0, test_fraction: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split by image: (train indices, test indices), each sorted. Every person of one
    image lands on the same side (persons of one photo share its scale, camera and often their
    pose), so a test person never has an image-mate in training. The share is of images.
    Without image ids (OpenPose files) each person is its own unit."""
    units = poses.image if poses.image is not None else np.arange(len(poses))
    uniq, inverse = np.unique(units, return_inverse=True)
    perm = np.random.default_rng(seed).permutation(len(uniq))
    n_test = int(round(test_fraction * len(uniq)))
    is_test = np.zeros(len(uniq), dtype=bool)
    is_test[perm[:n_test]] = True
    test_rows = is_test[inverse]
    return np.flatnonzero(~test_rows), np.flatnonzero(test_rows)


def split_record(poses: Poses, train: np.ndarray, test: np.ndarray, seed: int) -> dict:
    """What the manifest records of a split: unit, sizes, seed, and digests of the test ids."""
    digest = hashlib.sha256(np.sort(poses.ids[test]).tobytes()).hexdigest()
    rec = {"by": "image" if poses.image is not None else "person", "seed": seed, "train": int(len(train)),
           "test": int(len(test)), "test_ids_sha256": digest}
    if poses.image is not None:
        rec["test_images"] = int(len(np.unique(poses.image[test])))
        rec["test_image_ids_sha256"] = hashlib.sha256(np.unique(poses.image[test]).tobytes()).hexdigest()
    return rec
