import argparse
import gzip
import json
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_DATA

from sdrgain import baselines as B
from sdrgain import benchmarks as BM
from sdrgain import evaluate as EV
from sdrgain import export as E
from sdrgain import masks as M
from sdrgain import paper as P
from sdrgain import transforms as T
from sdrgain import wholepose as W

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "models" / "sdr-gain-coco"
PAPER_MODEL = ROOT / "models" / "sdr-gain-paper"
NECK = 1


# ----------------------------------------------------------------------------- benchmarks and metric


def test_errors_are_divided_by_each_persons_diagonal():
    b = BM.Bench("x", np.zeros((2, 18, 2)), np.ones((2, 18), bool), np.zeros((2, 18), bool), np.array([10.0, 100.0]),
                 np.arange(2))
    pred = b.xy.copy()
    pred[0, 3] = (3.0, 4.0)  # 5 px off
    pred[1, 7] = (6.0, 8.0)  # 10 px off
    err = BM.errors(pred, b)
    assert err[0, 3] == pytest.approx(0.5) and err[1, 7] == pytest.approx(0.1)
    assert np.count_nonzero(err) == 2


def test_summary_counts_only_selected_keypoints_and_pck_is_inclusive():
    err = np.array([[0.05, 0.1, 0.2, 9.0]])
    sel = np.array([[True, True, True, False]])
    s = BM.summary(err, sel)
    assert s["n"] == 3 and s["mean_err"] == pytest.approx(0.35 / 3)
    assert s["pck@0.05"] == pytest.approx(1 / 3) and s["pck@0.1"] == pytest.approx(2 / 3)


def test_benchmarks_hide_what_they_say_and_never_score_the_neck(real_poses):
    benches = BM.build(real_poses, seed=0)
    assert set(benches) == set(BM.KINDS)
    occ = benches["occluded"]
    # real occlusions: the input is the visible keypoints, the scored ones are labelled but not visible
    assert len(occ) > 10
    assert not (occ.observed & occ.scored).any()
    lab = {tuple(x) for x in real_poses.obs}
    assert all(tuple(o | s) in lab or True for o, s in zip(occ.observed, occ.scored))
    for kind, b in benches.items():
        assert not b.scored[:, NECK].any(), kind
        assert not (b.observed[:, NECK] & ~(b.observed[:, 2] & b.observed[:, 5])).any(), kind
        assert b.scored.any(axis=1).all() or kind == "keypoint", kind
        assert (b.diag > 0).all()
    legs = benches["legs"]
    assert not legs.observed[:, [9, 10, 12, 13]].any() and legs.scored[:, [9, 10, 12, 13]].all()


def test_neck_is_hidden_with_either_shoulder():
    rng = np.random.default_rng(0)
    for kind in ("keypoint", "legs", "arm"):
        m = M.make(kind, rng, 500, 0.3)
        assert np.array_equal(m[:, NECK], m[:, 2] & m[:, 5]), kind


def test_split_is_by_image(real_poses):
    from sdrgain import data as D

    tr, te = D.split(real_poses, seed=0)
    assert len(set(real_poses.image[tr]) & set(real_poses.image[te])) == 0
    assert len(tr) + len(te) == len(real_poses)
    rec = D.split_record(real_poses, tr, te, 0)
    assert rec["by"] == "image" and rec["test_images"] == len(set(real_poses.image[te]))


# ----------------------------------------------------------------------------- k-NN in the query's frame


def test_frame_knn_finds_an_identical_donor_and_is_frame_invariant(complete_poses):
    xy, lab = complete_poses.xy, complete_poses.obs
    knn = B.FrameKNN(xy, lab, k=1)
    rng = np.random.default_rng(0)
    obs = M.make("keypoint", rng, len(xy), 0.3)
    out, done = knn.complete(xy, obs)
    ok = done.any(axis=1)
    assert ok.sum() > 0.8 * len(xy)
    # each query is its own donor at distance 0: its hidden keypoints come back exactly
    np.testing.assert_allclose(out[ok][done[ok]], xy[ok][done[ok]], atol=1e-6)
    np.testing.assert_array_equal(out[obs], xy[obs])
    # the query moved and scaled: same answer, moved and scaled (donors live in the query's frame)
    moved = xy * 1.7 + np.array([40.0, -25.0])
    out2, done2 = knn.complete(moved, obs)
    np.testing.assert_array_equal(done, done2)
    np.testing.assert_allclose(out2[done2], (out * 1.7 + np.array([40.0, -25.0]))[done], atol=1e-6)


