import argparse
import gzip
import json
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import SHARED_DATA
from sdrgain import baselines as B
from sdrgain import evaluate as EV
from sdrgain import export as E
from sdrgain import pipeline as PL
from sdrgain import transforms as T

MODEL = Path(__file__).resolve().parents[2] / "models" / "sdr-gain-coco"
PARTS = T.default_parts()


# ----------------------------------------------------------------------------- metrics


def test_pixel_errors_are_divided_by_each_persons_diagonal():
    true = np.zeros((2, 18, 2))
    pred = true.copy()
    pred[0, 3] = (3.0, 4.0)  # 5 px off
    pred[1, 7] = (6.0, 8.0)  # 10 px off
    err = EV.pixel_errors(pred, true, np.array([10.0, 100.0]))
    assert err.shape == (2, 18)
    assert err[0, 3] == pytest.approx(0.5) and err[1, 7] == pytest.approx(0.1)
    assert np.count_nonzero(err) == 2


def test_pixel_summary_counts_only_selected_keypoints_and_pck_is_inclusive():
    err = np.array([[0.05, 0.1, 0.2, 9.0]])
    sel = np.array([[True, True, True, False]])  # the 9.0 is not scored
    s = EV.pixel_summary(err, sel)
    assert s["n"] == 3
    assert s["mean_err"] == pytest.approx(0.35 / 3)
    assert s["pck@0.05"] == pytest.approx(1 / 3)
    assert s["pck@0.1"] == pytest.approx(2 / 3)
    empty = EV.pixel_summary(err, np.zeros_like(sel))
    assert empty["n"] == 0 and np.isnan(empty["mean_err"]) and np.isnan(empty["pck@0.1"])


def test_rmse_uses_hidden_entries_only_and_pools_entries_not_parts():
    truth = np.zeros((2, 4))
    mask = np.array([[1, 0, 1, 1], [0, 0, 1, 1]], dtype=np.float32)
    out = np.where(mask > 0, 100.0, 0.0)  # wrong on every observed entry: must not count
    out[0, 1], out[1, 0], out[1, 1] = 3.0, 0.0, 3.0
    sse, n = EV.hidden_sse(out, truth, mask)
    assert (sse, n) == (18.0, 3)
    r = EV.rmse_parts({"head": (18.0, 3), "body": (0.0, 1)})
    assert r["head"] == pytest.approx(np.sqrt(6.0)) and r["body"] == 0.0
    assert r["pooled"] == pytest.approx(np.sqrt(18.0 / 4))  # not the mean of the two RMSEs
    assert r["hidden_entries"] == 4
    assert np.isnan(EV.rmse_parts({"head": (0.0, 0)})["pooled"])


def test_ratio_says_who_wins():
    assert EV.ratio(0.2, 0.1) == pytest.approx(2.0)
    assert EV.ratio(0.05, 0.1) < 1
    assert np.isnan(EV.ratio(0.1, 0.0)) and np.isnan(EV.ratio(float("nan"), 0.1))
    served = {"A": {"kinds": {k: {"mean_err": 0.1} for k in EV.KINDS}},
              "B": {"kinds": {k: {"mean_err": 0.05 if k == "legs" else 0.2} for k in EV.KINDS}}}
    c = EV.comparison(served, "A")
    assert list(c) == ["B"]
    assert not c["B"]["legs"]["served_wins"] and c["B"]["keypoint"]["served_wins"]


def test_coordinate_mask_is_the_same_for_every_part_structure():
    rng = np.random.default_rng(0)
    coord = rng.random((50, 18, 2)) >= 0.2
    head = EV.coordinate_part_mask(coord, PARTS["head"].indices)
    body = EV.coordinate_part_mask(coord, PARTS["body"].indices)
    whole = EV.coordinate_part_mask(coord, tuple(range(18)))
    assert head.shape == (50, 10) and body.shape == (50, 26) and whole.shape == (50, 36)
    assert (head == 0).sum() + (body == 0).sum() == (whole == 0).sum() == (~coord).sum()
    # r_ear (head position 3) y is entry 5 + 3 of the head vector and 18 + 16 of the whole one
    np.testing.assert_array_equal(head[:, 8], whole[:, 34])
    np.testing.assert_array_equal(body[:, 13 + 4], whole[:, 18 + 5])  # l_shoulder y


