"""GAIN-style adversarial training of one generator per part (paper section 3.3)."""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from . import masks as M
from . import transforms as T
from .layouts import MIRROR
from .model import MLP, ColumnScale, Served

DEFAULT_MIX = {"keypoint": 0.4, "real": 0.4, "legs": 0.1, "arm": 0.1}


@dataclass
class TrainConfig:
    """Every hyperparameter; the paper's values are the defaults."""

    part: str = "body"
    protocol: str = "observed"  # "observed" (served) or "paper" (leaky full-pose statistics)
    mask: str = "mixture"  # "coordinate" (paper), "keypoint", or "mixture" (see mix)
    mix: dict = field(default_factory=lambda: dict(DEFAULT_MIX))
    iterations: int = 5000  # GAIN's "epochs" are minibatch iterations
    batch_size: int = 128
    p_m: float = 0.2  # missing rate
    p_h: float = 0.9  # hint rate
    alpha: float = 10.0  # weight of the reconstruction loss on observed entries
    huber_delta: float = 0.6
    loss: str = "huber"  # "huber" or "mse" (ablation)
    l1_lambda: float = 0.001
    l1_reduction: str = "sum"  # the paper's sum of |W|, or "mean"
    adversarial_weight: float = 1.0  # weight of the adversarial term (paper: 1)
    hidden_weight: float = 0.0  # beyond the paper: loss on artificially hidden entries (0 = off)
    hidden_loss: str = "same"  # on hidden entries: "same" as `loss`, or "euclidean" (distance per keypoint)
    hidden: int = 0  # hidden width; 0 = the input dimension d (GAIN)
    layers: int = 8
    residual: bool | None = None  # None: the paper's choice (head no, body yes)
    optimizer: str = "adam"  # "adam" (GAIN's code) or "sgd" (the paper's text)
    lr: float = 1e-3
    lr_final: float = 1.0  # cosine decay of the learning rate to lr * lr_final (1 = constant, GAIN)
    flip: float = 0.0  # beyond the paper: share of training poses mirrored left/right (augmentation)
    noise: float = 0.01  # missing entries get U(0, noise) in training; fill = noise / 2 served
    scale_quantile: float = 0.01  # per-entry range that ColumnScale maps onto [0, 1]
    scale_shared: bool = False  # one width for every entry, so the loss weighs entries as pixels do
    seed: int = 0
    threads: int = 1

    def resolved(self, d: int) -> "TrainConfig":
        c = dataclasses.replace(self)
        if c.hidden <= 0:
            c.hidden = d
        if c.residual is None:
            c.residual = c.part == "body"
        return c


class Sampler:
    """Endless batches of (truth, mask) in normalized space for one part.

    Masks are drawn over the 18 keypoints and the transform is recomputed for each mask, since
    in the served protocol the rotation and the statistics depend on what is observed.
    """

    def __init__(self, xy: np.ndarray, part: T.PartParams, cfg: TrainConfig, patterns=None,
                 chunk: int = 32768, labelled: np.ndarray | None = None):
        self.xy = np.asarray(xy, dtype=np.float64)  # [P, 18, 2], the part fully labelled (unless `labelled`)
        # [P, 18] labelled keypoints of incomplete persons: masks never observe the others, and
        # their truth (unknown) is 0 in the rows (only the served protocol; unused by GAIN's own losses)
        self.labelled = None if labelled is None else np.asarray(labelled, dtype=bool)
        self.part, self.cfg, self.patterns = part, cfg, patterns
        self.rng = np.random.default_rng(cfg.seed)
        self.chunk = chunk
        self.cols = list(part.indices)
        self.buf: tuple[np.ndarray, np.ndarray] | None = None
        self.pos = 0
        if cfg.protocol == "paper":
            pxy = self.xy[:, self.cols]
            _, _, frame, _ = T.forward(pxy, np.ones(pxy.shape[:2], bool), part, "paper")
            self.paper_truth = T.normalize_with(pxy, frame)

    def refill(self):
        cfg, n = self.cfg, self.chunk
        pick = self.rng.integers(0, len(self.xy), n)
        if cfg.protocol == "paper":
            truth = self.paper_truth[pick]
            if cfg.mask == "coordinate":
                m = M.coordinate_mask(self.rng, n, self.part.d, cfg.p_m)
            else:
                obs = self._masks(n)[:, self.cols]
                m = np.concatenate([obs, obs], axis=1).astype(np.float64)
            keep = m.min(axis=1) < 1  # something to learn from
        else:
            flip = self.rng.random(n) < cfg.flip
            pxy = mirror(self.xy[pick], flip)[:, self.cols]
            obs = self._masks(n)
            if self.labelled is not None:
                lab = self.labelled[pick]
                lab[flip] = lab[flip][:, list(MIRROR)]
                obs &= lab
            obs = obs[:, self.cols]
            _, m, frame, _ = T.forward(pxy, obs, self.part, "observed")
            truth = T.normalize_with(pxy, frame)
            known = None
            if self.labelled is not None:
                known = np.concatenate([lab[:, self.cols]] * 2, axis=1)
                truth = np.where(known, truth, 0.0)
            keep = frame.status == T.OK
            self.known = None if known is None else known[keep]
        self.buf = (truth[keep].astype(np.float32), m[keep].astype(np.float32))
        self.pos = 0

    def _masks(self, n: int) -> np.ndarray:
        cfg = self.cfg
        if cfg.mask == "keypoint":
            return M.keypoint_mask(self.rng, n, cfg.p_m)
        if cfg.mask == "mixture":
            return M.mixture(self.rng, n, cfg.mix, cfg.p_m, self.patterns)
        if cfg.mask == "coordinate":
            raise ValueError("coordinate masks need the paper protocol (they split keypoints)")
        return M.make(cfg.mask, self.rng, n, cfg.p_m, self.patterns)

    def batch(self, size: int) -> tuple[torch.Tensor, torch.Tensor]:
        if self.buf is None or self.pos + size > len(self.buf[0]):
            self.refill()
        x, m = self.buf
        sl = slice(self.pos, self.pos + size)
        self.pos += size
        return torch.from_numpy(x[sl]), torch.from_numpy(m[sl])


