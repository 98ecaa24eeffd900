import gzip
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED_DATA = ROOT.parents[1] / "shared" / "data" / "person_keypoints_train2017.json.gz"


@pytest.fixture(scope="session")
def coco_doc():
    """A small real COCO document: the first 400 persons of the shared train file."""
    with gzip.open(SHARED_DATA, "rt") as f:
        doc = json.load(f)
    anns = doc["annotations"][:400]
    ids = {a["image_id"] for a in anns}
    return {"info": doc.get("info", {}), "images": [i for i in doc["images"] if i["id"] in ids],
            "annotations": anns, "categories": doc["categories"]}


@pytest.fixture(scope="session")
def coco_file(tmp_path_factory, coco_doc):
    path = tmp_path_factory.mktemp("coco") / "person_keypoints_small.json.gz"
    with gzip.open(path, "wt") as f:
        json.dump(coco_doc, f)
    return path


@pytest.fixture(scope="session")
def real_poses(coco_file):
    from sdrgain import data

    return data.load_coco(coco_file)


@pytest.fixture(scope="session")
def complete_poses(real_poses):
    return real_poses.subset(real_poses.complete())


@pytest.fixture
def rng():
    return np.random.default_rng(0)