def test_joint_normalization_is_optional_and_shares_one_scale():
    xy = np.random.default_rng(1).uniform(0, 300, (20, 13, 2))
    xy[:, :, 1] *= 3  # taller than wide
    obs = np.ones((20, 13), bool)
    _, _, per_axis, _ = T.forward(xy, obs, PARTS["body"], "paper")
    lo, sc = T.full_pose_stats(T.rotate(xy, per_axis.theta, per_axis.centre))
    np.testing.assert_allclose(per_axis.origin, lo)  # default unchanged: per axis
    np.testing.assert_allclose(per_axis.scale, sc)
    _, _, joint, _ = T.forward(xy, obs, PARTS["body"], "paper-joint")
    assert np.all(joint.origin[:, 0] == joint.origin[:, 1]) and np.all(joint.scale[:, 0] == joint.scale[:, 1])
    v = T.normalize_with(xy, joint)
    assert v.min() >= -1e-12 and v.max() <= 1 + 1e-12
    assert np.allclose(T.inverse(v, joint), xy)
    assert not np.allclose(v, T.normalize_with(xy, per_axis))


# ----------------------------------------------------------------------------- plumbing


def _bench(poses, seed=0):
    rng = np.random.default_rng(seed)
    n = len(poses)
    masks = {"keypoint": rng.random((n, 18)) >= 0.3, "legs": EV.M.legs_mask(n), "arm": EV.M.arm_mask(rng, n),
             "real": rng.random((n, 18)) >= 0.5}
    return EV.Bench(poses.xy, poses.bbox_diag(), masks, rng.random((n, 18, 2)) >= 0.2, poses.ids)


def _oracle(bench, part, mode, current):
    """A runner that returns the true normalized vector of the rows the pipeline passes it
    (current["obs"]: the mask the pipeline is running)."""

    def run(values, mask):
        pxy = bench.xy[:, list(part.indices)]
        _, m, frame, _ = T.forward(pxy, current["obs"][:, list(part.indices)], part, mode)
        rows = frame.status == T.OK
        np.testing.assert_array_equal(mask, m[rows])
        return T.normalize_with(pxy, frame)[rows].astype(np.float32)

    return run


def _runs(method, bench, current):
    runs = {}
    for k in EV.KINDS:
        current["obs"] = bench.masks[k]
        runs[k] = (PL.complete(bench.xy, bench.masks[k], method.runners, method.parts, method.mode), 0.0)
    return runs


def test_oracle_scores_zero_and_a_constant_does_not(complete_poses):
    bench = _bench(complete_poses)
    current = {}
    runners = {n: _oracle(bench, p, "observed", current) for n, p in PARTS.items()}
    oracle = EV.Method("oracle", "served", PARTS, "observed", runners)
    runs = _runs(oracle, bench, current)
    ref = {k: runs[k][0].imputed & ~bench.masks[k] for k in EV.KINDS}
    res = EV.evaluate_method(oracle, bench, runs, ref)
    for k in EV.KINDS:
        r = res["kinds"][k]
        assert r["n"] == ref[k].sum() > 0
        assert r["mean_err"] < 1e-5 and r["pck@0.05"] == 1.0
        assert r["rmse"]["pooled"] < 1e-5
        assert r["scored_share"] == 1.0 and 0 < r["coverage"] <= 1
    const = EV.Method("half", "served", PARTS, "observed",
                      {n: (lambda v, m: np.full_like(v, 0.5)) for n in PARTS})
    bad = EV.evaluate_method(const, bench, EV.run_kinds(const, bench), ref)
    assert all(bad["kinds"][k]["mean_err"] > 0.01 for k in EV.KINDS)
    assert all(bad["kinds"][k]["n"] == res["kinds"][k]["n"] for k in EV.KINDS)  # the same keypoints


def test_a_method_that_declines_is_scored_on_fewer_keypoints(complete_poses):
    bench = _bench(complete_poses)
    picky = {n: T.PartParams(p.name, p.indices, p.anchors, p.span, p.n - 1, p.min_extent_px) for n, p in PARTS.items()}
    mean = EV.Method("mean", "served", PARTS, "observed", {n: (lambda v, m: np.full_like(v, 0.5)) for n in PARTS})
    runs = EV.run_kinds(mean, bench)
    ref = {k: runs[k][0].imputed & ~bench.masks[k] for k in EV.KINDS}
    p2 = EV.Method("picky", "served", picky, "observed", mean.runners)
    res = EV.evaluate_method(p2, bench, EV.run_kinds(p2, bench), ref)
    assert res["kinds"]["keypoint"]["scored_share"] < 1.0
    assert res["kinds"]["keypoint"]["n"] < ref["keypoint"].sum()


