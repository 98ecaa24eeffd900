"""The whole-pose model (model v2): training rows, the network, mirroring, calibration, export."""

import json

import numpy as np
import pytest
import torch

from sdrgain import benchmarks as BM
from sdrgain import export as E
from sdrgain import masks as M
from sdrgain import transforms as T
from sdrgain import wholepose as W
from sdrgain.layouts import MIRROR, OP18_INDEX


def tiny_cfg(**kw):
    base = dict(hidden=32, layers=2, steps=300, batch_size=64, lr=3e-3, threads=1)
    base.update(kw)
    return W.WholeConfig(**base)


def test_sampler_rows_hide_labelled_keypoints_and_target_only_them(real_poses):
    cfg = tiny_cfg(flip=0.0)
    s = W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg, chunk=2048)
    s.refill()
    values, mask, truth, target, weight, box = (t.numpy() for t in s.buf)
    assert len(values) > 500
    obs = mask[:, :18] > 0
    assert np.array_equal(mask[:, :18], mask[:, 18:])  # x and y of a keypoint together
    assert not (obs & (target > 0)).any()  # a target is never observed
    assert (target.sum(1) > 0).all()  # every row teaches something
    assert (weight > 0).all() and np.isfinite(truth).all()
    neck, rs, ls = OP18_INDEX["neck"], OP18_INDEX["r_shoulder"], OP18_INDEX["l_shoulder"]
    assert not (obs[:, neck] & ~(obs[:, rs] & obs[:, ls])).any()  # the neck follows the shoulders
    assert np.allclose(values * mask, values)  # missing entries are 0


def test_prefetching_draws_the_same_rows_and_raises_the_samplers_failure(real_poses):
    cfg = tiny_cfg()
    plain = W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg, chunk=256)
    ahead = W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg, chunk=256)
    with ahead.prefetching():  # several chunks: the thread draws them one ahead
        for _ in range(12):
            for a, b in zip(plain.batch(64), ahead.batch(64)):
                assert torch.equal(a, b)
    assert ahead.ahead is None  # the thread is gone, the sampler synchronous again
    broken = W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg, chunk=256)
    broken.cfg = tiny_cfg(mix={"nonsense": 1.0})
    with pytest.raises(RuntimeError, match="background sampler") as e:
        with broken.prefetching():
            broken.batch(64)
    assert "nonsense" in str(e.value.__cause__)
    assert W.spare_core(0) and not W.spare_core(10**6)  # train prefetches only beside a free core


def test_complete_persons_only_still_get_real_pattern_rows(real_poses):
    # the `complete-persons-only` ablation: no incomplete person is kept, so the "real COCO
    # patterns" rows take the shapes of the persons given (not their data)
    cfg = tiny_cfg(min_labelled=18, mix={"real": 1.0})
    s = W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg, chunk=512)
    assert s.lab.all() and len(s.patterns) > 0
    values, mask, truth, target, weight, box = (t.numpy() for t in s.batch(64))
    assert (target.sum(1) > 0).all()


def test_occluded_rows_observe_exactly_the_visible_keypoints(real_poses):
    has = real_poses.occluded().any(1)
    p = real_poses.subset(has)
    cfg = tiny_cfg(flip=0.0, mix={"occluded": 1.0})
    s = W.Sampler(p.xy, p.obs, p.vis, cfg, chunk=1024)
    pick_rng = np.random.default_rng(cfg.seed)
    pick = pick_rng.integers(0, len(s.xy), s.chunk)
    s.refill()
    obs = s.buf[1].numpy()[:, :18] > 0
    target = s.buf[3].numpy() > 0
    vis, lab = M.neck_rule(s.vis[pick]), s.lab[pick]
    # rows that completed (status OK, something to learn) are these persons' own visible / occluded sets
    rows = [i for i in range(len(pick)) if (lab[i] & ~vis[i]).any() and vis[i].sum() >= 3]
    assert len(obs) <= len(pick)
    got = {tuple(o) + tuple(t) for o, t in zip(obs, target)}
    want = {tuple(vis[i]) + tuple(lab[i] & ~vis[i]) for i in rows}
    assert got <= want and len(got) > 0.5 * len(set(want))


