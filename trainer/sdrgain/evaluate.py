"""The paper's comparison and ablations on our own split, in one command.

    python -m sdrgain evaluate [--quick] [--model DIR] [--out DIR]      (run from trainer/)

writes `evaluation.md`, `evaluation.json`, `error_by_mask.png` and `error_by_keypoint.png`
into --out (default: the model directory).

Test set: the complete persons (all 18 OpenPose keypoints labelled) of the test split, the
paper's setting. Every method sees exactly the same masks:
- `coordinate`: the paper's mask, each x or y hidden i.i.d. with p_m 0.2 (paper protocol only);
- `keypoint`: each keypoint hidden i.i.d. with p_m 0.2 (x and y together);
- `legs`: both knees and both ankles; `arm`: elbow and wrist of one side;
- `real`: the labelled-keypoint pattern of a real incomplete person of the test split.

Two protocols:
- *served*: the normalization the server uses (statistics from observed keypoints only), the
  parts and constants of the served manifest. The served model runs from its ONNX files; every
  baseline is fitted per part in the same space, gets the same inputs and runs through the same
  `pipeline.complete`, so the pixel errors are comparable. Pixel metrics are computed over the
  same keypoints for every method: the hidden keypoints the served pipeline completes (it
  declines parts with too few observed keypoints or a degenerate extent); the share of hidden
  keypoints that this is, is reported as coverage.
- *paper*: the paper's protocol, rotation about the true anchors and per-axis min-max over the
  complete pose (it leaks the hidden keypoints): SDR-GAIN trained per part with the paper's
  defaults and per-coordinate masks, its ablations, and every baseline refitted in that space.
  The paper's RMSE (hidden entries, normalized space, per-coordinate masks p_m 0.2) is computed
  here; pixel metrics too, over the same keypoints as above.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from . import baselines as B
from . import data as D
from . import export as E
from . import masks as M
from . import pipeline as PL
from . import transforms as T
from .layouts import OPENPOSE18
from .train import DEFAULT_MIX, Sampler, TrainConfig, train
from .train import runner as torch_runner

KINDS = ("keypoint", "legs", "arm", "real")
KIND_LABEL = {"coordinate": "per-coordinate (paper, p_m 0.2)", "keypoint": "per-keypoint (p_m 0.2)",
              "legs": "legs (knees + ankles)", "arm": "one arm (elbow + wrist)",
              "real": "real COCO patterns"}
P_M = 0.2
PCK = (0.05, 0.1)

# The paper's Table tab:cp1 (COCO): RMSE and time per pose (s).
PAPER_CP1 = {
    "SDR-GAIN": (0.0225, 4.580e-4), "GAIN": (0.0768, 1.128e-4), "Transformer": (0.0506, 3.476e-3),
    "Reformer": (0.0463, 7.412e-3), "Pyraformer": (0.0494, 6.238e-3), "Crossformer": (0.0428, 1.060e-2),
    "k-NN": (0.3406, 2.131e-4), "MissForest": (0.3392, 3.560e-3),
}
# The paper's ablations (RMSE): tab:rot, and tab:ab2 (its "No Dev" columns, which the paper
# computes in a unified normalization "that results in lower RMSE values": indicative only).
PAPER_ABLATION = {
    "SDR-GAIN (paper protocol)": (0.0225, "tab:cp1"),
    "w/o rotation": (0.0233, "tab:rot"),
    "Huber & Res (both parts)": (0.0240, "tab:ab2"),
    "Huber w/o Res (both parts)": (0.0256, "tab:ab2"),
    "MSE & Res (both parts)": (0.0242, "tab:ab2"),
    "MSE w/o Res (both parts)": (0.0277, "tab:ab2"),
    "w/o DR": (0.0713, "tab:ab2, average over its four loss/structure rows"),
    "w/o separation": (0.0495, "tab:ab2, w/o S No Dev, Huber & Res"),
    "GAIN (w/o S, R, DR; MSE, no Res)": (0.0768, "tab:cp1 GAIN = tab:ab2 w/o S & DR, MSE w/o Res"),
    "GAIN + served losses": (0.0768, "tab:cp1 GAIN = tab:ab2 w/o S & DR, MSE w/o Res"),
}


RECIPE_ROW = "SDR-GAIN (paper protocol, served recipe)"
ABLATION_BASE = "paper defaults + served losses"
GAIN_ABLATION = "GAIN + served losses"
# What the ablation base takes over from the served model: its loss terms, not its size or schedule.
RECIPE_LOSSES = ("l1_reduction", "hidden_weight", "hidden_loss", "adversarial_weight")
# Training settings that belong to the served protocol and are not part of a recipe.
NOT_RECIPE = ("part", "protocol", "mask", "mix", "flip", "seed", "threads")


def served_recipe(training: dict, iterations: int = 0) -> dict:
    """Per part, the served model's training config (from its manifest) without what belongs to
    the served protocol, to train the same recipe in the paper's space."""
    out = {}
    for pname, rec in training.items():
        c = {k: v for k, v in rec.get("config", {}).items() if k not in NOT_RECIPE}
        if iterations:
            c["iterations"] = iterations
        out[pname] = c
    return out


@dataclass
class Settings:
    """Sizes of one evaluation run (the full one, or --quick for tests)."""

    test_max: int = 0  # cap on complete test persons (0: all)
    iterations: int = 5000  # GAIN iterations (paper: 5000), SDR-GAIN (paper protocol) and vanilla GAIN
    ablation_iterations: int = 5000
    recipe_iterations: int = 0  # the served recipe under the paper protocol (0: the served model's own)
    chunk: int = 32768  # sampler chunk
    served_rows: int = 30000  # training rows per part drawn for the baselines (served protocol)
    knn_k: int = 10
    knn_donors: int = 20000
    mf_rows: int = 3000
    mf_trees: int = 20
    mf_depth: int = 12
    mf_iter: int = 5
    pypots_rows: int = 6000
    pypots_epochs: int = 10
    pypots_batch: int = 32
    pypots_lr: float = 3e-3
    pypots_d_model: int = 64
    latency_poses: int = 30
    seed: int = 0
    threads: int = 1


