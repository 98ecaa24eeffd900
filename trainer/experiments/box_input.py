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

About 5 min on one core. A lead, not a result: COCO's boxes are drawn by hand around the
visible person, while a detector's box is noisier, and the k-NN baseline was not given the box.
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


def rows(poses, box_of: dict, with_box: bool):
    """Inputs, targets (observed frame), hidden-keypoint mask, frame scale, labelled diagonal, image."""
    vis, occ = poses.visible(), poses.occluded()
    ok = (vis.sum(1) >= 3) & occ.any(1)
    xy, vis, occ, lab = poses.xy[ok], vis[ok], occ[ok], poses.obs[ok]
    box = np.array([box_of[i] for i in poses.ids[ok]], dtype=np.float64)
    lo = np.where(vis[..., None], xy, np.inf).min(1)
    hi = np.where(vis[..., None], xy, -np.inf).max(1)
    centre, scale = (lo + hi) / 2, np.maximum((hi - lo).max(1), 1.0)
    norm = (xy - centre[:, None]) / scale[:, None, None]
    nbox = (box - np.tile(centre, 2)) / scale[:, None]
    labelled = np.where(lab[..., None], xy, np.nan)
    diag = np.hypot(*(np.nanmax(labelled, 1) - np.nanmin(labelled, 1)).T)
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10000)
    a = ap.parse_args()
    torch.set_num_threads(1)
    args = types.SimpleNamespace(data=cli.DEFAULT_DATA, split_seed=0, val_fraction=0.1, val_seed=123)
    _, _, _, fit, val = cli.fit_split(args)
    box_of = boxes(cli.DEFAULT_DATA)
    (with_box, image, n), (without, _, _) = (arm(fit, val, box_of, b, a.steps) for b in (True, False))
    hidden = ~np.isnan(with_box)
    r = EV.bootstrap_ratio(np.nan_to_num(with_box), np.nan_to_num(without), hidden, image, 2000, 0)
    print(f"real occlusions, validation persons ({hidden.sum()} keypoints; {n} training rows, {a.steps} steps)\n")
    print("| keypoints | with the box | without | ratio |\n|---|---:|---:|---|")
    print(f"| all | {np.nanmean(with_box):.4f} | {np.nanmean(without):.4f} | "
          f"{r['ratio']:.3f} [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}] |")
    for name, ix in PARTS.items():
        w, wo = np.nanmean(with_box[:, ix]), np.nanmean(without[:, ix])
        print(f"| {name} | {w:.4f} | {wo:.4f} | {w / wo:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