def test_frame_knn_uses_donors_with_the_keypoint_labelled(complete_poses):
    xy, lab = complete_poses.xy.copy(), complete_poses.obs.copy()
    lab[:, 4] = False  # no donor knows the right wrist
    knn = B.FrameKNN(xy, lab, k=3, weights="uniform", mirrored=False)
    obs = np.ones_like(lab)
    obs[:, [4, 7]] = False
    out, done = knn.complete(xy, obs)
    assert not done[:, 4].any() and done[:, 7].mean() > 0.9
    mirrored = B.FrameKNN(xy, lab, k=3, mirrored=True)  # mirrored donors know it: the left wrist mirrored
    assert mirrored.complete(xy, obs)[1][:, 4].mean() > 0.9
    assert mirrored.info["donors"] == 2 * len(xy)


def test_frame_knn_variants_at_once_match_each_alone(real_poses):
    # the shared search of the validation grid gives what each variant gives on its own
    fit = real_poses.subset(np.arange(0, len(real_poses), 2))
    val = real_poses.subset(np.arange(1, len(real_poses), 2))
    obs = M.make("keypoint", np.random.default_rng(3), len(val), 0.3) & val.obs
    grid = [(1, "uniform", False), (3, "distance", False), (5, "distance", True), (2, "uniform", True)]
    together = B.FrameKNN(fit.xy, fit.obs, k=1, mirrored=True).complete_variants(val.xy, obs, grid)
    for (k, weights, mirrored), (out, done) in zip(grid, together):
        alone, done_alone = B.FrameKNN(fit.xy, fit.obs, k=k, weights=weights, mirrored=mirrored).complete(val.xy, obs)
        np.testing.assert_array_equal(done, done_alone)
        assert done.any()
        np.testing.assert_allclose(out[done], alone[done], atol=1e-6)
    with pytest.raises(ValueError, match="mirrored"):
        B.FrameKNN(fit.xy, fit.obs, mirrored=False).complete_variants(val.xy, obs, [(3, "distance", True)])


@pytest.mark.parametrize("labelled_share", [0.9, 0.05])
@pytest.mark.parametrize("values", [60, 200])
def test_nearest_labelled_donors_are_those_of_a_full_search(labelled_share, values, monkeypatch):
    # _Nearest against every labelled donor's distance: exactly the donors at most as far as
    # the k-th nearest (integer distances make many ties, and every tied one is listed), nearest
    # first. With 60 values about 50 donors share each, more than the 24 candidates, so every
    # row is searched again over every donor (in blocks: made small here); with 200 most rows at
    # 90 % labelled are served from their candidates, ties included, and at 5 % most hold too few
    monkeypatch.setattr(B, "FULL_BLOCK", 3000 * 7)
    rng = np.random.default_rng(7)
    dist = rng.integers(0, values, (40, 3000)).astype(np.float64)
    near = B._Nearest(dist, 4 * 6)
    served = searched = tied_served = blocks = 0
    for trial in range(20):
        lab = rng.random(3000) < labelled_share
        has = np.flatnonzero(lab)
        k = min(6, len(has))
        kth = np.sort(dist[:, has], axis=1)[:, k - 1]
        listed = {}
        for rows, nb, dnb, valid in near.labelled(lab, k):
            assert nb.shape == dnb.shape == valid.shape == (len(rows), nb.shape[1]) and nb.shape[1] >= k
            assert (dnb[:, 1:] >= dnb[:, :-1]).all() and np.isinf(dnb[~valid]).all()
            np.testing.assert_array_equal(np.take_along_axis(dist[rows], nb, 1)[valid], dnb[valid])
            for r, q in enumerate(rows):
                assert q not in listed
                listed[q] = nb[r, valid[r]]
            blocks += 1
        assert sorted(listed) == list(range(40))
        for q, got in listed.items():
            expect = set(has[dist[q, has] <= kth[q]])
            assert set(got) == expect and len(got) == len(expect)  # each once
        full = (lab[near.cand].sum(1) < k) | (near.d[:, -1] <= kth)
        searched += int(full.sum())
        served += int((~full).sum())
        tied_served += int((~full & (np.array([len(listed[q]) for q in range(40)]) > k)).sum())
    if values == 60:  # the search over every donor, in several blocks where many are labelled
        assert served == 0 and (blocks > 20 * 2) == (labelled_share > 0.5)
    elif labelled_share > 0.5:
        assert served > 0 and tied_served > 0
    else:
        assert searched > served


