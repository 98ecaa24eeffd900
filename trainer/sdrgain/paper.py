"""The paper's own protocol, for its table: complete poses, per-coordinate masks (each x or y
hidden i.i.d. with p_m 0.2), RMSE over the hidden entries in a normalized space whose
statistics come from the complete pose (so they leak the hidden values; never served).

Eq. 3 of the paper ("min-max normalization") admits two readings, and both are reported:
- `per-pose`: per pose and per axis over the part's keypoints (the reading under which the
  paper's dimensionality reduction can matter; what the previous reports used);
- `dataset`: GAIN's reading, per column over the training set (GAIN's `norm_data`), after
  the paper's rotation about the part's anchors.

In each reading every method sees the same 36 columns, the head's 10 then the body's 26
(CONTRACT section 2 order), so the RMSEs are comparable within a reading: Mean, k-NN
(`KNNImputer`, complete training rows as donors), MissForest, the paper's SDR-GAIN (one GAIN
generator per part, the paper's defaults), the paper model's own recipe, and the whole-pose
recipe of the default model (one network over both parts' columns, trained on these masks
with a squared loss on the hidden entries, the metric's own loss). The ablations of the paper's
design (its tab:rot and tab:ab2) are in the per-pose reading, each in its own space.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import torch

from . import baselines as B
from . import masks as M
from . import transforms as T
from .report import log
from .train import Sampler, TrainConfig, train
from .train import runner as torch_runner

P_M = 0.2
READINGS = ("per-pose", "dataset")

# The paper's Table tab:cp1 (COCO): RMSE and time per pose (s).
PAPER_CP1 = {
    "SDR-GAIN": (0.0225, 4.580e-4), "GAIN": (0.0768, 1.128e-4), "Transformer": (0.0506, 3.476e-3),
    "Reformer": (0.0463, 7.412e-3), "Pyraformer": (0.0494, 6.238e-3), "Crossformer": (0.0428, 1.060e-2),
    "k-NN": (0.3406, 2.131e-4), "MissForest": (0.3392, 3.560e-3),
}
# The paper's ablations (RMSE): tab:rot, and tab:ab2 (its "No Dev" columns, which the paper
# computes in a unified normalization "that results in lower RMSE values": indicative only).
PAPER_ABLATION = {
    "w/o rotation": (0.0233, "tab:rot"),
    "Huber & Res (both parts)": (0.0240, "tab:ab2"),
    "Huber w/o Res (both parts)": (0.0256, "tab:ab2"),
    "MSE & Res (both parts)": (0.0242, "tab:ab2"),
    "MSE w/o Res (both parts)": (0.0277, "tab:ab2"),
    "w/o DR": (0.0713, "tab:ab2, average over its four loss/structure rows"),
    "w/o separation": (0.0495, "tab:ab2, w/o S No Dev, Huber & Res"),
    "GAIN (w/o S, R, DR; MSE, no Res)": (0.0768, "tab:cp1 GAIN = tab:ab2 w/o S & DR, MSE w/o Res"),
}
ABLATION_BASE = "paper defaults + served losses"
# What the ablation base takes over from the paper model's recipe: its loss terms, not its size or schedule.
RECIPE_LOSSES = ("l1_reduction", "hidden_weight", "hidden_loss", "adversarial_weight")
# Training settings that belong to the served protocol and are not part of a recipe.
NOT_RECIPE = ("part", "protocol", "mask", "mix", "flip", "seed", "threads")

READINGS_DOC = ("Eq. 3 of the paper admits two readings, and both are reported: **per-pose**, min-max per pose and "
                "per axis over the part's keypoints (what the previous reports used; the paper's dimensionality "
                "reduction matters only under it), and **dataset**, GAIN's own per-column min-max over the training "
                "set, after the paper's rotation about each part's anchors. Complete persons, per-coordinate masks "
                "(each x or y hidden i.i.d., p_m 0.2), RMSE over the hidden entries; the head's 10 and the body's 26 "
                "columns in every method. The statistics come from the complete pose, so the protocol leaks the "
                "hidden values; it is never served.")
PAPER_DEFAULTS = "SDR-GAIN (paper defaults)"
RECIPE_ROW = "SDR-GAIN (paper model's recipe)"
WHOLE_ROW = "whole-pose network (default model's recipe)"


@dataclass
class Settings:
    """Sizes of the paper-protocol part of one evaluation run."""

    iterations: int = 5000  # GAIN iterations (the paper's 5000)
    ablation_iterations: int = 5000
    recipe_iterations: int = 10000  # the paper model's recipe (its own training runs 40000)
    whole_steps: int = 20000  # the whole-pose recipe in the paper's space
    whole_hidden: int = 256
    whole_layers: int = 3
    whole_mirror: bool = True  # also train on the mirrored training persons (validation: 4.4 % lower RMSE)
    chunk: int = 32768
    knn_k: int = 10
    mf_rows: int = 4000
    mf_trees: int = 20
    mf_depth: int = 12
    mf_iter: int = 5
    ablations: bool = True
    seed: int = 0
    threads: int = 1


QUICK = Settings(iterations=30, ablation_iterations=20, recipe_iterations=30, whole_steps=30, whole_hidden=32,
                 chunk=1024, mf_rows=200, mf_trees=4, mf_depth=6, mf_iter=2)


def paper_reference(name: str) -> float | None:
    """The paper's tab:cp1 RMSE of the method a row stands for (every SDR-GAIN row: 0.0225)."""
    if name.startswith("SDR-GAIN") or name == WHOLE_ROW:
        return PAPER_CP1["SDR-GAIN"][0]
    return PAPER_CP1.get(name, (None,))[0]


