"""Tuning without the test split (from trainer/):

    python -m sdrgain validate [train options] [--baselines]        the whole-pose model
    python -m sdrgain validate-paper [train options] [--baselines]  the paper's architecture

Holds out a seeded share of the *training* split's images (the validation persons), trains the
given configuration on the rest as `train` would, and scores it on the validation persons with
the evaluation's benchmarks (benchmarks.py: real occlusions and the synthetic masks);
`--baselines` also scores the baselines there (for the whole-pose model the k-NN variants
whose k, weighting and donor set the evaluation then uses). The test split of `evaluate` is
never read, so a configuration chosen here is not tuned to it.
"""

from __future__ import annotations

import json
import sys
import time

from . import data as D
from . import masks as M
from . import pipeline as PL
from . import report as EV
from . import transforms as T
from .train import runner


def held_out(train_set, fraction: float, seed: int):
    """(fit, held-out) persons of the training split, split by image (data.split)."""
    fit, val = D.split(train_set, seed, fraction)
    if len(fit) == 0 or len(val) == 0:
        raise SystemExit(f"--val-fraction {fraction} leaves no persons on one side")
    return train_set.subset(fit), train_set.subset(val)


def main_paper(args, configs) -> int:
    """Trains the paper architecture's parts (as `train-paper` would) on the fit persons and
    scores them on the validation benchmarks, beside the k-NN variants with --baselines."""
    from . import benchmarks as BM
    from .cli import load_split, train_parts

    t0 = time.time()
    poses, tr, _ = load_split(args.data, args.split_seed)
    fit, val = held_out(poses.subset(tr), args.val_fraction, args.val_seed)
    benches = BM.build(val, seed=args.val_seed + 1, repeat=args.repeat)
    patterns = M.real_patterns(fit.obs)
    parts = T.default_parts()
    print(f"validate-paper: {len(fit)} persons to fit, {len(val)} validation persons", file=sys.stderr)
    tasks = [(p, cfg, fit.subset(fit.complete(p.indices)).xy, patterns, None, not args.quiet, i)
             for i, (cfg, p) in enumerate(zip(configs, parts.values()))]
    results = train_parts(tasks, args.jobs)
    runners = {t[0].name: runner(s) for t, (_, s) in zip(tasks, results)}
    name = "SDR-GAIN paper architecture (this configuration)"
    rows = {name: {}}
    for kind, b in benches.items():
        c = PL.complete(b.xy, b.observed, runners, parts, "observed")
        rows[name][kind] = BM.summary(BM.errors(c.xy, b), b.scored & c.imputed)["mean_err"]
    if args.baselines:
        grid = KNN_GRID[:1] if args.quick else KNN_GRID
        for knn_name, r in knn_scores(fit, benches, grid).items():
            rows[knn_name] = r["kinds"]
    header = ["method"] + [BM.LABEL[k] for k in BM.KINDS]
    print(EV.table(header, [[n] + [EV._f(r[k]) for k in BM.KINDS] for n, r in rows.items()]))
    doc = {"configs": {c.part: vars(c) for c in configs}, "val_fraction": args.val_fraction, "val_seed": args.val_seed,
           "repeat": args.repeat, "scores": rows, "seconds": time.time() - t0,
           "train_seconds": {t[0].name: rec["seconds"] for t, (rec, _) in zip(tasks, results)}}
    if args.json:
        args.json.write_text(json.dumps(EV.clean(doc), indent=1) + "\n")
    return 0


# The k-NN variants validation chooses from (k, weighting, donors mirrored too).
KNN_GRID = ((10, "distance", False), (20, "distance", False), (20, "uniform", False), (10, "distance", True),
            (20, "distance", True), (40, "distance", True))


def knn_scores(fit, benches, grid=KNN_GRID) -> dict:
    """Every k-NN variant's mean error per benchmark kind on the validation persons."""
    from . import baselines as B
    from . import benchmarks as BM

    # one search serves every variant: the distances are shared (FrameKNN.complete_variants)
    knn = B.FrameKNN(fit.xy, fit.obs, k=grid[0][0], weights=grid[0][1], mirrored=any(m for _, _, m in grid))
    completed = {kind: knn.complete_variants(b.xy, b.observed, grid) for kind, b in benches.items()}
    out = {}
    for i, (k, weights, mirrored) in enumerate(grid):
        name = B.FrameKNN.variant_name(k, weights, mirrored)
        out[name] = {"k": k, "weights": weights, "mirrored": mirrored, "kinds": {}}
        for kind, b in benches.items():
            xy, done = completed[kind][i]
            out[name]["kinds"][kind] = BM.summary(BM.errors(xy, b), b.scored & done)["mean_err"]
        print(f"  {name}: " + ", ".join(f"{k_} {v:.4f}" for k_, v in out[name]["kinds"].items()), file=sys.stderr)
    return out