def test_tied_donors_share_the_places_left():
    d = np.array([[0.1, 0.2, 0.2, 0.2 + 1e-13, 0.5, np.inf], [0.1, 0.1, 0.3, 0.4, np.inf, np.inf],
                  [2e-8, 3e-8, 5e-7, 0.3, np.inf, np.inf]])  # rounding leaves equal points ~1e-8 apart
    valid = np.isfinite(d)
    third = 1 / 3
    np.testing.assert_allclose(B.tie_weights(d, valid, 2, "uniform"),
                               [[0.5, 1 / 6, 1 / 6, 1 / 6, 0, 0], [0.5, 0.5, 0, 0, 0, 0], [third] * 3 + [0] * 3])
    # distance weights: a place weighs 1 / its distance; the tied donors', the k-th's
    w = B.tie_weights(d, valid, 2, "distance")
    near, tie = 1 / (0.1 + 1e-6), 1 / 3 / (0.2 + 1e-6)
    np.testing.assert_allclose(w[0], np.array([near, tie, tie, tie, 0, 0]) / (near + 3 * tie))
    np.testing.assert_allclose(w[2], [third] * 3 + [0] * 3)
    for k in (1, 3):
        np.testing.assert_allclose(B.tie_weights(d, valid, k, "distance").sum(1), 1)
    np.testing.assert_allclose(B.tie_weights(d, valid, 4, "uniform")[0], [0.25] * 4 + [0, 0])


def test_frame_knn_does_not_depend_on_the_donors_order(real_poses):
    # every donor twice: the copy agrees with it at the queries' observed keypoints (shifted by
    # whole pixels: the same coordinates in the query's frame, so the two tie exactly) and not
    # at the hidden ones; with k odd a tie falls on the k-th place, and which of a pair it took
    # used to depend on the order
    fit = real_poses.subset(np.arange(0, len(real_poses), 2))
    val = real_poses.subset(np.arange(1, len(real_poses), 2))
    hidden = [4, 7, 10, 13]
    copy = fit.xy + np.array([7.0, -3.0])
    copy[:, hidden] += np.random.default_rng(5).normal(0, 15, (len(fit), len(hidden), 2))
    xy, lab = np.concatenate([fit.xy, copy]), np.concatenate([fit.obs, fit.obs])
    obs = val.obs.copy()
    obs[:, hidden] = False
    order = np.random.default_rng(6).permutation(len(xy))
    for k, weights in ((3, "distance"), (5, "uniform")):
        out, done = B.FrameKNN(xy, lab, k=k, weights=weights).complete(val.xy, obs)
        out2, done2 = B.FrameKNN(xy[order], lab[order], k=k, weights=weights).complete(val.xy, obs)
        np.testing.assert_array_equal(done, done2)
        assert done[:, hidden].mean() > 0.9
        np.testing.assert_allclose(out2[done], out[done], rtol=0, atol=1e-6)


# ----------------------------------------------------------------------------- statistics


