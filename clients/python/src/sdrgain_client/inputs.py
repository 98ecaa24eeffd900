"""What `complete()` accepts, made into one frame of poses (`Frame`).

Accepted, by shape (duck-typed: none of these packages is imported or needed):

- a numpy array (or anything `numpy.asarray` takes, such as a CPU torch tensor) of shape
  (N, K, 3) — x, y, confidence in pixels — or (N, K, 2) with `confidences` of shape (N, K)
  (without them every keypoint counts as detected, confidence 1). NaN x or y: missing.
- an ultralytics ``Results`` (its ``.keypoints.xy`` (N, K, 2) and ``.keypoints.conf``
  (N, K) or None), its ``Keypoints`` itself, or the list ``model(image)`` returns when it
  holds one image. Ultralytics writes keypoints under its own confidence threshold as
  (0, 0): those are missing. (With no person found it gives an empty (1, 0, 2): no poses.)
- a supervision ``KeyPoints`` (``.xy`` (N, K, 2), ``.confidence`` (N, K) or None); (0, 0)
  is missing there too (what supervision's annotators skip).
- an MMPose ``PoseDataSample`` (``.pred_instances.keypoints`` (N, K, 2) and
  ``.pred_instances.keypoint_scores`` (N, K)), its ``pred_instances`` itself, or a list of
  data samples (``inference_topdown`` gives one per person box): one frame. Also what
  ``MMPoseInferencer`` yields for one image: ``result["predictions"][0]``, a list of
  ``{"keypoints": [[x, y], ...], "keypoint_scores": [...]}`` (one per person), or the
  result itself when it holds one image. MMPose predicts every keypoint: an occluded one
  comes with a low score, so pass ``min_confidence`` (e.g. 0.3).
- an OpenPose per-frame document (a dict with ``people[].pose_keypoints_2d``, flat x, y, c;
  OpenPose writes a missing keypoint as 0, 0, 0).

The layout is the one with K keypoints (openpose18 18, coco17 17, body25 25) unless given
(a frame without poses whose K says nothing: the given layout, else openpose18).

``boxes`` (optional, any of the inputs above) are the persons' boxes, shape (N, 4): x_min,
y_min, x_max, y_max in pixels (the keypoints' coordinates); a row of NaN: that person has
none. Without them, a detector's result gives its own: ultralytics' ``results.boxes.xyxy``,
MMPose's ``pred_instances.bboxes`` (and each MMPoseInferencer person's ``bbox``).
A `Frame` (what `to_frame` returns) is accepted as it is, with its own layout, confidence
threshold and boxes: the way to give each frame of a stream its boxes.
Each pose is sent with its box; a model that reads boxes (``uses_bbox`` in the server's
``GET /v1/models``) is given them, any other ignores them (the server checks them either way:
x_max > x_min, y_max > y_min, within [0, 1e6]).
A keypoint is missing when marked so above, or when its confidence is at most the request's
``min_confidence`` (the server's rule).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import InputError
from .layouts import KEYPOINT_NAMES, Layout, check_layout, layout_for


@dataclass(frozen=True)
class Frame:
    """One frame of poses, ready to send."""

    keypoints: NDArray[np.float64]
    """(N, K, 3): x, y, confidence. Rows where `missing` is set are sent as missing."""
    missing: NDArray[np.bool_]
    """(N, K): keypoints the input marks as missing (NaN, (0, 0) of ultralytics/supervision)."""
    layout: Layout
    min_confidence: float
    boxes: NDArray[np.float64] | None = None
    """(N, 4) or None: x_min, y_min, x_max, y_max per pose; a row of NaN: that pose has none."""

    @property
    def sent_missing(self) -> NDArray[np.bool_]:
        """(N, K): missing as the server sees it: marked missing, or confidence ≤ min_confidence."""
        return self.missing | (self.keypoints[..., 2] <= self.min_confidence)


def to_frame(
    poses: Any,
    *,
    confidences: Any = None,
    boxes: Any = None,
    layout: str | None = None,
    min_confidence: float = 0.0,
) -> Frame:
    """Makes `poses` (see the module) into a Frame; InputError names what is wrong."""
    if (
        isinstance(min_confidence, bool)
        or not isinstance(min_confidence, (int, float))
        or not np.isfinite(min_confidence)
    ):
        raise InputError(f"min_confidence: must be a finite number, got {min_confidence!r}")
    if isinstance(poses, Frame):
        if confidences is not None or boxes is not None:
            raise InputError("poses: a Frame carries its own confidences and boxes; leave them out")
        return poses
    chosen = check_layout_arg(layout) if layout is not None else None
    xy, conf, zero_missing, detected = _arrays(poses, confidences)
    keypoints, missing = _combine(xy, conf, zero_missing)
    if keypoints.size == 0:
        # No poses (ultralytics gives (1, 0, 2) for an image without people): the layout is
        # the one given, else the one of K if any, else openpose18; K is the layout's.
        if chosen is None:
            k = keypoints.shape[1]
            chosen = next((n for n, names in KEYPOINT_NAMES.items() if len(names) == k), None)
        chosen = chosen or "openpose18"
        k = len(KEYPOINT_NAMES[chosen])
        keypoints, missing = np.zeros((0, k, 3)), np.zeros((0, k), dtype=bool)
    layout_of = chosen or _layout_of(keypoints)
    if boxes is None and detected is not None and keypoints.shape[0] > 0:
        boxes = detected
    box_rows = None if boxes is None else _boxes(boxes, keypoints.shape[0])
    return Frame(keypoints, missing, layout_of, float(min_confidence), box_rows)


def _boxes(boxes: Any, n: int) -> NDArray[np.float64]:
    """The (N, 4) person boxes of `boxes`, a row of NaN where a person has none."""
    rows = _numpy(boxes, "boxes")
    if rows.shape != (n, 4):
        raise InputError(
            f"boxes: needs shape (N, 4) = {(n, 4)} (x_min, y_min, x_max, y_max per pose), "
            f"got {rows.shape}"
        )
    nan = np.isnan(rows)
    partial = np.argwhere(nan.any(axis=1) & ~nan.all(axis=1))
    if partial.size:
        i = int(partial[0][0])
        raise InputError(f"boxes[{i}]: a box is four numbers, or all NaN for none; got {rows[i]}")
    bad = np.argwhere(np.isinf(rows))
    if bad.size:
        i, k = (int(v) for v in bad[0])
        raise InputError(f"boxes[{i}][{k}]: must be a finite number, got {rows[i, k]}")
    return rows


def check_layout_arg(layout: str) -> Layout:
    """`layout` checked, as an InputError naming the argument."""
    try:
        return check_layout(layout)
    except ValueError as e:
        raise InputError(str(e)) from None


def _layout_of(keypoints: NDArray[np.float64]) -> Layout:
    try:
        return layout_for(keypoints.shape[1])
    except ValueError as e:
        raise InputError(f"{e}; or pass layout=") from None


def _arrays(poses: Any, confidences: Any) -> tuple[Any, Any, bool, Any]:
    """(xy or xyc, confidences or None, whether (0, 0) means missing, the detector's person
    boxes or None) of any accepted input."""
    if isinstance(poses, Mapping):
        return _mapping(poses, confidences)
    if _is_list_of(poses, lambda p: hasattr(p, "keypoints") and not isinstance(p, Mapping)):
        # what ultralytics' model(image) returns: one Results per image
        if len(poses) != 1:
            raise InputError(
                f"poses: a list of {len(poses)} ultralytics Results is one per image; "
                "pass one frame, e.g. results[0]"
            )
        poses = poses[0]
    kps = getattr(poses, "keypoints", None)
    if kps is not None and hasattr(kps, "xy"):  # ultralytics Results
        _no_confidences(confidences, "an ultralytics Results")
        boxes = getattr(getattr(poses, "boxes", None), "xyxy", None)
        return kps.xy, getattr(kps, "conf", None), True, boxes
    if hasattr(poses, "xy") and hasattr(poses, "conf"):  # ultralytics Keypoints
        _no_confidences(confidences, "an ultralytics Keypoints")
        return poses.xy, poses.conf, True, None
    if hasattr(poses, "xy") and hasattr(poses, "confidence"):  # supervision KeyPoints
        _no_confidences(confidences, "a supervision KeyPoints")
        return poses.xy, poses.confidence, True, None
    if hasattr(poses, "pred_instances"):  # MMPose PoseDataSample
        _no_confidences(confidences, "an MMPose data sample")
        return _mmpose([poses])
    if kps is not None and hasattr(poses, "keypoint_scores"):  # MMPose InstanceData
        _no_confidences(confidences, "MMPose pred_instances")
        return kps, poses.keypoint_scores, False, getattr(poses, "bboxes", None)
    if _is_list_of(poses, lambda p: hasattr(p, "pred_instances")):
        _no_confidences(confidences, "MMPose data samples")
        return _mmpose(poses)
    if _is_list_of(poses, lambda p: isinstance(p, Mapping)):
        _no_confidences(confidences, "MMPoseInferencer predictions")
        return _mmpose_dicts(poses, "poses")
    if hasattr(poses, "keypoints"):
        raise InputError(
            "poses: its .keypoints is None (an ultralytics result of a model without poses?)"
        )
    return poses, confidences, False, None


def _is_list_of(value: Any, test: Callable[[Any], bool]) -> bool:
    """Whether `value` is a non-empty list or tuple whose elements all pass `test`."""
    return isinstance(value, (list, tuple)) and len(value) > 0 and all(test(v) for v in value)


def _mapping(doc: Mapping[str, Any], confidences: Any) -> tuple[Any, Any, bool, Any]:
    """An OpenPose document, an MMPoseInferencer result or one of its per-person dicts."""
    if "people" in doc:
        _no_confidences(confidences, "an OpenPose document")
        return _openpose(doc), None, False, None
    _no_confidences(confidences, "an MMPose prediction")
    if "predictions" in doc:  # MMPoseInferencer: {"predictions": [[person, ...]], ...}
        images = doc["predictions"]
        if not isinstance(images, list) or len(images) != 1 or not isinstance(images[0], list):
            count = len(images) if isinstance(images, list) else "no"
            raise InputError(
                f"predictions: one image's list of people expected, got {count} images; "
                'pass one frame, e.g. result["predictions"][0]'
            )
        return _mmpose_dicts(images[0], "predictions[0]")
    if "keypoints" in doc:
        return _mmpose_dicts([doc], "poses")
    raise InputError(
        "poses: a dict is an OpenPose document (people) or an MMPose prediction "
        f"(keypoints, keypoint_scores); got keys {sorted(doc)[:6]}"
    )


def _mmpose_dicts(people: Sequence[Any], where: str) -> tuple[Any, Any, bool, Any]:
    """The per-person dicts of MMPoseInferencer as (N, K, 2) and (N, K) arrays, and their
    boxes when every person has one (MMPose writes ``bbox`` as one box in a list)."""
    xys, scores, boxes = [], [], []
    for i, person in enumerate(people):
        name = f"{where}[{i}]"
        if not isinstance(person, Mapping) or "keypoints" not in person:
            raise InputError(f"{name}: needs keypoints (and keypoint_scores)")
        xys.append(_numpy(person["keypoints"], f"{name}.keypoints"))
        if "keypoint_scores" in person:
            scores.append(_numpy(person["keypoint_scores"], f"{name}.keypoint_scores"))
        else:
            scores.append(np.ones(xys[-1].shape[:-1]))
        if "bbox" in person:
            box = _numpy(person["bbox"], f"{name}.bbox")
            if box.size != 4:
                raise InputError(
                    f"{name}.bbox: needs x_min, y_min, x_max, y_max, got {box.size} numbers"
                )
            boxes.append(box.reshape(4))
    if not people:
        return np.zeros((0, 0, 2)), None, False, None
    if len({x.shape for x in xys}) > 1 or len({s.shape for s in scores}) > 1:
        raise InputError(f"{where}: every person needs the same number of keypoints")
    return (
        np.stack(xys),
        np.stack(scores),
        False,
        np.stack(boxes) if len(boxes) == len(people) else None,
    )


def _no_confidences(confidences: Any, what: str) -> None:
    if confidences is not None:
        raise InputError(f"confidences: {what} carries its own confidences; leave it out")


def _mmpose(samples: Sequence[Any]) -> tuple[Any, Any, bool, Any]:
    """Concatenates the pred_instances of MMPose data samples (one frame), with their
    ``bboxes`` when every sample has them."""
    xys, scores, boxes = [], [], []
    for i, sample in enumerate(samples):
        inst = sample.pred_instances
        where = f"poses[{i}].pred_instances" if len(samples) > 1 else "pred_instances"
        if not hasattr(inst, "keypoints") or not hasattr(inst, "keypoint_scores"):
            raise InputError(f"{where}: needs .keypoints and .keypoint_scores")
        xys.append(_numpy(inst.keypoints, f"{where}.keypoints"))
        scores.append(_numpy(inst.keypoint_scores, f"{where}.keypoint_scores"))
        if getattr(inst, "bboxes", None) is not None:
            rows = _numpy(inst.bboxes, f"{where}.bboxes")
            if rows.ndim != 2 or rows.shape[1] != 4:
                raise InputError(f"{where}.bboxes: needs shape (N, 4), got {rows.shape}")
            boxes.append(rows)
    if len({x.shape[1:] for x in xys if x.ndim == 3}) > 1:
        raise InputError("poses: the data samples have different keypoint counts")
    detected = np.concatenate(boxes) if len(boxes) == len(samples) else None
    return np.concatenate(xys), np.concatenate(scores), False, detected


def _openpose(doc: Mapping[str, Any]) -> NDArray[np.float64]:
    people = doc.get("people")
    if not isinstance(people, list):
        raise InputError("people: an OpenPose document needs a list of people")
    rows = []
    for i, person in enumerate(people):
        flat = person.get("pose_keypoints_2d") if isinstance(person, Mapping) else None
        if not isinstance(flat, list) or len(flat) == 0 or len(flat) % 3:
            raise InputError(
                f"people[{i}].pose_keypoints_2d: needs a flat list x, y, c per keypoint"
            )
        rows.append(_numpy(flat, f"people[{i}].pose_keypoints_2d").reshape(-1, 3))
    if not rows:
        return np.zeros((0, 18, 3))
    if len({r.shape for r in rows}) > 1:
        raise InputError("people: every person needs the same number of keypoints")
    return np.stack(rows)


def _numpy(value: Any, name: str) -> NDArray[np.float64]:
    """Any array-like (numpy, a torch tensor on any device, nested lists) as float64."""
    for method in ("detach", "cpu", "numpy"):  # torch: off the graph, to the host, to numpy
        if hasattr(value, method) and not isinstance(value, np.ndarray):
            value = getattr(value, method)()
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: not an array of numbers ({e})") from None


def _combine(
    xy_in: Any, conf_in: Any, zero_missing: bool
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """(N, K, 3) keypoints and the (N, K) missing mask from xy or xyc and confidences."""
    xy = _numpy(xy_in, "keypoints")
    if xy.ndim == 2 and xy.shape[-1] in (2, 3):
        raise InputError(
            f"keypoints: shape {xy.shape} is one pose; pass (N, K, {xy.shape[-1]}), "
            "e.g. keypoints[None]"
        )
    if xy.ndim != 3 or xy.shape[-1] not in (2, 3):
        raise InputError(f"keypoints: needs shape (N, K, 3) or (N, K, 2), got {xy.shape}")
    n, k = xy.shape[:2]
    if xy.shape[-1] == 3:
        if conf_in is not None:
            raise InputError("confidences: keypoints (N, K, 3) carry their own; leave it out")
        conf = xy[..., 2]
    elif conf_in is None:
        conf = np.ones((n, k))
    else:
        conf = _numpy(conf_in, "confidences")
        if conf.shape != (n, k):
            raise InputError(
                f"confidences: needs shape (N, K) = {(n, k)} like the keypoints, got {conf.shape}"
            )
    coords = xy[..., :2]
    missing: NDArray[np.bool_] = np.asarray(np.isnan(coords).any(axis=-1), dtype=bool)
    if zero_missing:
        missing |= (coords == 0).all(axis=-1)
    bad = np.argwhere(np.isinf(coords))
    if bad.size:
        i, j, axis = bad[0]
        what = "xy"[axis]
        raise InputError(
            f"poses[{i}].keypoints[{j}][{axis}]: {what} must be a finite number "
            f"(NaN: missing), got {coords[i, j, axis]}"
        )
    bad = np.argwhere(~np.isfinite(conf) & ~missing)
    if bad.size:
        i, j = bad[0]
        raise InputError(
            f"poses[{i}].keypoints[{j}][2]: c must be a finite number, got {conf[i, j]}"
        )
    keypoints = np.empty((n, k, 3))
    keypoints[..., :2] = np.where(missing[..., None], 0.0, coords)
    keypoints[..., 2] = np.where(missing, 0.0, conf)
    return keypoints, missing
