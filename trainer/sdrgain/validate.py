"""Tuning without the test split: `python -m sdrgain validate [train options]` (from trainer/).

Holds out a seeded share of the *training* persons, trains the given configuration on the rest
(both parts, as `train` would), and scores it on the held-out complete persons under every
keypoint-level mask kind with the evaluation's pixel metric; `--baselines` fits k-NN and
MissForest on the same rows the evaluation uses. The test split of `evaluate` is never read,
so a configuration chosen here is not tuned to it.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from . import evaluate as EV
from . import masks as M
from . import pipeline as PL
from . import transforms as T
from .train import runner


def held_out(train_set, fraction: float, seed: int):
    """(fit, held-out) persons of the training split."""
    perm = np.random.default_rng(seed).permutation(len(train_set))
    n = int(round(len(train_set) * fraction))
    if n < 1 or n >= len(train_set):
        raise SystemExit(f"--val-fraction {fraction} leaves no persons on one side")
    return train_set.subset(np.sort(perm[n:])), train_set.subset(np.sort(perm[:n]))


def bench(val, repeat: int, seed: int) -> EV.Bench:
    """The held-out complete persons, each under `repeat` draws of every mask kind."""
    vc = val.subset(val.complete())
    if len(vc) == 0:
        raise SystemExit("no complete person among the held-out persons")
    xy, diag = np.tile(vc.xy, (repeat, 1, 1)), np.tile(vc.bbox_diag(), repeat)
    rng, n = np.random.default_rng(seed), len(xy)
    masks = {"keypoint": M.keypoint_mask(rng, n, EV.P_M), "legs": M.legs_mask(n), "arm": M.arm_mask(rng, n),
             "real": M.real_mask(rng, n, M.real_patterns(val.obs))}
    return EV.Bench(xy, diag, masks, None, None)


def score(runners: dict, parts: dict, b: EV.Bench) -> dict:
    """Mean pixel error / bbox diagonal per mask kind over the hidden keypoints completed."""
    out = {}
    for kind in EV.KINDS:
        c = PL.complete(b.xy, b.masks[kind], runners, parts, "observed")
        sel = c.imputed & ~b.masks[kind]
        out[kind] = EV.pixel_summary(EV.pixel_errors(c.xy, b.xy, b.diag), sel)
    return out


def main(args, configs) -> int:
    from .cli import load_split, train_parts

    t0 = time.time()
    poses, tr, _ = load_split(args.data, args.split_seed)
    fit, val = held_out(poses.subset(tr), args.val_fraction, args.val_seed)
    b = bench(val, args.repeat, args.val_seed + 1)
    patterns = M.real_patterns(fit.obs)
    parts = T.default_parts()
    print(f"validate: {len(fit)} persons to fit, {len(val)} held out ({len(b.xy) // args.repeat} complete, "
          f"x{args.repeat} mask draws)", file=sys.stderr)
    tasks = [(p, cfg, fit.subset(fit.complete(p.indices)).xy, patterns, None, not args.quiet, i)
             for i, (cfg, p) in enumerate(zip(configs, parts.values()))]
    results = train_parts(tasks, args.jobs)
    rows = {"SDR-GAIN (this configuration)": score({t[0].name: runner(s) for t, (_, s) in zip(tasks, results)},
                                                   parts, b)}
    if args.baselines:
        S = EV.QUICK if args.quick else EV.FULL
        rng = np.random.default_rng(S.seed + 3)
        data = {n: EV.served_rows(fit.subset(fit.complete(p.indices)).xy, p, S.served_rows, rng, cfg.mix, cfg.p_m,
                                  patterns) for cfg, (n, p) in zip(configs, parts.items())}
        for m in EV.fit_baselines("served", parts, "observed", data, S, only=("k-NN", "MissForest")):
            rows[m.name] = score(m.runners, parts, b)
    header = ["method"] + [EV.KIND_LABEL[k] for k in EV.KINDS]
    print(EV.table(header, [[n] + [EV._f(r[k]["mean_err"]) for k in EV.KINDS] for n, r in rows.items()]))
    doc = {"configs": {c.part: vars(c) for c in configs}, "val_fraction": args.val_fraction, "val_seed": args.val_seed,
           "repeat": args.repeat, "scores": rows, "seconds": time.time() - t0,
           "train_seconds": {t[0].name: rec["seconds"] for t, (rec, _) in zip(tasks, results)}}
    if args.json:
        args.json.write_text(json.dumps(EV.clean(doc), indent=1) + "\n")
    return 0