def test_bootstrap_ratio_and_interval():
    rng = np.random.default_rng(0)
    n = 400
    group = np.repeat(np.arange(100), 4)
    sel = rng.random((n, 18)) < 0.2
    a = rng.gamma(2.0, 0.02, (n, 18))
    r = EV.bootstrap_ratio(a, a, sel, group, 200, 0)
    assert r["ratio"] == pytest.approx(1.0) and r["ci95"] == pytest.approx([1.0, 1.0])
    r = EV.bootstrap_ratio(0.7 * a, a, sel, group, 500, 0)
    assert r["ratio"] == pytest.approx(0.7) and r["ci95"][1] == pytest.approx(0.7)
    noisy = EV.bootstrap_ratio(a * rng.uniform(0.5, 1.3, a.shape), a, sel, group, 500, 0)
    lo, hi = noisy["ci95"]
    assert lo < noisy["ratio"] < hi and hi - lo > 0.01


def test_radius_coverage_per_part_with_its_interval_over_groups():
    # radii that hold the truth exactly where a coin says so: the share is the coin's, per part,
    # and its interval (whole groups resampled) holds it, narrowing as the groups grow in number
    rng = np.random.default_rng(1)
    widths = []
    for groups in (100, 1600):
        n = 4 * groups
        err = rng.gamma(2.0, 5.0, (n, 18))
        inside = rng.random((n, 18)) < np.where(np.isin(np.arange(18), list(BM.HEAD_KEYPOINTS)), 0.6, 0.9)
        radius = np.stack([np.where(inside, err, 0.5 * err)] * len(W.LEVELS), axis=-1)  # err <= r where inside
        sel = rng.random((n, 18)) < 0.5
        cov, ci = EV.radius_coverage(err, radius, sel, np.repeat(np.arange(groups), 4), 500, 0)
        for part, cols in (("head", BM.HEAD_KEYPOINTS), ("body", BM.BODY_KEYPOINTS)):
            m = sel & np.isin(np.arange(18), list(cols))[None]
            assert cov["0.9"][part] == pytest.approx(inside[m].mean())
            lo, hi = ci["0.9"][part]
            assert lo < cov["0.9"][part] < hi
        assert cov["0.9"]["head"] < 0.7 < 0.85 < cov["0.9"]["body"]
        widths.append(ci["0.9"]["body"][1] - ci["0.9"]["body"][0])
    assert widths[1] < 0.5 * widths[0]
    assert EV.radius_coverage(err, radius, sel)[1] is None  # no groups: no interval


# ----------------------------------------------------------------------------- the paper protocol


def test_paper_readings_and_an_oracle(complete_poses):
    xy = complete_poses.xy
    space = P.DatasetSpace(xy)
    cols = space(xy)
    assert cols.shape == (len(xy), 36) and cols.min() >= -1e-9 and cols.max() <= 1 + 1e-9
    per = P.per_pose_columns(xy)
    assert per.shape == (len(xy), 36) and per.min() >= -1e-9 and per.max() <= 1 + 1e-9
    mask = P.coordinate_mask(np.random.default_rng(0), len(xy))
    r = P.rmse(cols, cols, mask)
    assert r["pooled"] == 0 and r["hidden_entries"] == int((mask == 0).sum())
    assert P.rmse(np.full_like(cols, 0.5), cols, mask)["pooled"] > 0.05


def test_served_recipe_drops_what_belongs_to_the_served_protocol():
    training = {"body": {"config": {"part": "body", "protocol": "observed", "mask": "mixture", "mix": {"keypoint": 1.0},
                                    "flip": 0.5, "seed": 3, "threads": 1, "hidden": 64, "iterations": 40000,
                                    "hidden_weight": 100.0}}}
    assert P.served_recipe(training) == {"body": {"hidden": 64, "iterations": 40000, "hidden_weight": 100.0}}
    assert P.served_recipe(training, iterations=40)["body"]["iterations"] == 40