def test_training_loss_falls_and_is_reproducible(real_poses):
    cfg = tiny_cfg()
    s = W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg, chunk=4096)
    _, rec = W.train(s, cfg, log_every=50)
    h = rec["history"]
    assert h[-1]["loss_point"] < 0.7 * h[0]["loss_point"]
    _, again = W.train(W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg, chunk=4096), cfg, log_every=50)
    assert [x["loss_point"] for x in again["history"]] == [x["loss_point"] for x in h]


def test_distillation_and_the_adversarial_ablation_run(real_poses):
    tcfg = tiny_cfg(steps=30)
    teacher, _ = W.train(W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, tcfg), tcfg)
    cfg = tiny_cfg(steps=30, distill=1.0, adversarial_weight=0.1)
    net, rec = W.train(W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg), cfg, teacher=teacher)
    assert np.isfinite(rec["history"][-1]["loss_point"]) and rec["config"]["distill"] == 1.0


def _mirror_inputs(values, mask):
    n = values.shape[1] // 2
    perm = list(MIRROR)
    idx = perm + [n + p for p in perm]
    mv = values[:, idx].copy()
    mv[:, :n] = 1.0 - mv[:, :n]
    return mv * mask[:, idx], mask[:, idx], idx


def test_mirror_average_is_the_mean_of_the_pose_and_its_mirror_image():
    torch.manual_seed(0)
    net = W.PoseNet(16, 2).eval()
    rng = np.random.default_rng(0)
    mask = np.repeat((rng.random((8, 18)) > 0.3), 2, axis=1).astype(np.float32)
    values = (rng.random((8, 36)) * mask).astype(np.float32)
    f = np.ones((2, 18))
    plain = W.Exported(net, f, mirror_average=False)
    both = W.Exported(net, f, mirror_average=True)
    with torch.no_grad():
        p1, r1 = (t.numpy() for t in plain(torch.from_numpy(values), torch.from_numpy(mask)))
        mv, mm, idx = _mirror_inputs(values, mask)
        p2, r2 = (t.numpy() for t in plain(torch.from_numpy(mv.astype(np.float32)), torch.from_numpy(mm)))
        pa, ra = (t.numpy() for t in both(torch.from_numpy(values), torch.from_numpy(mask)))
    back = p2.copy()
    back[:, :18] = 1.0 - back[:, :18]
    back = back[:, idx]  # the permutation is its own inverse
    np.testing.assert_allclose(pa, 0.5 * (p1 + back), atol=1e-5)
    rb = r2[:, :18][:, list(MIRROR)]
    np.testing.assert_allclose(ra[:, :18], 0.5 * (r1[:, :18] + rb), rtol=1e-5)
    # a mirrored pose in pixels is the same mirror in normalized space (the transforms commute)
    xy = rng.uniform(0, 200, (8, 18, 2))
    obs = rng.random((8, 18)) > 0.2
    v, m, _, _ = T.forward(xy, obs, W.WHOLE, "observed")
    mxy, (mobs,) = W.mirror(xy, [obs], np.ones(8, bool))
    v2, m2, _, _ = T.forward(mxy, mobs, W.WHOLE, "observed")
    mv, mm, _ = _mirror_inputs(v, m)
    np.testing.assert_allclose(v2, mv, atol=1e-9)
    np.testing.assert_array_equal(m2, mm)


def test_calibration_factors_are_conformal_quantiles():
    rng = np.random.default_rng(0)
    kp = rng.integers(0, 18, 20000)
    scale = rng.uniform(0.5, 2.0, 20000)
    err = scale * rng.gamma(2.0, 1.0, 20000) * (1 + kp / 18)  # each keypoint its own spread
    f = W.calibrate(err, scale, kp)
    assert f.shape == (2, 18) and (f[1] > f[0]).all()
    for li, q in enumerate(W.LEVELS):
        cover = (err <= scale * f[li, kp]).mean()
        assert abs(cover - q) < 0.01
        for j in (0, 17):
            assert abs((err[kp == j] <= scale[kp == j] * f[li, j]).mean() - q) < 0.03
    few = W.calibrate(err[:40], scale[:40], kp[:40])  # too few per keypoint: the pooled factor
    assert np.allclose(few[1], few[1, 0])


def exported(net, tmp_path, stem):
    """(module, its ONNX file, the file's runner) with and without mirror averaging, each file
    checked against PyTorch."""
    for mirror_average in (False, True):
        module = W.Exported(net, np.full((2, 18), 1.5), mirror_average)
        path = tmp_path / f"{stem}-{mirror_average}.onnx"
        E.export_whole(module, 36, path)
        assert E.parity_whole(module, path, 36) <= 1e-5
        yield module, path, E.ort_runner(path)


