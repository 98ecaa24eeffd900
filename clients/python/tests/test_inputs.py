"""What `complete()` accepts, made into the frame it sends (`to_frame`), and the InputError
(raised before anything is sent) naming the argument for what it cannot take. The detector
results are duck-typed stand-ins (stand_ins.py) with the attributes of ultralytics',
supervision's and MMPose's objects; those packages are not installed. End to end, through
the real server, these inputs are tested in test_server.py."""

from __future__ import annotations

import socket
from typing import Any

import numpy as np
import pytest
from stand_ins import (
    FakeTensorStandIn,
    MmposeDataSampleStandIn,
    MmposeInstanceDataStandIn,
    SupervisionKeyPointsStandIn,
    UltralyticsKeypointsStandIn,
    UltralyticsResultsStandIn,
)

from sdrgain_client import Client, InputError, to_frame
from sdrgain_client.codec import http_body, pb_request


def _poses(n: int = 2, k: int = 17) -> np.ndarray:
    rng = np.random.default_rng(1)
    xyc = rng.uniform(50, 400, (n, k, 3))
    xyc[..., 2] = rng.uniform(0.4, 1.0, (n, k))
    return xyc


def test_numpy_xyc_as_given_nan_missing() -> None:
    poses = _poses()
    poses[1, 4, :2] = np.nan
    frame = to_frame(poses, min_confidence=0.5)
    assert frame.layout == "coco17"
    assert frame.missing.nonzero() == (np.array([1]), np.array([4]))
    np.testing.assert_array_equal(frame.keypoints[~frame.missing], poses[~frame.missing])
    np.testing.assert_array_equal(frame.keypoints[1, 4], [0, 0, 0])
    # the server's rule on top: c <= min_confidence is missing too
    np.testing.assert_array_equal(frame.sent_missing, frame.missing | (poses[..., 2] <= 0.5))


def test_numpy_xy_with_and_without_confidences() -> None:
    poses = _poses(k=18)
    with_c = to_frame(poses[..., :2], confidences=poses[..., 2])
    np.testing.assert_array_equal(with_c.keypoints, poses)
    assert with_c.layout == "openpose18"
    without = to_frame(poses[..., :2].tolist(), layout="openpose18")  # nested lists work too
    np.testing.assert_array_equal(without.keypoints[..., 2], 1.0)
    assert not without.missing.any()


def test_torch_like_tensors_leave_the_graph_and_the_device() -> None:
    tensor = FakeTensorStandIn(_poses(k=25))
    frame = to_frame(tensor)
    assert tensor.calls == ["detach", "cpu", "numpy"]
    assert frame.layout == "body25" and frame.keypoints.dtype == np.float64


def test_ultralytics_zero_points_are_missing_conf_kept() -> None:
    poses = _poses()
    poses[0, [9, 15], :2] = 0
    for given in (
        UltralyticsResultsStandIn(poses[..., :2], poses[..., 2]),
        UltralyticsKeypointsStandIn(poses[..., :2], poses[..., 2]),
        [UltralyticsResultsStandIn(poses[..., :2], poses[..., 2])],
    ):
        frame = to_frame(given)
        assert frame.missing.nonzero()[1].tolist() == [9, 15]
        assert frame.layout == "coco17"
        kept = ~frame.missing
        np.testing.assert_allclose(frame.keypoints[kept], poses[kept], rtol=1e-6)


def test_ultralytics_without_visibility_counts_every_point_detected() -> None:
    poses = _poses()
    poses[1, 0, :2] = 0
    frame = to_frame(UltralyticsResultsStandIn(poses[..., :2], None))
    assert frame.missing.sum() == 1 and frame.missing[1, 0]
    np.testing.assert_array_equal(frame.keypoints[~frame.missing][:, 2], 1.0)


def test_no_people_is_an_empty_frame_answered_without_a_call() -> None:
    # ultralytics gives (1, 0, 2) keypoints for an image without people
    empty_ultralytics = UltralyticsResultsStandIn(np.zeros((1, 0, 2)), np.zeros((1, 0)))
    cases: list[tuple[Any, dict[str, Any], str, int]] = [
        (empty_ultralytics, {}, "openpose18", 18),
        (empty_ultralytics, {"layout": "coco17"}, "coco17", 17),
        (SupervisionKeyPointsStandIn(np.zeros((0, 17, 2)), None), {}, "coco17", 17),
        ({"version": 1.3, "people": []}, {}, "openpose18", 18),
        ({"version": 1.3, "people": []}, {"layout": "body25"}, "body25", 25),
        (np.zeros((0, 25, 3)), {}, "body25", 25),
    ]
    with socket.socket() as s:  # a port nobody listens on: no call may be made
        s.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{s.getsockname()[1]}"
    with Client(url, timeout=1) as client:
        for given, kw, layout, k in cases:
            assert to_frame(given, **kw).keypoints.shape == (0, k, 3)
            done = client.complete(given, **kw)
            got = (done.layout, done.keypoints.shape, done.radius.shape)
            assert got == (layout, (0, k, 3), (0, k, 0))