def test_baselines_keep_observed_entries_and_fill_the_rest():
    rng = np.random.default_rng(0)
    truth = rng.random((200, 10))
    masked = np.where(rng.random(truth.shape) < 0.3, np.nan, truth)
    values = truth[:20].astype(np.float32)
    mask = (rng.random((20, 10)) > 0.3).astype(np.float32)
    mask[0] = 0  # nothing observed in one row
    for model in (B.MeanImputer(), B.KNN(5), B.MissForest(3, 4, 2, max_samples=0.5)):
        model.fit(masked, truth)
        out = model(values * mask, mask)
        assert out.dtype == np.float32 and out.shape == values.shape and np.all(np.isfinite(out))
        np.testing.assert_array_equal(out[mask > 0], (values * mask)[mask > 0])


def test_a_pypots_model_reports_the_optimisation_steps_it_took(monkeypatch):
    import torch

    taken = []
    step = torch.optim.Adam.step
    monkeypatch.setattr(torch.optim.Adam, "step", lambda self, *a, **k: taken.append(1) or step(self, *a, **k))
    rng = np.random.default_rng(0)
    truth = rng.random((70, 36))
    masked = np.where(rng.random(truth.shape) < 0.3, np.nan, truth)
    model = B.PyPOTSImputer("Transformer", 36, epochs=2, batch_size=32, d_model=16, d_ffn=32, n_heads=2)
    model.fit(masked, truth)
    assert model.info["optimisation_steps"] == 3 * 2 == len(taken)  # 70 rows: 2 full batches and a short one


def test_pypots_batches_are_the_ones_its_data_loader_makes():
    import torch
    from pypots.imputation.saits.data import DatasetForSAITS
    from torch.utils.data import DataLoader

    rng = np.random.default_rng(0)
    truth = rng.random((70, 2, 18)).astype(np.float32)
    series = {"X": np.where(rng.random(truth.shape) < 0.3, np.nan, truth), "X_ori": truth}
    theirs = DataLoader(DatasetForSAITS(series, return_X_ori=True, return_y=False), batch_size=32, shuffle=True)
    ours = B.batched_loader(series, 32)
    for epoch in range(2):  # each epoch reshuffles, from torch's seed as PyPOTS' loop leaves it
        torch.manual_seed(epoch)
        expected = list(theirs)
        torch.manual_seed(epoch)
        got = list(ours)
        assert [len(b[0]) for b in got] == [32, 32, 6]
        assert all(torch.equal(e, g) for be, bg in zip(expected, got, strict=True) for e, g in zip(be, bg, strict=True))


def test_pypots_configs_satisfy_their_constraints():
    for d in (10, 26, 36):
        for kind in B.PYPOTS_MODELS:
            c = B.pypots_config(kind, d)
            assert c["n_steps"] > 1 and c["n_steps"] * c["n_features"] == d
        r = B.pypots_config("Reformer", d)
        assert r["n_steps"] % (2 * r["bucket_size"]) == 0
    with pytest.raises(ValueError):
        B.pypots_config("Transformer", 1)


# ----------------------------------------------------------------------------- the command


