import json

import numpy as np
import onnx
import pytest
import torch

from sdrgain import export as E
from sdrgain import fixtures as FX
from sdrgain import masks as M
from sdrgain import pipeline as PL
from sdrgain import transforms as T
from sdrgain.model import Folded
from sdrgain.train import Sampler, TrainConfig, runner, train

PARTS = T.default_parts()


def tiny(pool, part="body", checkpoints=None, **kw):
    cfg = TrainConfig(part=part, iterations=kw.pop("iterations", 300), batch_size=64,
                      hidden_weight=10.0, l1_reduction="mean", **kw)
    patterns = M.real_patterns(pool.obs)
    return train(Sampler(pool.xy, PARTS[part], cfg, patterns, chunk=4096), cfg, progress=False, log_every=10,
                 checkpoints=checkpoints)


def test_training_loss_falls_and_is_reproducible(real_poses):
    pool = real_poses.subset(real_poses.complete(PARTS["body"].indices))
    _, rec = tiny(pool, iterations=600)
    for key in ("loss_obs", "loss_d"):  # G learns to reproduce observed entries; D learns to spot imputed ones
        first = np.mean([h[key] for h in rec["history"][:5]])
        last = np.mean([h[key] for h in rec["history"][-5:]])
        assert last < 0.7 * first, (key, first, last)
    _, again = tiny(pool, iterations=600)
    assert rec["history"] == again["history"]
    assert rec["config"]["hidden"] == 26 and rec["config"]["residual"] is True


def test_foreach_updates_train_the_generator_the_per_tensor_loop_trains(real_poses, monkeypatch):
    # train() asks for foreach updates for speed only: the weights must be the loop's, bit for bit
    pool = real_poses.subset(real_poses.complete(PARTS["body"].indices))
    fast, _ = tiny(pool, iterations=150, lr_final=0.1)
    adam = torch.optim.Adam
    monkeypatch.setattr(torch.optim, "Adam", lambda params, lr, **_: adam(params, lr=lr, foreach=False))
    loop, _ = tiny(pool, iterations=150, lr_final=0.1)
    a, b = fast.state_dict(), loop.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_checkpoints_keep_the_best_scored_generator_and_stop_after_patience(real_poses):
    pool = real_poses.subset(real_poses.complete(PARTS["body"].indices))
    probe = torch.from_numpy(np.random.default_rng(0).random((8, PARTS["body"].d)).astype(np.float32))
    ones = torch.ones_like(probe)
    scores, seen = iter([3.0, 1.0, 2.0, 2.0, 2.0]), []

    def score(served):  # made-up scores; records what each scored generator answers
        with torch.no_grad():
            seen.append(served(probe, ones * (probe > 0.3)).clone())
        return next(scores)

    served, rec = tiny(pool, iterations=100, checkpoints=(5, 2, score))
    # scored after 5 (3.0), 10 (1.0: best), 15 and 20 updates (2.0: two no better, the patience): stop at 20
    assert [c["step"] for c in rec["checkpoints"]] == [5, 10, 15, 20]
    assert rec["kept_step"] == 10 and rec["trained_steps"] == 20
    with torch.no_grad():
        kept = served(probe, ones * (probe > 0.3))
    assert torch.equal(kept, seen[1]) and not torch.equal(kept, seen[3])
    # without a stop, the last generator is scored too and kept when it is the best
    scores, seen = iter([2.0, 1.0]), []
    served, rec = tiny(pool, iterations=10, checkpoints=(5, 3, score))
    assert [c["step"] for c in rec["checkpoints"]] == [5, 10] and rec["kept_step"] == 10 == rec["trained_steps"]


def test_paper_protocol_with_coordinate_masks_trains(real_poses):
    pool = real_poses.subset(real_poses.complete())
    _, rec = tiny(pool, part="head", protocol="paper", mask="coordinate", iterations=50)
    assert rec["config"]["residual"] is False
    assert np.isfinite(rec["history"][-1]["loss_g"])


