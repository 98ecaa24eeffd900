import json

import numpy as np
import pytest

from sdrgain import data, layouts


def test_coco_loader_reads_gz_and_plain(coco_file, coco_doc, tmp_path):
    gz = data.load_coco(coco_file)
    plain_path = tmp_path / "person_keypoints_small.json"
    plain_path.write_text(json.dumps(coco_doc))
    plain = data.load_coco(plain_path)
    assert len(gz) == len(plain) == sum(a["num_keypoints"] > 0 for a in coco_doc["annotations"])
    assert np.array_equal(gz.xy, plain.xy) and np.array_equal(gz.obs, plain.obs)


def test_coco_loader_reads_official_superset(coco_doc, tmp_path):
    """The official file has segmentation/area and crowd annotations; crowds are skipped."""
    doc = json.loads(json.dumps(coco_doc))
    for a in doc["annotations"]:
        a["segmentation"] = [[0, 0, 1, 1, 2, 2]]
        a["area"] = 10.0
    doc["annotations"][0]["iscrowd"] = 1
    path = tmp_path / "official.json"
    path.write_text(json.dumps(doc))
    poses = data.load_coco(path)
    assert len(poses) == len(coco_doc["annotations"]) - 1


def test_coco_to_openpose18_values(coco_doc, real_poses):
    a = coco_doc["annotations"][0]
    kp = np.array(a["keypoints"], dtype=float).reshape(17, 3)
    p = 0
    # nose, right shoulder, left ear go to their OpenPose slots
    assert tuple(real_poses.xy[p, 0]) == tuple(kp[0, :2])
    assert tuple(real_poses.xy[p, 2]) == tuple(kp[6, :2])
    assert tuple(real_poses.xy[p, 17]) == tuple(kp[3, :2])
    if kp[5, 2] > 0 and kp[6, 2] > 0:
        assert real_poses.obs[p, 1]
        np.testing.assert_allclose(real_poses.xy[p, 1], (kp[5, :2] + kp[6, :2]) / 2)


@pytest.mark.parametrize("layout", ["openpose18", "body25"])
def test_openpose_loader(layout, complete_poses, tmp_path):
    """Writes real poses the way OpenPose does (unlisted keypoints as 0,0,0) and reads them back."""
    names = layouts.LAYOUTS[layout]
    people = []
    for i in range(5):
        flat = []
        for n in names:
            if n in layouts.OP18_INDEX and not (i == 0 and n == "l_knee"):
                x, y = complete_poses.xy[i, layouts.OP18_INDEX[n]]
                flat += [float(x), float(y), 0.8]
            else:
                flat += [0.0, 0.0, 0.0]
        people.append({"person_id": [-1], "pose_keypoints_2d": flat})
    path = tmp_path / "frame_000000000000_keypoints.json"
    path.write_text(json.dumps({"version": 1.3, "people": people}))
    poses = data.load_openpose(path, layout)
    assert len(poses) == 5
    assert not poses.obs[0, layouts.OP18_INDEX["l_knee"]] and poses.obs[1:].all()
    np.testing.assert_allclose(poses.xy[1:], complete_poses.xy[1:5])


def test_openpose_loader_rejects_wrong_length(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"people": [{"pose_keypoints_2d": [1.0, 2.0, 0.5]}]}))
    with pytest.raises(ValueError, match="pose_keypoints_2d has 3 values"):
        data.load_openpose(path, "body25")


def test_split_is_seeded_disjoint_and_recorded(real_poses):
    a = data.split(real_poses, seed=3)
    b = data.split(real_poses, seed=3)
    c = data.split(real_poses, seed=4)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a[1], c[1])
    train, test = a
    assert len(np.intersect1d(train, test)) == 0 and len(train) + len(test) == len(real_poses)
    # by image: a fifth of the images, every person of an image on one side
    images = np.unique(real_poses.image)
    assert abs(len(np.unique(real_poses.image[test])) / len(images) - 0.2) < 0.01
    assert not set(real_poses.image[train]) & set(real_poses.image[test])
    rec = data.split_record(real_poses, train, test, 3)
    assert rec["train"] == len(train) and len(rec["test_ids_sha256"]) == 64 and rec["by"] == "image"
    # without image ids (OpenPose files) every person is its own unit
    no_images = data.Poses(real_poses.xy, real_poses.obs, real_poses.ids, "x")
    tr, te = data.split(no_images, seed=3)
    assert abs(len(te) / len(real_poses) - 0.2) < 0.01