def test_paper_rmse_of_an_oracle_is_zero(complete_poses):
    bench = _bench(complete_poses)

    def oracle(part):
        def run(values, mask):
            pxy = bench.xy[:, list(part.indices)]
            _, _, frame, _ = T.forward(pxy, np.ones(pxy.shape[:2], bool), part, "paper")
            truth = T.normalize_with(pxy, frame)
            full = EV.coordinate_part_mask(bench.coord, part.indices)
            rows = full.min(axis=1) < 1
            np.testing.assert_array_equal(mask, full[rows])
            return truth[rows].astype(np.float32)
        return run

    m = EV.Method("oracle", "paper", PARTS, "paper", {n: oracle(p) for n, p in PARTS.items()})
    r = EV.coordinate_rmse(m, bench)
    assert r["pooled"] < 1e-6 and r["hidden_entries"] == (~bench.coord).sum()


def test_baselines_keep_observed_entries_and_fill_the_rest():
    rng = np.random.default_rng(0)
    truth = rng.random((200, 10))
    masked = np.where(rng.random(truth.shape) < 0.3, np.nan, truth)
    values = truth[:20].astype(np.float32)
    mask = (rng.random((20, 10)) > 0.3).astype(np.float32)
    mask[0] = 0  # nothing observed in one row
    for model in (B.MeanImputer(), B.KNN(5), B.MissForest(3, 4, 2)):
        model.fit(masked, truth)
        out = model(values * mask, mask)
        assert out.dtype == np.float32 and out.shape == values.shape and np.all(np.isfinite(out))
        np.testing.assert_array_equal(out[mask > 0], (values * mask)[mask > 0])
    knn = B.KNN(1).fit(masked, truth)  # donors are the complete rows: a known row comes back exactly
    out = knn(values, (np.arange(10) % 2 == 0)[None].repeat(20, 0).astype(np.float32))
    np.testing.assert_allclose(out, values, atol=1e-6)
    mean = B.MeanImputer().fit(masked, truth)
    np.testing.assert_allclose(mean(values, np.zeros_like(values)), np.tile(truth.mean(0), (20, 1)), rtol=1e-6)


def test_pypots_configs_satisfy_their_constraints():
    for d in (10, 26, 36):
        for kind in B.PYPOTS_MODELS:
            c = B.pypots_config(kind, d)
            assert c["n_steps"] > 1 and c["n_steps"] * c["n_features"] == d
        r = B.pypots_config("Reformer", d)
        assert r["n_steps"] % (2 * r["bucket_size"]) == 0
    with pytest.raises(ValueError):
        B.pypots_config("Transformer", 1)


def test_pypots_series_layout_is_x_half_then_y_half():
    m = B.PyPOTSImputer("Transformer", 10, epochs=1)
    X = np.arange(20, dtype=float).reshape(2, 10)
    s = m._series(X)
    assert s.shape == (2, 2, 5)
    np.testing.assert_array_equal(s[0, 0], X[0, :5])  # step 0: the x of the 5 keypoints
    np.testing.assert_array_equal(s[0, 1], X[0, 5:])  # step 1: their y
    np.testing.assert_array_equal(s.reshape(2, 10), X)


# ----------------------------------------------------------------------------- the command


@pytest.fixture(scope="module")
def subset_file(tmp_path_factory):
    """The first 3000 persons of the shared COCO file: ~170 complete ones, ~35 in the test split."""
    with gzip.open(SHARED_DATA, "rt") as f:
        doc = json.load(f)
    anns = doc["annotations"][:3000]
    ids = {a["image_id"] for a in anns}
    small = {"images": [i for i in doc["images"] if i["id"] in ids], "annotations": anns,
             "categories": doc["categories"]}
    path = tmp_path_factory.mktemp("coco-eval") / "person_keypoints_subset.json.gz"
    with gzip.open(path, "wt") as f:
        json.dump(small, f)
    return path