def served_recipe(training: dict, iterations: int = 0) -> dict:
    """Per part, a model's training config (from its manifest) without what belongs to the
    served protocol, to train the same recipe in the paper's space."""
    out = {}
    for pname, rec in training.items():
        c = {k: v for k, v in rec.get("config", {}).items() if k not in NOT_RECIPE}
        if iterations:
            c["iterations"] = iterations
        out[pname] = c
    return out


# ----------------------------------------------------------------------------- the two readings

PARTS = T.default_parts()
COLUMNS = {"head": slice(0, 10), "body": slice(10, 36)}


def rotated_columns(xy: np.ndarray, labelled: np.ndarray | None = None) -> np.ndarray:
    """[N, 36]: each part rotated about its true anchors (the complete pose; with `labelled`
    [N, 18], the labelled ones, which must include the anchors), reduced, head then body."""
    lab = np.ones(xy.shape[:2], bool) if labelled is None else labelled
    cols = []
    for p in PARTS.values():
        idx = list(p.indices)
        theta, centre = T.rotation(xy[:, idx], lab[:, idx], p.anchors)
        cols.append(T.reduce(T.rotate(xy[:, idx], theta, centre)))
    return np.concatenate(cols, axis=1)


def anchored(labelled: np.ndarray) -> np.ndarray:
    """[N] persons whose every part has both its anchors labelled (rotated_columns' need)."""
    return np.all([labelled[:, p.indices[p.anchors[0]]] & labelled[:, p.indices[p.anchors[1]]]
                   for p in PARTS.values()], axis=0)


def column_labels(labelled: np.ndarray) -> np.ndarray:
    """[N, 36] which columns of rotated_columns are known (x and y of a labelled keypoint)."""
    return np.concatenate([np.tile(labelled[:, list(p.indices)], 2) for p in PARTS.values()], axis=1)


def per_pose_columns(xy: np.ndarray) -> np.ndarray:
    """[N, 36] in the per-pose reading: per part, per axis min-max over the complete part."""
    cols = []
    for p in PARTS.values():
        pxy = xy[:, list(p.indices)]
        _, _, frame, _ = T.forward(pxy, np.ones(pxy.shape[:2], bool), p, "paper")
        cols.append(T.normalize_with(pxy, frame))
    return np.concatenate(cols, axis=1)


class DatasetSpace:
    """The dataset reading: per-column min-max of the rotated vectors over the training rows."""

    def __init__(self, train_xy: np.ndarray):
        r = rotated_columns(train_xy)
        self.lo, self.hi = r.min(axis=0), r.max(axis=0)

    def __call__(self, xy: np.ndarray, labelled: np.ndarray | None = None) -> np.ndarray:
        """[N, 36] in this space (the statistics stay the training rows'); with `labelled`,
        the unlabelled entries are 0."""
        cols = (rotated_columns(xy, labelled) - self.lo) / np.maximum(self.hi - self.lo, 1e-6)
        return cols if labelled is None else np.where(column_labels(labelled), cols, 0.0)


