"""Exploration for issue 12, not part of the trainer: is the evaluation's PyPOTS budget enough?

`evaluate` fits each PyPOTS model for about 3,400 optimisation steps of 256 rows (16 epochs over
~54,000 training rows), against the default model's 220,000 steps of 512. A reviewer may ask
whether the PyPOTS rows would fall if the models were trained as long. This fits one PyPOTS
model (the Transformer, the best of the four in every evaluation so far, unless --kind says
otherwise) exactly as `evaluate` does (evaluate.pypots_imputer, its rows drawn as the default
model's training draws them, evaluate.training_rows) with more rows at the same epochs, so each
budget sees fresh masks rather than the same rows again. It fits on the fit persons and scores
on the validation persons (the test split is not read), beside the mean imputation (the floor)
and the evaluation's k-NN (k 20, distance-weighted, mirrored donors). Ratios are to the first
budget's error, with paired bootstrap 95 % intervals over validation images (✓: the whole interval
below 1).

    cd trainer && ../.venv/bin/python experiments/pypots_budget.py [--rows 60000,960000,1920000x32]

Budgets are fitted two at a time (one process per core), the largest first. What it gave
(2026-12-22, model 2.4.0, 12,001 validation persons, 108,153 fit persons; `--rows
60000,960000,1920000,1920000x32`, 57 min on the 2-core Zen 1 VM, fit seconds with two fits at once):

| Transformer budget | fit | real occlusions | random keypoints | legs | one arm | real patterns |
|---|---:|---|---|---|---|---|
| 3,408 steps (the evaluation's) | 51 s | 0.1191 | 0.0546 | 0.1280 | 0.1005 | 0.0873 |
| 54,384 steps (16x) | 814 s | 0.1038 | 0.0456 | 0.1150 | 0.0911 | 0.0807 |
| 108,800 steps (32x) | 1,626 s | 0.1010 | 0.0439 | 0.1151 | 0.0905 | 0.0788 |
| 217,600 steps (64x: 32 epochs over the 32x rows) | 3,366 s | 0.0993 | 0.0437 | 0.1135 | 0.0884 | 0.0775 |
| k-NN (k 20, distance, mirrored donors) | — | 0.1008 | 0.0485 | 0.1234 | 0.0890 | 0.0778 |
| default model 2.4.0 | — | 0.0916 | 0.0400 | 0.1070 | 0.0810 | 0.0729 |

| default model 2.4.0 / | the Transformer at 217,600 steps | the k-NN |
|---|---|---|
| real occlusions | 0.923 [0.912, 0.934] | 0.909 [0.897, 0.922] |
| random keypoints | 0.915 [0.892, 0.937] | 0.825 [0.796, 0.856] |
| legs | 0.944 [0.923, 0.962] | 0.867 [0.840, 0.893] |
| one arm | 0.917 [0.895, 0.940] | 0.910 [0.885, 0.937] |
| real patterns | 0.941 [0.916, 0.964] | 0.938 [0.912, 0.962] |

The evaluation's budget was far from enough: trained 64x as long (about the default model's
220,000 steps, though of 256 rows rather than 512, and 56 single-threaded minutes against the
default model's 2 x 28 on the faster VM) the Transformer's error falls 11-20 %, still falling,
and is below the k-NN's on every benchmark (real occlusions by 1.5 %, random keypoints by 10 %,
legs by 8 %; one arm and real patterns by under 1 %). The default model still beats it
everywhere (every interval below 1), but its ratios to the best baseline at a comparable budget
are 0.92-0.94x rather than 0.83-0.94x against the k-NN alone: on random keypoints 0.915x
rather than 0.825x (0.844x against the k-NN on the test split), so the issue's <= 0.85x is not
met there either once the baseline gets its budget.

What came of it: `evaluate` now screens the four PyPOTS models at this first budget on the
validation persons and fits the best (the Transformer) again at the 32x budget (1,920,000 rows
drawn, 16 epochs: 108,848 steps; the run took 50 min on 2 cores, 41–44 since the fit's batches
are taken whole); on the test split that row is the
best baseline on real occlusions, random keypoints and legs (evaluation.md, 2026-12-23).
"""

import json
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import _common  # puts the trainer on the path: first
import torch

from sdrgain import baselines as B
from sdrgain import benchmarks as BM
from sdrgain import cli
from sdrgain import evaluate as EV
from sdrgain import wholepose as W


def extra(ap):
    ap.add_argument("--kind", default="Transformer", choices=B.PYPOTS_MODELS, help="the PyPOTS model")
    ap.add_argument("--rows", default="60000,240000,480000,960000",
                    help="training rows drawn per budget, comma-separated, each ROWS or ROWSxEPOCHS; the first "
                         "budget is the evaluation's")
    ap.add_argument("--epochs", type=int, help="epochs over them where a budget names none (default: the "
                                               "evaluation's for --kind)")
    ap.add_argument("--jobs", type=int, default=2, help="budgets fitted at once, one process each")


