"""Exploration for issue 12, not part of the trainer: does the person's box (what every pose
detector also outputs) help complete real occlusions?

One small recipe trained twice, the same seed and steps, the only difference being 4 more
inputs: the COCO box's corners in the observed frame. Rows are the fit persons' real occlusions
(input: the visible, v = 2, keypoints; targets: the v = 1 ones). The observed frame is the one
the served model uses: the centre of the visible keypoints' box and its larger side. The loss
is the mean distance of the hidden keypoints. Scored on the validation persons' real
occlusions, so the test split is not read. The score is the distance divided by the diagonal
of the labelled keypoints' box. The ratio comes with a paired bootstrap over validation images.

    cd trainer && ../.venv/bin/python experiments/box_input.py [--steps 10000]

The k-NN gets the same information both ways: every fit person with at least 6 labelled
keypoints is a donor, normalized in the query's frame (its keypoints at the query's visible
set), k 20, distance-weighted. Its distance runs over the visible keypoints, plus the box
corners at a weight chosen here on these same validation rows (so its box column is
optimistic).

About 10 min on one core. A lead, not a result: COCO's boxes are drawn by hand around the
visible person, while a detector's box is noisier; and this network is a small recipe, not the
default model's.
"""

import argparse
import gzip
import json
import sys
import types
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from sdrgain import cli  # noqa: E402
from sdrgain import evaluate as EV  # noqa: E402

PARTS = {"legs": [9, 10, 12, 13], "arms": [3, 4, 6, 7], "head": [0, 14, 15, 16, 17], "torso": [1, 2, 5, 8, 11]}


def boxes(path: Path) -> dict:
    """annotation id -> [x0, y0, x1, y1]"""
    with gzip.open(path) if str(path).endswith(".gz") else open(path) as f:
        doc = json.load(f)
    return {a["id"]: [a["bbox"][0], a["bbox"][1], a["bbox"][0] + a["bbox"][2], a["bbox"][1] + a["bbox"][3]]
            for a in doc["annotations"]}


def frame(xy: np.ndarray, visible: np.ndarray):
    """Centre and scale of the observed frame of [N, 18, 2] poses: the centre of the visible
    keypoints' box and its larger side (visible: [N, 18], or [18] for every pose alike)."""
    visible = np.broadcast_to(visible, xy.shape[:2])
    lo = np.where(visible[..., None], xy, np.inf).min(1)
    hi = np.where(visible[..., None], xy, -np.inf).max(1)
    return (lo + hi) / 2, np.maximum((hi - lo).max(1), 1.0)


def rows(poses, box_of: dict, with_box: bool):
    """Inputs, targets (observed frame), hidden-keypoint mask, frame scale, labelled diagonal, image."""
    vis, occ = poses.visible(), poses.occluded()
    ok = (vis.sum(1) >= 3) & occ.any(1)
    xy, vis, occ = poses.xy[ok], vis[ok], occ[ok]
    box = np.array([box_of[i] for i in poses.ids[ok]], dtype=np.float64)
    centre, scale = frame(xy, vis)
    norm = (xy - centre[:, None]) / scale[:, None, None]
    nbox = (box - np.tile(centre, 2)) / scale[:, None]
    diag = poses.bbox_diag()[ok]
    x = [np.where(vis[..., None], norm, 0).reshape(len(norm), -1), vis.astype(np.float64)]
    x = np.concatenate(x + ([nbox] if with_box else []), axis=1)
    as_t = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    return as_t(x), as_t(np.nan_to_num(norm)), as_t(occ), scale, diag, poses.image[ok]