def test_the_exported_output_layer_is_folded_and_unfolds_back(tmp_path):
    """The exported graph gives the log radius as one matrix product with the factors in the
    bias, beside the point estimate in the same output layer; it answers as the net's log scale
    times the factors, and a model directory gives the net's weights back (onnx_state, for
    `--init` and `reexport`)."""
    import onnx

    torch.manual_seed(0)
    net = W.PoseNet(16, 2, residual=True, box=True).eval()
    rng = np.random.default_rng(0)
    factors = rng.uniform(0.5, 4.0, (2, 18))
    module = W.Exported(net, factors).eval()
    values, mask = torch.rand(6, 36), (torch.rand(6, 36) > 0.3).float()
    box = torch.from_numpy(rng.random((6, 5)).astype(np.float32))
    with torch.no_grad():
        pred, radius = module(values, mask, box)
        want_pred, lb = net(values, mask, box)
    torch.testing.assert_close(pred, want_pred)
    want_radius = torch.exp(lb).repeat(1, 2) * torch.from_numpy(factors.reshape(1, -1).astype(np.float32))
    torch.testing.assert_close(radius, want_radius, rtol=1e-5, atol=0)
    d = tmp_path / "m"
    d.mkdir()
    E.export_whole(module, 36, d / "pose.onnx")
    graph = onnx.load(str(d / "pose.onnx")).graph
    ops = [n.op_type for n in graph.node]
    # one input, one output layer, one output: no concat, mask product, slice or exp in the graph
    assert ops == ["Gemm", "Relu", "Gemm", "Relu", "Add", "Gemm"], ops
    assert [i.name for i in graph.input] == ["features"] and [o.name for o in graph.output] == ["estimate"]
    (d / "manifest.json").write_text(json.dumps({"parts": [{"calibration": {"factors": factors.tolist()}}]}))
    state = W.onnx_state(d)
    for k, v in net.state_dict().items():
        torch.testing.assert_close(state[k], v, rtol=1e-5, atol=1e-6)
    # `reexport` rebuilds the module from that directory: the same answers, the digest updated
    network = {"architecture": "whole-pose mlp", "hidden": 16, "layers": 2, "residual": True, "mirror_average": False}
    entry = E.part_entry(W.WHOLE, d / "pose.onnx", network, {"calibration": {"factors": factors.tolist()}},
                         radius_levels=W.LEVELS, box=True)
    (d / "manifest.json").write_text(json.dumps({"normalization": {"mode": "observed"}, "parts": [entry]}))
    before = E.ort_runner(d / "pose.onnx")(values.numpy(), mask.numpy(), box.numpy())
    assert E.reexport(d)["pose"] <= 1e-5
    after = E.ort_runner(d / "pose.onnx")(values.numpy(), mask.numpy(), box.numpy())
    for a, b in zip(after, before):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert json.loads((d / "manifest.json").read_text())["parts"][0]["sha256"] == E.sha256(d / "pose.onnx")


def test_export_has_both_outputs_and_matches_pytorch(real_poses, tmp_path):
    cfg = tiny_cfg(steps=20)
    net, _ = W.train(W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg), cfg)
    for _, path, run in exported(net, tmp_path, "pose"):
        imputed, radius = run(np.zeros((3, 36), np.float32), np.ones((3, 36), np.float32))
        assert imputed.shape == (3, 36) and radius.shape == (3, 36) and (radius > 0).all()
    entry = E.part_entry(W.WHOLE, path, {"hidden": 32}, {"calibration": {}}, radius_levels=W.LEVELS)
    assert entry["inputs"] == [{"name": "features", "dtype": "float32", "shape": [None, 72]}]
    assert entry["outputs"] == [{"name": "estimate", "dtype": "float32", "shape": [None, 72]}]
    assert entry["radius_levels"] == [0.5, 0.9] and entry["anchors"] == [2, 5] and entry["rotate"] is True
    assert json.loads(json.dumps(entry)) == entry
    # a part in the image's axes says so, and reads back as such
    flat = W.part_of(tiny_cfg(rotate=False))
    entry = E.part_entry(flat, path, {"hidden": 32}, radius_levels=W.LEVELS)
    assert entry["rotate"] is False
    assert E.load_parts({"parts": [entry]})["pose"] == flat
    assert E.load_parts({"parts": [{k: v for k, v in entry.items() if k != "rotate"}]})["pose"].rotate