def test_supervision_keypoints() -> None:
    poses = _poses()
    poses[1, 3, :2] = 0
    frame = to_frame(SupervisionKeyPointsStandIn(poses[..., :2], poses[..., 2]))
    assert frame.missing.nonzero()[1].tolist() == [3]
    assert frame.keypoints.shape == (2, 17, 3)


def test_mmpose_samples_instances_and_inferencer_dicts_are_one_frame() -> None:
    poses = _poses(n=3)
    xy, scores = poses[..., :2], poses[..., 2]
    given = {
        "data samples": [MmposeDataSampleStandIn(xy[i:i + 1], scores[i:i + 1]) for i in range(3)],
        "one merged sample": MmposeDataSampleStandIn(xy, scores),
        "pred_instances": MmposeInstanceDataStandIn(xy, scores),
        "inferencer result": {"predictions": [[
            {"keypoints": xy[i].tolist(), "keypoint_scores": scores[i].tolist()} for i in range(3)
        ]]},
        "inferencer predictions[0]": [
            {"keypoints": xy[i].tolist(), "keypoint_scores": scores[i].tolist()} for i in range(3)
        ],
    }  # fmt: skip
    for name, value in given.items():
        frame = to_frame(value)
        np.testing.assert_allclose(frame.keypoints, poses, rtol=1e-6, err_msg=name)
        assert not frame.missing.any(), name  # MMPose predicts every point: min_confidence
    one = to_frame({"keypoints": xy[0].tolist(), "keypoint_scores": scores[0].tolist()})
    assert one.keypoints.shape == (1, 17, 3)


def test_openpose_document() -> None:
    flat = _poses(n=2, k=25)
    flat[0, 7] = 0  # OpenPose writes a missing keypoint as 0, 0, 0
    doc = {"version": 1.3, "people": [{"person_id": [-1], "pose_keypoints_2d": p.ravel().tolist()}
                                      for p in flat]}  # fmt: skip
    frame = to_frame(doc)
    assert frame.layout == "body25"
    np.testing.assert_array_equal(frame.keypoints, flat)
    assert frame.sent_missing.nonzero() == (np.array([0]), np.array([7]))


@pytest.mark.parametrize(
    ("given", "kw", "field", "says"),
    [
        (_poses()[0], {}, "keypoints", "keypoints[None]"),
        (np.zeros((2, 17, 4)), {}, "keypoints", "(N, K, 3) or (N, K, 2)"),
        (_poses(k=19), {}, "keypoints", "19 keypoints per pose match no layout"),
        (_poses(), {"layout": "coco18"}, "layout", "unknown layout 'coco18'"),
        (_poses(), {"confidences": np.ones((2, 17))}, "confidences", "carry their own"),
        (_poses()[..., :2], {"confidences": np.ones((2, 18))}, "confidences", "(2, 17)"),
        (_poses(), {"min_confidence": float("nan")}, "min_confidence", "finite"),
        (_poses(), {"min_confidence": "0.1"}, "min_confidence", "finite"),
        ([["a", "b"]], {}, "keypoints", "not an array of numbers"),
        (
            UltralyticsResultsStandIn(np.ones((1, 17, 2)), np.ones((1, 17))),
            {"confidences": np.ones((1, 17))},
            "confidences",
            "ultralytics",
        ),
        (
            [UltralyticsResultsStandIn(np.ones((1, 17, 2)), None)] * 2,
            {},
            "poses",
            "results[0]",
        ),
        ({"people": [{"pose_keypoints_2d": [1, 2]}]}, {}, "people[0].pose_keypoints_2d", "flat"),
        (
            {"people": [{"pose_keypoints_2d": [1, 2, 3] * k} for k in (18, 25)]},
            {},
            "people",
            "same number",
        ),
        ({"predictions": [[], []]}, {}, "predictions", "got 2 images"),
        ({"boxes": []}, {}, "poses", "OpenPose document"),
        ([{"keypoint_scores": [1.0]}], {}, "poses[0]", "needs keypoints"),
        (
            [MmposeDataSampleStandIn(np.ones((1, 17, 2)), np.ones((1, 17))),
             MmposeDataSampleStandIn(np.ones((1, 18, 2)), np.ones((1, 18)))],
            {},
            "poses",
            "different keypoint counts",
        ),
    ],
)  # fmt: skip
def test_what_cannot_be_sent_names_the_argument(
    given: Any, kw: dict[str, Any], field: str, says: str
) -> None:
    with pytest.raises(InputError) as e:
        to_frame(given, **kw)
    assert e.value.field == field, e.value
    assert says in str(e.value), e.value
    assert isinstance(e.value, ValueError) and e.value.code == "invalid_input"