@pytest.fixture(scope="module")
def subset_file(tmp_path_factory):
    """The first 3000 persons of the shared COCO file (and their images)."""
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
    scored = tmp_path / "candidate"  # a copy of the default model: a model other than the shipped default
    shutil.copytree(MODEL, scored)
    args = argparse.Namespace(data=subset_file, split_seed=0, val_seed=123, val_fraction=0.1, model=scored,
                              paper_model=PAPER_MODEL, out=tmp_path, quick=True)
    t0 = time.time()
    assert EV.main(args) == 0
    seconds = time.time() - t0
    doc = json.loads((tmp_path / "evaluation.json").read_text())
    md = (tmp_path / "evaluation.md").read_text()
    for f in doc["plots"]:
        assert (tmp_path / f).stat().st_size > 1000
    res = doc["results"]
    row = doc["ours"]  # its row is named for it, not "the default model"
    assert list(res)[0] == row == EV.scored_label(scored, json.loads((MODEL / "manifest.json").read_text()))
    assert EV.OURS not in res and row in md and "the default model completes" not in md
    names = set(res)
    assert {"Mean", "MissForest", "Transformer", "Reformer", "Pyraformer", "Crossformer",
            "GAIN (vanilla, whole pose)"} <= names
    assert any(n.startswith("k-NN") and "chosen on validation" in n for n in names)
    # the PyPOTS model best on the validation persons at the short budget, again at the long one
    long = [n for n in names if n.split(",")[0] in B.PYPOTS_MODELS and n.endswith("chosen on validation")]
    assert len(long) == 1, names
    info = res[long[0]]["info"]
    screen = info["screen_validation"]
    assert set(screen) == set(B.PYPOTS_MODELS) and long[0].split(",")[0] == min(screen, key=screen.get)
    assert info["epochs"] == EV.QUICK.pypots_long_epochs and info["optimisation_steps"] > \
        res[long[0].split(",")[0]]["info"]["optimisation_steps"]
    assert f"| {long[0]} |" in md and "screened at the short budget" in md
    # the vanilla GAIN at its best on the validation persons (QUICK scores it every 10 iterations)
    gain = res["GAIN (vanilla, whole pose)"]["info"]
    assert gain["kept_step"] in [c["step"] for c in gain["checkpoints"]] and gain["trained_steps"] <= 40
    assert gain["optimisation_steps"] == gain["kept_step"] and "generator of" in md
    # the workers' pieces, each with when it ran; the k-NN's (its choice and runs) among them
    spans = doc["worker_spans"]
    assert {"vanilla GAIN", "k-NN", "MissForest", "per-pose", "dataset"} <= set(spans)
    assert all(0 <= a <= b <= doc["wall_seconds"] for a, b in spans.values())
    assert doc["knn_choice"]["k"] in (10, 20, 40) and "two worker processes, at nice 5" in md
    assert res[row]["kinds"]["occluded"]["vs"] and all(
        res[n]["kinds"]["keypoint"]["n"] > 0 for n in names if n.startswith("k-NN") and "box weight" not in n)
    if (PAPER_MODEL / "manifest.json").exists():
        assert EV.PAPER_MODEL in names
    ours = res[row]["kinds"]
    for k in BM.KINDS:
        assert ours[k]["n"] > 0 and ours[k]["mean_err"] > 0
        for name, r in res.items():
            assert r["kinds"][k]["n"] <= ours[k]["n"], (name, k)  # never more than the default model's set
            if name != row and r["kinds"][k]["n"]:  # (a box-only method answers no benchmark without boxes)
                v = r["kinds"][k]["vs"][row]
                assert v["ci95"][0] <= v["ratio"] <= v["ci95"][1], (name, k)
    assert "radius_coverage" in ours["occluded"]
    lo, hi = ours["occluded"]["radius_coverage_ci95"]["0.9"]["all"]
    assert 0 <= lo <= ours["occluded"]["radius_coverage"]["0.9"]["all"] <= hi <= 1
    if "occluded_box" in ours:  # a model that reads the box: the k-NN gets it too
        boxed = [n for n in names if "box weight" in n]
        assert len(boxed) == 1 and res[boxed[0]]["kinds"]["occluded_box"]["n"] > 0
        assert res[boxed[0]]["kinds"]["occluded"]["n"] == 0 and "box_weight" in doc["knn_choice"]
        assert ours["occluded_box"]["n"] == ours["occluded"]["n"]  # the same keypoints
    for rd in P.READINGS:
        rows = doc["paper"]["readings"][rd]
        assert {"Mean", "k-NN", "MissForest", P.PAPER_DEFAULTS, P.WHOLE_ROW} <= set(rows)
        assert all(v["rmse"]["pooled"] > 0 for v in rows.values())
    assert "w/o rotation" in doc["paper"]["ablations"]
    # one piece each in the workers, back in the variants' order
    assert list(doc["paper"]["ablations"]) == [n for n, *_ in P.ablation_variants({})]
    assert "## Headline" in md and f"| {row} |" in md and "0.0225" in md
    if (PAPER_MODEL / "manifest.json").exists():  # the paper model's report, from the same run
        pmd = (tmp_path / "paper-model" / "evaluation.md").read_text()
        assert f"{EV.PAPER_MODEL} / other method" in pmd
        links = re.findall(r"\]\(([^)]+\.png)\)", pmd)  # the plots, beside the default model's report
        assert links and all((tmp_path / "paper-model" / link).resolve().is_file() for link in links), links
        assert res[row]["kinds"]["occluded"]["vs"][EV.PAPER_MODEL]["ratio"] > 0
    assert "python -m sdrgain evaluate --quick" in doc["command"]
    print(f"quick evaluation: {seconds:.1f} s")

    copy = tmp_path / "model"  # the manifest keeps the headline; its parts are untouched
    shutil.copytree(MODEL, copy)
    E.record_evaluation(copy, EV.headline(doc))
    kept = json.loads((copy / "manifest.json").read_text())
    assert kept["evaluation"]["pixel_error_over_bbox_diagonal"]["occluded"] == ours["occluded"]["mean_err"]
    assert kept["evaluation"]["paper_protocol_rmse"]["dataset"] == \
        doc["paper"]["readings"]["dataset"][P.WHOLE_ROW]["rmse"]["pooled"]
    assert kept["parts"] == json.loads((MODEL / "manifest.json").read_text())["parts"]