def test_a_part_not_rotated_keeps_the_image_axes(real_poses):
    flat = W.part_of(tiny_cfg(rotate=False))
    xy, obs = real_poses.xy[:200], real_poses.obs[:200]
    _, _, frame, rotated = T.forward(xy, obs, flat)
    assert (frame.theta == 0).all() and (frame.centre == 0).all()
    np.testing.assert_array_equal(rotated, T.reduce(np.where(obs[..., None], xy, 0.0)))
    _, _, turned, _ = T.forward(xy, obs, W.WHOLE)
    assert (turned.theta != 0).any()


def test_calibration_on_benchmarks_reaches_its_levels(real_poses):
    cfg = tiny_cfg(steps=150)
    net, _ = W.train(W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg), cfg)
    benches = BM.build(real_poses, seed=0, repeat=3)
    factors, coverage = W.calibration_factors(net, benches, mirror_average=False)
    assert factors.shape == (2, 18) and np.isfinite(factors).all()
    # pooled over the benchmarks it was calibrated on, the levels hold (conformal: >= the level)
    module = W.Exported(net, factors)
    inside, total = np.zeros(2), 0
    for b in benches.values():
        c = W.complete_with(module, b.xy, b.observed)
        sel = b.scored & c.imputed
        e = BM.errors(c.xy, b)[sel] * np.broadcast_to(b.diag[:, None], sel.shape)[sel]
        inside += [(e <= c.radius[..., li][sel]).sum() for li in range(2)]
        total += sel.sum()
    assert total > 100
    assert inside[0] / total == pytest.approx(0.5, abs=0.06) and inside[1] / total == pytest.approx(0.9, abs=0.04)
    assert set(coverage) == set(BM.KINDS)


def test_bfloat16_only_where_the_cpu_has_it():
    # emulated bfloat16 made a training step 12x slower than float32 on an AVX2-only CPU
    cpu = torch.cpu
    native = cpu._is_amx_tile_supported() or cpu._is_avx512_bf16_supported()
    assert W.native_bf16() == native
    assert W.WholeConfig().bf16 == native


# ----------------------------------------------------------------------------- the person's box

def test_box_rows_are_the_corners_through_the_keypoints_frame(real_poses):
    xy, obs, box = real_poses.xy[:300], real_poses.obs[:300], real_poses.box[:300]
    for part in (W.WHOLE, W.part_of(tiny_cfg(rotate=False))):
        _, _, frame, _ = T.forward(xy, obs, part)
        rows = T.box_rows(box, frame)
        corners = T.normalize_with(box.reshape(-1, 2, 2), frame)  # x0, x1, y0, y1
        np.testing.assert_allclose(rows[:, :4], corners[:, [0, 2, 1, 3]])
        assert (rows[:, 4] == 1).all()
        # the corners normalize exactly as keypoints at those places would
        fake = xy.copy()
        fake[:, 0], fake[:, 17] = box[:, :2], box[:, 2:]
        kp = T.normalize_with(fake, frame)
        np.testing.assert_allclose(rows[:, [0, 1, 2, 3]], kp[:, [0, 18, 17, 35]], atol=1e-12)
        none = box.copy()
        none[::2] = np.nan
        r2 = T.box_rows(none, frame)
        assert (r2[::2] == 0).all() and np.array_equal(r2[1::2], rows[1::2])
        assert (T.box_rows(None, frame) == 0).all()
    # a mirrored box frames the mirrored pose as the box frames the pose
    mxy, (mobs,) = W.mirror(xy, [obs], np.ones(len(xy), bool))
    mbox = W.mirror_box(box, np.ones(len(xy), bool))
    assert (mbox[:, 2] >= mbox[:, 0]).all()
    inside = (xy[..., 0] >= box[:, None, 0]) & (xy[..., 0] <= box[:, None, 2])
    minside = (mxy[..., 0] >= mbox[:, None, 0]) & (mxy[..., 0] <= mbox[:, None, 2])
    assert np.array_equal(inside[:, list(MIRROR)], minside)


