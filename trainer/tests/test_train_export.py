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


def tiny(pool, part="body", **kw):
    cfg = TrainConfig(part=part, iterations=kw.pop("iterations", 300), batch_size=64,
                      hidden_weight=10.0, l1_reduction="mean", **kw)
    patterns = M.real_patterns(pool.obs)
    return train(Sampler(pool.xy, PARTS[part], cfg, patterns, chunk=4096), cfg, progress=False, log_every=10)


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
        assert [i.name for i in model.graph.input] == ["values", "mask"]
        assert [o.name for o in model.graph.output] == ["imputed"]
        dim = model.graph.input[0].type.tensor_type.shape.dim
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
        with torch.no_grad():
            np.testing.assert_allclose(Folded(served)(v, m).numpy(), served(v, m).numpy(), atol=1e-5)
        # an unfolded file (as exported before folding) re-exports to the folded form
        unfolded = tmp_path / f"{name}.onnx"
        torch.onnx.export(served, (v[:2], m[:2]), str(unfolded), input_names=["values", "mask"],
                          output_names=["imputed"], opset_version=E.OPSET, dynamo=False,
                          dynamic_axes={n: {0: "N"} for n in ("values", "mask", "imputed")})
        entry = {"name": name, "file": unfolded.name, "sha256": "",
                 "network": {"hidden": rec["config"]["hidden"], "layers": rec["config"]["layers"],
                             "residual": rec["config"]["residual"]},
                 "column_scale": rec["column_scale"]}
        manifest = {"normalization": {"fill": served.fill}, "parts": [entry]}
        (tmp_path / "manifest.json").write_text(json.dumps(manifest))
        before = len(onnx.load(str(unfolded)).graph.node)
        diffs = E.reexport(tmp_path)
        assert diffs[name] <= 1e-5
        assert len(onnx.load(str(unfolded)).graph.node) < before
        assert json.loads((tmp_path / "manifest.json").read_text())["parts"][0]["sha256"] == E.sha256(unfolded)
        with pytest.raises(ValueError, match="not an unfolded export"):
            E.reexport(tmp_path)