FULL = Settings()
QUICK = Settings(test_max=40, iterations=40, ablation_iterations=25, recipe_iterations=40, chunk=2048, served_rows=600,
                 knn_donors=400, mf_rows=200, mf_trees=4, mf_depth=6, mf_iter=2, pypots_rows=200,
                 pypots_epochs=1, pypots_d_model=16, latency_poses=2)


# ----------------------------------------------------------------------------- metrics

def pixel_errors(pred_xy: np.ndarray, true_xy: np.ndarray, diag: np.ndarray) -> np.ndarray:
    """[N, K] distance between prediction and truth, divided by each person's bbox diagonal."""
    return np.hypot(*(np.asarray(pred_xy) - np.asarray(true_xy)).transpose(2, 0, 1)) / np.asarray(diag)[:, None]


def pixel_summary(err: np.ndarray, sel: np.ndarray) -> dict:
    """Mean error and PCK over the selected keypoints (NaN when none is selected)."""
    e = err[sel]
    out = {"n": int(e.size), "mean_err": float(e.mean()) if e.size else float("nan")}
    for t in PCK:
        out[f"pck@{t}"] = float((e <= t).mean()) if e.size else float("nan")
    return out


def rmse_parts(sse_n: dict[str, tuple[float, int]]) -> dict:
    """RMSE per part and pooled over all parts' hidden entries (GAIN's metric)."""
    out = {name: (float(np.sqrt(s / n)) if n else float("nan")) for name, (s, n) in sse_n.items()}
    s = sum(v[0] for v in sse_n.values())
    n = sum(v[1] for v in sse_n.values())
    out["pooled"] = float(np.sqrt(s / n)) if n else float("nan")
    out["hidden_entries"] = int(n)
    return out