def test_only_real_occlusion_rows_get_a_box_and_only_some(real_poses):
    cfg = tiny_cfg(box=True, box_share=0.5, mix={"occluded": 0.5, "keypoint": 0.5}, rotate=False)
    with pytest.raises(ValueError, match="boxes"):
        W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg)
    s = W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg, W.part_of(cfg), chunk=4096, box=real_poses.box)
    s.refill()
    box = s.buf[5].numpy()
    has = box[:, 4] == 1
    # half the occluded rows of persons with v = 1 keypoints: a quarter of the rows at most
    assert 0.05 < has.mean() < 0.3
    assert (box[~has] == 0).all()
    # the box is near the observed keypoints (the same frame, within a few extents; in the
    # image's axes its corners stay ordered, mirrored rows included)
    assert np.isfinite(box).all() and (np.abs(box[has, :4]) < 5).all()
    assert (box[has, 2] > box[has, 0]).all() and (box[has, 3] > box[has, 1]).all()
    plain = W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, tiny_cfg(), chunk=1024)
    plain.refill()
    assert (plain.buf[5].numpy() == 0).all()


def test_a_box_model_trains_exports_and_runs_with_and_without_a_box(real_poses, tmp_path):
    cfg = tiny_cfg(steps=40, box=True, rotate=False)
    net, _ = W.train(W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg, box=real_poses.box), cfg)
    assert net.box and net.inp.in_features == 2 * 36 + T.BOX_WIDTH
    for module, path, run in exported(net, tmp_path, "box"):
        assert run.takes_box
        b = BM.build(real_poses, seed=0, box=True)["occluded_box"]
        part = W.part_of(cfg)
        import sdrgain.pipeline as PL

        with_box = PL.complete(b.xy, b.observed, {"pose": run}, {"pose": part}, box=b.box)
        without = PL.complete(b.xy, b.observed, {"pose": run}, {"pose": part})
        torch_box = W.complete_with(module, b.xy, b.observed, part, b.box)
        np.testing.assert_allclose(with_box.xy, torch_box.xy, atol=1e-3)
        assert not np.allclose(with_box.xy[with_box.imputed], without.xy[without.imputed])
        assert (with_box.parts["pose"].box[:, 4] == 1).all() and (without.parts["pose"].box == 0).all()
    entry = E.part_entry(part, path, {}, radius_levels=W.LEVELS, box=True)
    assert entry["inputs"] == [{"name": "features", "dtype": "float32", "shape": [None, 2 * 36 + 5]}]
    assert E.takes_box(entry) and not E.takes_box(E.part_entry(part, path, {}, radius_levels=W.LEVELS))
    # the mirrored box in the graph is the box of the mirrored pose
    mod = W.Exported(net, np.ones((2, 18)), mirror_average=True)
    xy, obs, bx = b.xy[:50], b.observed[:50], b.box[:50]
    mxy, (mobs,) = W.mirror(xy, [obs], np.ones(len(xy), bool))
    a = W.complete_with(mod, xy, obs, part, bx)
    m = W.complete_with(mod, mxy, mobs, part, W.mirror_box(bx, np.ones(len(xy), bool)))
    back, _ = W.mirror(m.xy, [], np.ones(len(xy), bool))
    np.testing.assert_allclose(a.xy[a.imputed], back[a.imputed], atol=1e-3)


