"""Exploration for issue 12, not part of the trainer: how close can the whole-pose network get
to the paper's 0.0225 in the paper protocol's dataset reading (GAIN's per-column min-max after
the rotation; complete persons, each coordinate hidden i.i.d. with p_m 0.2)?

Trains `paper.whole_network` with the given settings on the complete *fit* persons (6,137; with
--mirror also their mirror images) and scores it on the 685 complete *validation* persons (the
test split is not read), beside Mean, k-NN and MissForest fitted as the evaluation fits them
(--baselines). --incomplete trains on every fit person whose four anchors (ears, shoulders)
are labelled instead (23,806; the 21,987 inside the complete rows' per-column range), with the
unlabelled entries neither input nor target.

    cd trainer && ../.venv/bin/python experiments/paper_dataset.py --mirror --seed 1

One thread each, two runs at a time on the 2-core VM; about 3.5 min at 256 x 3. What it gave
(2026-12-18; RMSE over the hidden entries of the validation persons; on the evaluation's test
split the first row's recipe gave 0.0271 and the --mirror one 0.0263, so these persons are
~8 % easier):

| run | seed | RMSE | head | body | train s |
|---|---|---|---|---|---|
| 256 x 3, 20,000 steps (the evaluation's recipe until now) | 0 | 0.0249 | 0.0119 | 0.0284 | 197 |
| the same | 1 | 0.0254 | 0.0123 | 0.0290 | 192 |
| the same | 2 | 0.0252 | 0.0126 | 0.0287 | 198 |
| --mirror (the evaluation's recipe now) | 0 | 0.0240 | 0.0114 | 0.0275 | 201 |
| --mirror | 1 | 0.0238 | 0.0113 | 0.0273 | 178 |
| --mirror | 2 | 0.0244 | 0.0116 | 0.0279 | 179 |
| --mirror --steps 10000 | 0 | 0.0256 | 0.0138 | 0.0290 | 105 |
| --mirror --steps 60000 | 0 | 0.0250 | 0.0119 | 0.0286 | 626 |
| --mirror --hidden 512 --layers 4 (residual) | 0 | 0.0235 | 0.0113 | 0.0268 | 877 |
| --incomplete | 0 | 0.0253 | 0.0127 | 0.0287 | 230 |
| --incomplete --mirror | 0 | 0.0250 | 0.0125 | 0.0285 | 218 |
| --incomplete --mirror --steps 40000 | 0 | 0.0244 | 0.0121 | 0.0278 | 447 |
| Mean / k-NN (k 10) / MissForest (--baselines) | 0 | 0.0699 / 0.0317 / 0.0261 | | | 0 / 0 / 131 |

Mirroring is worth 4.4 % (mean of three seeds: 0.0241 against 0.0252; the seeds of one recipe
differ by up to 0.0006), so the evaluation now trains its whole-pose row with it. The rest
does not reach the target: 3x the steps is worse (each of these 12,274 rows is seen ~830 times
in 20,000 steps), 4x the persons with incomplete labels is no better, and twice the width with
a fourth layer buys 2 % for 4.4x the time (outside the evaluation's 45 min). 0.0225 on the test split would be
~0.0207 here: 12 % below the best row.
"""

import dataclasses
import json
import sys
import time
from pathlib import Path

import _common  # puts the trainer on the path: first
import numpy as np
import torch

from sdrgain import cli
from sdrgain import paper as P
from sdrgain import wholepose as W


def options(ap) -> None:
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--mirror", action="store_true")
    ap.add_argument("--incomplete", action="store_true",
                    help="train on every fit person with its anchors labelled (loss on labelled entries)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0, help="the network's seed (the masks keep theirs)")
    ap.add_argument("--baselines", action="store_true")
    ap.add_argument("--json", type=Path)


def main() -> int:
    args = _common.parse(__doc__, model=False, extra=options)
    _, _, _, fit, val = cli.fit_split(args)
    comp, val = fit.subset(fit.complete()), val.subset(val.complete())
    mask_seed = P.Settings().seed + 11  # the evaluation's masks, whatever the network's seed
    S = dataclasses.replace(P.Settings(), whole_hidden=args.hidden, whole_layers=args.layers, whole_steps=args.steps,
                            whole_mirror=args.mirror, threads=args.threads, seed=args.seed)
    space = P.DatasetSpace(comp.xy)
    tr, va = space(comp.xy), space(val.xy)
    if args.incomplete:
        use = fit.subset(P.anchored(fit.obs))
        xy, lab = use.xy, use.obs
    else:
        xy, lab = comp.xy, np.ones(comp.xy.shape[:2], bool)
    if args.mirror:
        mxy, (mlab,) = W.mirror(xy, [lab], np.ones(len(xy), bool))
        xy, lab = np.concatenate([xy, mxy]), np.concatenate([lab, mlab])
    rows, known = space(xy, lab), P.column_labels(lab)
    if args.incomplete:
        # close-ups and the like lie far outside the complete rows' per-column range (pixels are
        # not rescaled in this reading) and would dominate a squared loss: only rows inside it
        inside = np.all(((rows >= 0) & (rows <= 1)) | (known == 0), axis=1)
        print(f"{len(rows)} rows, {inside.sum()} inside the space's range", flush=True)
        rows, known = rows[inside], known[inside]
    mask = P.coordinate_mask(np.random.default_rng(mask_seed), len(va))
    values = (va * mask).astype(np.float32)
    methods = {"whole": P.whole_network(rows, S, None if known.all() else known)}
    if args.baselines:
        methods.update(P.baselines(tr, S))
    out = {"fit_persons": len(comp), "training_rows": len(rows), "validation_persons": len(val),
           "settings": dataclasses.asdict(S)}
    for name, (impute, secs, _) in methods.items():
        t0 = time.time()
        pred = np.where(mask > 0, va, impute(values, mask))
        r = P.rmse(pred, va, mask)
        out[name] = {**r, "train_seconds": secs, "impute_seconds": time.time() - t0}
        print(f"{name}: RMSE {r['pooled']:.4f} (head {r['head']:.4f}, body {r['body']:.4f}); {secs:.0f} s",
              flush=True)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    torch.set_num_threads(1)
    sys.exit(main())