def coordinate_mask(rng: np.random.Generator, n: int, p_m: float = P_M) -> np.ndarray:
    """[N, 36] the paper's mask: every entry hidden i.i.d. (1 = observed); rows with nothing
    hidden keep one hidden entry away from nothing (they would not count anyway)."""
    return (rng.random((n, 36)) >= p_m).astype(np.float32)


def rmse(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> dict:
    """RMSE over hidden entries, pooled and per part."""
    hid = mask == 0
    sq = (np.asarray(pred, np.float64) - truth) ** 2
    out = {"pooled": float(np.sqrt(sq[hid].mean())), "hidden_entries": int(hid.sum())}
    for name, sl in COLUMNS.items():
        h = hid[:, sl]
        out[name] = float(np.sqrt(sq[:, sl][h].mean())) if h.any() else float("nan")
    return out


# ----------------------------------------------------------------------------- methods over the 36 columns

class MatrixSampler(Sampler):
    """train.train's sampler over fixed rows (one part's columns), with per-coordinate masks
    (its own rows and masks; batching as train.Sampler's)."""

    def __init__(self, rows: np.ndarray, part: T.PartParams, cfg: TrainConfig, chunk: int):
        self.rows, self.part, self.cfg, self.chunk = rows, part, cfg, chunk
        self.rng = np.random.default_rng(cfg.seed)
        self.buf, self.pos = None, 0

    def refill(self):
        pick = self.rng.integers(0, len(self.rows), self.chunk)
        truth = self.rows[pick]
        m = M.coordinate_mask(self.rng, len(truth), truth.shape[1], self.cfg.p_m)
        keep = m.min(axis=1) < 1
        self.buf = (truth[keep].astype(np.float32), m[keep].astype(np.float32))
        self.pos = 0


def gain_per_part(rows: np.ndarray, S: Settings, overrides: dict, per_part: dict | None = None):
    """One GAIN generator per part over its columns (train.py); returns (impute fn, seconds, info)."""
    runners, info, seconds = {}, {}, 0.0
    for pname, p in PARTS.items():
        values = {"iterations": S.iterations, **overrides, **(per_part or {}).get(pname, {})}
        cfg = TrainConfig(part=pname, seed=S.seed, threads=S.threads, protocol="paper", mask="coordinate", **values)
        served, rec = train(MatrixSampler(rows[:, COLUMNS[pname]], p, cfg, S.chunk), cfg, progress=False)
        runners[pname] = torch_runner(served)
        seconds += rec["seconds"]
        info[pname] = {"config": rec["config"], "final": rec["history"][-1], "seconds": rec["seconds"]}

    def impute(values, mask):
        out = np.empty_like(values)
        for pname, sl in COLUMNS.items():
            out[:, sl] = runners[pname](values[:, sl], mask[:, sl])
        return out

    return impute, seconds, info


def mirror_poses(xy: np.ndarray) -> np.ndarray:
    """Every pose mirrored (x -> -x, left and right swapped); the columns are translation
    invariant (rotation about an anchor, per-pose min-max), and in the dataset reading the
    mirrored rows go through the training rows' column statistics."""
    from .wholepose import mirror

    return mirror(xy, [], np.ones(len(xy), dtype=bool))[0]


def whole_network(rows: np.ndarray, S: Settings, labelled: np.ndarray | None = None):
    """The default model's recipe in this space: one wholepose.PoseNet over the 36 columns,
    trained on per-coordinate masks with the squared error of the hidden entries (RMSE is
    the metric here), one-cycle Adam, bf16 products where the CPU has them. `labelled`
    ([N, 36], 1 = known; None: every entry) admits incomplete rows: an unlabelled entry is
    never an input and never a target."""
    from .wholepose import PoseNet, native_bf16, one_cycle

    torch.manual_seed(S.seed)
    torch.set_num_threads(S.threads)
    rng = np.random.default_rng(S.seed)
    net = PoseNet(S.whole_hidden, S.whole_layers, S.whole_layers > 3, 36)
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: one_cycle(step, S.whole_steps, 100.0))
    data = torch.from_numpy(rows.astype(np.float32))
    known = None if labelled is None else torch.from_numpy(labelled.astype(np.float32))
    bf16 = native_bf16()
    t0 = time.time()
    for _ in range(S.whole_steps):
        pick = torch.from_numpy(rng.integers(0, len(rows), 512))
        x = data[pick]
        m = torch.from_numpy(coordinate_mask(rng, len(x)))
        hid = 1 - m
        if known is not None:
            k = known[pick]
            x, m, hid = x * k, m * k, hid * k
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            pred, _ = net(x, m)
        loss = (((pred.float() - x) ** 2) * hid).sum() / hid.sum().clamp_min(1)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    net.eval()

    def impute(values, mask):
        with torch.no_grad():
            return net(torch.from_numpy(values), torch.from_numpy(mask))[0].numpy()

    return impute, time.time() - t0, {"hidden": S.whole_hidden, "layers": S.whole_layers, "steps": S.whole_steps,
                                     "mirrored_rows": S.whole_mirror,
                                     "batch_size": 512, "loss": "squared error of the hidden entries"}


