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
    values, mask, truth, target, weight = (t.numpy() for t in s.buf)
    assert len(values) > 500
    obs = mask[:, :18] > 0
    assert np.array_equal(mask[:, :18], mask[:, 18:])  # x and y of a keypoint together
    assert not (obs & (target > 0)).any()  # a target is never observed
    assert (target.sum(1) > 0).all()  # every row teaches something
    assert (weight > 0).all() and np.isfinite(truth).all()
    neck, rs, ls = OP18_INDEX["neck"], OP18_INDEX["r_shoulder"], OP18_INDEX["l_shoulder"]
    assert not (obs[:, neck] & ~(obs[:, rs] & obs[:, ls])).any()  # the neck follows the shoulders
    assert np.allclose(values * mask, values)  # missing entries are 0


def test_complete_persons_only_still_get_real_pattern_rows(real_poses):
    # the `complete-persons-only` ablation: no incomplete person is kept, so the "real COCO
    # patterns" rows take the shapes of the persons given (not their data)
    cfg = tiny_cfg(min_labelled=18, mix={"real": 1.0})
    s = W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg, chunk=512)
    assert s.lab.all() and len(s.patterns) > 0
    values, mask, truth, target, weight = (t.numpy() for t in s.batch(64))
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


def test_export_has_both_outputs_and_matches_pytorch(real_poses, tmp_path):
    cfg = tiny_cfg(steps=20)
    net, _ = W.train(W.Sampler(real_poses.xy, real_poses.obs, real_poses.vis, cfg), cfg)
    for mirror_average in (False, True):
        module = W.Exported(net, np.full((2, 18), 1.5), mirror_average)
        path = tmp_path / f"pose-{mirror_average}.onnx"
        E.export_whole(module, 36, path)
        assert E.parity_whole(module, path, 36) <= 1e-5
        run = E.ort_runner(path)
        imputed, radius = run(np.zeros((3, 36), np.float32), np.ones((3, 36), np.float32))
        assert imputed.shape == (3, 36) and radius.shape == (3, 36) and (radius > 0).all()
    entry = E.part_entry(W.WHOLE, path, {"hidden": 32}, {"calibration": {}}, radius_levels=W.LEVELS)
    assert entry["outputs"][1] == {"name": "radius", "dtype": "float32", "shape": [None, 36]}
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