def mirror(xy: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """[N, 18, 2] poses with the selected rows mirrored: x negated and left/right swapped. The
    transforms are invariant to where the pose sits, so x -> -x needs no image width."""
    if not rows.any():
        return xy
    out = xy.copy()
    out[rows] = xy[rows][:, list(MIRROR)] * np.array([-1.0, 1.0])
    return out


def _recon(cfg: TrainConfig, pred, target, weight):
    """Masked reconstruction loss, averaged over the weighted entries."""
    if cfg.loss == "huber":
        per = F.huber_loss(pred, target, delta=cfg.huber_delta, reduction="none")
    elif cfg.loss == "mse":
        per = (pred - target) ** 2
    else:
        raise ValueError(f"unknown loss {cfg.loss!r}")
    return (per * weight).sum() / weight.sum().clamp_min(1.0)


def _euclidean(pred, target, m, width):
    """Mean distance between predicted and true keypoint over hidden keypoints, in the contract's
    (isotropic) normalized space: the evaluation's pixel metric up to each pose's scale, which a
    squared loss only approximates. A keypoint with one coordinate hidden counts that one's |error|."""
    n = pred.shape[1] // 2
    diff = (pred - target) * width
    hx, hy = 1 - m[:, :n], 1 - m[:, n:]
    both, only_x, only_y = hx * hy, hx * (1 - hy), hy * (1 - hx)
    dist = torch.sqrt(diff[:, :n] ** 2 + diff[:, n:] ** 2 + 1e-10)
    total = dist * both + diff[:, :n].abs() * only_x + diff[:, n:].abs() * only_y
    return total.sum() / (both + only_x + only_y).sum().clamp_min(1.0)


def train(sampler: Sampler, cfg: TrainConfig, progress: bool = True, log_every: int = 100, position: int = 0,
          checkpoints: tuple | None = None):
    """Train G and D; returns (generator, record with the history of losses). position: the
    progress bar's line (parts trained side by side each get their own). `checkpoints` (every,
    patience, score): every `every` iterations `score(served generator)` (lower is better, e.g.
    an error on validation persons); the generator kept is the best one scored, and training
    stops once `patience` scores in a row are no better (the record says which step was kept)."""
    d = sampler.part.d
    cfg = cfg.resolved(d)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    G = MLP(d, cfg.hidden, cfg.layers, cfg.residual)
    D = MLP(d, cfg.hidden, cfg.layers, cfg.residual)
    # foreach: one update over all of a net's tensors rather than a loop over its 18; the same
    # values (checked bit for bit), and these small nets' steps are overhead: Adam's was over a
    # third of an iteration's CPU time, and foreach makes the body's iterations ~13 % faster
    if cfg.optimizer == "adam":
        opt_g, opt_d = (torch.optim.Adam(n.parameters(), lr=cfg.lr, foreach=True) for n in (G, D))
    elif cfg.optimizer == "sgd":
        opt_g, opt_d = (torch.optim.SGD(n.parameters(), lr=cfg.lr, foreach=True) for n in (G, D))
    else:
        raise ValueError(f"unknown optimizer {cfg.optimizer!r}")
    schedules = []
    if cfg.lr_final != 1.0:
        decay = lambda step: cfg.lr_final + (1 - cfg.lr_final) * 0.5 * (1 + np.cos(np.pi * step / cfg.iterations))  # noqa: E731
        schedules = [torch.optim.lr_scheduler.LambdaLR(o, decay) for o in (opt_g, opt_d)]
    gen = torch.Generator().manual_seed(cfg.seed)
    scale = column_scale(sampler, cfg.scale_quantile, cfg.scale_shared)
    history, scored, best = [], [], None  # best: (score, steps trained, G's weights)

    def checkpoint(steps: int) -> bool:
        """Scores G after `steps` updates, keeps it if best; True: stop (no better for `patience`)."""
        nonlocal best
        every, patience, score = checkpoints
        scored.append({"step": steps, "score": float(score(Served(G, scale, cfg.noise / 2).eval()))})
        G.train()
        if best is None or scored[-1]["score"] < best[0]:
            best = (scored[-1]["score"], steps, copy.deepcopy(G.state_dict()))
        return steps >= best[1] + patience * every

    bar = tqdm(range(cfg.iterations), desc=f"train {cfg.part}", disable=not progress, mininterval=1.0,
                position=position)
    t0 = time.time()
    trained = cfg.iterations
    for step in bar:
        if checkpoints and step and step % checkpoints[0] == 0 and checkpoint(step):
            trained = step
            break
        x, m = sampler.batch(cfg.batch_size)
        x = scale.to_unit(x)
        z = torch.rand(x.shape, generator=gen) * cfg.noise
        x_in = m * x + (1 - m) * z
        h = (torch.rand(x.shape, generator=gen) < cfg.p_h).float() * m

        # discriminator: tell observed (1) from imputed (0) entries
        with torch.no_grad():
            g = G(x_in, m)
        x_hat = m * x_in + (1 - m) * g
        d_prob = D(x_hat, h)
        loss_d = -torch.mean(m * torch.log(d_prob + 1e-8) + (1 - m) * torch.log(1 - d_prob + 1e-8))
        opt_d.zero_grad()
        loss_d.backward()
        opt_d.step()

        # generator: fool D on missing entries, reproduce observed ones, L1 on weights
        g = G(x_in, m)
        x_hat = m * x_in + (1 - m) * g
        d_prob = D(x_hat, h)
        loss_adv = -torch.mean((1 - m) * torch.log(d_prob + 1e-8))
        loss_obs = _recon(cfg, g, x_in, m)
        loss_g = cfg.adversarial_weight * loss_adv + cfg.alpha * loss_obs + cfg.l1_lambda * G.l1(cfg.l1_reduction)
        if cfg.hidden_weight > 0:
            loss_hid = (_euclidean(g, x, m, scale.width) if cfg.hidden_loss == "euclidean"
                        else _recon(cfg, g, x, 1 - m))
            loss_g = loss_g + cfg.hidden_weight * loss_hid
        opt_g.zero_grad()
        loss_g.backward()
        opt_g.step()
        for sched in schedules:
            sched.step()

        if step % log_every == 0 or step == cfg.iterations - 1:
            with torch.no_grad():
                rmse_hidden = torch.sqrt(((g - x) ** 2 * (1 - m)).sum() / (1 - m).sum().clamp_min(1)).item()
            rec = {"step": step, "loss_d": loss_d.item(), "loss_g": loss_g.item(), "loss_adv": loss_adv.item(),
                   "loss_obs": loss_obs.item(), "rmse_hidden": rmse_hidden}
            history.append(rec)
            bar.set_postfix(d=f"{rec['loss_d']:.3f}", g=f"{rec['loss_g']:.3f}", rmse=f"{rmse_hidden:.4f}")
    G.eval()
    record = {"config": dataclasses.asdict(cfg), "history": history, "seconds": time.time() - t0,
              "column_scale": {"lo": scale.lo.tolist(), "hi": (scale.lo + scale.width).tolist()}}
    if checkpoints:
        if trained == cfg.iterations:  # the last generator is a candidate too
            checkpoint(trained)
        G.load_state_dict(best[2])
        G.eval()
        record.update(checkpoints=scored, kept_step=best[1], trained_steps=trained)
    return Served(G, scale, cfg.noise / 2).eval(), record


def column_scale(sampler: Sampler, q: float, shared: bool = False) -> ColumnScale:
    """Per-entry [q, 1 - q] quantile range of the training truth (hidden entries too), widened by
    the same width on each side: outliers beyond it are rare, and a plain min-max would squeeze
    the bulk into a sliver of [0, 1]."""
    sampler.refill()
    x = sampler.buf[0].astype(np.float64)
    known = getattr(sampler, "known", None)
    if known is not None:  # incomplete persons: quantiles over the labelled entries only
        x = np.where(known, x, np.nan)
    lo, hi = np.nanquantile(x, q, axis=0), np.nanquantile(x, 1 - q, axis=0)
    if shared:
        mid, half = 0.5 * (lo + hi), 0.5 * np.max(hi - lo)
        lo, hi = mid - half, mid + half
    pad = np.maximum(hi - lo, 1e-6) * (0.5 if q > 0 else 0.05)
    return ColumnScale(lo - pad, hi + pad)


def runner(served: Served):
    """A pipeline runner backed by the PyTorch model (the graph that is exported)."""

    def run(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return served(torch.from_numpy(values), torch.from_numpy(mask)).numpy()

    return run


def save_config(path: Path, record: dict):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2))