def baselines(rows: np.ndarray, S: Settings) -> dict:
    """Mean, k-NN and MissForest fitted on the training rows; name -> (impute fn, seconds, info)."""
    rng = np.random.default_rng(S.seed + 7)
    out = {}
    for name, model, fit_rows in (
        ("Mean", B.MeanImputer(), rows),
        ("k-NN", B.KNN(S.knn_k), rows),
        ("MissForest", B.MissForest(S.mf_trees, S.mf_depth, S.mf_iter, S.seed), None),
    ):
        if fit_rows is None:  # MissForest learns from masked rows plus as many complete ones
            order = rng.permutation(len(rows))
            half = min(S.mf_rows // 2, len(rows) // 2)
            a, b = rows[order[:half]], rows[order[half:2 * half]]
            masked = np.where(coordinate_mask(rng, len(b)) > 0, b, np.nan)
            model.fit(masked, a)
        else:
            model.fit(fit_rows, fit_rows)
        out[name] = (model, model.fit_seconds, model.info)
    return out


def reading(name: str, train_xy: np.ndarray, test_xy: np.ndarray, S: Settings, recipe: dict) -> dict:
    """Every method's RMSE in one reading; name -> {rmse, seconds, info}."""
    t0 = time.time()
    columns = per_pose_columns if name == "per-pose" else DatasetSpace(train_xy)
    tr, te = columns(train_xy), columns(test_xy)
    # the whole-pose recipe also sees the training persons mirrored (its served training does)
    mirrored = columns(mirror_poses(train_xy)) if S.whole_mirror else None
    mask = coordinate_mask(np.random.default_rng(S.seed + 11), len(te))
    values = (te * mask).astype(np.float32)
    methods = baselines(tr, S)
    methods[PAPER_DEFAULTS] = gain_per_part(tr, S, {})
    if recipe:
        methods[RECIPE_ROW] = gain_per_part(tr, S, {}, recipe)
    methods[WHOLE_ROW] = whole_network(tr if mirrored is None else np.concatenate([tr, mirrored]), S)
    out = {}
    for mname, (impute, secs, info) in methods.items():
        pred = np.where(mask > 0, te, impute(values, mask))
        out[mname] = {"rmse": rmse(pred, te, mask), "train_seconds": secs, "info": info}
        log(f"  paper protocol, {name} reading, {mname}: RMSE {out[mname]['rmse']['pooled']:.4f} ({secs:.0f} s)")
    log(f"paper protocol, {name} reading: {time.time() - t0:.0f} s")
    return out


# ----------------------------------------------------------------------------- ablations (per-pose reading)

class JointSampler(Sampler):
    """The paper protocol's sampler with one min-max over x and y together ("without DR")."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        pxy = self.xy[:, self.cols]
        _, _, frame, _ = T.forward(pxy, np.ones(pxy.shape[:2], bool), self.part, "paper-joint")
        self.paper_truth = T.normalize_with(pxy, frame)


def whole_part(rotate: bool) -> T.PartParams:
    """All 18 keypoints as one part ("without separation"), rotated about the shoulders."""
    return T.PartParams("all", tuple(range(18)), (2, 5), 6.0, 3, 1.0, rotate)


def ablation_rmse(parts: dict, mode: str, train_xy: np.ndarray, test_xy: np.ndarray, S: Settings,
                  overrides: dict) -> dict:
    """Train one generator per part of `parts` in `mode`'s space (train.py's paper sampler) and
    score it with per-coordinate masks in that same space."""
    rng = np.random.default_rng(S.seed + 13)
    sse, n, seconds = 0.0, 0, 0.0
    for pname, p in parts.items():
        cfg = TrainConfig(part=pname, seed=S.seed, threads=S.threads, protocol="paper", mask="coordinate",
                          **{"iterations": S.ablation_iterations, **overrides})
        sampler = (JointSampler if mode == "paper-joint" else Sampler)(train_xy, p, cfg, None, chunk=S.chunk)
        served, rec = train(sampler, cfg, progress=False)
        seconds += rec["seconds"]
        pxy = test_xy[:, list(p.indices)]
        _, _, frame, _ = T.forward(pxy, np.ones(pxy.shape[:2], bool), p, mode)
        truth = T.normalize_with(pxy, frame)
        m = M.coordinate_mask(rng, len(truth), p.d, P_M).astype(np.float32)
        out = torch_runner(served)((truth * m).astype(np.float32), m)
        hid = m == 0
        sse += float(((out - truth)[hid] ** 2).sum())
        n += int(hid.sum())
    return {"rmse": float(np.sqrt(sse / max(n, 1))), "train_seconds": seconds}


def ablation_variants(recipe: dict) -> list:
    """(name, parts, mode, overrides) of each ablation: each differs from ABLATION_BASE (the
    paper's defaults with the paper model's loss terms) in one respect; the first rows are the
    paper's defaults as they are and with λ·mean|W|."""
    losses = {k: v for k, v in recipe.get("body", {}).items() if k in RECIPE_LOSSES}
    base = dict(losses)
    norot = {n: dataclasses.replace(p, rotate=False) for n, p in PARTS.items()}
    return [
        ("paper defaults", PARTS, "paper", {}),
        ("paper defaults, λ·mean|W|", PARTS, "paper", {"l1_reduction": "mean"}),
        (ABLATION_BASE, PARTS, "paper", base),
        ("w/o separation", {"all": whole_part(True)}, "paper", {**base, "residual": True}),
        ("w/o DR", PARTS, "paper-joint", base),
        ("w/o rotation", norot, "paper", base),
        ("Huber & Res (both parts)", PARTS, "paper", {**base, "residual": True}),
        ("Huber w/o Res (both parts)", PARTS, "paper", {**base, "residual": False}),
        ("MSE & Res (both parts)", PARTS, "paper", {**base, "loss": "mse", "residual": True}),
        ("MSE w/o Res (both parts)", PARTS, "paper", {**base, "loss": "mse", "residual": False}),
        ("GAIN (w/o S, R, DR; MSE, no Res)", {"all": whole_part(False)}, "paper-joint",
         {"loss": "mse", "residual": False}),
    ]


