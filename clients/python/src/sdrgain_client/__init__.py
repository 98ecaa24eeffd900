"""Python client of sdr-gain: completes the occluded keypoints of pedestrian poses.

    from sdrgain_client import Client

    with Client("grpc://localhost:50051") as client:      # or "http://localhost:8080"
        done = client.complete(keypoints)                 # (N, K, 3) x, y, confidence
        done.keypoints, done.imputed, done.radius, done.parts

`complete()` also takes (N, K, 2) + ``confidences=``, an ultralytics ``Results``, a
supervision ``KeyPoints``, an MMPose ``PoseDataSample`` / ``pred_instances`` or an OpenPose
frame dict (see `sdrgain_client.inputs`). `complete_stream()` takes a camera's frames and
gives one answer per frame, in order. `AsyncClient` is the asyncio twin. A server with
authentication on needs ``token=`` (default: the ``SDR_GAIN_TOKEN`` environment variable).
Errors are the typed exceptions of `sdrgain_client.errors`. `sdrgain_client.render` draws a
completion as a picture (Pillow: the ``render`` extra; also ``sdr-gain-client render``).
"""

from .client import AsyncClient, Client
from .errors import (
    DeadlineExceededError,
    InputError,
    InvalidArgumentError,
    OverloadedError,
    PayloadTooLargeError,
    SdrGainError,
    ServerError,
    UnauthenticatedError,
    UnavailableError,
)
from .inputs import Frame, to_frame
from .layouts import BODY25, BONES, COCO17, KEYPOINT_NAMES, LAYOUTS, OPENPOSE18, Layout
from .result import Completion, PartStatus

__version__ = "0.1.0"

__all__ = [
    "BODY25",
    "BONES",
    "COCO17",
    "KEYPOINT_NAMES",
    "LAYOUTS",
    "OPENPOSE18",
    "AsyncClient",
    "Client",
    "Completion",
    "DeadlineExceededError",
    "Frame",
    "InputError",
    "InvalidArgumentError",
    "Layout",
    "OverloadedError",
    "PartStatus",
    "PayloadTooLargeError",
    "SdrGainError",
    "ServerError",
    "UnauthenticatedError",
    "UnavailableError",
    "to_frame",
]