def test_export_parity_manifest_and_fixtures(real_poses, tmp_path):
    records = {}
    for name, p in PARTS.items():
        pool = real_poses.subset(real_poses.complete(p.indices))
        served, rec = tiny(pool, part=name, iterations=30)
        path = tmp_path / f"{name}.onnx"
        E.export_onnx(served, p.d, path)
        assert E.parity(served, path, p.d) <= 1e-5
        model = onnx.load(str(path))
        assert [i.name for i in model.graph.input] == ["features"]
        assert [o.name for o in model.graph.output] == ["estimate"]
        dim = model.graph.input[0].type.tensor_type.shape.dim
        assert dim[0].dim_param == "N" and dim[1].dim_value == 2 * p.d
        dim = model.graph.output[0].type.tensor_type.shape.dim
        assert dim[0].dim_param == "N" and dim[1].dim_value == p.d
        # the batch axis is dynamic: 1 and 7 rows both run
        for n in (1, 7):
            out = E.ort_runner(path)(np.zeros((n, p.d), np.float32), np.ones((n, p.d), np.float32))
            assert out.shape == (n, p.d)
        del rec["history"]
        records[name] = rec
    info = {"source": "test", "sha256": "0" * 64, "split": {}}
    manifest = E.write_manifest(tmp_path, "tiny", "0.0.1", PARTS, records, info, 0.005)
    assert manifest["parts"][1]["anchors"] == [2, 5]
    assert E.load_parts(json.loads((tmp_path / "manifest.json").read_text()))["head"] == PARTS["head"]

    out = tmp_path / "golden.json"
    n = FX.write(tmp_path, out, real_poses.xy, real_poses.obs, M.real_patterns(real_poses.obs), n=40)
    doc = json.loads(out.read_text())
    assert n == 40 and len(doc["cases"]) == 40
    statuses = {c["parts"]["head"]["status"] for c in doc["cases"]}
    assert {"imputed", "complete", "too_few_observed", "degenerate_extent"} <= statuses
    for case in doc["cases"]:
        for j, kp in enumerate(case["keypoints"]):
            done = case["completed"][j]
            if kp is not None and kp[2] > 0:
                assert done == kp[:2], "observed keypoints come back exactly"
                assert not case["imputed"][j]
            elif case["imputed"][j]:
                assert done is not None
        # the final pose follows from the recorded intermediates
        for name, p in PARTS.items():
            part = case["parts"][name]
            if part["status"] != "imputed":
                assert part["model_output"] is None
                continue
            frame = T.Frame(np.array([part["theta"]]), np.array([part["centre"]]),
                            np.array([part["origin"]]), np.array([part["scale"]]), np.array([T.OK]))
            back = T.inverse(np.array([part["model_output"]]), frame)[0]
            for k, j in enumerate(p.indices):
                if case["imputed"][j]:
                    np.testing.assert_allclose(back[k], case["completed"][j], atol=1e-9)


def test_pipeline_with_torch_and_onnx_runners_agree(real_poses, tmp_path):
    p = PARTS["body"]
    pool = real_poses.subset(real_poses.complete(p.indices))
    served, _ = tiny(pool, iterations=20)
    E.export_onnx(served, p.d, tmp_path / "body.onnx")
    obs = M.keypoint_mask(np.random.default_rng(0), len(pool), 0.3) & pool.obs
    a = PL.complete(pool.xy, obs, {"body": runner(served)}, {"body": p})
    b = PL.complete(pool.xy, obs, {"body": E.ort_runner(tmp_path / "body.onnx")}, {"body": p})
    np.testing.assert_allclose(a.xy, b.xy, atol=1e-3)
    assert np.array_equal(a.imputed, b.imputed)


