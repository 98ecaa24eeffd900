"""The evaluation, in one command (from trainer/):

    python -m sdrgain evaluate [--quick] [--model DIR] [--paper-model DIR] [--out DIR]

writes `evaluation.md`, `evaluation.json` and two plots into --out (default: the model
directory) and the headline into its manifest.

    python -m sdrgain compare --model DIR --against DIR [--quick] [--json FILE]

prints two models' errors on the same test benchmarks, paired (`compare`).

Test split: the 20 % of images the models never saw (data.split, by image). Benchmarks
(benchmarks.py): the headline is **real occlusions** (persons with COCO v = 1 keypoints, input
their visible ones, scored on the occluded ones), then the synthetic masks on complete persons.
Every method gets exactly the same inputs and is scored on the same keypoints: the hidden ones
the default model completes (its coverage is reported; a baseline that leaves one of them
unfilled is reported with its own share). Metric: pixel error over the bbox diagonal.

Baselines, each at its best (same information: every labelled training person; the same frame
as the query; budgets reported):
- **k-NN in the query's frame** (baselines.FrameKNN): donors normalized with the query's own
  observed keypoints; k, weighting and mirrored donors chosen on the validation persons; also the
  variant with complete persons only as donors (what the issue measured);
- Mean, MissForest, the four PyPOTS models: fitted in the default model's normalized space on
  training rows drawn as its training draws them (every labelled person, its masks), the truth of
  the hidden labelled entries as their target where the method can use one; the four PyPOTS
  models at a short budget (a screen), then the one with the lowest validation error again at
  a budget comparable to the default model's (fresh rows, ~32x the steps);
- vanilla GAIN (Yoon et al.: no L1 term, alpha 100, hint 0.9), one generator over the whole pose,
  the number of its iterations chosen on the validation persons (it does not improve steadily);
- the paper-architecture model (models/sdr-gain-paper), when present.
Ratios are ours / baseline (< 1: ours is better) with paired bootstrap 95 % intervals over test
images; "beats" only where the whole interval is below 1. The radii's coverage is measured per
benchmark and part. The paper's own protocol (both readings of its eq. 3, its ablations;
paper.py), the vanilla GAIN's training, the k-NN's choice and runs and MissForest's fit run
beside the PyPOTS fits, in two worker processes; the report says when each piece ran.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import platform
import shlex
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from . import baselines as B
from . import benchmarks as BM
from . import data as D
from . import export as E
from . import paper as P
from . import pipeline as PL
from . import wholepose as W
from .report import _f, _pct, bars, clean, log, table

OURS = "SDR-GAIN v2 (default model)"  # the scored model's row, when it is the shipped default
PAPER_MODEL = "SDR-GAIN paper architecture (models/sdr-gain-paper)"
WORKER_NICENESS = 5  # the worker processes' nice value (Workers)


@dataclass
class Settings:
    """Sizes of one evaluation run (the full one, or --quick for tests)."""

    test_max: int = 0  # cap on rows per benchmark (0: all)
    val_max: int = 2000  # cap on validation rows per benchmark for the k-NN choice (0: all)
    rows: int = 60000  # training rows drawn for the fitted baselines (masks as the default model's)
    mf_rows: int = 20000
    mf_trees: int = 10
    mf_depth: int = 12
    mf_iter: int = 3
    mf_max_samples: float = 0.25
    pypots_rows: int = 60000
    # epochs over pypots_rows per model: about 3 min of training each on one thread (Crossformer
    # costs ~6x a step of the others); steps are reported beside the default model's
    pypots_epochs: dict = field(default_factory=lambda: {"Transformer": 16, "Reformer": 16, "Pyraformer": 16,
                                                         "Crossformer": 3})
    # the PyPOTS model with the lowest validation error at that budget is fitted again with fresh rows at
    # about 32x its steps (experiments/pypots_budget.py: 16-64x measured; 64x would add as much again to
    # the run), so the best PyPOTS row has a budget comparable to the default model's
    pypots_long_rows: int = 1920000
    pypots_long_epochs: int = 16
    pypots_batch: int = 256
    pypots_lr: float = 1e-3
    pypots_d_model: int = 64
    gain_iterations: int = 100000
    gain_batch: int = 512
    # the vanilla GAIN is trained on the fit persons and scored on the validation persons every that
    # many iterations, the best kept, stopping after gain_patience scores no better: it does not improve
    # steadily (its error on the validation persons' real occlusions: 0.39 / 0.35 / 0.31 / 0.36 / 0.51 at
    # 2k / 4k / 6k / 10k / 20k iterations; 0: the whole budget on every training person, without a choice)
    gain_checkpoint_every: int = 2000
    gain_patience: int = 5
    bootstrap: int = 1000
    latency_poses: int = 30
    seed: int = 0
    threads: int = 1
    paper: P.Settings = field(default_factory=P.Settings)


FULL = Settings()
QUICK = Settings(test_max=60, val_max=60, rows=600, mf_rows=300, mf_trees=4, mf_depth=6, mf_iter=2, pypots_rows=300,
                 pypots_epochs={k: 1 for k in B.PYPOTS_MODELS}, pypots_long_rows=600, pypots_long_epochs=2,
                 pypots_batch=32, pypots_d_model=16,
                 gain_iterations=40, gain_batch=64, gain_checkpoint_every=10, gain_patience=2, bootstrap=50,
                 latency_poses=2, paper=P.QUICK)


# ----------------------------------------------------------------------------- methods

@dataclass
class Method:
    """Something that completes poses: complete(xy, observed) -> (xy, done [N, 18], radius or
    None); a method that `uses_box` is called complete(xy, observed, box) on a benchmark with
    boxes; one that is `box_only` is not run on the others."""

    name: str
    complete: object
    train_seconds: float | None = None  # None: trained elsewhere (a shipped model)
    info: dict = field(default_factory=dict)
    uses_box: bool = False
    box_only: bool = False


def pipeline_method(name: str, runners: dict, parts: dict, seconds=None, info=None) -> Method:
    def complete(xy, observed, box=None):
        c = PL.complete(xy, observed, runners, parts, box=box)
        return c.xy, c.imputed, c.radius

    uses_box = any(getattr(r, "takes_box", False) for r in runners.values())
    return Method(name, complete, seconds, info or {}, uses_box)


def scored_label(model_dir: Path, manifest: dict) -> str:
    """The scored model's row: OURS for the shipped default, else its name and version (another
    profile or a candidate is not the default model)."""
    from .cli import DEFAULT_MODEL

    if model_dir.resolve() == DEFAULT_MODEL.resolve():
        return OURS
    return f"SDR-GAIN v2 ({manifest['model']['name']} {manifest['model']['version']})"


def model_method(name: str, model_dir: Path) -> Method:
    """A shipped model through its ONNX files (onnxruntime, one thread), as the server runs it."""
    manifest = json.loads((model_dir / "manifest.json").read_text())
    runners = {p["name"]: E.ort_runner(model_dir / p["file"]) for p in manifest["parts"]}
    return pipeline_method(name, runners, E.load_parts(manifest), None,
                           {"manifest": str(model_dir / "manifest.json"), "version": manifest["model"]["version"]})


def knn_method(knn: B.FrameKNN, name: str | None = None) -> Method:
    def complete(xy, observed, box=None):
        out, done = knn.complete(xy, observed, box)
        return out, done, None

    with_box = knn.box_weight > 0
    return Method(name or knn.name, complete, 0.0, dict(knn.info), with_box, with_box)


def training_rows(train_set: D.Poses, mix: dict, n: int, seed: int):
    """(masked [R, 36] NaN where hidden, truth [R, 36] NaN where unlabelled): rows as the default
    model's training draws them, in its normalized space."""
    cfg = W.WholeConfig(mix=dict(mix), seed=seed)
    s = W.Sampler(train_set.xy, train_set.obs, train_set.vis, cfg, chunk=max(n, 1024))
    s.refill()
    values, mask, truth, target, _, _ = (t.numpy().astype(np.float64) for t in s.buf)
    values, mask, truth, target = values[:n], mask[:n], truth[:n], target[:n]
    known = np.concatenate([mask[:, :18] + target, mask[:, 18:] + target], axis=1) > 0
    return np.where(mask > 0, values, np.nan), np.where(known, truth, np.nan)