def test_frame_knn_uses_the_box_only_when_given_a_weight_and_a_box(real_poses):
    from sdrgain import baselines as B

    donors = real_poses.subset(np.arange(250))
    b = BM.build(real_poses.subset(np.arange(250, len(real_poses))), seed=0, box=True)["occluded_box"]
    plain = B.FrameKNN(donors.xy, donors.obs, k=5, mirrored=True)
    boxed = B.FrameKNN(donors.xy, donors.obs, k=5, mirrored=True, boxes=donors.box, box_weight=0.1)
    p0, d0 = plain.complete(b.xy, b.observed)
    p1, d1 = boxed.complete(b.xy, b.observed)  # no box given: the plain k-NN
    np.testing.assert_allclose(np.nan_to_num(p0), np.nan_to_num(p1))
    p2, d2 = boxed.complete(b.xy, b.observed, b.box)
    assert np.array_equal(d0, d2) and not np.allclose(np.nan_to_num(p0), np.nan_to_num(p2))
    # a query whose box is its donor's own finds that donor first (distance 0 on keypoints and box)
    q = donors.subset(np.flatnonzero(donors.complete())[:5])
    obs = q.obs.copy()
    obs[:, [9, 10, 12, 13]] = False
    one = B.FrameKNN(donors.xy, donors.obs, k=1, boxes=donors.box, box_weight=1.0)
    got, done = one.complete(q.xy, obs, q.box)
    np.testing.assert_allclose(got[done], q.xy[done], atol=1e-6)
    with pytest.raises(ValueError, match="boxes"):
        B.FrameKNN(donors.xy, donors.obs, box_weight=0.1)
    # several box weights in one call (their keypoint distances shared) answer exactly as one
    # k-NN per weight; a variant without a weight takes the k-NN's own
    weights = (0.0, 0.02, 0.5)
    shared = boxed.complete_variants(b.xy, b.observed, [(5, "distance", True, w) for w in weights]
                                     + [(5, "distance", True)], b.box)
    for w, (p, d) in zip((*weights, 0.1), shared):
        alone = B.FrameKNN(donors.xy, donors.obs, k=5, mirrored=True, boxes=donors.box, box_weight=w)
        pa, da = alone.complete(b.xy, b.observed, b.box)
        assert np.array_equal(d, da) and np.array_equal(np.nan_to_num(p), np.nan_to_num(pa))
    assert not np.array_equal(np.nan_to_num(shared[0][0]), np.nan_to_num(shared[2][0]))
    with pytest.raises(ValueError, match="boxes"):
        plain.complete_variants(b.xy, b.observed, [(5, "distance", True, 0.1)], b.box)


def test_box_benchmark_shares_the_real_occlusion_rows(real_poses):
    benches = BM.build(real_poses, seed=0, box=True)
    a, b = benches["occluded"], benches["occluded_box"]
    assert b.xy is a.xy and b.observed is a.observed and a.box is None and b.box.shape == (len(a), 4)
    assert "occluded_box" not in BM.build(real_poses, seed=0)
    from sdrgain import evaluate as EV

    capped = EV._cap(benches, 20, 0)
    assert capped["occluded_box"].xy is capped["occluded"].xy and len(capped["occluded_box"].box) == 20


def test_a_box_net_started_from_one_without_begins_as_that_network(real_poses, tmp_path):
    torch.manual_seed(0)
    plain = W.PoseNet(16, 2).eval()
    boxed = W.PoseNet(16, 2, box=True)
    W.load_initial(boxed, plain.state_dict())
    boxed.eval()
    rng = np.random.default_rng(0)
    values, mask = torch.rand(5, 36), (torch.rand(5, 36) > 0.3).float()
    box = torch.from_numpy(rng.random((5, 5)).astype(np.float32))
    with torch.no_grad():
        want = plain(values, mask)
        for got in (boxed(values, mask), boxed(values, mask, box)):  # the box has no weight yet
            for g, w in zip(got, want):
                torch.testing.assert_close(g, w)
    # the same from an exported model directory (its pose.onnx weights; the manifest's factors
    # unfold the output layer)
    (tmp_path / "m").mkdir()
    E.export_whole(W.Exported(plain, np.ones((2, 18))), 36, tmp_path / "m" / "pose.onnx")
    factors = {"parts": [{"calibration": {"factors": [[1.0] * 18] * 2}}]}
    (tmp_path / "m" / "manifest.json").write_text(json.dumps(factors))
    again = W.PoseNet(16, 2, box=True)
    W.load_initial(again, W.onnx_state(tmp_path / "m"))
    with torch.no_grad():
        torch.testing.assert_close(again.eval()(values, mask, box)[0], want[0])
    with pytest.raises(ValueError, match="does not fit"):
        W.load_initial(W.PoseNet(32, 2), plain.state_dict())


def test_the_box_phase_follows_the_steps_without_it(real_poses):
    from sdrgain import cli

    cfg = tiny_cfg(steps=30, box=True, box_steps=20, box_lr=1e-3, rotate=False)
    net, records = cli.train_whole(real_poses, tiny_cfg(steps=0), cfg, quiet=True)
    first, second = records["student_before_box"]["config"], records["student"]["config"]
    assert (first["box"], first["steps"], second["box"], second["steps"], second["lr"]) == (False, 30, True, 20, 1e-3)
    assert net.box and cli.total_steps({k: {"config": r["config"]} for k, r in records.items()}) == 50
