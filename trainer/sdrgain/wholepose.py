"""Model v2: one whole-pose completion network (all 18 keypoints as one part), trained on every
labelled COCO person, with a calibrated uncertainty per imputed keypoint.

What it changes against the paper's separated generators (each choice measured on the
validation split, see MODEL_CARD.md):
- **one part**: the head sees the body and the body the head, so a fully hidden head is
  placed from the shoulders;
- **every labelled person** (not only part-complete ones): a training row hides labelled
  keypoints (synthetic masks, or exactly the person's own real occlusions, COCO v = 1) and the
  loss is taken on the hidden *labelled* keypoints only, so incomplete persons teach too;
- **the evaluation's metric as the loss**: mean distance of the hidden keypoints to their
  truth, in pixels over the person's bbox diagonal (the normalized distance times k / diagonal);
- a linear output (the observed-only normalization puts hidden keypoints outside [0, 1]);
- mirrored poses and detector-like jitter of the observed keypoints;
- an uncertainty head: the scale b of the distance error (Gamma(2, b) likelihood, the point
  estimate detached), turned into radii that hold the truth with 50 % and 90 % probability by
  split-conformal factors measured on validation persons (`calibrate`).
- optionally a wide teacher distilled into a narrow student that fits the serving budget;
- optionally the person's box (what every detector gives with a pose) as a fifth input row:
  given with the real-occlusion rows only (COCO draws it around the visible person, as a
  detector does), so the network learns where hidden keypoints lie against the visible extent;
  every other row, and some of those, go without it, so the model works without a box too.
GAIN's discriminator and hint are not used: the ablation (`validate`) measures them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from . import masks as M
from . import transforms as T
from .layouts import MIRROR

# The whole pose as one part: rotation about the shoulders, like the paper's body.
WHOLE = T.PartParams("pose", tuple(range(18)), (2, 5), span=1.0, min_observed=3, min_extent_px=1.0)
LEVELS = (0.5, 0.9)  # probabilities of the uncertainty radii
TRAIN_KINDS = ("occluded", "keypoint", "real", "legs", "arm")
DEFAULT_MIX = {"occluded": 0.4, "keypoint": 0.3, "real": 0.2, "legs": 0.05, "arm": 0.05}


def native_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 natively (AMX or AVX-512 BF16). Elsewhere PyTorch
    emulates it: on an AVX2-only AMD EPYC a 256-wide training step took 163 ms in bfloat16
    against 13 ms in float32, so autocast is only used where it is native."""
    cpu = torch.cpu
    return bool(cpu._is_amx_tile_supported() or cpu._is_avx512_bf16_supported())


@dataclass
class WholeConfig:
    """Every setting of a whole-pose training run (the defaults are the shipped student's)."""

    hidden: int = 256
    layers: int = 3  # hidden layers
    residual: bool = False  # residual connections between hidden layers
    steps: int = 20000
    batch_size: int = 512
    lr: float = 2e-3  # peak of a one-cycle schedule (5 % warm-up from lr / 25, cosine down to lr / final_div)
    final_div: float = 2500.0
    mix: dict = field(default_factory=lambda: dict(DEFAULT_MIX))  # training row kinds (TRAIN_KINDS)
    p_range: tuple = (0.1, 0.4)  # `keypoint` rows: hide rate drawn per row from this range
    flip: float = 0.5  # share of rows mirrored left/right
    jitter: float = 0.0  # std of Gaussian noise on observed keypoints, in bbox diagonals
    min_labelled: int = 6  # persons with fewer labelled keypoints are not used
    unc_weight: float = 0.01  # weight of the uncertainty head's likelihood
    adversarial_weight: float = 0.0  # > 0: GAIN's discriminator with hints (ablation)
    p_h: float = 0.9  # hint rate of the discriminator
    distill: float = 0.0  # > 0: weight of the teacher's targets (every missing keypoint)
    bf16: bool = field(default_factory=native_bf16)  # bfloat16 autocast of the matrix products
    rotate: bool = True  # rotation about the shoulders (the paper's); False: the image's own axes
    box: bool = False  # the person's box as an input (the box row of the ONNX `features`, CONTRACT section 5)
    box_share: float = 0.5  # with `box`: share of the real-occlusion rows given their box (the rest: none)
    # with `box` and box_steps > 0 (the shipped recipe): `steps` without the box rows, then
    # `box_steps` more with them from that network (its box columns starting at zero), at peak
    # learning rate box_lr; the network without a box stays as it was (validation persons)
    box_steps: int = 0
    box_lr: float = 1e-3
    init: str = ""  # a model directory whose network starts this one (a fine-tune); "": random weights
    seed: int = 0
    threads: int = 1

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def part_of(cfg: WholeConfig) -> T.PartParams:
    """The whole pose's transform parameters under `cfg` (WHOLE, or WHOLE without rotation)."""
    return WHOLE if cfg.rotate else dataclasses.replace(WHOLE, rotate=False)