def pypots_imputer(kind: str, S: Settings, epochs: int | None = None) -> B.PyPOTSImputer:
    """The PyPOTS model `kind` as the evaluation fits it (its epochs unless `epochs` is given)."""
    return B.PyPOTSImputer(kind, W.WHOLE.d, S.pypots_epochs[kind] if epochs is None else epochs, S.pypots_batch,
                           S.seed, S.threads, S.pypots_lr, d_model=S.pypots_d_model, d_ffn=2 * S.pypots_d_model,
                           n_heads=4 if S.pypots_d_model >= 32 else 2)


def baseline_rows(fit: D.Poses, mix: dict, S: Settings):
    """The rows Mean, MissForest and the short PyPOTS fits learn from: S.rows drawn from the fit
    persons (the training persons less the validation ones: their draw loses nothing by it, and
    the PyPOTS models' screen on the validation persons stays clean). The same rows wherever
    drawn (the draw is seeded), so a worker that fits MissForest draws them itself."""
    return training_rows(fit, mix, S.rows, S.seed + 3)


def fit_missforest(fit: D.Poses, mix: dict, S: Settings) -> B.MissForest:
    """MissForest on the baseline rows: half of them masked, the other half with their truth."""
    masked, truth = baseline_rows(fit, mix, S)
    half = min(S.mf_rows, len(masked)) // 2
    model = B.MissForest(S.mf_trees, S.mf_depth, S.mf_iter, S.seed, max_samples=S.mf_max_samples)
    return model.fit(masked[half:2 * half], truth[:half])


def fitted_baselines(train_set: D.Poses, fit: D.Poses, mix: dict, S: Settings, val_benches: dict) -> list[Method]:
    """Mean and the PyPOTS models in the default model's normalized space, on the baseline rows;
    then the PyPOTS model best on the validation persons, fitted again at the long budget on every
    training person. (MissForest is fitted beside, in a worker: fit_missforest.)"""
    masked, truth = baseline_rows(fit, mix, S)
    out = [_fitted("Mean", B.MeanImputer().fit(masked, truth))]
    for kind in B.PYPOTS_MODELS:
        out.append(_fitted(kind, pypots_imputer(kind, S).fit(masked[:S.pypots_rows], truth[:S.pypots_rows])))
    del masked, truth
    screen = screen_pypots([m for m in out if m.name in B.PYPOTS_MODELS], val_benches)
    kind = min(screen, key=screen.get)
    masked, truth = training_rows(train_set, mix, S.pypots_long_rows, S.seed + 5)  # fresh masks, not the same rows
    model = pypots_imputer(kind, S, S.pypots_long_epochs).fit(masked, truth)
    name = f"{kind}, {model.info['optimisation_steps']:,} steps — chosen on validation"
    out.append(_fitted(name, model, {"screen_validation": screen}))
    return out


def _fitted(name: str, model, extra: dict | None = None) -> Method:
    log(f"  fitted {name}: {model.fit_seconds:.0f} s")
    return pipeline_method(name, {W.WHOLE.name: model}, {W.WHOLE.name: W.WHOLE}, model.fit_seconds,
                           {"optimisation_steps": None, **model.info, **(extra or {})})


def validation_error(m: Method, val_benches: dict) -> float:
    """Mean error over the validation benchmarks given (each kind weighted equally, as the k-NN's
    choice): what every choice on the validation persons minimises."""
    runs = run_method(m, val_benches)
    return float(np.mean([BM.summary(runs[k][0], b.scored & runs[k][1])["mean_err"] for k, b in val_benches.items()]))


def screen_pypots(methods: list[Method], val_benches: dict) -> dict:
    """name -> validation_error over the validation benchmarks without boxes: which PyPOTS model
    gets the long budget."""
    out = {}
    for m in methods:
        out[m.name] = validation_error(m, val_benches)
        log(f"  {m.name} on validation persons: {out[m.name]:.4f}")
    return out


def train_vanilla_gain(train_set: D.Poses, fit: D.Poses, val_benches: dict, S: Settings):
    """GAIN as Yoon et al. wrote it (MSE on observed entries, adversarial term with hints, no L1
    penalty, alpha 100), one generator over all 18 keypoints without rotation, trained on every
    labelled person (masks as the default model's, over its labelled keypoints). With
    S.gain_checkpoint_every, on the fit persons only, scored on the validation benchmarks (without
    boxes) that often, and the best generator kept (train.train's checkpoints): the recipe at its
    best, since it does not improve steadily. (served generator, its part, training record,
    training persons); run in a worker process."""
    from .train import Sampler, TrainConfig, train
    from .train import runner as torch_runner

    part = P.whole_part(rotate=False)
    cfg = TrainConfig(part="all", mask="mixture", mix={"keypoint": 0.4, "real": 0.4, "legs": 0.1, "arm": 0.1},
                      iterations=S.gain_iterations, batch_size=S.gain_batch, loss="mse", residual=False,
                      l1_lambda=0.0, alpha=100.0, seed=S.seed, threads=S.threads)
    persons = fit if S.gain_checkpoint_every else train_set  # never trained on the persons it is chosen on
    pool = persons.subset(persons.obs.sum(1) >= 6)
    sampler = Sampler(pool.xy, part, cfg, M_patterns(persons), labelled=pool.obs)
    checkpoints = None
    if S.gain_checkpoint_every:
        def score(served):
            return validation_error(pipeline_method("GAIN", {"all": torch_runner(served)}, {"all": part}), val_benches)

        checkpoints = (S.gain_checkpoint_every, S.gain_patience, score)
    served, rec = train(sampler, cfg, progress=False, checkpoints=checkpoints)
    return served, part, rec, int(len(pool))


