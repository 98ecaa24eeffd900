"""Stand-ins for the result objects of pose detectors, of the same shape as theirs, so the
client's adapters are tested without installing ultralytics, supervision or MMPose (each
hundreds of MB with torch). Only the attributes the client reads are modelled, with the
types those packages give (numpy arrays here; ultralytics gives torch tensors, which the
client converts the same way through .cpu().numpy()).

- ultralytics ``Results``: ``.keypoints`` a ``Keypoints`` with ``.xy`` (N, K, 2), ``.conf``
  (N, K) or None, ``.data`` (N, K, 3); keypoints under its threshold written as (0, 0);
  ``.boxes`` a ``Boxes`` with ``.xyxy`` (N, 4) (None here unless boxes are given).
- supervision ``KeyPoints``: ``.xy`` (N, K, 2) float32, ``.confidence`` (N, K) or None,
  ``.class_id``.
- MMPose ``PoseDataSample``: ``.pred_instances`` an ``InstanceData`` with ``.keypoints``
  (N, K, 2), ``.keypoint_scores`` (N, K) and, given boxes, ``.bboxes`` (N, 4).
"""

from __future__ import annotations

from typing import Any

import numpy as np


class FakeTensorStandIn:
    """What the client reads of a torch tensor: .detach(), .cpu(), .numpy()."""

    def __init__(self, array: Any) -> None:
        self._array = np.asarray(array, dtype=np.float32)
        self.calls: list[str] = []

    def detach(self) -> FakeTensorStandIn:
        self.calls.append("detach")
        return self

    def cpu(self) -> FakeTensorStandIn:
        self.calls.append("cpu")
        return self

    def numpy(self) -> np.ndarray:
        self.calls.append("numpy")
        return self._array


class UltralyticsKeypointsStandIn:
    """Like ``ultralytics.engine.results.Keypoints``."""

    def __init__(self, xy: Any, conf: Any | None) -> None:
        self.xy = FakeTensorStandIn(xy)
        self.conf = None if conf is None else FakeTensorStandIn(conf)
        xyc = (
            np.concatenate([np.asarray(xy), np.asarray(conf)[..., None]], -1)
            if conf is not None
            else np.asarray(xy)
        )
        self.data = FakeTensorStandIn(xyc)


class UltralyticsBoxesStandIn:
    """Like ``ultralytics.engine.results.Boxes``: ``.xyxy`` (N, 4) in pixels."""

    def __init__(self, xyxy: Any) -> None:
        self.xyxy = FakeTensorStandIn(xyxy)


class UltralyticsResultsStandIn:
    """Like ``ultralytics.engine.results.Results`` of a pose model (one image)."""

    def __init__(self, xy: Any, conf: Any | None, boxes: Any | None = None) -> None:
        self.keypoints: UltralyticsKeypointsStandIn | None = UltralyticsKeypointsStandIn(xy, conf)
        self.boxes = None if boxes is None else UltralyticsBoxesStandIn(boxes)
        self.names = {0: "person"}


class SupervisionKeyPointsStandIn:
    """Like ``supervision.KeyPoints``."""

    def __init__(self, xy: Any, confidence: Any | None) -> None:
        self.xy = np.asarray(xy, dtype=np.float32)
        self.confidence = None if confidence is None else np.asarray(confidence, np.float32)
        self.class_id = np.zeros(len(self.xy), dtype=int)


class MmposeInstanceDataStandIn:
    """Like ``mmengine.structures.InstanceData`` as MMPose fills ``pred_instances``."""

    def __init__(self, keypoints: Any, keypoint_scores: Any, bboxes: Any | None = None) -> None:
        self.keypoints = np.asarray(keypoints, dtype=np.float32)
        self.keypoint_scores = np.asarray(keypoint_scores, dtype=np.float32)
        if bboxes is not None:  # MMPose's top-down results carry the boxes they were given
            self.bboxes = np.asarray(bboxes, dtype=np.float32)


class MmposeDataSampleStandIn:
    """Like ``mmpose.structures.PoseDataSample`` (``inference_topdown`` gives one per box)."""

    def __init__(self, keypoints: Any, keypoint_scores: Any, bboxes: Any | None = None) -> None:
        self.pred_instances = MmposeInstanceDataStandIn(keypoints, keypoint_scores, bboxes)