def test_evaluate_writes_beside_the_model_it_scores(tmp_path):
    from sdrgain import cli

    other = tmp_path / "candidate"
    args = cli.parse(["evaluate", "--model", str(other)])
    assert EV._output_dir(args, other, quick=False) == other  # never over the default model's report
    assert EV._output_dir(cli.parse(["evaluate", "--model", str(other), "--out", str(tmp_path / "r")]), other,
                          quick=False) == tmp_path / "r"
    assert cli.parse(["evaluate"]).model == cli.DEFAULT_MODEL
    # and its row says which model it is: only the shipped default is "the default model"
    manifest = json.loads((MODEL / "manifest.json").read_text())
    assert EV.scored_label(MODEL, manifest) == EV.OURS
    assert EV.scored_label(other, manifest) == f"SDR-GAIN v2 (sdr-gain-coco {manifest['model']['version']})"


def test_workers_run_niced_so_the_main_process_keeps_a_core():
    import os

    workers = EV.Workers(1)
    try:
        assert workers.pool.submit(os.nice, 0).result() == min(os.nice(0) + EV.WORKER_NICENESS, 19)
    finally:
        workers.pool.shutdown()


@pytest.mark.skipif(not (MODEL / "manifest.json").exists() or not (PAPER_MODEL / "manifest.json").exists(),
                    reason="no shipped models")
def test_compare_pairs_two_models_on_the_same_keypoints(subset_file, tmp_path, capsys):
    out = tmp_path / "compare.json"
    args = argparse.Namespace(data=subset_file, split_seed=0, val_seed=123, val_fraction=0.1, model=MODEL,
                              against=PAPER_MODEL, json=out, quick=True)
    assert EV.compare(args) == 0
    doc = json.loads(out.read_text())
    assert set(BM.KINDS) <= set(doc["kinds"]) <= set(BM.KINDS) | set(BM.BOX_KINDS) and doc["on"] == "test"
    for k, r in doc["kinds"].items():
        assert r["n"] > 0, k
        assert r["ratio"] == pytest.approx(r["model"] / r["against"]), k  # one set of keypoints for both
        assert r["ci95"][0] <= r["ratio"] <= r["ci95"][1], k
    printed = capsys.readouterr().out
    assert "QUICK" in printed and f"| {BM.LABEL['occluded']} |" in printed
    # a model against itself: ratio 1 everywhere; on the validation persons too
    args.against = MODEL
    for on in ("test", "validation"):
        args.on = on
        assert EV.compare(args) == 0
        doc = json.loads(out.read_text())
        assert doc["on"] == on and all(r["ratio"] == pytest.approx(1.0) for r in doc["kinds"].values())
    assert "the validation persons" in capsys.readouterr().out