def distance(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    return torch.sqrt(((pred.view(-1, 18, 2) - truth) ** 2).sum(-1) + 1e-12)


def arm(fit, val, box_of: dict, with_box: bool, steps: int):
    """Errors [N, 18] / labelled diagonal on the validation rows (NaN where not hidden), images."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    xf, tf, of, _, _, _ = rows(fit, box_of, with_box)
    xv, tv, ov, scale, diag, image = rows(val, box_of, with_box)
    net = torch.nn.Sequential(torch.nn.Linear(xf.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                              torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(), torch.nn.Linear(256, 36))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 2e-3, total_steps=steps)
    for _ in range(steps):
        i = torch.from_numpy(rng.integers(0, len(xf), 512))
        loss = (distance(net(xf[i]), tf[i]) * of[i]).sum() / of[i].sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        err = distance(net(xv), tv).numpy() * scale[:, None] / diag[:, None]
    return np.where(ov.numpy() > 0, err, np.nan), image, len(xf)


def knn(fit, val, box_of: dict, weights: list[float], k: int = 20) -> dict:
    """weight -> errors [N, 18] / labelled diagonal (NaN where not hidden), the rows of `rows`."""
    donors = fit.subset(np.flatnonzero(fit.obs.sum(1) >= 6))
    dbox = np.array([box_of[i] for i in donors.ids], dtype=np.float64)
    vis, occ, diags = val.visible(), val.occluded(), val.bbox_diag()
    ok = np.flatnonzero((vis.sum(1) >= 3) & occ.any(1))
    out = {w: np.full((len(ok), 18), np.nan) for w in weights}
    for row, n in enumerate(ok):
        v, h = vis[n], occ[n]
        cand = donors.obs[:, v].all(1) & donors.obs[:, h].all(1)
        xy, box = donors.xy[cand], dbox[cand]
        c, s = frame(xy, v)
        dn, dnb = (xy - c[:, None]) / s[:, None, None], (box - np.tile(c, 2)) / s[:, None]
        qc, qs = frame(val.xy[n : n + 1], v)
        qn, qnb = (val.xy[n] - qc[0]) / qs[0], (np.asarray(box_of[val.ids[n]]) - np.tile(qc[0], 2)) / qs[0]
        dv, db = ((dn[:, v] - qn[v]) ** 2).sum((1, 2)), ((dnb - qnb) ** 2).sum(1)
        for w in weights:
            dist = np.sqrt(dv + w * db)
            nn = np.argpartition(dist, min(k, len(dist) - 1))[:k]
            wt = 1 / np.maximum(dist[nn], 1e-6)
            pred = (dn[nn][:, h] * wt[:, None, None]).sum(0) / wt.sum()
            out[w][row, h] = np.hypot(*((pred - qn[h]) * qs[0]).T) / diags[n]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10000)
    a = ap.parse_args()
    torch.set_num_threads(1)
    args = types.SimpleNamespace(data=cli.DEFAULT_DATA, split_seed=0, val_fraction=0.1, val_seed=123)
    _, _, _, fit, val = cli.fit_split(args)
    box_of = boxes(cli.DEFAULT_DATA)
    (with_box, image, n), (without, _, _) = (arm(fit, val, box_of, b, a.steps) for b in (True, False))
    weights = [0.0, 0.02, 0.05, 0.1, 0.2]
    by_knn = knn(fit, val, box_of, weights)
    best = min(weights[1:], key=lambda w: np.nanmean(by_knn[w]))
    hidden = ~np.isnan(with_box)

    def ratio(x, y):
        r = EV.bootstrap_ratio(np.nan_to_num(x), np.nan_to_num(y), hidden, image, 2000, 0)
        return f"{r['ratio']:.3f} [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}]"

    print(f"real occlusions, validation persons ({hidden.sum()} keypoints; {n} training rows, {a.steps} steps; "
          f"k-NN box weight {best}, the best of {weights[1:]})\n")
    print("| keypoints | network with the box | without | ratio | k-NN with the box | without | ratio | "
          "network / k-NN, both with the box | both without |\n|---|---:|---:|---|---:|---:|---|---|---|")
    sel = {"all": slice(None), **PARTS}
    for name, ix in sel.items():
        e = [np.nanmean(x[:, ix]) for x in (with_box, without, by_knn[best], by_knn[0.0])]
        if name == "all":
            cells = [ratio(with_box, without), ratio(by_knn[best], by_knn[0.0]), ratio(with_box, by_knn[best]),
                     ratio(without, by_knn[0.0])]
        else:
            cells = [f"{e[0] / e[1]:.3f}", f"{e[2] / e[3]:.3f}", f"{e[0] / e[2]:.3f}", f"{e[1] / e[3]:.3f}"]
        print(f"| {name} | {e[0]:.4f} | {e[1]:.4f} | {cells[0]} | {e[2]:.4f} | {e[3]:.4f} | {cells[1]} | "
              f"{cells[2]} | {cells[3]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