def budget(text: str, epochs: int) -> tuple[int, int]:
    """"ROWS" or "ROWSxEPOCHS" -> (rows, its epochs or `epochs`)."""
    rows, _, own = text.strip().partition("x")
    return int(rows), int(own) if own else epochs


def paired(run_a, run_b, b: BM.Bench) -> dict:
    """Error of a / error of b on the keypoints both complete, with its interval over images."""
    sel = b.scored & run_a[1] & run_b[1]
    return EV.bootstrap_ratio(run_a[0], run_b[0], sel, b.group, EV.FULL.bootstrap, EV.FULL.seed)


def fit_and_score(task):
    """One budget in a worker process: (rows, info, seconds, {kind: (errors, done)})."""
    kind, rows, epochs, fit, mix, benches = task
    S = EV.FULL
    torch.set_num_threads(S.threads)
    masked, truth = EV.training_rows(fit, mix, rows, S.seed + 3)
    model = EV.pypots_imputer(kind, S, epochs).fit(masked, truth)
    method = EV.pipeline_method(kind, {W.WHOLE.name: model}, {W.WHOLE.name: W.WHOLE})
    runs = EV.run_method(method, benches)
    print(f"  {rows} rows: {model.info['optimisation_steps']} steps, {model.fit_seconds:.0f} s", file=sys.stderr,
          flush=True)
    return rows, model.info, model.fit_seconds, {k: r[:2] for k, r in runs.items()}


def main() -> int:
    args = _common.parse(__doc__, extra=extra)
    t0 = time.time()
    budgets = [budget(b, args.epochs or EV.FULL.pypots_epochs[args.kind]) for b in args.rows.split(",")]
    _, _, _, fit, val = cli.fit_split(args)
    benches = BM.build(val, seed=args.val_seed + 1)
    mix = json.loads((args.model / "manifest.json").read_text())["training"]["student"]["config"]["mix"]
    pool = ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn"))
    futures = {b: pool.submit(fit_and_score, (args.kind, *b, fit, mix, benches))
               for b in sorted(budgets, key=lambda b: b[0] * b[1], reverse=True)}
    # the references, while the workers train
    masked, truth = EV.training_rows(fit, mix, EV.FULL.rows, EV.FULL.seed + 3)
    ours = f"the default model ({args.model.name})"
    refs = {ours: EV.model_method(ours, args.model),
            "k-NN (k 20, distance, mirrored donors)": EV.knn_method(
                B.FrameKNN(fit.xy, fit.obs, k=20, weights="distance", mirrored=True)),
            "Mean": EV.pipeline_method("Mean", {W.WHOLE.name: B.MeanImputer().fit(masked, truth)},
                                       {W.WHOLE.name: W.WHOLE})}
    ref_runs = {n: EV.run_method(m, benches) for n, m in refs.items()}
    done = [futures[b].result() for b in budgets]
    pool.shutdown()

    first = done[0][3]
    print(f"{args.kind} on the validation persons ({len(val)} persons, {len(fit)} fit persons): mean error "
          "(pixels / box diagonal) and the ratio to the first budget [95 % interval]\n")
    print("| method | rows | epochs | steps | fit | " + " | ".join(BM.LABEL[k] for k in benches) + " |")
    print("|---|---:|---:|---:|---:|" + "---|" * len(benches))
    for rows, info, secs, runs in done:
        cells = [f"{BM.summary(runs[k][0], b.scored & runs[k][1] & first[k][1])['mean_err']:.4f} "
                 f"({EV._ratio(paired(runs[k], first[k], b))})" for k, b in benches.items()]
        print(f"| {args.kind} | {info['rows']:,} | {info['epochs']} | {info['optimisation_steps']:,} | {secs:.0f} s | "
              + " | ".join(cells) + " |")
    for name, runs in ref_runs.items():
        cells = [f"{BM.summary(runs[k][0], b.scored & runs[k][1])['mean_err']:.4f}" for k, b in benches.items()]
        print(f"| {name} | — | — | — | — | " + " | ".join(cells) + " |")
    # the default model against each: the ratio the evaluation would report with that baseline
    print(f"\n{ours} / each, on the keypoints both complete [95 % interval]\n")
    print("| against | " + " | ".join(BM.LABEL[k] for k in benches) + " |")
    print("|---|" + "---|" * len(benches))
    mine = ref_runs[ours]
    against = [(f"{args.kind}, {info['optimisation_steps']:,} steps", runs) for _, info, _, runs in done]
    for name, runs in [*against, *((n, r) for n, r in ref_runs.items() if n != ours)]:
        cells = [EV._ratio(paired(mine[k], runs[k], b)) for k, b in benches.items()]
        print(f"| {name} | " + " | ".join(cells) + " |")
    print(f"\n{(time.time() - t0) / 60:.1f} min; {EV.FULL.threads} thread per fit, {args.jobs} fits at once")
    return 0


if __name__ == "__main__":
    sys.exit(main())