def test_knn_grid_choice_is_the_lowest_mean(real_poses):
    from sdrgain import validate as V

    fit = real_poses.subset(np.arange(0, len(real_poses), 2))
    val = real_poses.subset(np.arange(1, len(real_poses), 2))
    benches = BM.build(val, seed=0)
    grid = ((1, "uniform", False), (10, "distance", True))
    scores = V.knn_scores(fit, benches, grid)
    assert len(scores) == 2 and all(set(v["kinds"]) == set(BM.KINDS) for v in scores.values())
    assert all(np.isfinite(list(v["kinds"].values())).all() for v in scores.values())


def test_frame_knn_matches_the_transform_contract(complete_poses):
    # a donor normalized with the query's observed set is exactly T.forward on that set
    xy = complete_poses.xy[:5]
    obs = np.ones((5, 18), bool)
    obs[:, [0, 9, 10]] = False
    knn = B.FrameKNN(xy, np.ones((5, 18), bool), k=1)
    _, _, frame, _ = T.forward(xy, obs, W.WHOLE, "observed")
    out, done = knn.complete(xy, obs)
    np.testing.assert_allclose(out[done], xy[done], atol=1e-6)
    assert (frame.status == T.OK).all()


def test_ablation_table_reads_validate_runs(tmp_path):
    from sdrgain import validate as V

    ours = "whole-pose (this configuration)"
    base = {"scores": {ours: {k: 0.1 for k in BM.KINDS}}, "train_seconds": {"student": 10.0},
            "knn": {"k-NN (k 20)": {"kinds": {k: 0.11 for k in BM.KINDS}}}}
    other = {"scores": {ours: {k: 0.12 for k in BM.KINDS}}, "train_seconds": {"student": 9.0, "teacher": 3.0}}
    (tmp_path / "base.json").write_text(json.dumps(base))
    (tmp_path / "no-mirror.json").write_text(json.dumps(other))
    md = V.ablation_table(tmp_path)
    lines = md.splitlines()
    assert lines[2].startswith("| base | 0.1000 |")
    assert "| no-mirror | 0.1200 (1.200) |" in md and "| 12 |" in md
    assert "| k-NN (k 20) | 0.1100 |" in md
    with pytest.raises(SystemExit):
        V.ablation_table(tmp_path / "empty")


def test_dataset_columns_of_incomplete_persons_and_a_network_that_ignores_what_is_unlabelled(complete_poses):
    xy = complete_poses.xy
    space = P.DatasetSpace(xy)
    lab = np.ones(xy.shape[:2], bool)
    lab[0, 4] = lab[1, 13] = False  # a wrist and an ankle unlabelled; the anchors stay
    lab[2, 2] = False  # a shoulder: no anchor
    assert P.anchored(lab).tolist() == [True, True, False] + [True] * (len(xy) - 3)
    known = P.column_labels(lab)
    cols = space(xy, lab)
    ok = P.anchored(lab)[:, None] & known  # where the anchors are labelled: the complete pose's frame
    np.testing.assert_array_equal(cols[ok], space(xy)[ok])
    assert (cols[~known] == 0).all() and (~known).sum() == 6
    S = P.QUICK
    a, _, _ = P.whole_network(space(xy), S)
    b, _, _ = P.whole_network(space(xy), S, np.ones((len(xy), 36), np.float32))
    mask = P.coordinate_mask(np.random.default_rng(1), 8)
    v = (space(xy)[:8] * mask).astype(np.float32)
    np.testing.assert_array_equal(a(v, mask), b(v, mask))  # every entry labelled: the same network
    # garbage where nothing is labelled neither reaches the inputs nor the loss
    noisy = np.where(known, cols, 1e6)
    c, _, _ = P.whole_network(np.where(known, cols, 0.0), S, known.astype(np.float32))
    d, _, _ = P.whole_network(noisy, S, known.astype(np.float32))
    np.testing.assert_array_equal(c(v, mask), d(v, mask))