def test_folded_export_is_the_same_function_with_fewer_nodes(real_poses, tmp_path):
    for name, p in PARTS.items():
        pool = real_poses.subset(real_poses.complete(p.indices))
        served, rec = tiny(pool, part=name, iterations=20)
        rng = np.random.default_rng(1)
        v = torch.from_numpy(rng.random((64, p.d)).astype(np.float32))
        m = torch.from_numpy((rng.random((64, p.d)) > 0.4).astype(np.float32))
        features = torch.from_numpy(E.pack(v.numpy(), m.numpy()))
        with torch.no_grad():
            np.testing.assert_allclose(Folded(served)(features).numpy(), served(v, m).numpy(), atol=1e-5)
        # an unfolded file with the inputs apart (as exported before schema 3) re-exports to the
        # served form, and that form re-exports to itself
        unfolded = tmp_path / f"{name}.onnx"
        torch.onnx.export(served, (v[:2], m[:2]), str(unfolded), input_names=["values", "mask"],
                          output_names=["imputed"], opset_version=E.OPSET, dynamo=False,
                          dynamic_axes={n: {0: "N"} for n in ("values", "mask", "imputed")})
        old_tensors = {"inputs": [{"name": n, "dtype": "float32", "shape": [None, p.d]} for n in ("values", "mask")],
                       "outputs": [{"name": "imputed", "dtype": "float32", "shape": [None, p.d]}]}
        entry = {"name": name, "file": unfolded.name, "sha256": "", "indices": list(p.indices), **old_tensors,
                 "network": {"hidden": rec["config"]["hidden"], "layers": rec["config"]["layers"],
                             "residual": rec["config"]["residual"]},
                 "column_scale": rec["column_scale"]}
        manifest = {"schema_version": 2, "normalization": {"fill": served.fill}, "parts": [entry]}
        (tmp_path / "manifest.json").write_text(json.dumps(manifest))
        before = len(onnx.load(str(unfolded)).graph.node)
        diffs = E.reexport(tmp_path)
        assert diffs[name] <= 1e-5
        graph = onnx.load(str(unfolded)).graph
        assert len(graph.node) < before and [i.name for i in graph.input] == ["features"]
        written = json.loads((tmp_path / "manifest.json").read_text())
        assert written["schema_version"] == E.SCHEMA_VERSION == 3
        assert written["parts"][0]["sha256"] == E.sha256(unfolded)
        assert {k: written["parts"][0][k] for k in ("inputs", "outputs")} == E.tensor_spec(p.d)
        first = unfolded.read_bytes()
        assert E.reexport(tmp_path)[name] <= 1e-5
        assert unfolded.read_bytes() == first  # the same weights, the same file


def test_mirror_swaps_left_and_right_and_negates_x(real_poses):
    from sdrgain.layouts import MIRROR, OP18_INDEX
    from sdrgain.train import mirror

    xy = real_poses.xy[:20]
    rows = np.arange(20) % 2 == 0
    m = mirror(xy, rows)
    np.testing.assert_array_equal(m[~rows], xy[~rows])  # unselected rows untouched
    r, l = OP18_INDEX["r_knee"], OP18_INDEX["l_knee"]
    np.testing.assert_array_equal(m[rows][:, r, 0], -xy[rows][:, l, 0])
    np.testing.assert_array_equal(m[rows][:, r, 1], xy[rows][:, l, 1])
    np.testing.assert_array_equal(m[rows][:, OP18_INDEX["nose"]], xy[rows][:, OP18_INDEX["nose"]] * [-1, 1])
    np.testing.assert_array_equal(mirror(m, rows), xy)  # an involution
    assert sorted(MIRROR) == list(range(18))


def test_mirrored_training_poses_keep_the_sampler_valid(real_poses):
    pool = real_poses.subset(real_poses.complete(PARTS["body"].indices))
    cfg = TrainConfig(part="body", flip=1.0)
    s = Sampler(pool.xy, PARTS["body"], cfg, M.real_patterns(real_poses.obs), chunk=512)
    x, m = s.batch(256)
    assert np.isfinite(x.numpy()).all() and x.shape == (256, 26) and set(np.unique(m.numpy())) <= {0.0, 1.0}