def vanilla_gain_method(trained, S: Settings) -> Method:
    from .train import runner as torch_runner

    served, part, rec, persons = trained
    log(f"  trained vanilla GAIN: {rec['seconds']:.0f} s")
    info = {"config": rec["config"], "optimisation_steps": rec.get("kept_step", S.gain_iterations),
            "training_persons": persons}
    if "checkpoints" in rec:
        info.update({k: rec[k] for k in ("checkpoints", "kept_step", "trained_steps")})
    return pipeline_method("GAIN (vanilla, whole pose)", {"all": torch_runner(served)}, {"all": part}, rec["seconds"],
                           info)


def M_patterns(poses: D.Poses) -> np.ndarray:
    from . import masks as M

    return M.real_patterns(poses.obs)


def choose_knn(fit: D.Poses, val_benches: dict) -> tuple[dict, dict]:
    """The k-NN variant with the lowest mean error over the validation benchmarks (each kind
    weighted equally); (its settings, every variant's scores)."""
    from .validate import knn_scores

    scores = knn_scores(fit, val_benches)
    best = min(scores.values(), key=lambda r: np.mean(list(r["kinds"].values())))
    return {k: best[k] for k in ("k", "weights", "mirrored")}, scores


# ----------------------------------------------------------------------------- scoring

def run_method(m: Method, benches: dict) -> dict:
    """kind -> (errors [N, 18], done [N, 18], radius [N, 18, L] px or None, seconds). A method
    without a box answers a benchmark with boxes as the one without (the same rows, run once);
    a box-only method leaves the benchmarks without boxes unanswered."""
    out, seen = {}, {}
    for kind, b in benches.items():
        if m.box_only and b.box is None:
            out[kind] = (np.full(b.scored.shape, np.nan), np.zeros_like(b.scored), None, 0.0)
            continue
        key = (id(b.xy), id(b.observed))
        if not m.uses_box and key in seen:
            out[kind] = seen[key]
            continue
        t0 = time.perf_counter()
        xy, done, radius = m.complete(b.xy, b.observed, b.box) if m.uses_box else m.complete(b.xy, b.observed)
        out[kind] = (BM.errors(xy, b), done & ~b.observed, radius, time.perf_counter() - t0)
        seen[key] = out[kind]
    return out


def bootstrap_ratio(err_a, err_b, sel, group, draws: int, seed: int) -> dict:
    """mean(err_a) / mean(err_b) over the selected keypoints, and its paired bootstrap 95 %
    interval, resampling whole groups (test images) with replacement."""
    rows = sel.any(axis=1)
    g = np.unique(group[rows], return_inverse=True)[1]
    sa = np.bincount(g, weights=np.where(sel, err_a, 0.0)[rows].sum(1))
    sb = np.bincount(g, weights=np.where(sel, err_b, 0.0)[rows].sum(1))
    ratio = float(sa.sum() / sb.sum()) if sb.sum() > 0 else float("nan")
    if len(sa) < 2:
        return {"ratio": ratio, "ci95": [float("nan"), float("nan")]}
    rng = np.random.default_rng(seed)
    counts = rng.multinomial(len(sa), np.full(len(sa), 1.0 / len(sa)), size=draws)
    boot = (counts @ sa) / np.maximum(counts @ sb, 1e-300)
    lo, hi = np.quantile(boot, [0.025, 0.975])
    return {"ratio": ratio, "ci95": [float(lo), float(hi)]}


def score(methods: list[Method], benches: dict, S: Settings, done: dict | None = None) -> dict:
    """Per method and benchmark: error summaries on the keypoints the scored model (the first
    method) completes, ratios to it with intervals, coverage, and (for models with radii) how often
    the radii hold the truth. `done`: name -> run_method's runs of methods run already (a worker's)."""
    runs = {m.name: (done or {}).get(m.name) or run_method(m, benches) for m in methods}
    ours = runs[methods[0].name]
    shipped = [n for n in (methods[0].name, PAPER_MODEL) if n in runs]
    res = {}
    for m in methods:
        r = runs[m.name]
        res[m.name] = {"train_seconds": m.train_seconds, "info": m.info, "kinds": {}}
        for kind, b in benches.items():
            err, done, radius, secs = r[kind]
            ref = b.scored & ours[kind][1]
            sel = ref & done
            entry = {**BM.summary(err, sel), "parts": BM.by_part(err, sel),
                     "share_of_scored": float(sel.sum() / max(ref.sum(), 1)),
                     "coverage": float((b.scored & done).sum() / max(b.scored.sum(), 1)),
                     "seconds_per_pose": secs / max(len(b), 1)}
            # each shipped model / this method, on the keypoints both completed
            entry["vs"] = {s: bootstrap_ratio(runs[s][kind][0], err, sel & runs[s][kind][1], b.group, S.bootstrap,
                                              S.seed) for s in shipped if s != m.name}
            if radius is not None:
                entry["radius_coverage"], entry["radius_coverage_ci95"] = radius_coverage(
                    err * b.diag[:, None], radius, sel, b.group, S.bootstrap, S.seed)
            res[m.name]["kinds"][kind] = entry
        log(f"  {m.name}: " + ", ".join(f"{k} {res[m.name]['kinds'][k]['mean_err']:.4f}" for k in benches))
    return res


def radius_coverage(err_px, radius, sel, group=None, draws: int = 0, seed: int = 0):
    """(share of scored keypoints within each radius level, overall and per part; and with
    `group` and `draws`, the bootstrap 95 % interval of each share, resampling whole groups
    (test images) as the ratios' intervals do, else None)."""
    out, ci = {}, ({} if draws and group is not None else None)
    for li, q in enumerate(W.LEVELS):
        inside = (err_px <= radius[..., li]).astype(np.float64)
        row, row_ci = {}, {}
        for name, cols in (("all", range(18)), ("head", BM.HEAD_KEYPOINTS), ("body", BM.BODY_KEYPOINTS)):
            m = np.zeros(18, dtype=bool)
            m[list(cols)] = True
            s = sel & m[None, :]
            row[name] = float(inside[s].mean()) if s.any() else float("nan")
            if ci is not None:
                row_ci[name] = bootstrap_ratio(inside, np.ones_like(inside), s, group, draws, seed)["ci95"] \
                    if s.any() else [float("nan"), float("nan")]
        out[f"{q:g}"] = row
        if ci is not None:
            ci[f"{q:g}"] = row_ci
    return out, ci