def test_an_infinite_value_names_its_keypoint() -> None:
    poses = _poses()
    poses[1, 6, 1] = np.inf
    with pytest.raises(InputError) as e:
        to_frame(poses)
    assert e.value.field == "poses[1].keypoints[6][1]"
    poses[1, 6] = [10, 10, np.inf]
    with pytest.raises(InputError) as e:
        to_frame(poses)
    assert e.value.field == "poses[1].keypoints[6][2]"
    poses[1, 6] = [np.nan, np.nan, np.inf]  # missing: its confidence is not looked at
    assert to_frame(poses).missing[1, 6]


def test_boxes_go_with_their_poses_over_both_wires() -> None:
    poses = _poses(n=3)
    boxes = [[10.0, 20.0, 110.0, 220.0], [np.nan] * 4, [5.5, 6.0, 50.0, 60.25]]
    frame = to_frame(poses, boxes=boxes)
    assert frame.boxes is not None and frame.boxes.shape == (3, 4)
    body = http_body(frame)
    assert [p.get("bbox") for p in body["poses"]] == [boxes[0], None, boxes[2]]
    assert "bbox" not in body["poses"][1]
    req = pb_request(frame)
    assert [p.HasField("bbox") for p in req.poses] == [True, False, True]
    b = req.poses[2].bbox
    assert (b.x_min, b.y_min, b.x_max, b.y_max) == (5.5, 6.0, 50.0, 60.25)
    # without boxes nothing is sent for them
    plain = to_frame(poses)
    assert plain.boxes is None
    assert all("bbox" not in p for p in http_body(plain)["poses"])
    assert not any(p.HasField("bbox") for p in pb_request(plain).poses)


def test_a_detectors_result_brings_its_own_boxes() -> None:
    poses = _poses(n=2)
    xyxy = np.array([[40.0, 45.0, 410.0, 420.0], [30.0, 35.0, 300.0, 330.0]], np.float32)
    xy, conf = poses[..., :2], poses[..., 2]
    person = {"keypoints": xy[0].tolist(), "keypoint_scores": conf[0].tolist()}
    results = [
        UltralyticsResultsStandIn(xy, conf, xyxy),
        [UltralyticsResultsStandIn(xy, conf, xyxy)],
        MmposeDataSampleStandIn(xy, conf, xyxy),
        [
            MmposeDataSampleStandIn(xy[i : i + 1], conf[i : i + 1], xyxy[i : i + 1])
            for i in range(2)
        ],
        MmposeInstanceDataStandIn(xy, conf, xyxy),
        [{**person, "bbox": [xyxy[0].tolist()]}, {**person, "bbox": [xyxy[1].tolist()]}],
    ]
    for result in results:
        frame = to_frame(result)
        assert frame.boxes is not None, result
        np.testing.assert_array_equal(frame.boxes, xyxy.astype(np.float64))
    # boxes given win over the detector's; without any, none are sent
    mine = np.array([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]])
    np.testing.assert_array_equal(to_frame(results[0], boxes=mine).boxes, mine)
    assert to_frame(UltralyticsResultsStandIn(xy, conf)).boxes is None
    assert to_frame(MmposeDataSampleStandIn(xy, conf)).boxes is None
    assert to_frame([person, {**person, "bbox": [xyxy[1].tolist()]}]).boxes is None  # not every one
    with pytest.raises(InputError) as e:
        to_frame([{**person, "bbox": [1.0, 2.0, 3.0]}])
    assert e.value.field == "poses[0].bbox", e.value
    with pytest.raises(InputError) as e:
        to_frame(MmposeDataSampleStandIn(xy, conf, np.zeros((2, 5))))
    assert e.value.field == "pred_instances.bboxes", e.value


def test_a_frame_is_taken_as_it_is() -> None:
    frame = to_frame(_poses(n=2), boxes=[[1.0, 2.0, 3.0, 4.0], [np.nan] * 4], min_confidence=0.5)
    assert to_frame(frame) is frame
    assert to_frame(frame, layout="coco17", min_confidence=0.0) is frame
    with pytest.raises(InputError, match="carries its own"):
        to_frame(frame, boxes=[[1.0, 2.0, 3.0, 4.0]] * 2)


@pytest.mark.parametrize(
    ("boxes", "field", "says"),
    [
        (np.zeros((2, 4)), "boxes", "needs shape (N, 4) = (3, 4)"),
        (np.zeros((3, 5)), "boxes", "needs shape (N, 4) = (3, 4)"),
        ([[1, 2, 3, 4], [1, np.nan, 3, 4], [1, 2, 3, 4]], "boxes[1]", "all NaN for none"),
        ([[1, 2, 3, 4], [1, 2, 3, 4], [1, 2, np.inf, 4]], "boxes[2][2]", "finite"),
        ("wide", "boxes", "not an array of numbers"),
    ],
    ids=["too few rows", "five numbers", "partly NaN", "infinite", "not numbers"],
)
def test_boxes_that_cannot_be_sent_name_the_argument(boxes: Any, field: str, says: str) -> None:
    with pytest.raises(InputError) as e:
        to_frame(_poses(n=3), boxes=boxes)
    assert e.value.field == field, e.value
    assert says in str(e.value), e.value