def test_train_command_writes_the_same_model_with_one_or_two_processes(coco_file, tmp_path):
    from sdrgain import cli

    rng = np.random.default_rng(1)
    probe = {n: (rng.random((4, p.d)).astype(np.float32), (rng.random((4, p.d)) > 0.3).astype(np.float32))
             for n, p in PARTS.items()}
    outputs = []
    for jobs in ("1", "2"):
        out, fixtures = tmp_path / f"model-{jobs}", tmp_path / f"golden-{jobs}.json"
        argv = ["train-paper", "--data", str(coco_file), "--out", str(out), "--fixtures", str(fixtures), "--quiet",
                "--fixture-cases", "5", "--iterations", "20", "--batch-size", "32", "--flip", "0.5", "--jobs", jobs]
        assert cli.main(argv) == 0
        manifest = json.loads((out / "manifest.json").read_text())
        assert [p["name"] for p in manifest["parts"]] == ["head", "body"]
        assert manifest["training"]["body"]["config"]["flip"] == 0.5
        assert fixtures.stat().st_size > 1000
        outputs.append({n: E.ort_runner(out / f"{n}.onnx")(*probe[n]) for n in PARTS})
    for n in PARTS:  # same seeds, same model, however the parts were scheduled
        np.testing.assert_allclose(outputs[0][n], outputs[1][n], atol=1e-6)


def test_validate_scores_a_configuration_on_held_out_training_persons(coco_file, tmp_path, capsys):
    from sdrgain import benchmarks as BM
    from sdrgain import cli
    from sdrgain import validate as V
    from sdrgain.data import load_coco

    out = tmp_path / "val.json"
    argv = ["validate-paper", "--data", str(coco_file), "--quiet", "--iterations", "30", "--batch-size", "32",
            "--val-fraction", "0.3", "--repeat", "2", "--baselines", "--quick", "--json", str(out), "--jobs", "1"]
    assert cli.main(argv) == 0
    doc = json.loads(out.read_text())
    ours = "SDR-GAIN paper architecture (this configuration)"
    assert ours in doc["scores"] and any(n.startswith("k-NN") for n in doc["scores"])
    for row in doc["scores"].values():
        assert set(row) == set(BM.KINDS) and all(v > 0 for v in row.values())
    assert f"| {ours} |" in capsys.readouterr().out
    # the held-out persons never overlap the fitted ones (nor their images), and come from the training split only
    poses = load_coco(coco_file)
    train_idx, test_idx = cli.D.split(poses, 0)
    fit, val = V.held_out(poses.subset(train_idx), 0.3, 123)
    assert not set(fit.ids) & set(val.ids) and len(fit) + len(val) == len(train_idx)
    assert not set(fit.image) & set(val.image)
    assert not set(val.ids) & set(poses.subset(test_idx).ids)