@pytest.mark.skipif(not (MODEL / "manifest.json").exists(), reason="no shipped model")
def test_evaluate_quick_writes_the_report(subset_file, tmp_path):
    args = argparse.Namespace(data=subset_file, split_seed=0, model=MODEL, out=tmp_path, quick=True)
    t0 = time.time()
    assert EV.main(args) == 0
    seconds = time.time() - t0
    doc = json.loads((tmp_path / "evaluation.json").read_text())
    md = (tmp_path / "evaluation.md").read_text()
    for f in ("error_by_mask.png", "error_by_keypoint.png"):
        assert (tmp_path / f).stat().st_size > 1000
    served = doc["served"]
    assert list(served)[0] == "SDR-GAIN (served model)"
    assert set(served) == {"SDR-GAIN (served model)", "GAIN (vanilla)", "Mean", "k-NN", "MissForest",
                           "Transformer", "Reformer", "Pyraformer", "Crossformer"}
    assert {"SDR-GAIN (paper protocol)", EV.RECIPE_ROW, EV.ABLATION_BASE, EV.GAIN_ABLATION, "w/o separation", "w/o DR", "w/o rotation", "MSE & Res (both parts)",
            "Huber w/o Res (both parts)", "GAIN (w/o S, R, DR; MSE, no Res)", "k-NN", "Crossformer"} <= set(doc["paper"])
    n_scored = {k: served["SDR-GAIN (served model)"]["kinds"][k]["n"] for k in EV.KINDS}
    assert all(v > 0 for v in n_scored.values())
    for name, r in {**served, **doc["paper"]}.items():
        for k in EV.KINDS:
            assert r["kinds"][k]["n"] <= n_scored[k], name  # never more than the served set
            assert r["kinds"][k]["mean_err"] is not None and r["kinds"][k]["mean_err"] >= 0, (name, k)
    for name, r in doc["paper"].items():
        assert r["coordinate"]["pooled"] is not None and r["coordinate"]["pooled"] > 0, name
    assert set(doc["comparison"]) == set(served) - {"SDR-GAIN (served model)"}
    assert "## Headline" in md and "| SDR-GAIN (served model) |" in md and "0.0225" in md
    assert "python -m sdrgain evaluate --quick" in doc["command"]
    print(f"quick evaluation: {seconds:.1f} s")

    # the manifest keeps the headline of the report
    import shutil

    copy = tmp_path / "model"
    shutil.copytree(MODEL, copy)
    E.record_evaluation(copy, EV.headline(doc))
    kept = json.loads((copy / "manifest.json").read_text())["evaluation"]
    assert kept["pixel_error_over_bbox_diagonal"]["legs"] == served["SDR-GAIN (served model)"]["kinds"]["legs"]["mean_err"]
    assert kept["paper_protocol_rmse"] == doc["paper"][EV.RECIPE_ROW]["coordinate"]["pooled"]
    assert kept["paper_protocol_rmse_paper_defaults"] == doc["paper"]["SDR-GAIN (paper protocol)"]["coordinate"]["pooled"]
    # the served recipe under the paper protocol is the manifest's, with the paper's masks
    rec = doc["paper"][EV.RECIPE_ROW]["info"]["body"]["config"]
    shipped = json.loads((MODEL / "manifest.json").read_text())["training"]["body"]["config"]
    assert rec["mask"] == "coordinate" and rec["protocol"] == "paper"
    assert {k: rec[k] for k in ("hidden", "hidden_weight", "batch_size")} == {k: shipped[k] for k in ("hidden", "hidden_weight", "batch_size")}
    assert json.loads((copy / "manifest.json").read_text())["parts"] == json.loads((MODEL / "manifest.json").read_text())["parts"]


def test_served_recipe_drops_what_belongs_to_the_served_protocol():
    training = {"body": {"config": {"part": "body", "protocol": "observed", "mask": "mixture", "mix": {"keypoint": 1.0},
                                    "flip": 0.5, "seed": 3, "threads": 1, "hidden": 64, "iterations": 40000,
                                    "hidden_weight": 100.0}}}
    assert EV.served_recipe(training) == {"body": {"hidden": 64, "iterations": 40000, "hidden_weight": 100.0}}
    assert EV.served_recipe(training, iterations=40)["body"]["iterations"] == 40