def latency(m: Method, bench: BM.Bench, n: int, budget_s: float = 4.0) -> float:
    """Median seconds to complete one pose (batch 1, pre/post-processing included)."""
    idx = np.arange(min(n, len(bench)))
    if len(idx) == 0:
        return float("nan")
    m.complete(bench.xy[:1], bench.observed[:1])
    times, start = [], time.perf_counter()
    for i in idx:
        t0 = time.perf_counter()
        m.complete(bench.xy[i:i + 1], bench.observed[i:i + 1])
        times.append(time.perf_counter() - t0)
        if len(times) >= 3 and time.perf_counter() - start > budget_s:
            break
    return float(np.median(times))


# ----------------------------------------------------------------------------- main

def _cap(benches: dict, n: int, seed: int) -> dict:
    """At most n rows per benchmark, drawn once for benchmarks that share their rows (a kind with
    boxes and the same kind without keep sharing their arrays)."""
    if not n:
        return benches
    rng = np.random.default_rng(seed)
    out, done = {}, {}
    for k, b in benches.items():
        if len(b) > n:
            key = (id(b.xy), id(b.observed))
            if key not in done:
                i = np.sort(rng.choice(len(b), n, replace=False))
                done[key] = (i, b.xy[i], b.observed[i], b.scored[i], b.diag[i], b.group[i])
            i, xy, obs, scored, diag, group = done[key]
            b = BM.Bench(b.kind, xy, obs, scored, diag, group, None if b.box is None else b.box[i])
        out[k] = b
    return out


def benches_of_test_split(test_set: D.Poses, S: Settings, box: bool = False) -> dict:
    """The test split's benchmarks, as every reading of the test split builds them (`evaluate`,
    `compare`): the same masks, seed and cap (the real occlusions with boxes too, when asked)."""
    return _cap(BM.build(test_set, seed=S.seed + 1, box=box), S.test_max, S.seed)


BOX_WEIGHTS = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2)  # the k-NN box weights validation chooses from


def choose_box_weight(fit: D.Poses, val_benches: dict, knn_choice: dict) -> tuple[float, dict]:
    """The box weight of the chosen k-NN with the lowest error on the validation persons' real
    occlusions given their box; (it, every weight's error)."""
    b = val_benches["occluded_box"]
    knn = B.FrameKNN(fit.xy, fit.obs, boxes=fit.box, **knn_choice)
    plain = (knn_choice["k"], knn_choice["weights"], knn_choice["mirrored"])
    runs = knn.complete_variants(b.xy, b.observed, [(*plain, w) for w in BOX_WEIGHTS], b.box)  # distances shared
    scores = {}
    for w, (xy, done) in zip(BOX_WEIGHTS, runs):
        scores[w] = BM.summary(BM.errors(xy, b), b.scored & done)["mean_err"]
        log(f"  k-NN box weight {w:g}: real occlusions with the box {scores[w]:.4f}")
    return min(scores, key=scores.get), scores


def _job(task):
    """One piece of the run in a worker process (single-threaded, as the main one): a reading of
    the paper protocol, its ablations, the vanilla GAIN's training, the k-NN's choice and runs,
    or MissForest's fit."""
    what, S, payload = task
    torch.set_num_threads(S.threads)
    t0 = time.time()
    if what == "vanilla GAIN":
        out = train_vanilla_gain(*payload, S)
    elif what == "k-NN":
        out = knn_part(*payload)
    elif what == "MissForest":
        out = fit_missforest(*payload, S)
    else:
        train_xy, test_xy, recipe = payload
        if what.startswith("ablations "):  # "ablations i/n": a share of them (paper.ablations)
            i, n = (int(v) for v in what.split()[1].split("/"))
            out = P.ablations(train_xy, test_xy, S.paper, recipe, (i - 1, n))
        else:
            out = P.reading(what, train_xy, test_xy, S.paper, recipe)
    return out, (t0, time.time())


class Workers:
    """The worker processes' pieces: submitted in order, each one's result and when it ran."""

    def __init__(self, n: int = 2):
        # The workers run niced: the main process's PyPOTS fits are the critical path, and on two
        # cores the scheduler then keeps one core for them and shares the other between the workers.
        self.pool = ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn"),
                                        initializer=os.nice, initargs=(WORKER_NICENESS,))
        self.futures: dict = {}
        self.spans: dict[str, tuple[float, float]] = {}

    def submit(self, what: str, S: Settings, payload) -> None:
        self.futures[what] = self.pool.submit(_job, (what, S, payload))

    def result(self, what: str):
        out, self.spans[what] = self.futures[what].result()
        return out

    def shutdown(self, t_start: float) -> dict:
        """Each piece's start and end, in seconds from the run's start."""
        self.pool.shutdown()
        return {w: [round(a - t_start, 1), round(b - t_start, 1)] for w, (a, b) in self.spans.items()}