def hidden_sse(out: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> tuple[float, int]:
    """Sum of squared errors over entries with mask == 0, and their count."""
    hid = np.asarray(mask) == 0
    diff = (np.asarray(out, dtype=np.float64) - truth)[hid]
    return float((diff ** 2).sum()), int(hid.sum())


def ratio(baseline: float, ours: float) -> float:
    """How many times the baseline's error is the served model's (> 1: the served model wins)."""
    if not np.isfinite(baseline) or not np.isfinite(ours) or ours <= 0:
        return float("nan")
    return float(baseline / ours)


def coordinate_part_mask(coord: np.ndarray, indices) -> np.ndarray:
    """The shared per-coordinate mask [N, 18, 2] as one part's [N, d] mask ([x.., y..] order), so
    every part structure (separated or not) hides exactly the same entries."""
    c = coord[:, list(indices)]
    return np.concatenate([c[..., 0], c[..., 1]], axis=1).astype(np.float32)


# ----------------------------------------------------------------------------- data

@dataclass
class Bench:
    xy: np.ndarray  # [N, 18, 2] complete test persons
    diag: np.ndarray  # [N] bbox diagonal of the complete pose (pixels)
    masks: dict  # kind -> [N, 18] bool, True observed
    coord: np.ndarray  # [N, 18, 2] bool, the paper's per-coordinate mask
    ids: np.ndarray


@dataclass
class Setup:
    bench: Bench
    train_set: D.Poses
    patterns_train: np.ndarray
    patterns_test: np.ndarray
    info: dict


def prepare(args, S: Settings) -> Setup:
    from .cli import load_split

    poses, tr, te = load_split(Path(args.data), args.split_seed)
    train_set, test_set = poses.subset(tr), poses.subset(te)
    test_c = test_set.subset(test_set.complete())
    rng = np.random.default_rng(S.seed + 1)
    if S.test_max and len(test_c) > S.test_max:
        test_c = test_c.subset(np.sort(rng.choice(len(test_c), S.test_max, replace=False)))
    n = len(test_c)
    if n == 0:
        raise SystemExit("no complete person in the test split")
    patterns_test = M.real_patterns(test_set.obs)
    patterns_train = M.real_patterns(train_set.obs)
    masks = {"keypoint": M.keypoint_mask(rng, n, P_M), "legs": M.legs_mask(n), "arm": M.arm_mask(rng, n),
             "real": M.real_mask(rng, n, patterns_test)}
    coord = rng.random((n, 18, 2)) >= P_M
    bench = Bench(test_c.xy, test_c.bbox_diag(), masks, coord, test_c.ids)
    info = {"source": str(args.data), "sha256": D.sha256(args.data), "persons": len(poses),
            "split": D.split_record(poses, tr, te, args.split_seed),
            "test_complete_persons": int(test_set.complete().sum()), "test_persons_used": n,
            "train_complete_persons": int(train_set.complete().sum()),
            "real_patterns": {"test": int(len(patterns_test)), "train": int(len(patterns_train))},
            "hidden_keypoints": {k: int((~m).sum()) for k, m in masks.items()},
            "hidden_coordinates": int((~coord).sum())}
    return Setup(bench, train_set, patterns_train, patterns_test, info)


# ----------------------------------------------------------------------------- methods

@dataclass
class Method:
    name: str
    protocol: str  # "served" | "paper"
    parts: dict  # name -> T.PartParams
    mode: str  # transforms mode: "observed" | "paper" | "paper-joint"
    runners: dict  # part name -> pipeline runner
    family: str = ""  # row of the paper's table it corresponds to
    train_seconds: float | None = 0.0  # None: not trained here (the served model)
    info: dict = field(default_factory=dict)


class JointSampler(Sampler):
    """The paper protocol's sampler with one min-max over x and y together ("without DR")."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        pxy = self.xy[:, self.cols]
        _, _, frame, _ = T.forward(pxy, np.ones(pxy.shape[:2], bool), self.part, "paper-joint")
        self.paper_truth = T.normalize_with(pxy, frame)


def whole_part(span: float, min_observed: int, min_extent_px: float, rotate: bool) -> T.PartParams:
    """All 18 keypoints as one part ("without separation"), rotated about the shoulders."""
    return T.PartParams("all", tuple(range(18)), (2, 5), span, min_observed, min_extent_px, rotate)


def train_gain(name: str, protocol: str, parts: dict, mode: str, pool_xy: np.ndarray, S: Settings,
               overrides: dict, patterns=None, family: str = "", iterations: int | None = None,
               per_part: dict | None = None) -> Method:
    """One generator per part, trained with train.py (cfg = TrainConfig defaults + overrides, then
    per_part[part name] where given)."""
    runners, info, seconds = {}, {}, 0.0
    for pname, p in parts.items():
        values = {"iterations": iterations or S.iterations, **overrides, **(per_part or {}).get(pname, {})}
        cfg = TrainConfig(part=pname, seed=S.seed, threads=S.threads, **values)
        sampler_cls = JointSampler if mode == "paper-joint" else Sampler
        sampler = sampler_cls(pool_xy, p, cfg, patterns, chunk=S.chunk)
        served, rec = train(sampler, cfg, progress=False)
        runners[pname] = torch_runner(served)
        seconds += rec["seconds"]
        info[pname] = {"config": rec["config"], "final": rec["history"][-1], "seconds": rec["seconds"],
                       "rotate": p.rotate, "training_persons": int(len(pool_xy))}
    log(f"  trained {name}: {seconds:.0f} s")
    return Method(name, protocol, parts, mode, runners, family or name, seconds, info)


def served_rows(pool_xy, p: T.PartParams, n: int, rng, mix, p_m, patterns):
    """Training rows of one part in the served space: masks drawn as the served model's training
    draws them, statistics from the observed keypoints; (truth [R, d], masked [R, d] NaN hidden)."""
    cols = list(p.indices)
    pick = rng.integers(0, len(pool_xy), n)
    pxy = pool_xy[pick][:, cols]
    obs = M.mixture(rng, n, mix, p_m, patterns)[:, cols]
    _, mask, frame, _ = T.forward(pxy, obs, p, "observed")
    keep = frame.status == T.OK
    truth = T.normalize_with(pxy, frame)[keep]
    return truth, np.where(mask[keep] > 0, truth, np.nan)


def paper_rows(pool_xy, p: T.PartParams, mode: str, rng, p_m):
    """Training rows in the paper's space (complete-pose statistics), per-coordinate masks."""
    pxy = pool_xy[:, list(p.indices)]
    _, _, frame, _ = T.forward(pxy, np.ones(pxy.shape[:2], bool), p, mode)
    truth = T.normalize_with(pxy, frame)
    cm = M.coordinate_mask(rng, len(truth), p.d, p_m)
    return truth, np.where(cm > 0, truth, np.nan)


def fit_baselines(protocol: str, parts: dict, mode: str, rows: dict, S: Settings,
                  only: tuple[str, ...] | None = None) -> list[Method]:
    """Mean, k-NN, MissForest and the four PyPOTS models, one instance per part, each fitted on
    what it can use of the training rows (truth [R, d] complete, masked [R, d] NaN hidden):
    Mean and k-NN on complete rows; MissForest on masked rows plus as many complete ones;
    PyPOTS on the masked rows with the truth of their hidden entries as the target."""
    makers = {
        "Mean": lambda d: B.MeanImputer(),
        "k-NN": lambda d: B.KNN(S.knn_k),
        "MissForest": lambda d: B.MissForest(S.mf_trees, S.mf_depth, S.mf_iter, S.seed),
        **{k: (lambda d, k=k: B.PyPOTSImputer(k, d, S.pypots_epochs, S.pypots_batch, S.seed, S.threads, S.pypots_lr,
                                              d_model=S.pypots_d_model, d_ffn=2 * S.pypots_d_model,
                                              n_heads=4 if S.pypots_d_model >= 32 else 2))
           for k in B.PYPOTS_MODELS},
    }
    methods = []
    for name, make in makers.items():
        if only is not None and name not in only:
            continue
        runners, info, secs = {}, {}, 0.0
        for pname, p in parts.items():
            truth, masked = rows[pname]
            rng = np.random.default_rng(S.seed + 7)
            order = rng.permutation(len(truth))
            model = make(p.d)
            if name == "Mean":
                model.fit(masked, truth)
            elif name == "k-NN":
                model.fit(masked[order[:S.knn_donors]], truth[order[:S.knn_donors]])
            elif name == "MissForest":
                half = S.mf_rows // 2
                a, b = np.sort(order[:half]), np.sort(order[half:2 * half])
                model.fit(masked[b], truth[a])
            else:
                sel = np.sort(order[:S.pypots_rows])
                model.fit(masked[sel], truth[sel])
            runners[pname] = model
            secs += model.fit_seconds
            info[pname] = {**model.info, "fit_seconds": model.fit_seconds}
        log(f"  fitted {name} ({protocol}): {secs:.0f} s")
        methods.append(Method(name, protocol, parts, mode, runners, name, secs, info))
    return methods


# ----------------------------------------------------------------------------- evaluation

def run_kinds(m: Method, bench: Bench) -> dict:
    out = {}
    for kind in KINDS:
        t0 = time.perf_counter()
        comp = PL.complete(bench.xy, bench.masks[kind], m.runners, m.parts, m.mode)
        out[kind] = (comp, time.perf_counter() - t0)
    return out


def evaluate_method(m: Method, bench: Bench, runs: dict, ref: dict) -> dict:
    """Metrics of one method under every keypoint-level mask kind (ref: kind -> [N, 18] the
    keypoints every method is scored on), plus the per-coordinate RMSE under the paper protocol."""
    res = {"protocol": m.protocol, "family": m.family, "mode": m.mode, "parts": list(m.parts),
           "train_seconds": m.train_seconds, "info": m.info, "kinds": {}}
    per_kp_sum, per_kp_n = np.zeros(18), np.zeros(18)
    for kind in KINDS:
        comp, secs = runs[kind]
        hidden = ~bench.masks[kind]
        completed = comp.imputed & hidden
        sel = ref[kind]
        got = sel & completed
        err = pixel_errors(comp.xy, bench.xy, bench.diag)
        px = pixel_summary(err, got)
        sse = {}
        for pname, p in m.parts.items():
            r = comp.parts[pname]
            rows = r.frame.status == T.OK
            if rows.any():
                truth = T.normalize_with(bench.xy[:, list(p.indices)], r.frame)[rows]
                sse[pname] = hidden_sse(r.output[rows], truth, r.mask[rows])
            else:
                sse[pname] = (0.0, 0)
        per_kp_sum += np.where(got, err, 0.0).sum(axis=0)
        per_kp_n += got.sum(axis=0)
        res["kinds"][kind] = {
            **px, "rmse": rmse_parts(sse),
            "coverage": float(completed.sum() / max(hidden.sum(), 1)),
            "scored_share": float(got.sum() / max(sel.sum(), 1)),
            "seconds": secs, "seconds_per_pose": secs / len(bench.xy),
        }
    res["per_keypoint_err"] = [float(s / n) if n else float("nan") for s, n in zip(per_kp_sum, per_kp_n)]
    if m.protocol == "paper":
        res["coordinate"] = coordinate_rmse(m, bench)
    return res


def coordinate_rmse(m: Method, bench: Bench) -> dict:
    """The paper's metric: RMSE over hidden entries of per-coordinate masks, normalized space."""
    sse = {}
    for pname, p in m.parts.items():
        pxy = bench.xy[:, list(p.indices)]
        _, _, frame, _ = T.forward(pxy, np.ones(pxy.shape[:2], bool), p, m.mode)
        truth = T.normalize_with(pxy, frame)
        mask = coordinate_part_mask(bench.coord, p.indices)
        rows = mask.min(axis=1) < 1
        values = (truth * mask)[rows].astype(np.float32)
        out = m.runners[pname](values, mask[rows])
        sse[pname] = hidden_sse(out, truth[rows], mask[rows])
    return rmse_parts(sse)


def latency(m: Method, bench: Bench, n: int, budget_s: float = 4.0) -> float:
    """Median seconds to complete one pose (batch 1, pre/post-processing included), over up to n
    poses of the per-keypoint masks that have something to complete (at least 3, or fewer once
    budget_s is spent: the slow baselines take a second per pose)."""
    obs = bench.masks["keypoint"]
    idx = np.flatnonzero((~obs).any(axis=1))[: max(n, 1)]
    if len(idx) == 0:
        return float("nan")
    PL.complete(bench.xy[idx[:1]], obs[idx[:1]], m.runners, m.parts, m.mode)  # warm-up
    times, start = [], time.perf_counter()
    for i in idx:
        t0 = time.perf_counter()
        PL.complete(bench.xy[i:i + 1], obs[i:i + 1], m.runners, m.parts, m.mode)
        times.append(time.perf_counter() - t0)
        if len(times) >= 3 and time.perf_counter() - start > budget_s:
            break
    return float(np.median(times))


# ----------------------------------------------------------------------------- report

def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _f(v, fmt="{:.4f}"):
    return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)