def ablations(train_xy: np.ndarray, test_xy: np.ndarray, S: Settings, recipe: dict, share: tuple = (0, 1)) -> dict:
    """The ablations' RMSEs (ablation_variants), name -> {rmse, train_seconds}; `share` (i, n):
    only every n-th variant from the i-th, so that n workers can share them (each variant's
    result does not depend on the others)."""
    out = {}
    for name, parts, mode, over in ablation_variants(recipe)[share[0]::share[1]]:
        out[name] = ablation_rmse(parts, mode, train_xy, test_xy, S, over)
        log(f"  ablation {name}: RMSE {out[name]['rmse']:.4f}")
    return out


def assemble(parts: dict, train_xy: np.ndarray, test_xy: np.ndarray, S: Settings) -> dict:
    """The protocol's record from its pieces (each reading, and "ablations"), which `evaluate`
    computes in worker processes side by side."""
    doc = {"readings": {r: parts[r] for r in READINGS},
           "train_persons": int(len(train_xy)), "test_persons": int(len(test_xy)), "p_m": P_M,
           "settings": dataclasses.asdict(S)}
    shares = [v for k, v in parts.items() if k.startswith("ablations")]
    if shares:  # in the variants' own order, whichever worker ran each
        done = {name: r for share in shares for name, r in share.items()}
        doc["ablations"] = {name: done[name] for name, *_ in ablation_variants({}) if name in done}
    return doc
