"""Exploration for issue 12, not part of the trainer: do the shipped network and the best k-NN
make different mistakes? If they did, a blend of the two would beat both, and a k-NN beside
the network (or one fed to it) would be a way towards the issue's 0.70x.

On the validation persons (the test split is not read), for each benchmark kind, the mean
error of (1 - a) * network + a * k-NN for a in 0, 0.1, ..., 0.5, over the keypoints both
complete. The network is the shipped model through ONNX Runtime. The k-NN is the evaluation's
best (k 20, distance-weighted, mirrored fit persons as donors, in the query's frame). Each
ratio is to the k-NN alone, with a paired bootstrap interval over validation images. The best
a is picked on these same rows, so its row is optimistic.

    cd trainer && ../.venv/bin/python experiments/knn_blend.py

About 1 min on 2 cores. What it gave (2026-12-18, model 2.2.0, 12,001 validation persons,
ratio to the k-NN alone):

| kind | network alone | best blend | a |
|---|---|---|---|
| real occlusions | 0.907 | 0.896 | 0.2 |
| random keypoints | 0.820 | 0.814 | 0.1-0.2 |
| legs | 0.852 | 0.852 | 0 |
| one arm | 0.906 | 0.904 | 0.1-0.2 |
| real patterns | 0.943 | 0.930 | 0.3 |

The best blend buys at most 1.4 % over the network alone (real patterns 0.930
[0.910, 0.948] against 0.943 [0.916, 0.969]; every blend's interval overlaps the network's):
the two are wrong in much the same places. Where the truth is ambiguous, a lookup does not
resolve it either, and a k-NN beside the network is not the way to the target.
"""

import sys

import _common  # puts the trainer on the path: first

from sdrgain import baselines as B
from sdrgain import benchmarks as BM
from sdrgain import cli
from sdrgain import evaluate as EV

WEIGHTS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)


def main() -> int:
    args = _common.parse(__doc__)
    _, _, _, fit, val = cli.fit_split(args)
    benches = BM.build(val, seed=args.val_seed + 1, repeat=1)
    net = EV.model_method("network", args.model)
    knn = B.FrameKNN(fit.xy, fit.obs, k=20, weights="distance", mirrored=True)
    print("| kind | " + " | ".join(f"a = {a:g}" for a in WEIGHTS) + " |")
    print("|---|" + "---|" * len(WEIGHTS))
    for kind, b in benches.items():
        n_xy, n_done, _ = net.complete(b.xy, b.observed)
        k_xy, k_done = knn.complete(b.xy, b.observed, None)
        sel = b.scored & n_done & k_done & ~b.observed
        k_err = BM.errors(k_xy, b)
        cells = []
        for a in WEIGHTS:
            r = EV.bootstrap_ratio(BM.errors((1 - a) * n_xy + a * k_xy, b), k_err, sel, b.group, 1000, 0)
            cells.append(f"{r['ratio']:.3f} [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}]")
        print(f"| {kind} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
