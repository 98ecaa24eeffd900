"""The answer to one frame, as arrays (`Completion`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from .layouts import KEYPOINT_NAMES, Layout

PartStatus = Literal["imputed", "complete", "too_few_observed", "degenerate_extent"]
"""Per part of the model (the default model: ``pose``; the paper model: ``head``, ``body``):
``imputed`` (missing keypoints completed), ``complete`` (nothing missing, model not run),
``too_few_observed`` / ``degenerate_extent`` (not completed: missing keypoints stay missing)."""

PART_STATUSES: tuple[PartStatus, ...] = (
    "imputed",
    "complete",
    "too_few_observed",
    "degenerate_extent",
)


@dataclass(frozen=True)
class Completion:
    """One completed frame: N poses of K keypoints in the request's layout.

    Observed keypoints are exactly as sent. Imputed ones carry the model's x, y (and the
    confidence that was sent, 0 for a keypoint sent as missing). A keypoint that was missing
    and could not be completed (its part's status says why) is NaN.
    """

    model: str
    """The model that answered, ``name@version``."""
    layout: Layout
    keypoints: NDArray[np.float64]
    """(N, K, 3): x, y, confidence, in pixels."""
    imputed: NDArray[np.bool_]
    """(N, K): filled in by the model."""
    missing: NDArray[np.bool_]
    """(N, K): missing in the request and not filled in (NaN in `keypoints`, or, for one
    sent with a confidence ≤ min_confidence, as sent)."""
    radius: NDArray[np.float64]
    """(N, K, L): for an imputed keypoint, the radii in pixels within which its true position
    lies with the probabilities of `radius_levels`; NaN for every other keypoint. L = 0 when
    the model gives no radii."""
    radius_levels: NDArray[np.float64]
    """(L,): the probabilities of the radii, increasing (the default model: 0.5, 0.9)."""
    parts: tuple[dict[str, PartStatus], ...]
    """Per pose: part name → status."""
    request_id: str | None = None
    """The request id (``x-request-id``) the server logged this call under."""

    @property
    def xy(self) -> NDArray[np.float64]:
        """(N, K, 2): the keypoints' x, y."""
        return self.keypoints[..., :2]

    @property
    def confidence(self) -> NDArray[np.float64]:
        """(N, K): the keypoints' confidences."""
        return self.keypoints[..., 2]

    @property
    def names(self) -> tuple[str, ...]:
        """The K keypoint names of the layout."""
        return KEYPOINT_NAMES[self.layout]

    def radius_at(self, level: float) -> NDArray[np.float64]:
        """(N, K): the radii at probability `level` (one of `radius_levels`)."""
        hits = np.flatnonzero(np.isclose(self.radius_levels, level))
        if hits.size == 0:
            levels = ", ".join(str(v) for v in self.radius_levels) or "none: no radii"
            raise ValueError(f"level: {level} is not a radius level ({levels})")
        return self.radius[..., hits[0]]

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


def empty(layout: Layout, k: int, request_id: str | None = None) -> Completion:
    """The answer to a frame with no poses (no call is made for it)."""
    return Completion(
        model="",
        layout=layout,
        keypoints=np.zeros((0, k, 3)),
        imputed=np.zeros((0, k), bool),
        missing=np.zeros((0, k), bool),
        radius=np.zeros((0, k, 0)),
        radius_levels=np.zeros(0),
        parts=(),
        request_id=request_id,
    )