def main_whole(args) -> int:
    """Trains the configuration (teacher + student) on the fit persons; prints its errors on the
    validation benchmarks beside the k-NN variants (--baselines) and the ratios to the best."""
    from . import benchmarks as BM
    from . import wholepose as W
    from .cli import fit_split, train_whole, whole_config

    t0 = time.time()
    _, _, _, fit, val = fit_split(args)
    if args.fit_share < 1:  # the same validation persons, fewer to train on (by image, seeded)
        fit = fit.subset(D.split(fit, args.val_seed + 2, 1 - args.fit_share)[0])
    tcfg, scfg = whole_config(args, "teacher_"), whole_config(args)
    benches = BM.build(val, seed=args.val_seed + 1, repeat=args.repeat, box=scfg.box)
    print(f"validate: {len(fit)} fit persons, {len(val)} validation persons; rows per benchmark: " +
          ", ".join(f"{k} {len(b)}" for k, b in benches.items()), file=sys.stderr)
    student, records = train_whole(fit, tcfg, scfg, args.quiet)
    part = W.part_of(scfg)
    factors, coverage = W.calibration_factors(student, benches, args.mirror_average, part)
    module = W.Exported(student, factors, args.mirror_average)
    rows = {"whole-pose (this configuration)": {}}
    for kind, b in benches.items():
        c = W.complete_with(module, b.xy, b.observed, part, b.box)
        rows["whole-pose (this configuration)"][kind] = BM.summary(BM.errors(c.xy, b), b.scored & c.imputed)["mean_err"]
    knn = knn_scores(fit, {k: b for k, b in benches.items() if b.box is None}) if args.baselines else {}
    for name, r in knn.items():
        rows[name] = r["kinds"]
    header = ["method"] + [BM.LABEL[k] for k in benches]
    print(EV.table(header, [[n] + [EV._f(r.get(k)) for k in benches] for n, r in rows.items()]))
    if knn:
        ours = rows["whole-pose (this configuration)"]
        best = {k: min(r["kinds"][k] for r in knn.values()) for k in BM.KINDS}
        print("ratio to the best k-NN: " + ", ".join(f"{k} {ours[k] / best[k]:.3f}" for k in BM.KINDS))
    print("calibration coverage (pooled factors, per kind): " + json.dumps(coverage))
    doc = {"teacher": vars(tcfg), "student": vars(scfg), "mirror_average": args.mirror_average,
           "fit_share": args.fit_share, "fit_persons": len(fit),
           "val_fraction": args.val_fraction, "val_seed": args.val_seed, "repeat": args.repeat, "scores": rows,
           "knn": knn, "coverage": coverage, "seconds": time.time() - t0,
           "train_seconds": {k: r["seconds"] for k, r in records.items()}}
    if args.json:
        args.json.write_text(json.dumps(EV.clean(doc), indent=1) + "\n")
    return 0


def ablation_table(directory) -> str:
    """Markdown table of the `validate --json` files in a directory (scripts/ablations): each
    run's validation errors and its ratio to the base run; the k-NN variants of the base run."""
    from pathlib import Path

    from . import benchmarks as BM

    runs = {f.stem: json.loads(f.read_text()) for f in sorted(Path(directory).glob("*.json"))}
    if not runs:
        raise SystemExit(f"no validate --json files in {directory}")
    base = runs.get("base")
    ours = "whole-pose (this configuration)"
    # a run with a box input also has the real occlusions given the box: its ratio is to the
    # base's real occlusions (the base has no box)
    kinds = BM.KINDS + tuple(k for k in BM.BOX_KINDS if any(k in r["scores"][ours] for r in runs.values()))
    header = ["run"] + [BM.LABEL[k] for k in kinds] + ["train s"]
    rows = []
    for name, r in sorted(runs.items(), key=lambda t: (t[0] != "base", t[0])):
        sc = r["scores"][ours]
        ref = base["scores"][ours] if base else {}

        def cell(k):
            if k not in sc:
                return "—"
            against = ref.get(k, ref.get("occluded") if k in BM.BOX_KINDS else None)
            return f"{sc[k]:.4f}" + (f" ({sc[k] / against:.3f})" if against and name != "base" else "")

        rows.append([name] + [cell(k) for k in kinds] + [f"{sum(r['train_seconds'].values()):.0f}"])
    out = [EV.table(header, rows)]
    if base and base.get("knn"):
        out += ["", EV.table(["k-NN variant (validation)"] + [BM.LABEL[k] for k in BM.KINDS],
                             [[n] + [f"{v['kinds'][k]:.4f}" for k in BM.KINDS] for n, v in base["knn"].items()])]
    return "\n".join(out)