def test_train_and_validate_the_whole_pose_model(coco_file, tmp_path, capsys):
    from sdrgain import cli
    from sdrgain import wholepose as W

    out, fixtures = tmp_path / "model", tmp_path / "golden.json"
    small = ["--steps", "40", "--box-steps", "20", "--hidden", "16", "--layers", "2", "--batch-size", "32", "--quiet"]
    assert cli.main(["train", "--data", str(coco_file), "--out", str(out), "--fixtures", str(fixtures),
                     "--fixture-cases", "12", *small]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    part = manifest["parts"][0]
    assert manifest["schema_version"] == 3 and len(manifest["parts"]) == 1
    assert part["name"] == "pose" and part["indices"] == list(range(18)) and part["radius_levels"] == [0.5, 0.9]
    assert part["outputs"] == [{"name": "estimate", "dtype": "float32", "shape": [None, 72]}]
    # the default takes the box: values·mask, mask, box
    assert part["inputs"] == [{"name": "features", "dtype": "float32", "shape": [None, 77]}]
    assert part["sha256"] == E.sha256(out / "pose.onnx")
    assert manifest["training"]["student"]["config"]["hidden"] == 16
    assert manifest["data"]["split"]["by"] == "image" and manifest["training"]["onnx_parity_max_abs"] <= 1e-5
    golden = json.loads(fixtures.read_text())
    assert golden["radius_levels"] == [0.5, 0.9]
    imputed = [c for c in golden["cases"] if c["parts"]["pose"]["status"] == "imputed"]
    assert imputed and all(len(c["parts"]["pose"]["model_radius"]) == 36 for c in imputed)
    for c in imputed:
        for flag, r in zip(c["imputed"], c["radius"]):
            assert (r is not None) == flag and (r is None or 0 < r[0] < r[1])
        assert len(c["parts"]["pose"]["box"]) == 5 and c["parts"]["pose"]["box"][4] == (1.0 if "bbox" in c else 0.0)
    assert any("bbox" in c for c in imputed) and any("bbox" not in c for c in imputed)
    # the same through validate, with a teacher distilled into the student
    js = tmp_path / "val.json"
    assert cli.main(["validate", "--data", str(coco_file), "--val-fraction", "0.3", "--json", str(js),
                     "--teacher-steps", "20", "--teacher-hidden", "16", "--distill", "1.0", *small]) == 0
    doc = json.loads(js.read_text())
    assert set(doc["train_seconds"]) == {"teacher", "student_before_box", "student"}  # the box phase last
    assert set(doc["scores"]["whole-pose (this configuration)"]) == set(W.TRAIN_KINDS) | {"occluded_box"}
    # a data-size ablation: half the fit persons' images, the same validation persons
    half = tmp_path / "half.json"
    assert cli.main(["validate", "--data", str(coco_file), "--val-fraction", "0.3", "--json", str(half),
                     "--fit-share", "0.5", "--teacher-steps", "0", *small]) == 0
    fewer = json.loads(half.read_text())
    assert doc["fit_share"] == 1.0 and fewer["fit_share"] == 0.5
    assert 0.3 * doc["fit_persons"] < fewer["fit_persons"] < 0.7 * doc["fit_persons"]
    for bad in ("0", "1.5", "-0.2"):
        with pytest.raises(SystemExit):
            cli.main(["validate", "--data", str(coco_file), "--fit-share", bad])


def test_served_settings_are_defaults_that_explicit_options_override(monkeypatch):
    from sdrgain import cli

    seen = []
    monkeypatch.setattr(cli, "cmd_train_paper", lambda a: seen.append(a) or 0)
    cli.main(["train-paper", "--served", "--flip", "0", "--hidden-body", "48"])
    cli.main(["train-paper"])
    served, paper = seen
    body, head = cli.config_from(served, "body"), cli.config_from(served, "head")
    assert (body.hidden, body.flip, head.hidden, head.flip) == (48, 0.0, cli.SERVED_HIDDEN["head"], 0.0)
    assert body.iterations == cli.SERVED["iterations"] and body.mix == cli.SERVED["mix"]
    p = cli.config_from(paper, "body")
    assert (p.iterations, p.batch_size, p.hidden, p.hidden_weight, p.flip) == (5000, 128, 0, 0.0, 0.0)


def test_euclidean_hidden_loss_is_the_mean_keypoint_distance_in_normalized_space():
    from sdrgain.train import _euclidean

    width = torch.tensor([2.0, 2.0, 1.0, 1.0])  # 2 keypoints: [x1, x2, y1, y2]
    target = torch.zeros(2, 4)
    pred = torch.tensor([[1.5, 9.0, 4.0, 9.0],  # keypoint 1 hidden: (3, 4) after scaling, distance 5
                         [0.0, 0.5, 0.0, 7.0]])  # only x2 hidden: |0.5 * 2| = 1; y2 observed, ignored
    m = torch.tensor([[0.0, 1.0, 0.0, 1.0],
                      [1.0, 0.0, 1.0, 1.0]])
    assert _euclidean(pred, target, m, width).item() == pytest.approx((5.0 + 1.0) / 2)
