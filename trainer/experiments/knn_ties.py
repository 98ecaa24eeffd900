"""Exploration for issue 12, not part of the trainer: how much do the k-NN baseline's validation
errors depend on the order in which it meets donors tied at exactly the k-th distance?

FrameKNN takes each hidden keypoint's k nearest donors; with integer pixel coordinates many
donors can sit at exactly the k-th distance (donors with the same coordinates at the query's
keypoints in its frame: with the neck and both shoulders alone, most donors). This script runs the
evaluation's k-NN grid (validate.KNN_GRID) on the evaluation's validation benchmarks (the same
persons, masks and cap) with the training donors in their own order and in shuffled ones: the
distances are the same, only the order in which the ties are met differs. The spread is what
the k-NN's validation scores, and so its choice, carry from the ties.

    cd trainer && ../.venv/bin/python experiments/knn_ties.py [--orders 3]

About 30 s per order. The test split is not read.

Result before the ties were shared (2026-12-24, commit d56b252, which took whichever tied
donors the partial sort met first; mean error over the bbox diagonal on the 2,000 validation
persons of each benchmark; order 0 is the donors' own; in brackets the spread, (max - min) / min):

| variant | real occlusions, orders 0 / 1 / 2 | the four synthetic kinds |
|---|---|---|
| k 10, distance | 0.1039 / 0.1048 / 0.1038 (0.88 %) | equal to 4 digits in every order |
| k 20, distance | 0.1032 / 0.1038 / 0.1035 (0.56 %) | equal |
| k 20, uniform | 0.1032 / 0.1038 / 0.1035 (0.57 %) | equal |
| k 10, distance, mirrored donors | 0.1022 / 0.1026 / 0.1020 (0.59 %) | equal |
| k 20, distance, mirrored donors | 0.1009 / 0.1011 / 0.1014 (0.47 %) | equal |
| k 40, distance, mirrored donors | 0.1018 / 0.1018 / 0.1017 (0.10 %) | equal |

Now (the same day, later): the donors tied at the k-th distance share the places left equally
(baselines.tie_weights), and every cell is the same in the three orders (the largest spread
of any cell 1.4e-16, the rounding of a sum; the script prints it last): real
occlusions 0.1040, 0.1033, 0.1032, 0.1025, 0.1012, 0.1017 in the rows' order, near the middle
of each row's three orders before. The chosen variant (k 20, distance, mirrored donors; lowest
mean over the five kinds) is the same as before.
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
    spreads = []
    for v in grid:
        cells = []
        for kind in benches:
            e = np.asarray(scores[v][kind])
            spreads.append((e.max() - e.min()) / e.min())
            cells.append(" / ".join(f"{x:.4f}" for x in e) + f" ({100 * spreads[-1]:.2f} %)")
        print(f"| {B.FrameKNN.variant_name(*v)} | " + " | ".join(cells) + " |")
    print(f"\nlargest spread of any cell: {max(spreads):.1e} (relative)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
