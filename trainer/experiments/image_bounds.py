"""Exploration for issue 12, not part of the trainer: would the image's size, which a detector
always knows, help? COCO labels a hidden keypoint only inside the image, so a completion that
lands outside it is wrong by at least its distance to the border; moving it to the border can
only bring it closer to the truth.

On the validation persons (the test split is not read), per benchmark kind, the mean error of
the shipped network and of the evaluation's best k-NN (k 20, distance-weighted, mirrored fit
persons as donors), as they answer and with every completion clamped to the image; and the
share of completions outside it.

    cd trainer && ../.venv/bin/python experiments/image_bounds.py

About 1 min on 2 cores. What it gave (2026-12-18, model 2.2.0, 12,001 validation persons):

| kind | network | clamped | outside | k-NN | clamped | outside |
|---|---|---|---|---|---|---|
| real occlusions | 0.0914 | 0.0907 (0.992) | 1.3 % | 0.1008 | 0.0998 (0.990) | 1.4 % |
| random keypoints | 0.0398 | 0.0397 (0.999) | 0.2 % | 0.0485 | 0.0485 (1.000) | 0.0 % |
| legs | 0.1052 | 0.1041 (0.990) | 1.1 % | 0.1234 | 0.1220 (0.988) | 1.4 % |
| one arm | 0.0807 | 0.0807 (1.000) | 0.0 % | 0.0890 | 0.0890 (1.000) | 0.1 % |
| real patterns | 0.0734 | 0.0729 (0.994) | 0.5 % | 0.0778 | 0.0774 (0.994) | 0.5 % |

At most 1 % for either, and the same for both: few completions leave the image, so the image
size is not worth a new request field for the accuracy it buys.
"""

import gzip
import json
import sys

import _common  # puts the trainer on the path: first
import numpy as np

from sdrgain import baselines as B
from sdrgain import benchmarks as BM
from sdrgain import cli
from sdrgain import evaluate as EV


def main() -> int:
    args = _common.parse(__doc__)
    _, _, _, fit, val = cli.fit_split(args)
    with gzip.open(args.data, "rt") as f:
        size = {im["id"]: (im["width"], im["height"]) for im in json.load(f)["images"]}
    benches = BM.build(val, seed=args.val_seed + 1, repeat=1)
    methods = (EV.model_method("network", args.model),
               EV.knn_method(B.FrameKNN(fit.xy, fit.obs, k=20, weights="distance", mirrored=True)))
    print("| kind | network | clamped | outside | k-NN | clamped | outside |")
    print("|---|---|---|---|---|---|---|")
    for kind, b in benches.items():
        wh = np.array([size[g] for g in b.group], dtype=np.float64)[:, None, :]  # group: the image id
        cells = []
        for m in methods:
            xy, done, _ = m.complete(b.xy, b.observed)
            sel = b.scored & done
            err = BM.errors(xy, b)[sel].mean()
            outside = ((xy < 0) | (xy > wh)).any(axis=2)[sel].mean()
            clamped = BM.errors(np.clip(xy, 0, wh - 1), b)[sel].mean()
            cells += [f"{err:.4f}", f"{clamped:.4f} ({clamped / err:.3f})", f"{100 * outside:.1f} %"]
        print(f"| {BM.LABEL[kind]} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