def _pct(v):
    return _f(v, "{:.1%}")


def _sci(v):
    return _f(v, "{:.2e}")


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def metric_table(results: dict, names: list[str], key: str, fmt) -> str:
    rows = [[n] + [fmt(results[n]["kinds"][k][key]) for k in KINDS] for n in names]
    return table(["method"] + [KIND_LABEL[k] for k in KINDS], rows)


def comparison(served: dict, ours: str) -> dict:
    out = {}
    for name, r in served.items():
        if name == ours:
            continue
        out[name] = {}
        for k in KINDS:
            b, o = r["kinds"][k]["mean_err"], served[ours]["kinds"][k]["mean_err"]
            out[name][k] = {"ratio": ratio(b, o), "difference": float(b - o), "served_wins": bool(b > o)}
    return out


def write_plots(out: Path, served: dict, names: list[str]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    by_kind = {n: _nan([served[n]["kinds"][k]["mean_err"] for k in KINDS]) for n in names}
    _bars(out / "error_by_mask.png", [KIND_LABEL[k] for k in KINDS], by_kind, (12.5, 4.5),
          "mean error of hidden keypoints / bbox diagonal",
          "Error by mask kind (served protocol, COCO test split, complete persons)")

    # the served model, the four best other methods (mean error over the kinds) and the mean floor
    others = sorted((n for n in names[1:] if n != "Mean"), key=lambda n: np.nanmean(by_kind[n]))
    pick = [names[0]] + others[:4] + (["Mean"] if "Mean" in served else [])
    _bars(out / "error_by_keypoint.png", list(OPENPOSE18),
          {n: _nan(served[n]["per_keypoint_err"]) for n in pick}, (13.5, 4.5),
          "mean error / bbox diagonal",
          "Error by keypoint (served protocol, all keypoint-level mask kinds pooled)", rotate=True)
    return ["error_by_mask.png", "error_by_keypoint.png"]


def _bars(path: Path, groups: list[str], series: dict, size, ylabel: str, title: str,
          rotate: bool = False) -> None:
    """One grouped bar chart: a bar per series in each group."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=size)
    x = np.arange(len(groups))
    width = 0.8 / max(len(series), 1)
    for i, (name, values) in enumerate(series.items()):
        ax.bar(x + i * width, values, width, label=name)
    ax.set_xticks(x + width * (len(series) - 1) / 2, groups, rotation=60 if rotate else 0,
                  fontsize=8 if rotate else None)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _nan(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=float)


def clean(o):
    """JSON-safe: NaN/inf -> None, numpy scalars -> Python."""
    if isinstance(o, dict):
        return {str(k): clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [clean(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return float(o) if np.isfinite(o) else None
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def render(doc: dict) -> str:
    served, paper, abl = doc["served"], doc["paper"], doc["ablations"]
    ours = doc["served_model_row"]
    s_names = list(served)
    heads = [RECIPE_ROW, "SDR-GAIN (paper protocol)", "GAIN (w/o S, R, DR; MSE, no Res)"]
    p_names = [n for n in heads if n in paper] + [n for n in paper if n not in abl and n not in heads]
    L = []
    L.append(f"# Evaluation of {doc['model']['name']} {doc['model']['version']}")
    L.append("")
    L.append(f"Command: `{doc['command']}` (from `trainer/`){' — QUICK run, sizes reduced: not a result' if doc['quick'] else ''}")
    L.append(f"Wall time: {doc['wall_seconds'] / 60:.1f} min on {doc['machine']}. Generated {doc['created']}.")
    di = doc["data"]
    L.append(f"Data: `{Path(di['source']).name}` (sha256 {di['sha256'][:12]}…), {di['persons']} persons, "
             f"split seed {di['split']['seed']} → {di['split']['train']} train / {di['split']['test']} test persons. "
             f"Test set: {di['test_persons_used']} complete persons of the test split "
             f"({di['test_complete_persons']} in it); real occlusion patterns from {di['real_patterns']['test']} "
             f"incomplete test persons (training draws from {di['real_patterns']['train']} train ones).")
    if doc.get("warnings"):
        L.append("")
        for w in doc["warnings"]:
            L.append(f"> **Warning:** {w}")
    L.append("")
    L.append("Pixel metric: distance between completed and true keypoint divided by the person's bbox diagonal "
             "(of the complete pose), over hidden keypoints; PCK@t = share of them within t. Every method is scored "
             "on the same keypoints: the hidden keypoints the served pipeline completes (coverage below; it "
             "declines parts with fewer than `min_observed` observed keypoints or a degenerate extent).")
    L.append("")
    L.append("## Headline")
    L.append("")
    L.append("Served protocol (statistics from observed keypoints only, what the server does), mean error / bbox "
             "diagonal (lower is better); last columns: the paper's RMSE under the paper's protocol, ours and the "
             "paper's (tab:cp1).")
    L.append("")
    rows, own_space = [], False
    for n in s_names:
        r = served[n]
        pf = doc["paper_family_row"].get(n)
        prm = _f(paper[pf]["coordinate"]["pooled"]) if pf in paper else "—"
        if pf in paper and (paper[pf]["mode"] != "paper" or paper[pf]["parts"] != ["head", "body"]):
            prm, own_space = prm + " *", True
        ref = PAPER_CP1.get(r["family"], (None, None))[0]
        rows.append([n] + [_f(r["kinds"][k]["mean_err"]) for k in KINDS] + [prm, _f(ref)])
    L.append(table(["method"] + [KIND_LABEL[k] for k in KINDS] + ["RMSE, paper protocol (ours)", "RMSE (paper)"], rows))
    L.append("")
    L.append("The RMSE columns are the paper's metric (per-coordinate masks p_m 0.2, hidden entries, the paper's leaky "
             "normalized space) for the same method fitted under the paper's protocol; for SDR-GAIN that is a model "
             "trained here with the served model's recipe in the paper's space and with its per-coordinate masks, "
             "not the served model itself (the paper's own defaults: see the paper-protocol section)." +
             (" * In the method's own normalized space (one part over 18 keypoints, joint x/y min-max): not "
              "comparable with the other rows." if own_space else ""))
    L.append("")
    cov = served[ours]["kinds"]
    L.append("Coverage of the served pipeline (share of hidden keypoints it completes): " +
             ", ".join(f"{KIND_LABEL[k]} {_pct(cov[k]['coverage'])}" for k in KINDS) + ".")
    L.append("")
    L.append("### Does the served model beat every baseline? (pixel metric, served protocol)")
    L.append("")
    L.append("Ratio = baseline error / served-model error (> 1: the served model is better); in brackets the "
             "difference in % of the bbox diagonal.")
    L.append("")
    rows = []
    for n, per in doc["comparison"].items():
        rows.append([n] + [f"{_f(per[k]['ratio'], '{:.2f}×')} ({per[k]['difference'] * 100:+.2f})" for k in KINDS])
    L.append(table(["baseline"] + [KIND_LABEL[k] for k in KINDS], rows))
    L.append("")
    losses = {n: [k for k in KINDS if not per[k]["served_wins"]] for n, per in doc["comparison"].items()}
    losses = {n: ks for n, ks in losses.items() if ks}
    if losses:
        L.append("**The served model does NOT beat every baseline.** As good or better than the served model: " +
                 "; ".join(f"{n} on " + ("every mask kind" if len(ks) == len(KINDS) else ", ".join(KIND_LABEL[k] for k in ks))
                           for n, ks in losses.items()) + ".")
    else:
        L.append("The served model beats every baseline on every keypoint-level mask kind.")
    rmse = {n: r["coordinate"]["pooled"] for n, r in paper.items()}
    sp, sd = rmse.get(RECIPE_ROW), rmse.get("SDR-GAIN (paper protocol)")
    if sp is not None:
        best = min(((n, v) for n, v in rmse.items() if n in p_names and paper[n]["family"] != "SDR-GAIN"
                    and paper[n]["mode"] == "paper" and v is not None), key=lambda t: t[1], default=(None, None))
        L.append("")
        L.append(f"Paper target (RMSE ≤ 0.0225 under the paper's protocol): ours **{sp:.4f}** with the served "
                 f"recipe, {_f(sd)} with the paper's defaults; {'met' if min(sp, sd or sp) <= 0.0225 else 'not met'}. "
                 f"Under the same protocol mean imputation gets {_f(rmse.get('Mean'))} and the best baseline "
                 f"({best[0]}) {_f(best[1])}.")
    L.append("")
    L.append("## Served protocol, every metric")
    L.append("")
    for key, label, fmt in (("mean_err", "Mean error / bbox diagonal", _f), ("pck@0.05", "PCK@0.05", _pct),
                            ("pck@0.1", "PCK@0.1", _pct), ("coverage", "Coverage (share of hidden keypoints completed by the method itself)", _pct),
                            ("scored_share", "Share of the scored keypoints the method completed", _pct)):
        L.append(f"### {label}")
        L.append("")
        L.append(metric_table(served, s_names, key, fmt))
        L.append("")
    L.append("### RMSE in the served normalized space (hidden keypoints' entries; head and body pooled)")
    L.append("")
    L.append("Not the paper's space: the served normalization scales by `span` × the observed extent, so these "
             "numbers are smaller than the paper's and comparable only between methods with the same parts "
             "(all but vanilla GAIN, which is one part over all 18 keypoints).")
    L.append("")
    rows = [[n] + [_f(served[n]["kinds"][k]["rmse"]["pooled"]) for k in KINDS] for n in s_names]
    L.append(table(["method"] + [KIND_LABEL[k] for k in KINDS], rows))
    L.append("")
    L.append("## Paper protocol (leaky: complete-pose statistics)")
    L.append("")
    L.append("Every method here is fitted in the paper's normalized space (rotation about the true anchors, per-axis "
             "min-max over the complete pose), on the complete persons of the training split. The per-coordinate "
             "RMSE is the paper's metric; its values depend on the space (vanilla GAIN's is its own: no separation, "
             "rotation or per-axis normalization).")
    L.append("")
    rows = []
    for n in p_names:
        r = paper[n]
        ref = PAPER_CP1.get(r["family"], (None, None))[0]
        c = r["coordinate"]
        rows.append([n, _f(c["pooled"]), _f(c.get("head")), _f(c.get("body")), _f(ref)] +
                    [_f(r["kinds"][k]["rmse"]["pooled"]) for k in KINDS])
    L.append(table(["method", "RMSE per-coordinate (pooled)", "head", "body", "paper (tab:cp1)"] +
                   [f"RMSE {KIND_LABEL[k]}" for k in KINDS], rows))
    L.append("")
    if sd is not None and rmse.get("Mean") is not None:
        l1m = rmse.get("paper defaults, λ·mean|W|")
        L.append(f"With the paper's defaults SDR-GAIN ends where mean imputation is ({sd:.4f} vs {rmse['Mean']:.4f}): "
                 "the L1 term λ·Σ|W| (λ 0.001, summed over every weight) pulls the weights towards zero faster than "
                 "the reconstruction term, which is small in [0, 1] data, can hold them, so the output hardly "
                 "depends on the input" + (f"; the same training with λ·mean|W| gets {l1m:.4f}" if l1m else "") +
                 ". The served recipe adds a loss on the artificially hidden entries (whose truth is known in "
                 "training) and trains longer.")
        L.append("")
    L.append("Pixel metric under the paper protocol (mean error / bbox diagonal; the normalization has seen the hidden "
             "keypoints, so these are optimistic; same scored keypoints as above):")
    L.append("")
    L.append(metric_table(paper, p_names, "mean_err", _f))
    L.append("")
    L.append("PCK@0.1 under the paper protocol:")
    L.append("")
    L.append(metric_table(paper, p_names, "pck@0.1", _pct))
    L.append("")
    L.append("## Ablations (paper protocol)")
    L.append("")
    L.append(f"Each variant differs from `{ABLATION_BASE}` (the paper's defaults with the served model's loss terms: "
             f"{', '.join(RECIPE_LOSSES)}) in one respect; {doc['settings']['ablation_iterations']} iterations each. "
             "The first two rows are the paper's defaults as they are and with the L1 term averaged instead of "
             "summed. RMSE values of variants with another normalization (w/o DR, w/o separation, GAIN) are in "
             "their own space; the pixel metric compares them all. The paper's tab:ab2 numbers come from its own "
             "unified normalization and are indicative only.")
    L.append("")
    rows = []
    for n in abl:
        r = paper[n]
        ref = PAPER_ABLATION.get(n)
        rows.append([n, _f(r["coordinate"]["pooled"]), _f(ref[0]) + (f" ({ref[1]})" if ref else "") if ref else "—"] +
                    [_f(r["kinds"][k]["mean_err"]) for k in KINDS])
    L.append(table(["variant", "RMSE per-coordinate", "paper"] + [f"pixel {KIND_LABEL[k]}" for k in KINDS], rows))
    L.append("")
    L.append("## Timings")
    L.append("")
    L.append("Per pose: batch-1 latency (median, pre/post-processing and both parts included) and per-pose time in one "
             "batch over the test set (per-keypoint masks). Training/fit time of the evaluation's own models.")
    L.append("")
    rows = []
    for proto, res in (("served", served), ("paper", paper)):
        for n, r in res.items():
            ref = PAPER_CP1.get(r["family"], (None, None))[1] if n in p_names or proto == "served" else None
            rows.append([n, proto, _sci(r.get("latency")), _sci(r["kinds"]["keypoint"]["seconds_per_pose"]),
                         _f(r["train_seconds"], "{:.0f} s"), _sci(ref)])
    L.append(table(["method", "protocol", "s / pose (batch 1)", "s / pose (batched)", "train / fit", "paper s / pose"], rows))
    L.append("")
    L.append(f"Stages: " + ", ".join(f"{k} {v:.0f} s" for k, v in doc["stage_seconds"].items()) + ".")
    L.append("")
    L.append("## Setup")
    L.append("")
    L.append("- Served model: " + ", ".join(f"{p['name']} `{p['file']}` (sha256 {p['sha256'][:12]}…)" for p in doc["model"]["parts"]) +
             f", manifest created {doc['model']['created']}.")
    L.append("- Baselines, served protocol: fitted per part on training rows drawn like the served model's own "
             "(training persons with the part labelled, masks from the served training mixture, statistics from the "
             "observed keypoints), each row as the masked input and its truth in the same frame. Paper protocol: the "
             "complete training persons in the paper's space, per-coordinate masks p_m 0.2. Mean and k-NN "
             "(`KNNImputer`, distance-weighted) use the complete rows; MissForest (`IterativeImputer` with random "
             "forests) fits on masked rows plus as many complete ones; the PyPOTS models (layout [N, 2 steps (x, y), "
             "n features]) train with PyPOTS' loop on the masked rows with the truth of the hidden entries as their "
             "MIT target — the same supervision the served model's training has.")
    L.append(f"- Settings: `{json.dumps(doc['settings'])}`.")
    L.append("- Vanilla GAIN: one generator over all 18 keypoints, no rotation, MSE, no residual, the paper's other "
             "defaults; under the served protocol trained on the served mask mixture with observed statistics "
             "(there the normalization is one isotropic scale already, so the paper's DR has nothing left to "
             "remove), under the paper protocol with joint x/y min-max.")
    L.append("- Plots: " + ", ".join(f"`{f}`" for f in doc["plots"]) + ".")
    L.append("")
    for f in doc["plots"]:
        L.append(f"![{f}]({f})")
    L.append("")
    return "\n".join(L)


# ----------------------------------------------------------------------------- main

def main(args) -> int:
    t_start = time.time()
    quick = bool(getattr(args, "quick", False))
    S = QUICK if quick else FULL
    model_dir = Path(args.model)
    out = Path(args.out if getattr(args, "out", None) else model_dir)
    if quick and out.resolve() == _default_model().resolve():
        import tempfile

        out = Path(tempfile.gettempdir()) / "sdrgain-evaluate-quick"  # never over the shipped report
        log(f"--quick: writing to {out}, not over the shipped model's report")
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(S.threads)
    torch.manual_seed(S.seed)
    stages = {}

    def stage(name, t0):
        stages[name] = time.time() - t0
        log(f"{name}: {stages[name]:.0f} s")

    t0 = time.time()
    setup = prepare(args, S)
    bench = setup.bench
    manifest = json.loads((model_dir / "manifest.json").read_text())
    served_parts = E.load_parts(manifest)
    warnings = []
    msplit = manifest.get("data", {}).get("split", {})
    if msplit.get("test_ids_sha256") not in (None, setup.info["split"]["test_ids_sha256"]):
        warnings.append("the model's recorded test split differs from this evaluation's split: its training data "
                        "may overlap the test persons")
    stage("data", t0)
    log(f"{len(bench.xy)} complete test persons; hidden keypoints {setup.info['hidden_keypoints']}")

    # --- served protocol
    t0 = time.time()
    served_methods = [Method("SDR-GAIN (served model)", "served", served_parts, "observed",
                             {p["name"]: E.ort_runner(model_dir / p["file"]) for p in manifest["parts"]},
                             "SDR-GAIN", None, {"manifest": str(model_dir / "manifest.json")})]
    tcfg = manifest.get("training", {})
    rng = np.random.default_rng(S.seed + 3)
    rows, pools = {}, {}
    for pname, p in served_parts.items():
        c = tcfg.get(pname, {}).get("config", {})
        mix, p_m = c.get("mix") or dict(DEFAULT_MIX), float(c.get("p_m", P_M))
        pool = setup.train_set.subset(setup.train_set.complete(p.indices))
        pools[pname] = len(pool)
        rows[pname] = served_rows(pool.xy, p, S.served_rows, rng, mix, p_m, setup.patterns_train)
    complete_train = setup.train_set.subset(setup.train_set.complete())
    body = served_parts.get("body", next(iter(served_parts.values())))
    vanilla_served = {"all": whole_part(body.span, body.min_observed, body.min_extent_px, rotate=False)}
    vc = tcfg.get("body", {}).get("config", {})
    served_methods.append(train_gain(
        "GAIN (vanilla)", "served", vanilla_served, "observed", complete_train.xy, S,
        {"protocol": "observed", "mask": vc.get("mask", "mixture") if vc.get("mask") != "coordinate" else "mixture",
         "mix": vc.get("mix") or dict(DEFAULT_MIX), "p_m": float(vc.get("p_m", P_M)), "loss": "mse", "residual": False},
        setup.patterns_train, family="GAIN"))
    stage("served: vanilla GAIN", t0)
    t0 = time.time()
    served_methods += fit_baselines("served", served_parts, "observed", rows, S)
    stage("served: baselines", t0)

    t0 = time.time()
    served_res, ref = {}, None
    for m in served_methods:
        runs = run_kinds(m, bench)
        if ref is None:  # the served model comes first: it defines the scored keypoints
            ref = {k: runs[k][0].imputed & ~bench.masks[k] for k in KINDS}
        served_res[m.name] = evaluate_method(m, bench, runs, ref)
        served_res[m.name]["latency"] = latency(m, bench, S.latency_poses)
        log(f"  {m.name}: " + ", ".join(f"{k} {served_res[m.name]['kinds'][k]['mean_err']:.4f}" for k in KINDS))
    stage("served: evaluation", t0)

    # --- paper protocol
    t0 = time.time()
    paper_parts = T.default_parts()
    norot = {n: dataclasses.replace(p, rotate=False) for n, p in paper_parts.items()}
    both = {"all": whole_part(6.0, 3, 1.0, rotate=True)}
    gain_all = {"all": whole_part(6.0, 3, 1.0, rotate=False)}
    paper = {"protocol": "paper", "mask": "coordinate"}
    xy_c = complete_train.xy
    ai = S.ablation_iterations
    # The paper's defaults; the served model's own recipe in the paper's space; and as the base of
    # the ablations the paper's defaults with the served model's losses (with the paper's λ·Σ|W|
    # every variant ends at mean imputation, so an ablation from there would measure nothing).
    recipe = served_recipe(tcfg, S.recipe_iterations)
    losses = {k: v for k, v in recipe.get("body", {}).items() if k in RECIPE_LOSSES}
    base = {**paper, **losses}
    paper_methods = [
        train_gain("SDR-GAIN (paper protocol)", "paper", paper_parts, "paper", xy_c, S, paper, family="SDR-GAIN"),
        train_gain(RECIPE_ROW, "paper", paper_parts, "paper", xy_c, S, paper, family="SDR-GAIN",
                   per_part={n: {**recipe.get(n, {}), **paper} for n in paper_parts}),
        train_gain("paper defaults, λ·mean|W|", "paper", paper_parts, "paper", xy_c, S,
                   {**paper, "l1_reduction": "mean"}, iterations=ai),
        train_gain(ABLATION_BASE, "paper", paper_parts, "paper", xy_c, S, base, iterations=ai),
    ]
    ablations = [
        ("w/o separation", both, "paper", {**base, "residual": True}),
        ("w/o DR", paper_parts, "paper-joint", base),
        ("w/o rotation", norot, "paper", base),
        ("Huber & Res (both parts)", paper_parts, "paper", {**base, "residual": True}),
        ("Huber w/o Res (both parts)", paper_parts, "paper", {**base, "residual": False}),
        ("MSE & Res (both parts)", paper_parts, "paper", {**base, "loss": "mse", "residual": True}),
        ("MSE w/o Res (both parts)", paper_parts, "paper", {**base, "loss": "mse", "residual": False}),
        ("MSE (paper's residual choice)", paper_parts, "paper", {**base, "loss": "mse"}),
    ]
    for name, parts, mode, over in ablations:
        paper_methods.append(train_gain(name, "paper", parts, mode, xy_c, S, over, family=name, iterations=ai))
    paper_methods.append(train_gain("GAIN (w/o S, R, DR; MSE, no Res)", "paper", gain_all, "paper-joint", xy_c, S,
                                    {**paper, "loss": "mse", "residual": False}, family="GAIN"))
    paper_methods.append(train_gain(GAIN_ABLATION, "paper", gain_all, "paper-joint", xy_c, S,
                                    {**base, "loss": "mse", "residual": False}, iterations=ai))
    stage("paper: GAIN variants", t0)
    t0 = time.time()
    rng = np.random.default_rng(S.seed + 5)
    prow = {n: paper_rows(xy_c, p, "paper", rng, P_M) for n, p in paper_parts.items()}
    paper_methods += fit_baselines("paper", paper_parts, "paper", prow, S)
    stage("paper: baselines", t0)

    t0 = time.time()
    paper_res = {}
    for m in paper_methods:
        paper_res[m.name] = evaluate_method(m, bench, run_kinds(m, bench), ref)
        paper_res[m.name]["latency"] = latency(m, bench, S.latency_poses)
        log(f"  {m.name}: RMSE {paper_res[m.name]['coordinate']['pooled']:.4f}")
    stage("paper: evaluation", t0)

    abl_names = ["SDR-GAIN (paper protocol)", "paper defaults, λ·mean|W|", ABLATION_BASE] + \
        [a[0] for a in ablations] + [GAIN_ABLATION]
    family_row = {"SDR-GAIN (served model)": RECIPE_ROW, "GAIN (vanilla)": "GAIN (w/o S, R, DR; MSE, no Res)",
                  **{n: n for n in served_res if n in paper_res}}
    ours = "SDR-GAIN (served model)"
    plots = write_plots(out, served_res, list(served_res))
    argv = ["python", "-m", "sdrgain", "evaluate"] + (["--quick"] if quick else [])
    if Path(args.model).resolve() != _default_model().resolve():
        argv += ["--model", str(args.model)]
    if getattr(args, "out", None) and Path(args.out).resolve() != Path(args.model).resolve():
        argv += ["--out", str(args.out)]
    if Path(args.data).resolve() != _default_data().resolve():
        argv += ["--data", str(args.data)]
    if args.split_seed:
        argv += ["--split-seed", str(args.split_seed)]
    doc = {
        "command": " ".join(shlex.quote(a) for a in argv), "quick": quick,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": f"{platform.machine()}, {_cores()} cores, torch {torch.__version__} ({S.threads} thread(s))",
        "settings": dataclasses.asdict(S), "data": setup.info, "warnings": warnings,
        "model": {**manifest["model"], "dir": str(model_dir),
                  "parts": [{k: p[k] for k in ("name", "file", "sha256", "span", "min_observed", "min_extent_px")}
                            for p in manifest["parts"]]},
        "kinds": {k: KIND_LABEL[k] for k in ("coordinate", *KINDS)},
        "served_model_row": ours, "paper_family_row": family_row,
        "served": served_res, "paper": paper_res, "ablations": abl_names,
        "comparison": comparison(served_res, ours),
        "paper_reference": {"tab:cp1": {k: {"rmse": v[0], "seconds_per_pose": v[1]} for k, v in PAPER_CP1.items()},
                            "ablations": {k: {"rmse": v[0], "source": v[1]} for k, v in PAPER_ABLATION.items()}},
        "training_pools": {"served_baselines_rows": {n: int(len(r[0])) for n, r in rows.items()},
                           "served_part_persons": pools, "complete_train_persons": int(len(xy_c))},
        "plots": plots, "stage_seconds": stages,
    }
    doc["wall_seconds"] = time.time() - t_start
    doc = clean(doc)
    (out / "evaluation.json").write_text(json.dumps(doc, indent=1) + "\n")
    (out / "evaluation.md").write_text(render(doc))
    if out.resolve() == model_dir.resolve():
        E.record_evaluation(model_dir, headline(doc))
    log(f"wrote {out / 'evaluation.md'} and evaluation.json in {doc['wall_seconds'] / 60:.1f} min")
    return 0


def headline(doc: dict) -> dict:
    """What the manifest keeps of the report: the served model's pixel metrics per mask kind and
    the paper-protocol RMSE; the rest stays in evaluation.json."""
    served = doc["served"][doc["served_model_row"]]["kinds"]
    paper = doc["paper"].get(RECIPE_ROW, {}).get("coordinate", {})
    defaults = doc["paper"].get("SDR-GAIN (paper protocol)", {}).get("coordinate", {})
    return {
        "report": "evaluation.md",
        "created": doc["created"],
        "test_persons": doc["data"]["test_persons_used"],
        "pixel_error_over_bbox_diagonal": {k: v["mean_err"] for k, v in served.items()},
        "pck@0.1": {k: v["pck@0.1"] for k, v in served.items()},
        "coverage": {k: v["coverage"] for k, v in served.items()},
        "paper_protocol_rmse": paper.get("pooled"),
        "paper_protocol_rmse_paper_defaults": defaults.get("pooled"),
    }


def _cores() -> int:
    import os

    return os.cpu_count() or 1


def _default_model() -> Path:
    from .cli import DEFAULT_MODEL

    return DEFAULT_MODEL


def _default_data() -> Path:
    from .cli import DEFAULT_DATA

    return DEFAULT_DATA