def mirror(xy: np.ndarray, flags: list[np.ndarray], rows: np.ndarray):
    """[N, 18, 2] poses (and [N, 18] flag arrays) with the selected rows mirrored: x -> -x and
    left/right swapped. The transforms are translation invariant, so no image width is needed."""
    xy = xy.copy()
    flags = [f.copy() for f in flags]
    if rows.any():
        m = list(MIRROR)
        xy[rows] = xy[rows][:, m] * np.array([-1.0, 1.0])
        for f in flags:
            f[rows] = f[rows][:, m]
    return xy, flags


def mirror_box(box: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """[N, 4] boxes [x_min, y_min, x_max, y_max] with the selected rows mirrored as `mirror`
    mirrors their poses (x -> -x, so x_min and x_max trade places)."""
    box = np.asarray(box, np.float64).copy()
    box[rows] = box[rows][:, [2, 1, 0, 3]] * np.array([-1.0, 1.0, -1.0, 1.0])
    return box


def diagonal(xy: np.ndarray, labelled: np.ndarray) -> np.ndarray:
    """[N] bbox diagonal of the labelled keypoints (0 with fewer than one labelled)."""
    lo = np.where(labelled[..., None], xy, np.inf).min(axis=1)
    hi = np.where(labelled[..., None], xy, -np.inf).max(axis=1)
    with np.errstate(invalid="ignore"):
        d = np.hypot(*(hi - lo).T)
    return np.where(np.isfinite(d), d, 0.0)


class Sampler:
    """Endless training rows: (values, mask, truth, target flags, weight, box) as float32 tensors.

    A row is one labelled person (mirrored with probability `flip`) with an input mask of one
    of TRAIN_KINDS: `occluded` observes exactly its visible (v = 2) keypoints; the others hide
    labelled keypoints at random, the two legs, one arm, or another person's labelled pattern.
    The neck follows the shoulders (masks.neck_rule). Targets are the hidden labelled keypoints;
    the weight k / diagonal turns a normalized distance into the evaluation's pixel metric.
    With `cfg.box`, a `box_share` of the real-occlusion rows (`occluded` rows of persons with
    v = 1 keypoints) get their person box ([N, 4] `box`, jittered like the keypoints) as the
    box row; every other row gets the zeros of "no box".
    """

    def __init__(self, xy, labelled, visible, cfg: WholeConfig, part: T.PartParams = WHOLE, chunk: int = 65536,
                 box=None):
        xy, labelled = np.asarray(xy, np.float64), np.asarray(labelled, bool)
        visible = labelled if visible is None else np.asarray(visible, bool)
        if cfg.box and box is None:
            raise ValueError("a model with a box input needs the persons' boxes (COCO bbox)")
        diag = diagonal(xy, labelled)
        keep = (labelled.sum(1) >= cfg.min_labelled) & (diag > 1.0)
        self.xy, self.lab, self.vis, self.diag = xy[keep], labelled[keep], visible[keep], diag[keep]
        self.box = np.asarray(box, np.float64)[keep] if cfg.box else None
        self.has_occluded = (self.lab & ~self.vis).any(1)
        self.patterns = M.real_patterns(self.lab)
        if len(self.patterns) == 0:  # trained on complete persons only: the others' shapes
            self.patterns = M.real_patterns(labelled)
        self.cfg, self.part, self.chunk = cfg, part, chunk
        self.rng = np.random.default_rng(cfg.seed)
        self.buf, self.pos = None, 0
        self.ahead = None  # inside `prefetching`: the queue the background thread fills

    def __len__(self) -> int:
        return len(self.xy)

    def masks(self, kind: str, lab: np.ndarray, vis: np.ndarray, has_occ: np.ndarray) -> np.ndarray:
        rng, n = self.rng, len(lab)
        if kind == "occluded":  # persons without an occluded keypoint get a random mask instead
            rnd = lab & (rng.random((n, 18)) >= rng.uniform(*self.cfg.p_range, size=(n, 1)))
            return np.where(has_occ[:, None], vis, rnd)
        if kind == "keypoint":
            return lab & (rng.random((n, 18)) >= rng.uniform(*self.cfg.p_range, size=(n, 1)))
        if kind == "real":
            return lab & M.real_mask(rng, n, self.patterns)
        if kind == "legs":
            return lab & M.legs_mask(n)
        if kind == "arm":
            return lab & M.arm_mask(rng, n)
        raise ValueError(f"unknown training row kind {kind!r} (one of {TRAIN_KINDS})")

    def refill(self):
        """Draws the next chunk of rows into `buf` (synchronously)."""
        self.buf, self.pos = self.draw(), 0

    def draw(self) -> tuple:
        """A new chunk of `chunk` rows (fewer: those without a target or a frame are dropped)."""
        cfg, rng, n = self.cfg, self.rng, self.chunk
        pick = rng.integers(0, len(self.xy), n)
        flip = rng.random(n) < cfg.flip
        xy, (lab, vis) = mirror(self.xy[pick], [self.lab[pick], self.vis[pick]], flip)
        has = self.has_occluded[pick]
        diag = self.diag[pick]
        kinds = [k for k, w in cfg.mix.items() if w > 0]
        p = np.array([cfg.mix[k] for k in kinds], dtype=np.float64)
        which = rng.choice(len(kinds), size=n, p=p / p.sum())
        obs = np.zeros_like(lab)
        for i, kind in enumerate(kinds):
            r = which == i
            if r.any():
                obs[r] = self.masks(kind, lab[r], vis[r], has[r])
        obs = M.neck_rule(obs)
        target = lab & ~obs
        seen = xy
        if cfg.jitter > 0:
            seen = xy + rng.normal(0.0, 1.0, xy.shape) * (cfg.jitter * diag)[:, None, None]
        values, mask, frame, _ = T.forward(seen, obs, self.part, "observed")
        if self.box is not None:
            box = mirror_box(self.box[pick], flip)
            if cfg.jitter > 0:
                box = box + rng.normal(0.0, 1.0, box.shape) * (cfg.jitter * diag)[:, None]
            kind_of = np.array(kinds)[which]
            given = (kind_of == "occluded") & has & (rng.random(n) < cfg.box_share)
            box_in = T.box_rows(np.where(given[:, None], box, np.nan), frame)
        else:
            box_in = np.zeros((n, T.BOX_WIDTH))
        truth = T.normalize_with(xy, frame)
        keep = (frame.status == T.OK) & target.any(1)
        weight = frame.scale[:, 0] / diag

        def f32(a):
            return torch.from_numpy(np.ascontiguousarray(a[keep], dtype=np.float32))

        return f32(values), f32(mask), f32(truth), f32(target), f32(weight), f32(box_in)

    def batch(self, size: int):
        if self.buf is None or self.pos + size > len(self.buf[0]):
            self.buf, self.pos = (self.draw() if self.ahead is None else self.ahead.get()), 0
            if isinstance(self.buf, BaseException):
                raise RuntimeError("the background sampler failed") from self.buf
        sl = slice(self.pos, self.pos + size)
        self.pos += size
        return [b[sl] for b in self.buf]

    @contextlib.contextmanager
    def prefetching(self):
        """Within it, `batch` takes chunks a background thread draws one ahead. Drawing a chunk
        is about a quarter of a training step and numpy releases the GIL, so on a spare core it
        overlaps the network's step (`train` uses it where there is one: `spare_core`). The
        draws are the same, in the same order, so training gives the same network; after it the
        generator has drawn one chunk more than was used."""
        ahead, stop = queue.Queue(maxsize=1), threading.Event()

        def offer(item) -> None:
            while not stop.is_set():
                try:
                    ahead.put(item, timeout=0.05)
                    return
                except queue.Full:
                    pass

        def work() -> None:
            try:
                while not stop.is_set():
                    offer(self.draw())
            except BaseException as e:  # handed to the consumer, which raises it
                offer(e)

        worker = threading.Thread(target=work, name="sampler", daemon=True)
        self.ahead = ahead
        worker.start()
        try:
            yield self
        finally:
            stop.set()
            worker.join()
            self.ahead = None


class PoseNet(nn.Module):
    """[values·mask, mask (, box)] (2d, + 5) -> hidden ReLU layers -> (imputed [N, d], log scale [N, n]).

    Linear output in the contract's normalized space; the log scale is that of the distance
    error of each keypoint (the uncertainty head). With `box`, the part's box row
    (transforms.box_rows; zeros: no box) is part of the input."""

    def __init__(self, hidden: int = 256, layers: int = 3, residual: bool = False, d: int = 36, box: bool = False):
        super().__init__()
        self.d, self.residual, self.box = d, residual, box
        self.inp = nn.Linear(2 * d + (T.BOX_WIDTH if box else 0), hidden)
        self.hid = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(layers - 1))
        self.out = nn.Linear(hidden, d + d // 2)

    def features(self, values: torch.Tensor, mask: torch.Tensor, box: torch.Tensor | None = None):
        """The last hidden layer's output, which the `out` layer reads."""
        x = [values * mask, mask]
        if self.box:
            x.append(box if box is not None else torch.zeros(len(values), T.BOX_WIDTH, dtype=values.dtype))
        return self.hidden(torch.cat(x, dim=1))

    def hidden(self, x: torch.Tensor):
        """`features` on the packed input [values·mask, mask (, box)]."""
        h = torch.relu(self.inp(x))
        for lin in self.hid:
            h = h + torch.relu(lin(h)) if self.residual else torch.relu(lin(h))
        return h

    def forward(self, values: torch.Tensor, mask: torch.Tensor, box: torch.Tensor | None = None):
        o = self.out(self.features(values, mask, box))
        return o[:, : self.d], o[:, self.d:]


def distances(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """[N, n] Euclidean distance per keypoint of two [N, 2n] vectors ([x.., y..] order)."""
    n = pred.shape[1] // 2
    diff = pred - truth
    return torch.sqrt(diff[:, :n] ** 2 + diff[:, n:] ** 2 + 1e-12)


class Discriminator(nn.Module):
    """GAIN's discriminator over keypoints (ablation only): which keypoints were observed."""

    def __init__(self, hidden: int, d: int = 36):
        super().__init__()
        n = d // 2
        self.net = nn.Sequential(nn.Linear(d + n, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, n))

    def forward(self, x: torch.Tensor, hint: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([x, hint], dim=1))


def onnx_state(model_dir: str | Path) -> dict:
    """The network weights of a whole-pose model directory (its pose.onnx initializers). A
    graph whose output layer is folded (`Exported`) gets that layer back from the folded rows
    and the radius factors of the manifest beside it."""
    import json

    import onnx
    from onnx import numpy_helper

    graph = onnx.load(str(Path(model_dir) / "pose.onnx")).graph
    init = {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in graph.initializer}
    state = {k[len("net."):]: v for k, v in init.items() if k.startswith("net.")}
    if "out.weight" not in state and (FOLDED[0] in init or FOLDED_OUT[0] in init):
        manifest = json.loads((Path(model_dir) / "manifest.json").read_text())
        first = manifest["parts"][0]["calibration"]["factors"][0]  # its rows hold each log scale once
        n = len(first)
        if FOLDED[0] in init:
            pw, pb, rw, rb = (init[k] for k in FOLDED)
        else:  # the point estimate's 2n rows, then the log scale's once per level
            w, b = (init[k] for k in FOLDED_OUT)
            pw, pb, rw, rb = w[: 2 * n], b[: 2 * n], w[2 * n:], b[2 * n:]
        state["out.weight"] = torch.cat([pw, rw[:n]])
        state["out.bias"] = torch.cat([pb, rb[:n] - torch.log(torch.tensor(first, dtype=torch.float32))])
    return state


def load_initial(net: PoseNet, state: dict, source: str = "the initial network") -> None:
    """Starts `net` from another network's weights (`state`). A net with a box input started
    from one without gets zero weights on the box columns, so it begins as exactly that
    network, box or not."""
    state = dict(state)
    w = state.get("inp.weight")
    if w is not None and w.shape[1] < net.inp.in_features:
        state["inp.weight"] = torch.cat([w, torch.zeros(w.shape[0], net.inp.in_features - w.shape[1])], dim=1)
    try:
        missing = net.load_state_dict(state, strict=False)
    except RuntimeError as e:  # a tensor of another shape
        raise ValueError(f"{source} does not fit this configuration: {e}") from e
    if missing.missing_keys or missing.unexpected_keys:
        raise ValueError(f"{source} does not fit this configuration ({missing})")


def spare_core(threads: int) -> bool:
    """Whether a core is left beside `threads` PyTorch threads for the sampler's background
    thread. Where there is none, the two contend and a step is slower than drawing in line
    (2-vCPU VM, 1,500 steps each: 2 threads in line 11.3-13.8 ms a step, 2 threads with the
    background sampler 13.0-15.7, 1 thread with it 13.2-14.5, 1 thread in line 16.2-17.4)."""
    affinity = getattr(os, "sched_getaffinity", None)  # Linux; elsewhere every core counts
    cores = len(affinity(0)) if affinity else (os.cpu_count() or 1)
    return cores > threads


def one_cycle(step: int, steps: int, final_div: float, warm: float = 0.05) -> float:
    """Learning-rate factor: linear warm-up from 1/25 over the first `warm` share of the steps,
    then cosine down to 1/final_div (the one-cycle shape, defined for any number of steps)."""
    w = max(1, int(warm * steps))
    if step < w:
        return 0.04 + 0.96 * step / w
    t = (step - w) / max(1, steps - w)
    end = 1.0 / final_div
    return end + (1 - end) * 0.5 * (1 + np.cos(np.pi * min(t, 1.0)))


def train(sampler: Sampler, cfg: WholeConfig, teacher: PoseNet | None = None, log=None, log_every: int = 1000,
          start: PoseNet | None = None):
    """Trains a PoseNet (from `start`'s weights, or cfg.init's, when given); returns (net in eval
    mode, record with config, history and seconds)."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    d = 2 * sampler.part.n
    net = PoseNet(cfg.hidden, cfg.layers, cfg.residual, d, cfg.box)
    if start is not None:
        load_initial(net, start.state_dict())
    elif cfg.init:
        load_initial(net, onnx_state(cfg.init), cfg.init)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: one_cycle(step, cfg.steps, cfg.final_div))
    disc = opt_d = None
    if cfg.adversarial_weight > 0:
        disc = Discriminator(max(cfg.hidden // 2, 32), d)
        opt_d = torch.optim.Adam(disc.parameters(), lr=cfg.lr)
    if teacher is not None:
        teacher.eval()
    history, run, t0 = [], None, time.time()
    bce = nn.functional.binary_cross_entropy_with_logits
    with sampler.prefetching() if spare_core(cfg.threads) else contextlib.nullcontext():
        for step in range(cfg.steps):
            values, mask, truth, target, weight, box = sampler.batch(cfg.batch_size)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                pred, log_b = net(values, mask, box)
            pred, log_b = pred.float(), log_b.float()
            dist = distances(pred, truth)
            n_target = target.sum().clamp_min(1.0)
            loss_point = (dist * target * weight[:, None]).sum() / n_target
            loss = loss_point
            if teacher is not None and cfg.distill > 0:
                with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                    t_pred, _ = teacher(values, mask, box)
                missing = 1.0 - mask[:, : d // 2]
                loss = loss + cfg.distill * (distances(pred, t_pred.float()) * missing * weight[:, None]).sum() / \
                    missing.sum().clamp_min(1.0)
            # uncertainty: distance r ~ Gamma(2, b) over the hidden targets; the point estimate is detached
            r = dist.detach()
            nll = ((2.0 * log_b + r * torch.exp(-log_b)) * target).sum() / n_target
            loss = loss + cfg.unc_weight * nll
            if disc is not None:
                obs = mask[:, : d // 2]
                hint = obs * (torch.rand_like(obs) < cfg.p_h).float()
                x_hat = mask * values + (1 - mask) * pred
                loss_d = bce(disc(x_hat.detach(), hint), obs)
                opt_d.zero_grad()
                loss_d.backward()
                opt_d.step()
                fool = bce(disc(x_hat, hint), torch.ones_like(obs), reduction="none")
                loss = loss + cfg.adversarial_weight * (fool * (1 - obs)).sum() / (1 - obs).sum().clamp_min(1.0)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            lp = loss_point.item()
            run = lp if run is None else 0.98 * run + 0.02 * lp
            if step % log_every == 0 or step == cfg.steps - 1:
                history.append({"step": step, "loss_point": run, "nll": nll.item(), "seconds": time.time() - t0})
                if log:
                    log(f"step {step}: loss {run:.5f}, nll {nll.item():.3f}, {time.time() - t0:.0f} s")
    net.eval()
    return net, {"config": cfg.to_dict(), "history": history, "seconds": time.time() - t0,
                 "training_persons": len(sampler)}


def predict(net: PoseNet, values: np.ndarray, mask: np.ndarray, batch: int = 8192, box: np.ndarray | None = None):
    """(imputed [N, d], scale b [N, n]) in normalized units, float64, without autocast (box:
    the box rows, None: no box)."""
    outs, scales = [], []

    def t(a, i):
        return None if a is None else torch.from_numpy(np.ascontiguousarray(a[i:i + batch], np.float32))

    with torch.no_grad():
        for i in range(0, len(values), batch):
            p, lb = net(t(values, i), t(mask, i), t(box, i))
            outs.append(p.double().numpy())
            scales.append(np.exp(lb.double().numpy()))
    d = 2 * net.d // 2
    if not outs:
        return np.zeros((0, d)), np.zeros((0, d // 2))
    return np.concatenate(outs), np.concatenate(scales)


# initializers of the folded output layer in an exported graph (Exported, onnx_state)
FOLDED = ("fold_pred_weight", "fold_pred_bias", "fold_radius_weight", "fold_radius_bias")
# ... and of the one output layer of a packed graph (Packed): the rows of both side by side
FOLDED_OUT = ("fold_out_weight", "fold_out_bias")


class Exported(nn.Module):
    """What is exported (CONTRACT.md section 5, whole-pose form): (values, mask) ->
    (imputed [N, d], radius [N, len(levels)·n]): the point estimate and, per level, the radius
    (normalized units) that holds the true keypoint with that probability, b times the
    calibrated factor of the keypoint. With `mirror_average` the net also runs on the mirrored
    pose (x -> 1 - x in normalized space, left/right swapped) and the two answers are averaged.
    A net with a box input takes (values, mask, box)."""

    def __init__(self, net: PoseNet, factors: np.ndarray, mirror_average: bool = False):
        super().__init__()
        self.net = net.eval()
        n = net.d // 2
        f = torch.as_tensor(np.asarray(factors, dtype=np.float32).reshape(-1, n))  # [levels, n]
        self.register_buffer("factors", f.reshape(1, -1))
        self.levels = f.shape[0]
        self.mirror_average = mirror_average
        # Without the averaging the output layer is folded in two: the point estimate's rows, and
        # the log scale's rows once per level with log(factor) in the bias, so that radius =
        # exp(...) at once: two graph nodes fewer than slice, exp, tile and multiply (a one-pose
        # run pays ORT's cost per node; about 1 µs), the same answer within float rounding.
        with torch.no_grad():
            w, b = net.out.weight.detach(), net.out.bias.detach()
            folded = (w[: net.d], b[: net.d], w[net.d:].repeat(self.levels, 1),
                      b[net.d:].repeat(self.levels) + torch.log(f.reshape(-1)))
        for name, t in zip(FOLDED, folded):
            self.register_buffer(name, t.clone())
        perm = list(MIRROR)
        self.register_buffer("perm_d", torch.tensor(perm + [n + p for p in perm]))
        self.register_buffer("perm_n", torch.tensor(perm))
        flip = torch.cat([-torch.ones(n), torch.ones(n)])
        self.register_buffer("flip_mul", flip)
        self.register_buffer("flip_add", torch.cat([torch.ones(n), torch.zeros(n)]))
        # the mirrored box row: x_min' = 1 - x_max, x_max' = 1 - x_min where there is a box
        self.register_buffer("box_mul", torch.tensor([-1.0, 1.0, -1.0, 1.0, 1.0]))
        self.register_buffer("box_add", torch.tensor([1.0, 0.0, 1.0, 0.0, 0.0]))

    @property
    def takes_box(self) -> bool:
        return self.net.box

    def forward(self, values: torch.Tensor, mask: torch.Tensor, box: torch.Tensor | None = None):
        if self.mirror_average:
            mv = values[:, self.perm_d] * self.flip_mul + self.flip_add
            mm = mask[:, self.perm_d]
            boxes = None
            if self.net.box:
                mb = box[:, [2, 1, 0, 3, 4]] * self.box_mul + self.box_add * box[:, 4:5]
                boxes = torch.cat([box, mb], 0)
            pred2, lb2 = self.net(torch.cat([values, mv], 0), torch.cat([mask, mm], 0), boxes)
            nrows = values.shape[0]
            p1, p2 = pred2[:nrows], pred2[nrows:]
            p2 = (p2 * self.flip_mul + self.flip_add)[:, self.perm_d]
            pred = 0.5 * (p1 + p2)
            b = 0.5 * (torch.exp(lb2[:nrows]) + torch.exp(lb2[nrows:])[:, self.perm_n])
            return pred, b.repeat(1, self.levels) * self.factors
        h = self.net.features(values, mask, box)
        pred = nn.functional.linear(h, self.fold_pred_weight, self.fold_pred_bias)
        return pred, torch.exp(nn.functional.linear(h, self.fold_radius_weight, self.fold_radius_bias))


class Packed(nn.Module):
    """The exported graph of an `Exported` module (CONTRACT.md section 5): features [N, 2d
    (+ 5)] = [values·mask, mask (, box)] -> estimate [N, d + L·n] = the point estimate, then
    the log radius per level. One input, one output and one output layer (the folded rows
    side by side) instead of three inputs, two outputs, two output layers and an exp: four
    graph nodes fewer, so a one-pose run pays ONNX Runtime's fixed cost fewer times; the
    server takes the exp (docs/BENCHMARKS.md, "One input, one output")."""

    def __init__(self, exported: Exported):
        super().__init__()
        self.net = exported.net
        self.mirror = exported if exported.mirror_average else None
        with torch.no_grad():
            w = torch.cat([exported.fold_pred_weight, exported.fold_radius_weight])
            b = torch.cat([exported.fold_pred_bias, exported.fold_radius_bias])
        self.register_buffer(FOLDED_OUT[0], w.clone())
        self.register_buffer(FOLDED_OUT[1], b.clone())

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if self.mirror is not None:
            d = self.net.d
            box = features[:, 2 * d:] if self.net.box else None
            pred, radius = self.mirror(features[:, :d], features[:, d:2 * d], box)
            return torch.cat([pred, torch.log(radius)], dim=1)
        h = self.net.hidden(features)
        return nn.functional.linear(h, getattr(self, FOLDED_OUT[0]), getattr(self, FOLDED_OUT[1]))


def exported_runner(module: Exported):
    """pipeline runner over the exported module in PyTorch: (imputed, radius)."""

    def run(values: np.ndarray, mask: np.ndarray, box: np.ndarray | None = None):
        with torch.no_grad():
            p, r = module(torch.from_numpy(values), torch.from_numpy(mask),
                          None if box is None else torch.from_numpy(box))
        return p.numpy(), r.numpy()

    run.takes_box = module.takes_box
    return run


def calibrate(errors: np.ndarray, scales: np.ndarray, keypoint: np.ndarray, levels=LEVELS, n: int = 18):
    """Split-conformal radius factors [len(levels), n]: per keypoint, the level-quantile of the
    ratio error / b over validation completions (errors and b in the same unit; keypoint: the
    OpenPose-18 index of each). Keypoints with fewer than 50 samples take the pooled factor."""
    ratio = np.asarray(errors, np.float64) / np.maximum(np.asarray(scales, np.float64), 1e-12)
    keypoint = np.asarray(keypoint)
    out = np.zeros((len(levels), n))
    for li, q in enumerate(levels):
        pooled = np.quantile(ratio, q) if len(ratio) else 1.0
        for j in range(n):
            r = ratio[keypoint == j]
            # the conformal (n + 1) correction: the ceil((n + 1) q)-th smallest of n
            out[li, j] = np.quantile(r, min(1.0, q * (len(r) + 1) / len(r))) if len(r) >= 50 else pooled
    return out


def complete_with(module: Exported, xy: np.ndarray, obs: np.ndarray, part: T.PartParams = WHOLE, box=None):
    """pipeline.complete over one whole-pose module (PyTorch); box: [N, 4] person boxes or None."""
    from . import pipeline as PL

    return PL.complete(xy, obs, {part.name: exported_runner(module)}, {part.name: part}, box=box)


def calibration_factors(net: PoseNet, benches: dict, mirror_average: bool, part: T.PartParams = WHOLE):
    """Radius factors [len(LEVELS), 18] from validation benchmarks (benchmarks.build on persons
    the net did not train on), every kind pooled; and the coverage each kind then gets."""
    from . import benchmarks as BM

    ones = Exported(net, np.ones((len(LEVELS), 18)), mirror_average)
    errs, scales, kps, per_kind = [], [], [], {}
    for kind, b in benches.items():
        c = complete_with(ones, b.xy, b.observed, part, b.box)
        sel = b.scored & c.imputed
        e = BM.errors(c.xy, b) * b.diag[:, None]  # pixels
        rows, cols = np.nonzero(sel)
        per_kind[kind] = (e[rows, cols], c.radius[rows, cols, 0], cols)
        errs.append(e[rows, cols])
        scales.append(c.radius[rows, cols, 0])
        kps.append(cols)
    factors = calibrate(np.concatenate(errs), np.concatenate(scales), np.concatenate(kps))
    coverage = {kind: {f"{q:g}": float(np.mean(e <= s * factors[li, k])) for li, q in enumerate(LEVELS)}
                for kind, (e, s, k) in per_kind.items()}
    return factors, coverage
