"""Exploration for issue 12, not part of the trainer: how much do the k-NN baseline's validation
errors depend on the order in which it meets donors tied at exactly the k-th distance?

FrameKNN takes each hidden keypoint's k nearest donors; with integer pixel coordinates many
donors can sit at exactly the k-th distance, and which of them are taken is up to the partial
sort (baselines._Nearest). This script runs the evaluation's k-NN grid (validate.KNN_GRID) on the
evaluation's validation benchmarks (the same persons, masks and cap) with the training donors in
their own order and in shuffled ones: the distances are the same, only the ties break
differently. The spread is what the k-NN's validation scores, and so its choice, carry from the
ties alone.

    cd trainer && ../.venv/bin/python experiments/knn_ties.py [--orders 3]

About 30 s per order. The test split is not read.

Result (2026-12-24; mean error over the bbox diagonal on the 2,000 validation persons of each
benchmark; order 0 is the donors' own, as the evaluation runs them, and gives its validation
scores exactly; in brackets the spread, (max - min) / min):

| variant | real occlusions, orders 0 / 1 / 2 | the four synthetic kinds |
|---|---|---|
| k 10, distance | 0.1039 / 0.1048 / 0.1038 (0.88 %) | equal to 4 digits in every order |
| k 20, distance | 0.1032 / 0.1038 / 0.1035 (0.56 %) | equal |
| k 20, uniform | 0.1032 / 0.1038 / 0.1035 (0.57 %) | equal |
| k 10, distance, mirrored donors | 0.1022 / 0.1026 / 0.1020 (0.59 %) | equal |
| k 20, distance, mirrored donors | 0.1009 / 0.1011 / 0.1014 (0.47 %) | equal |
| k 40, distance, mirrored donors | 0.1018 / 0.1018 / 0.1017 (0.10 %) | equal |

The real occlusions' queries can see as few as 3 keypoints, so many donors tie there; the
synthetic masks leave more keypoints and no ties that move a score. The chosen variant (k 20,
distance, mirrored donors; lowest mean over the five kinds) stays the chosen one in every
order. A k-NN that gave the donors tied at the k-th distance equal shares of that place's weight
would not depend on the order at all; it is not built.
"""

import sys

import _common  # puts the trainer on the path: first
import numpy as np

from sdrgain import baselines as B
from sdrgain import benchmarks as BM
from sdrgain import cli
from sdrgain import evaluate as EV
from sdrgain import validate as V


def main() -> int:
    args = _common.parse(__doc__, model=False,
                         extra=lambda ap: ap.add_argument("--orders", type=int, default=3,
                                                          help="donor orders to try (the first is the donors' own)"))
    _, _, _, fit, val = cli.fit_split(args)
    S = EV.FULL
    benches = EV.plain_benches(EV._cap(BM.build(val, seed=args.val_seed + 1, box=True), S.val_max, S.seed))
    grid = list(V.KNN_GRID)
    scores = {v: {k: [] for k in benches} for v in grid}
    for order in range(args.orders):
        perm = np.random.default_rng(order).permutation(len(fit.xy)) if order else np.arange(len(fit.xy))
        knn = B.FrameKNN(fit.xy[perm], fit.obs[perm], k=grid[0][0], weights=grid[0][1], mirrored=True)
        for kind, b in benches.items():
            for v, (xy, done) in zip(grid, knn.complete_variants(b.xy, b.observed, grid), strict=True):
                scores[v][kind].append(BM.summary(BM.errors(xy, b), b.scored & done)["mean_err"])
        print(f"order {order} done", file=sys.stderr, flush=True)
    print("| variant | " + " | ".join(BM.LABEL[k] for k in benches) + " |")
    print("|---" * (len(benches) + 1) + "|")
    for v in grid:
        cells = []
        for kind in benches:
            e = np.asarray(scores[v][kind])
            cells.append(" / ".join(f"{x:.4f}" for x in e) + f" ({100 * (e.max() - e.min()) / e.min():.2f} %)")
        print(f"| {B.FrameKNN.variant_name(*v)} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
