import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from sdrgain import layouts
from sdrgain import transforms as T

PARTS = T.default_parts()
coords = st.floats(min_value=0.0, max_value=4000.0, allow_nan=False, width=64)


def part_case(n):
    return st.tuples(arrays(np.float64, (3, n, 2), elements=coords), arrays(bool, (3, n)))


@settings(max_examples=200, deadline=None)
@given(part_case(13))
def test_body_round_trip_recovers_every_keypoint(case):
    xy, obs = case
    p = PARTS["body"]
    _, _, frame, _ = T.forward(xy, obs, p)
    usable = (frame.status == T.OK) | (frame.status == T.COMPLETE)
    back = T.inverse(T.normalize_with(xy, frame), frame)
    np.testing.assert_allclose(back[usable], xy[usable], atol=1e-6 * 4000)


@settings(max_examples=200, deadline=None)
@given(part_case(5))
def test_head_rotation_is_rigid_and_invertible(case):
    xy, obs = case
    p = PARTS["head"]
    theta, centre = T.rotation(xy, obs, p.anchors)
    rxy = T.rotate(xy, theta, centre)
    np.testing.assert_allclose(T.unrotate(rxy, theta, centre), xy, atol=1e-8)
    # distances are preserved
    d0 = np.linalg.norm(xy[:, :, None] - xy[:, None], axis=-1)
    d1 = np.linalg.norm(rxy[:, :, None] - rxy[:, None], axis=-1)
    np.testing.assert_allclose(d0, d1, atol=1e-7)
    assert np.all(np.abs(theta) <= np.pi / 2 + 1e-12)


def test_anchor_line_becomes_horizontal_and_back_facing_stays_upright():
    p = PARTS["body"]
    xy = np.zeros((2, 13, 2))
    obs = np.ones((2, 13), bool)
    xy[:, :, 1] = np.linspace(0, 300, 13)  # head above feet (image y grows downward)
    # person 0 faces the camera: right shoulder at the left of the image
    xy[0, 1], xy[0, 4] = (100, 10), (160, 40)
    # person 1 seen from behind: right shoulder at the right
    xy[1, 1], xy[1, 4] = (160, 40), (100, 10)
    theta, centre = T.rotation(xy, obs, p.anchors)
    rxy = T.rotate(xy, theta, centre)
    np.testing.assert_allclose(rxy[:, 4, 1], 0.0, atol=1e-9)
    # acute angle: the feet stay below the shoulders in both (no upside-down flip)
    assert np.all(rxy[:, -1, 1] > rxy[:, 1, 1])


def test_missing_anchor_means_no_rotation():
    p = PARTS["head"]
    xy = np.random.default_rng(0).uniform(0, 500, (4, 5, 2))
    obs = np.ones((4, 5), bool)
    obs[0, 3] = False  # r_ear missing
    obs[1, 4] = False  # l_ear missing
    xy[2, 4] = xy[2, 3]  # coincident anchors
    theta, centre = T.rotation(xy, obs, p.anchors)
    assert np.all(theta[:3] == 0) and np.all(centre[:3] == 0)
    assert theta[3] != 0


def test_status_too_few_and_degenerate():
    p = PARTS["head"]
    xy = np.random.default_rng(1).uniform(100, 200, (4, 5, 2))
    obs = np.ones((4, 5), bool)
    obs[0] = [False, False, False, False, True]  # one observed < min_observed 2
    obs[1] = [True, True, True, False, False]
    xy[1, :3] = xy[1, 0]  # three observed at one point: extent 0
    obs[2, 0] = False  # ordinary
    _, _, frame, _ = T.forward(xy, obs, p)
    assert list(frame.status) == [T.TOO_FEW_OBSERVED, T.DEGENERATE, T.OK, T.COMPLETE]
    assert np.all(np.isfinite(frame.origin)) and np.all(frame.scale > 0)


def test_observed_box_is_centred_and_hidden_is_reachable():
    p = PARTS["body"]
    xy = np.random.default_rng(2).uniform(0, 300, (50, 13, 2))
    obs = np.random.default_rng(3).random((50, 13)) > 0.3
    norm, mask, frame, _ = T.forward(xy, obs, p)
    ok = frame.status == T.OK
    vals = norm[ok][mask[ok] == 1]
    lo, hi = 0.5 - 0.5 / p.span, 0.5 + 0.5 / p.span
    assert vals.min() >= lo - 1e-9 and vals.max() <= hi + 1e-9
    assert np.all(norm[mask == 0] == 0)


def test_merge_keeps_observed_exactly():
    xy = np.random.default_rng(4).uniform(0, 1000, (5, 13, 2))
    obs = np.random.default_rng(5).random((5, 13)) > 0.5
    status = np.array([T.OK, T.OK, T.TOO_FEW_OBSERVED, T.DEGENERATE, T.COMPLETE])
    fake = np.full_like(xy, -7.0)
    out, filled, after = T.merge(xy, obs, fake, status)
    assert np.array_equal(out[obs], xy[obs])
    assert not filled[2:].any()
    assert np.array_equal(filled[:2], ~obs[:2])
    assert np.all(out[filled] == -7.0)


def test_paper_mode_maps_complete_pose_onto_unit_interval():
    p = PARTS["body"]
    xy = np.random.default_rng(6).uniform(0, 300, (20, 13, 2))
    obs = np.random.default_rng(7).random((20, 13)) > 0.2
    _, _, frame, _ = T.forward(xy, obs, p, mode="paper")
    full = T.normalize_with(xy, frame)
    assert full.min() >= -1e-12 and full.max() <= 1 + 1e-12


@settings(max_examples=100, deadline=None)
@given(arrays(np.float64, (4, 17, 2), elements=coords), arrays(bool, (4, 17)))
def test_coco17_neck_only_from_both_shoulders(xy, obs):
    out_xy, out_obs = layouts.to_openpose18(xy, obs, "coco17")
    both = obs[:, 5] & obs[:, 6]
    assert np.array_equal(out_obs[:, 1], both)
    np.testing.assert_allclose(out_xy[both, 1], 0.5 * (xy[both, 5] + xy[both, 6]))
    # every other keypoint is a relabelling
    src = layouts.source_index("coco17")
    for i, s in enumerate(src):
        if s is not None:
            assert np.array_equal(out_obs[:, i], obs[:, s])
            assert np.array_equal(out_xy[:, i], xy[:, s])


def test_body25_mapping_by_name():
    src = layouts.source_index("body25")
    assert [layouts.BODY25[s] for s in src] == list(layouts.OPENPOSE18)