class Stages:
    """Wall time per stage of the run, logged as each ends."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.t0 = time.time()

    def done(self, name: str) -> None:
        self.seconds[name] = time.time() - self.t0
        log(f"{name}: {self.seconds[name]:.0f} s")
        self.t0 = time.time()


def _output_dir(args, model_dir: Path, quick: bool) -> Path:
    from .cli import DEFAULT_MODEL

    out = Path(args.out if getattr(args, "out", None) else model_dir)
    if quick and out.resolve() == DEFAULT_MODEL.resolve():
        import tempfile

        out = Path(tempfile.gettempdir()) / "sdrgain-evaluate-quick"  # never over the shipped report
        log(f"--quick: writing to {out}, not over the shipped model's report")
    out.mkdir(parents=True, exist_ok=True)
    return out


def knn_methods(train_set: D.Poses, knn_choice: dict) -> list[Method]:
    """The k-NN rows: the variant chosen on validation (and with the box, when a box weight was
    chosen), both with every training person as a donor; and the complete persons as donors."""
    plain = {k: knn_choice[k] for k in ("k", "weights", "mirrored")}
    best = B.FrameKNN(train_set.xy, train_set.obs, **plain)
    out = [knn_method(best, f"{best.name} — chosen on validation")]
    if "box_weight" in knn_choice:
        boxed = B.FrameKNN(train_set.xy, train_set.obs, boxes=train_set.box, box_weight=knn_choice["box_weight"],
                           **plain)
        out.append(knn_method(boxed, f"{boxed.name} — chosen on validation"))
    comp = train_set.subset(train_set.complete())
    out.append(knn_method(B.FrameKNN(comp.xy, comp.obs, k=10, weights="distance"),
                          "k-NN (k 10, distance, complete persons as donors)"))
    return out


def knn_part(train_set: D.Poses, fit: D.Poses, val_benches: dict, benches: dict) -> tuple[dict, dict, dict]:
    """The k-NN's share of the run (a worker's): its settings chosen on the validation persons
    (the box weight too where the benchmarks have boxes), then every k-NN row run on the test
    benchmarks. (its settings, every variant's validation scores, name -> run_method's runs)."""
    knn_choice, knn_val = choose_knn(fit, plain_benches(val_benches))
    if "occluded_box" in val_benches:
        knn_choice["box_weight"], knn_choice["box_weight_validation"] = choose_box_weight(fit, val_benches,
                                                                                          knn_choice)
    return knn_choice, knn_val, {m.name: run_method(m, benches) for m in knn_methods(train_set, knn_choice)}


def plain_benches(benches: dict) -> dict:
    """The benchmarks without boxes: what every choice on the validation persons is made on."""
    return {k: b for k, b in benches.items() if b.box is None}


def _command(args, model_dir: Path, quick: bool) -> str:
    """The command line that reproduces this run."""
    from .cli import DEFAULT_DATA, DEFAULT_MODEL

    argv = ["python", "-m", "sdrgain", "evaluate"] + (["--quick"] if quick else [])
    if model_dir.resolve() != DEFAULT_MODEL.resolve():
        argv += ["--model", str(args.model)]
    if getattr(args, "out", None) and Path(args.out).resolve() != model_dir.resolve():
        argv += ["--out", str(args.out)]
    if Path(args.data).resolve() != DEFAULT_DATA.resolve():
        argv += ["--data", str(args.data)]
    return " ".join(shlex.quote(a) for a in argv)


def _write(doc: dict, out: Path, model_dir: Path, paper_dir: Path | None, paper_manifest: dict | None) -> None:
    """evaluation.json / .md (and the headline in the manifest) for the default model; the
    paper model's evaluation.md (and headline) from the same run: into the paper model's folder
    only when the model scored is the shipped default one (another model, e.g. a candidate, is
    not the paper model's comparison), else beside the report, in paper-model/."""
    from .cli import DEFAULT_MODEL

    (out / "evaluation.json").write_text(json.dumps(doc, indent=1) + "\n")
    (out / "evaluation.md").write_text(render(doc))
    full = out.resolve() == model_dir.resolve()
    if full:
        E.record_evaluation(model_dir, headline(doc))
    if paper_manifest:
        shipped = full and model_dir.resolve() == DEFAULT_MODEL.resolve()
        pout = paper_dir if shipped else out / "paper-model"
        pout.mkdir(parents=True, exist_ok=True)
        title = f"{paper_manifest['model']['name']} {paper_manifest['model']['version']} (the paper's architecture)"
        # its plots are the default model's, beside that model's report
        text = render(doc, PAPER_MODEL, title).replace("](", f"]({os.path.relpath(out.resolve(), pout.resolve())}/")
        if shipped:
            E.record_evaluation(paper_dir, headline(doc, PAPER_MODEL))
        (pout / "evaluation.md").write_text(text)


def main(args) -> int:
    from .cli import PAPER_MODEL as PAPER_DIR
    from .cli import fit_split, total_steps

    t_start = time.time()
    quick = bool(getattr(args, "quick", False))
    S = QUICK if quick else FULL
    model_dir = Path(args.model)
    out = _output_dir(args, model_dir, quick)
    torch.set_num_threads(S.threads)
    stages = Stages()

    poses, tr, te, fit, val = fit_split(args)
    train_set, test_set = poses.subset(tr), poses.subset(te)
    manifest = json.loads((model_dir / "manifest.json").read_text())
    box = any(E.takes_box(p) for p in manifest["parts"])
    ours = scored_label(model_dir, manifest)
    benches = benches_of_test_split(test_set, S, box)
    val_benches = _cap(BM.build(val, seed=args.val_seed + 1, box=box), S.val_max, S.seed)
    split = D.split_record(poses, tr, te, args.split_seed)
    warnings = []
    if manifest.get("data", {}).get("split", {}).get("test_ids_sha256") not in (None, split["test_ids_sha256"]):
        warnings.append("the model's recorded test split differs from this evaluation's split: its training data "
                        "may overlap the test persons")
    stages.done("data")

    # The pieces that need nothing the main process makes run beside it in two worker processes:
    # the paper protocol's readings and ablations and the vanilla GAIN's training (the longest
    # first), then the k-NN's choice and its runs on the test benchmarks, and MissForest. The
    # main process fits the PyPOTS models, whose long fit is the run's longest piece (the workers
    # are niced so that it keeps a core); three single-threaded processes on two cores keep both
    # busy to the end.
    paper_dir = Path(getattr(args, "paper_model", None) or PAPER_DIR)
    paper_manifest = json.loads((paper_dir / "manifest.json").read_text()) \
        if (paper_dir / "manifest.json").exists() else None
    recipe = P.served_recipe(paper_manifest.get("training", {}), S.paper.recipe_iterations) if paper_manifest else {}
    comp_train, comp_test = train_set.subset(train_set.complete()), test_set.subset(test_set.complete())
    paper_payload = (comp_train.xy, comp_test.xy, recipe)
    mix = manifest.get("training", {}).get("student", {}).get("config", {}).get("mix") or dict(W.DEFAULT_MIX)
    workers = Workers()
    plain_val = plain_benches(val_benches)  # what the choices on the validation persons are made on
    workers.submit("vanilla GAIN", S, (train_set, fit, plain_val))
    for what in P.READINGS:
        workers.submit(what, S, paper_payload)
    workers.submit("k-NN", S, (train_set, fit, val_benches, benches))
    workers.submit("MissForest", S, (fit, mix))
    # the ablations last, one piece each, so that both workers end together
    n = len(P.ablation_variants(recipe)) if S.paper.ablations else 0
    paper_parts = (*P.READINGS, *(f"ablations {i}/{n}" for i in range(1, n + 1)))
    for what in paper_parts[len(P.READINGS):]:
        workers.submit(what, S, paper_payload)

    fitted = fitted_baselines(train_set, fit, mix, S, plain_val)
    stages.done("PyPOTS models fitted")
    knn_choice, knn_val, knn_runs = workers.result("k-NN")
    stages.done("k-NN chosen on validation persons and run (waited for)")
    methods = [model_method(ours, model_dir)]
    if paper_manifest:
        methods.append(model_method(PAPER_MODEL, paper_dir))
    methods += knn_methods(train_set, knn_choice)
    methods += [fitted[0], _fitted("MissForest", workers.result("MissForest")), *fitted[1:]]
    methods.append(vanilla_gain_method(workers.result("vanilla GAIN"), S))
    stages.done("MissForest and vanilla GAIN (waited for)")
    results = score(methods, benches, S, knn_runs)
    stages.done("scoring")
    paper = P.assemble({what: workers.result(what) for what in paper_parts}, comp_train.xy, comp_test.xy, S.paper)
    stages.done("paper protocol (waited for)")
    worker_spans = workers.shutdown(t_start)
    for m in methods:  # once the workers are done: timed on an otherwise idle machine
        results[m.name]["latency"] = latency(m, benches["keypoint"], S.latency_poses)
    stages.done("latency")

    doc = {
        "command": _command(args, model_dir, quick), "quick": quick,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": f"{platform.machine()}, {_cores()} cores, torch {torch.__version__} "
                   f"({S.threads} thread(s) per process)",
        "settings": dataclasses.asdict(S), "warnings": warnings,
        "model": {**manifest["model"], "dir": str(model_dir),
                  "steps": total_steps(manifest.get("training", {})),
                  "parts": [{k: p[k] for k in ("name", "file", "sha256")} for p in manifest["parts"]]},
        "data": {"source": Path(args.data).name, "sha256": D.sha256(args.data), "persons": len(poses),
                 "split": split, "validation_persons": len(val),
                 "benchmark_rows": {k: len(b) for k, b in benches.items()},
                 "scored_keypoints": {k: int(b.scored.sum()) for k, b in benches.items()}},
        "labels": {k: BM.LABEL[k] for k in benches}, "ours": ours, "knn_choice": knn_choice, "knn_validation": knn_val,
        "results": results, "paper": paper, "stage_seconds": stages.seconds,
        "worker_spans": worker_spans, "worker_niceness": WORKER_NICENESS,
    }
    doc["plots"] = plots(out, doc)
    doc["wall_seconds"] = time.time() - t_start
    doc = clean(doc)
    _write(doc, out, model_dir, paper_dir, paper_manifest)
    log(f"wrote {out / 'evaluation.md'} and evaluation.json in {doc['wall_seconds'] / 60:.1f} min")
    return 0


def paired(a: Method, b: Method, benches: dict, S: Settings) -> dict:
    """kind -> keypoints both complete (n), each one's mean error there (model, against) and
    the ratio a / b with its paired bootstrap interval over the benchmark's groups (images)."""
    ra, rb = run_method(a, benches), run_method(b, benches)
    rows = {}
    for kind, bench in benches.items():
        sel = bench.scored & ra[kind][1] & rb[kind][1]
        rows[kind] = {"n": int(sel.sum()),
                      "model": BM.summary(ra[kind][0], sel)["mean_err"],
                      "against": BM.summary(rb[kind][0], sel)["mean_err"],
                      **bootstrap_ratio(ra[kind][0], rb[kind][0], sel, bench.group, S.bootstrap, S.seed)}
    return rows


def compare(args) -> int:
    """Two models on the test split's benchmarks, paired: the error of --model over that of
    --against on the hidden keypoints both complete, with the paired bootstrap interval over test
    images (the same benchmarks, settings and seed as `evaluate`). For the decision between two
    finished models whose recipes were chosen on the validation persons; choosing a recipe here
    would tune it to the test split; `--on validation` reads the validation persons instead (the
    benchmarks `validate` builds), for that choice."""
    from .cli import fit_split

    S = QUICK if args.quick else FULL
    poses, tr, te, _, val = fit_split(args)
    a, b = (model_method(str(d), Path(d)) for d in (args.model, args.against))
    box = a.uses_box or b.uses_box
    on = getattr(args, "on", "test")
    if on == "validation":
        benches = _cap(BM.build(val, seed=args.val_seed + 1, box=box), S.test_max, S.seed)
    else:
        benches = benches_of_test_split(poses.subset(te), S, box)
    rows = paired(a, b, benches, S)
    doc = {"model": a.info, "against": b.info, "quick": bool(args.quick), "on": on, "kinds": rows}
    head = f"{a.info['manifest']} ({a.info['version']}) / {b.info['manifest']} ({b.info['version']}), " + \
        ("the validation persons" if on == "validation" else "the test split")
    lines = [f"| benchmark | keypoints | {a.info['version']} | {b.info['version']} | ratio [95 % interval] |",
             "|---|---:|---:|---:|---|"]
    for kind, r in rows.items():
        verdict = " better" if r["ci95"][1] < 1 else " worse" if r["ci95"][0] > 1 else ""
        lines.append(f"| {BM.LABEL[kind]} | {r['n']} | {r['model']:.4f} | {r['against']:.4f} | "
                     f"{r['ratio']:.3f} [{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}]{verdict} |")
    print(head + (" — QUICK run, sizes reduced: not a result" if args.quick else "") + "\n\n" + "\n".join(lines))
    if args.json:
        Path(args.json).write_text(json.dumps(clean(doc), indent=2) + "\n")
    return 0


def _cores() -> int:
    import os

    return os.cpu_count() or 1


# ----------------------------------------------------------------------------- report

def scored_row(doc: dict) -> str:
    """The scored model's row of a report (reports older than that key scored the default)."""
    return doc.get("ours", OURS)


def best_baseline(doc: dict, kind: str) -> str | None:
    """The baseline with the lowest error on a benchmark (the shipped models are not baselines)."""
    cands = [(r["kinds"][kind]["mean_err"], n) for n, r in doc["results"].items()
             if n not in (scored_row(doc), PAPER_MODEL) and r["kinds"][kind]["mean_err"] is not None
             and r["kinds"][kind]["share_of_scored"] >= 0.99]
    return min(cands)[1] if cands else None


def headline(doc: dict, name: str | None = None) -> dict:
    """What a shipped model's manifest keeps of the report (`name`: its row; the scored model's)."""
    name = name or scored_row(doc)
    ours = doc["results"][name]["kinds"]
    out = {"report": "evaluation.md", "created": doc["created"],
           "pixel_error_over_bbox_diagonal": {k: v["mean_err"] for k, v in ours.items()},
           "pck@0.1": {k: v["pck@0.1"] for k, v in ours.items()},
           "coverage": {k: v["coverage"] for k, v in ours.items()}, "ratio_to_best_baseline": {}}
    for k in ours:
        b = best_baseline(doc, k)
        if b:
            out["ratio_to_best_baseline"][k] = {"baseline": b, **doc["results"][b]["kinds"][k]["vs"][name]}
    if "radius_coverage" in ours.get("occluded", {}):
        out["radius_coverage"] = {k: v["radius_coverage"] for k, v in ours.items()}
        out["radius_coverage_ci95"] = {k: v.get("radius_coverage_ci95") for k, v in ours.items()}
    rd = doc["paper"]["readings"]
    out["paper_protocol_rmse"] = {r: rd[r][P.WHOLE_ROW]["rmse"]["pooled"] for r in rd}
    return out


def _ratio(e: dict | None) -> str:
    if not e or e.get("ratio") is None:
        return "—"
    lo, hi = e["ci95"]
    mark = " ✓" if hi is not None and hi < 1 else ""
    return f"{e['ratio']:.3f} [{_f(lo, '{:.3f}')}, {_f(hi, '{:.3f}')}]{mark}"


def plots(out: Path, doc: dict) -> list[str]:
    kinds = list(doc["labels"])
    names = [n for n in doc["results"] if doc["results"][n]["kinds"]["occluded"]["share_of_scored"] > 0.5]
    series = {n: [doc["results"][n]["kinds"][k]["mean_err"] for k in kinds] for n in names}
    bars(out / "error_by_benchmark.png", [doc["labels"][k] for k in kinds], series, (13, 4.8),
         "mean error of hidden keypoints / bbox diagonal", "Error by benchmark (COCO test split, by image)")
    ours = doc["results"][scored_row(doc)]["kinds"]
    cov = {f"{q} radius": [(ours[k].get("radius_coverage") or {}).get(q, {}).get("all") for k in kinds]
           for q in ("0.5", "0.9")}
    bars(out / "radius_coverage.png", [doc["labels"][k] for k in kinds], cov, (10, 4),
         "share of true keypoints inside the radius", "Uncertainty radii: coverage on the test split")
    return ["error_by_benchmark.png", "radius_coverage.png"]


def render(doc: dict, name: str | None = None, title: str | None = None) -> str:
    """The report, read from one shipped model's row (`name`; the scored model's): its ratios,
    coverage and radii."""
    name = name or scored_row(doc)
    L = _intro(doc, name, title) + _headline(doc, name) + _uncertainty(doc, name) + _baselines(doc) + \
        _paper_section(doc)
    L += ["## Stages", "", "Main process: " + ", ".join(f"{k} {v:.0f} s" for k, v in doc["stage_seconds"].items())
          + ".", ""]
    if doc.get("worker_spans"):
        spans = {k: v for k, v in doc["worker_spans"].items() if not k.startswith("ablations ")}
        abl = [v for k, v in doc["worker_spans"].items() if k.startswith("ablations ")]
        if abl:
            spans[f"the {len(abl)} ablations, one piece each"] = [min(a for a, _ in abl), max(b for _, b in abl)]
        nice = f", at nice {doc['worker_niceness']}" if "worker_niceness" in doc else ""
        L += [f"Beside it, in two worker processes{nice} (minutes from the start): " + ", ".join(
            f"{k} {a / 60:.1f}–{b / 60:.1f}" for k, (a, b) in sorted(spans.items(), key=lambda s: s[1])) + ".", ""]
    L += [f"![{f}]({f})" for f in doc["plots"]] + [""]
    return "\n".join(L)


def _scored(doc: dict) -> str:
    """The scored model in a sentence: "the default model", or its row's name for another one."""
    return "the default model" if scored_row(doc) == OURS else scored_row(doc)


def _intro(doc: dict, name: str, title: str | None) -> list[str]:
    labels, di = doc["labels"], doc["data"]
    sp = di["split"]
    L = [f"# Evaluation of {title or doc['model']['name'] + ' ' + doc['model']['version']}", ""]
    L.append(f"Command: `{doc['command']}` (from `trainer/`)"
             f"{' — QUICK run, sizes reduced: not a result' if doc['quick'] else ''}. "
             f"Wall time {doc['wall_seconds'] / 60:.1f} min on {doc['machine']}; generated {doc['created']}.")
    L.append(f"Data: `{di['source']}` (sha256 {di['sha256'][:12]}…), {di['persons']} persons, split by {sp['by']} "
             f"(seed {sp['seed']}): {sp['train']} train / {sp['test']} test persons"
             f"{', ' + str(sp.get('test_images')) + ' test images' if sp.get('test_images') else ''}. "
             f"Choices (k-NN settings, radius calibration) were made on {di['validation_persons']} validation "
             "persons from training images; the test split is read once, here.")
    for w in doc.get("warnings", []):
        L += ["", f"> **Warning:** {w}"]
    L += ["", "Rows scored per benchmark: " + ", ".join(f"{labels[k]} {di['benchmark_rows'][k]} persons / "
                                                        f"{di['scored_keypoints'][k]} keypoints" for k in labels) + ".",
          "", "Metric: distance between completed and true keypoint over the person's bbox diagonal (lower is "
          f"better), over the hidden keypoints {_scored(doc)} completes (coverage below); every method is scored "
          f"on those same keypoints. Ratio = {name} / baseline (on the keypoints both completed) with a paired "
          f"bootstrap 95 % interval over test images ({doc['settings']['bootstrap']} draws); ✓ = the interval is "
          "below 1 (it beats that baseline).", ""]
    return L


def _headline(doc: dict, name: str) -> list[str]:
    res, labels = doc["results"], doc["labels"]
    kinds, ours = list(labels), res[name]["kinds"]
    header = ["method"] + [labels[k] for k in kinds]
    def cell(e):
        if not e["share_of_scored"]:
            return "—"  # not run there (a box-only method on a benchmark without boxes)
        return _f(e["mean_err"]) + ("" if e["share_of_scored"] >= 0.99 else f" ({_pct(e['share_of_scored'])} filled)")

    rows = [[n] + [cell(r["kinds"][k]) for k in kinds] for n, r in res.items()]
    L = ["## Headline", "", table(header, rows), ""]
    L += [f"### {name} / other method (95 % interval)", ""]
    L += [table(header, [[n] + [_ratio(r["kinds"][k]["vs"].get(name)) for k in kinds]
                         for n, r in res.items() if n != name]), ""]
    L.append("Against the best baseline of each benchmark: " + "; ".join(
        f"{labels[k]} {best_baseline(doc, k)} {_ratio(res[best_baseline(doc, k)]['kinds'][k]['vs'][name])}"
        for k in kinds if best_baseline(doc, k)) + ".")
    L += ["", f"Coverage of {name} (share of hidden keypoints it completes): " +
          ", ".join(f"{labels[k]} {_pct(ours[k]['coverage'])}" for k in kinds) + ".", ""]
    L += ["### Per part (mean error; head = nose, eyes, ears)", ""]
    part_kinds = [k for k in ("occluded", "occluded_box", "real") if k in labels]
    L += [table(["method"] + [f"{labels[k]} {p}" for k in part_kinds for p in ("head", "body")],
                [[n] + [_f(r["kinds"][k]["parts"][p]["mean_err"])
                        for k in part_kinds for p in ("head", "body")]
                 for n, r in res.items()]), ""]
    L += ["### PCK@0.1", "", table(header, [[n] + [_pct(r["kinds"][k]["pck@0.1"]) for k in kinds]
                                             for n, r in res.items()]), ""]
    return L


def _uncertainty(doc: dict, name: str) -> list[str]:
    labels, ours = doc["labels"], doc["results"][name]["kinds"]
    if "radius_coverage" not in ours["occluded"]:
        return []
    L = ["## Uncertainty: how often the radii hold the truth", "",
         "Each imputed keypoint comes with two radii (pixels) that should hold its true position with 50 % and "
         "90 % probability, calibrated on validation persons (split conformal, per keypoint). Measured here on "
         "the test split (target for the 90 % radius: 0.88–0.92), with the bootstrap 95 % interval over test "
         "images where the run gives one:", ""]
    cells = [(q, p) for q in ("0.5", "0.9") for p in ("all", "head", "body")]

    def cell(k, q, p):
        v, ci = ours[k]["radius_coverage"][q][p], (ours[k].get("radius_coverage_ci95") or {}).get(q, {}).get(p)
        if ci is None or v is None or v != v:
            return _pct(v)
        return f"{_pct(v)} [{ci[0] * 100:.1f}, {ci[1] * 100:.1f}]"

    rows = [[labels[k]] + [cell(k, q, p) for q, p in cells] for k in labels]
    return L + [table(["benchmark"] + [f"{q} radius, {p}" for q in ("50 %", "90 %") for p in ("all", "head", "body")],
                      rows), ""]


def _baselines(doc: dict) -> list[str]:
    res, labels, kc = doc["results"], doc["labels"], doc["knn_choice"]
    L = ["## Baselines", "",
         f"- k-NN chosen on validation persons: k {kc['k']}, {kc['weights']} weights, mirrored donors "
         f"{'yes' if kc['mirrored'] else 'no'} (lowest mean error over the five benchmarks). Validation scores:", ""]
    plain = [k for k in labels if k not in BM.BOX_KINDS]
    L += [table(["variant"] + [labels[k] for k in plain],
                [[n] + [_f(v["kinds"].get(k)) for k in plain] for n, v in doc["knn_validation"].items()]), ""]
    if "box_weight" in kc:
        L += [f"- The k-NN given the person's box (real occlusions with the box): the same k-NN, its squared "
              f"distance plus the box weight times that of the two box corners (each box normalized in its "
              f"pose's frame); weight {kc['box_weight']:g} chosen on the validation persons from " +
              ", ".join(f"{w} ({_f(v)})" for w, v in kc["box_weight_validation"].items()) + ".", ""]
    L += ["- Training budgets (optimisation steps where there are any; fit time: wall seconds of one "
          "single-threaded process while the run's three processes share the machine's cores, so up to ~1.5× "
          "the same fit alone):", ""]
    rows = []
    for n, r in res.items():
        info = r["info"] or {}
        fit = "shipped (MODEL_CARD.md)" if r["train_seconds"] is None else \
            ("none (search at query time)" if n.startswith("k-NN") else _f(r["train_seconds"], "{:.0f} s"))
        rows.append([n, fit, str(info.get("optimisation_steps") or "—"), _f(r.get("latency"), "{:.2e} s")])
    who = _scored(doc)
    who = who[:1].upper() + who[1:]
    return L + [table(["method", "fit / train", "optimisation steps", "latency, 1 pose (Python, batch 1)"], rows),
                "", f"{who} trained for {_f(doc['model'].get('steps'), '{:,}')} steps of 512 rows "
                f"(MODEL_CARD.md); the PyPOTS models the steps listed, of {doc['settings'].get('pypots_batch')} rows "
                "(Crossformer's step costs ~6× the others'), vanilla GAIN "
                f"{_f(doc['settings'].get('gain_iterations'), '{:,}')} iterations of "
                f"{doc['settings'].get('gain_batch')} rows{_gain_checkpoints(doc)}.", ""] + _pypots_screen(doc)


def _gain_checkpoints(doc: dict) -> str:
    """How the vanilla GAIN's iterations were chosen, where they were (Settings.gain_checkpoint_every)."""
    info = next((r["info"] for n, r in doc["results"].items() if n.startswith("GAIN (vanilla") and r["info"]), {})
    if "checkpoints" not in info:
        return ""
    return (f" at most: trained on the fit persons, scored on the validation persons every "
            f"{doc['settings']['gain_checkpoint_every']:,} iterations ("
            + ", ".join(f"{c['step']:,}: {_f(c['score'])}" for c in info["checkpoints"])
            + f"), the generator of {info['kept_step']:,} kept and training stopped at {info['trained_steps']:,}")


def _pypots_screen(doc: dict) -> list[str]:
    """Which PyPOTS model got the long budget, and why."""
    for n, r in doc["results"].items():
        screen = (r["info"] or {}).get("screen_validation")
        if screen:
            st = doc["settings"]
            return ["- The PyPOTS models were screened at the short budget: mean error over the validation "
                    "benchmarks (fitted on the fit persons, which exclude them) " +
                    ", ".join(f"{k} {_f(v)}" for k, v in screen.items()) +
                    f". The lowest was fitted again on {r['info'].get('rows', 0):,} fresh rows of every training "
                    f"person ({st.get('pypots_long_rows', 0):,} drawn) for {st.get('pypots_long_epochs')} epochs: "
                    f"the row \"{n}\".", ""]
    return []


def _paper_section(doc: dict) -> list[str]:
    L = ["## The paper's protocol", "", P.READINGS_DOC, ""]
    for rname, rows in doc["paper"]["readings"].items():
        L += [f"### {rname} reading (RMSE, hidden entries, p_m 0.2; the paper's SDR-GAIN: 0.0225)", ""]
        L += [table(["method", "RMSE", "head", "body", "train / fit", "paper (tab:cp1)"],
                    [[n, _f(v["rmse"]["pooled"]), _f(v["rmse"]["head"]), _f(v["rmse"]["body"]),
                      _f(v["train_seconds"], "{:.0f} s"), _f(P.paper_reference(n))]
                     for n, v in rows.items()]), ""]
    if doc["paper"].get("ablations"):
        L += ["### Ablations of the paper's design (per-pose reading, each in its own space)", ""]
        L += [table(["variant", "RMSE", "paper"],
                    [[n, _f(v["rmse"]), _f(P.PAPER_ABLATION.get(n, (None,))[0])]
                     for n, v in doc["paper"]["ablations"].items()]), ""]
    return L
