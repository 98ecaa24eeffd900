"""Baseline imputers of the paper's comparison, as pipeline runners.

Each baseline is fitted on the training rows of one part, in the same normalized space the
generator of that part sees, and is then called like a generator (pipeline.Runner):
(values float32 [N, d], mask float32 [N, d]) -> float32 [N, d]. Entries with mask == 0 are
missing (their values are ignored); the pipeline only reads the output at those entries.

- `MeanImputer`: per-entry mean of the training rows: the floor.
- `KNN`: scikit-learn `KNNImputer` over complete training rows (donors).
- `MissForest`: scikit-learn `IterativeImputer` with a `RandomForestRegressor`, fitted on the
  incomplete training rows (the MissForest procedure, made inductive so that it can serve).
- `PyPOTSImputer`: Transformer, Reformer, Pyraformer and Crossformer of PyPOTS. PyPOTS wants
  [N, steps, features]: a part's vector [x_1..x_n, y_1..y_n] is a series of 2 steps (x, y) of
  n features (PyPOTS needs steps > 1; `pypots_layout` says why not d steps of one). Trained with PyPOTS' own loop: ORT on the
  observed entries plus, as MIT target, the true values of the hidden entries (or PyPOTS' default
  of 20 % re-hidden observed entries when no truth is given).
"""

from __future__ import annotations

import abc
import contextlib
import logging
import os
import time

import numpy as np
import torch

PYPOTS_MODELS = ("Transformer", "Reformer", "Pyraformer", "Crossformer")


def with_nan(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """float64 copy of values with NaN where mask == 0."""
    return np.where(np.asarray(mask) > 0, np.asarray(values, dtype=np.float64), np.nan)


def keep_observed(pred: np.ndarray, values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """float32 output: observed entries as given, missing ones from pred."""
    return np.where(np.asarray(mask) > 0, values, pred).astype(np.float32)


class Baseline(abc.ABC):
    """fit(X [N, d] float, NaN = missing) once; then call it like a runner."""

    name = "baseline"

    def __init__(self):
        self.fit_seconds = 0.0
        self.info: dict = {}

    def fit(self, X: np.ndarray, truth: np.ndarray | None = None) -> "Baseline":
        """X: training rows, NaN where hidden; truth: the same rows complete, for the models that
        can learn from the true values of hidden entries (None: X alone)."""
        t0 = time.perf_counter()
        self._fit(np.asarray(X, dtype=np.float64), None if truth is None else np.asarray(truth, dtype=np.float64))
        self.fit_seconds = time.perf_counter() - t0
        return self

    @abc.abstractmethod
    def _fit(self, X: np.ndarray, truth: np.ndarray | None) -> None:
        """Learn from rows X (NaN = hidden), with the hidden entries' truth where given."""

    @abc.abstractmethod
    def impute(self, X: np.ndarray) -> np.ndarray:
        """X [N, d] with NaN -> [N, d] without NaN."""

    def __call__(self, values: np.ndarray, mask: np.ndarray) -> np.ndarray:
        return keep_observed(self.impute(with_nan(values, mask)), values, mask)


class MeanImputer(Baseline):
    name = "Mean"

    def _fit(self, X, truth):
        self.mean = np.nanmean(X if truth is None else truth, axis=0)
        self.info = {"rows": int(len(X))}

    def impute(self, X):
        return np.where(np.isnan(X), self.mean[None, :], X)


class KNN(Baseline):
    """KNNImputer; fit it on complete rows: every donor then has every entry."""

    name = "k-NN"

    def __init__(self, n_neighbors: int = 10, weights: str = "distance"):
        super().__init__()
        from sklearn.impute import KNNImputer

        self.model = KNNImputer(n_neighbors=n_neighbors, weights=weights)
        self.info = {"n_neighbors": n_neighbors, "weights": weights}

    def _fit(self, X, truth):
        donors = X if truth is None else truth
        self.model.fit(donors)
        self.info["donors"] = int(len(donors))

    def impute(self, X):
        out = self.model.transform(X)
        # a row with nothing observed has no neighbours: the imputer leaves the column mean
        return out


class MissForest(Baseline):
    """Iterative imputation with random forests (Stekhoven & Buehlmann's MissForest), sklearn's
    IterativeImputer(RandomForestRegressor); fit on incomplete rows."""

    name = "MissForest"

    def __init__(self, n_estimators: int = 20, max_depth: int | None = 12, max_iter: int = 5,
                 seed: int = 0, min_samples_leaf: int = 2, max_samples: float | None = None):
        super().__init__()
        from sklearn.ensemble import RandomForestRegressor
        from sklearn.experimental import enable_iterative_imputer  # noqa: F401
        from sklearn.impute import IterativeImputer

        # max_samples: each tree's bootstrap draws that share of the rows, so a forest over many
        # rows stays affordable while every row still reaches some trees
        forest = RandomForestRegressor(n_estimators=n_estimators, max_depth=max_depth,
                                       min_samples_leaf=min_samples_leaf, n_jobs=1, random_state=seed,
                                       max_samples=max_samples)
        self.model = IterativeImputer(estimator=forest, max_iter=max_iter, tol=1e-4,
                                      initial_strategy="mean", random_state=seed)
        self.info = {"n_estimators": n_estimators, "max_depth": max_depth, "max_iter": max_iter,
                     "min_samples_leaf": min_samples_leaf, "max_samples": max_samples}

    def _fit(self, X, truth):
        import warnings

        from sklearn.exceptions import ConvergenceWarning

        if truth is not None:  # the complete rows teach the forests where hidden entries lie
            X = np.concatenate([truth, X])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            self.model.fit(X)
        self.info.update(rows=int(len(X)), iterations_run=int(self.model.n_iter_))

    def impute(self, X):
        return self.model.transform(X)


@contextlib.contextmanager
def _quiet_stdout():
    """PyPOTS prints a banner on import; its sibling package reads sys.stdout.encoding."""
    with open(os.devnull, "w", encoding="utf-8") as devnull, contextlib.redirect_stdout(devnull):
        yield


def import_pypots():
    with _quiet_stdout():
        import pypots  # noqa: F401
        from pypots import imputation
    for name in ("pypots", "ai4ts"):
        logging.getLogger(name).setLevel(logging.ERROR)
    try:
        from pypots.utils.logging import logger
    except Exception:  # pragma: no cover - the logger moved between versions
        return imputation
    # verbose=False resets PyPOTS' level to "warning"; its only warning here is that nothing is saved
    if not any(isinstance(f, _DropSavingNotice) for f in logger.filters):
        logger.addFilter(_DropSavingNotice())
    return imputation


class _DropSavingNotice(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "saving_path" not in record.getMessage()


def pypots_version() -> str:
    with _quiet_stdout():
        import pypots
    return getattr(pypots, "__version__", "?")


def pypots_layout(kind: str, d: int) -> tuple[int, int]:
    """(n_steps, n_features) of a part's vector [x_1..x_n, y_1..y_n] for the PyPOTS models: 2 steps
    (the x half and the y half) of n features each.

    The layout the notes suggest, d steps of one feature, fails Reformer outright: PyPOTS'
    Reformer has no positional embedding, so over one-feature steps it cannot tell one keypoint's
    x from another's (body RMSE 0.32 under the paper protocol, twice the mean imputation's 0.145).
    With features = keypoints every entry has its own input and output weights, and every model
    did better in that layout, at a fraction of the cost (body, paper protocol, 5 epochs: Transformer
    0.112 vs 0.128, Reformer 0.110 vs 0.324, Pyraformer 0.120 vs 0.121, Crossformer 0.117 vs 0.122).
    """
    if d < 2 or d % 2:
        raise ValueError(f"PyPOTS needs an even number of entries > 1, got {d}")
    return 2, d // 2


def pypots_config(kind: str, d: int, d_model: int = 64, n_layers: int = 2, n_heads: int = 4,
                  d_ffn: int = 128) -> dict:
    """Architecture of each PyPOTS model for one part's vector of d entries."""
    n_steps, n_features = pypots_layout(kind, d)
    base = dict(n_steps=n_steps, n_features=n_features, n_layers=n_layers, d_model=d_model, n_heads=n_heads,
                d_ffn=d_ffn)
    if kind == "Transformer":
        return {**base, "d_k": d_model // n_heads, "d_v": d_model // n_heads}
    if kind == "Reformer":
        # LSH attention: steps must be a multiple of 2 * bucket_size
        return {**base, "bucket_size": n_steps // 2, "n_hashes": 2, "causal": False}
    if kind == "Pyraformer":
        # a pyramid over 2 steps: window 1 (window 2 coarsens 2 steps to 1 and trains to NaN)
        return {**base, "window_size": [1, 1], "inner_size": 3}
    if kind == "Crossformer":
        # PyPOTS' Crossformer embeds the series into d_model channels of n_steps/seg_len segments
        # each: its cost grows with d_model squared, so it gets half the width
        half = max(d_model // 2, 8)
        return {**base, "d_model": half, "n_heads": max(n_heads // 2, 1), "d_ffn": max(d_ffn // 2, 16),
                "factor": 5, "seg_len": 1, "win_size": 2}
    raise ValueError(f"unknown PyPOTS model {kind!r}")


class PyPOTSImputer(Baseline):
    def __init__(self, kind: str, d: int, epochs: int = 5, batch_size: int = 32, seed: int = 0,
                 threads: int = 1, lr: float = 3e-3, **arch):
        super().__init__()
        self.kind, self.d, self.seed, self.threads = kind, d, seed, threads
        self.name = kind
        self.cfg = pypots_config(kind, d, **arch)
        self.train_args = {"epochs": epochs, "batch_size": batch_size, "lr": lr}
        self.shape = (self.cfg["n_steps"], self.cfg["n_features"])
        self.info = {"model": kind, "pypots": pypots_version(), **self.cfg, **self.train_args,
                     "layout": f"[N, {self.shape[0]} steps, {self.shape[1]} features]"}
        self.model = None

    def _build(self):
        imputation = import_pypots()
        from pypots.optim import Adam

        cls = getattr(imputation, self.kind)
        return cls(**self.cfg, batch_size=self.train_args["batch_size"], epochs=self.train_args["epochs"],
                   patience=None, optimizer=Adam(lr=self.train_args["lr"]), device="cpu",
                   saving_path=None, model_saving_strategy=None, verbose=False)

    def _fit(self, X, truth):
        torch.set_num_threads(self.threads)
        np.random.seed(self.seed)
        torch.manual_seed(self.seed)
        self.model = self._build()
        series = {"X": self._series(X)}
        with _quiet_stdout():
            if truth is None:  # PyPOTS' own recipe: ORT on observed + MIT on 20 % re-hidden entries
                self.model.fit(series)
            else:  # the same loop, with the true values of the hidden entries as the MIT target
                series["X_ori"] = self._series(truth)
                self.model._train_model(batched_loader(series, self.train_args["batch_size"]), None)
                self.model.model.load_state_dict(self.model.best_model_dict)
        batches = -(-len(X) // self.train_args["batch_size"])  # PyPOTS keeps the last, short batch
        self.info.update(rows=int(len(X)), optimisation_steps=batches * self.train_args["epochs"],
                         target="true hidden entries" if truth is not None else "PyPOTS MIT")

    def _series(self, X):
        """[N, d] -> [N, steps, features]; [x..., y...] reshaped row-major, so back is reshape(N, d)."""
        return np.ascontiguousarray(X, dtype=np.float32).reshape(len(X), *self.shape)

    def impute(self, X):
        torch.set_num_threads(self.threads)
        with _quiet_stdout():
            out = self.model.predict({"X": self._series(X)})["imputation"]
        return np.asarray(out, dtype=np.float64).reshape(len(X), self.d)


def batched_loader(series: dict, batch_size: int):
    """PyPOTS' training batches of (index, X, missing mask, X_ori, indicating mask), shuffled as
    `DataLoader(DatasetForSAITS(series, return_X_ori=True), batch_size, shuffle=True)` shuffles
    them and with the same values, but each batch taken by one indexing per tensor: that loader
    fetches and stacks the rows one by one, 42 % of the Transformer's profiled training time (its
    long fit takes a quarter less without it)."""
    from pypots.imputation.saits.data import DatasetForSAITS
    from torch.utils.data import DataLoader

    class Batched(DatasetForSAITS):
        def __getitems__(self, rows):
            rows = torch.as_tensor(rows)
            return [rows, self.X[rows], self.missing_mask[rows], self.X_ori[rows], self.indicating_mask[rows]]

    return DataLoader(Batched(series, return_X_ori=True, return_y=False), batch_size=batch_size, shuffle=True,
                      num_workers=0, collate_fn=lambda batch: batch)


# FrameKNN's candidates per query: this many times the most neighbours a variant takes. Most
# hidden keypoints are labelled on most donors, so their k nearest donors that have one are
# nearly always among these; a query for which they are not searches every donor (_Nearest).
NEAR_FACTOR = 4
# The most entries (rows x donors) of one block of _Nearest's search over every donor: a tie can
# take in most donors, and each block's arrays are [rows, donors in the tie].
FULL_BLOCK = 1 << 21
# Two distances tie when their squares differ by at most this (in the query's normalized units:
# far above the rounding of the distances' expansion, |a|² + |b|² - 2ab, and far below any
# difference of poses). Donors with the same coordinates in the query's frame tie so.
TIE_D2 = 1e-12


def _tie_bound(dk: np.ndarray) -> np.ndarray:
    """The largest distance that ties with dk."""
    return np.sqrt(dk ** 2 + TIE_D2)


def _padded(rows, nb, d, valid):
    """One block of _Nearest.labelled: padding entries get index 0 and distance inf."""
    return rows, np.where(valid, nb, 0), np.where(valid, d, np.inf), valid


class _Nearest:
    """The nearest donors of each query (rows of `dist` [queries, donors]) that have a given
    keypoint labelled, every donor tied at the k-th distance included (tie_weights then splits
    that place among them, so the answer does not depend on the donors' order). One partial
    sort of every donor finds each query's `n` nearest, sorted; a keypoint's nearest donors with
    it labelled are then the labelled ones among those, whenever those hold k and the k-th's
    ties end before the last candidate: each keypoint then costs a pass over n candidates, not
    over every donor. Any other query has its donors taken from every donor that has the keypoint."""

    def __init__(self, dist: np.ndarray, n: int):
        self.dist = dist
        self.every = n >= dist.shape[1]  # the candidates are every donor: none lies beyond them
        self.cand, self.d = self.smallest(dist, n)

    @staticmethod
    def smallest(dist: np.ndarray, n: int):
        """(column indices, values) of each row's n smallest (all when n >= the columns), sorted."""
        if n < dist.shape[1]:
            cols = np.argpartition(dist, n - 1, axis=1)[:, :n]
        else:
            cols = np.broadcast_to(np.arange(dist.shape[1]), dist.shape)
        d = np.take_along_axis(dist, cols, 1)
        order = np.argsort(d, axis=1, kind="stable")
        return np.take_along_axis(cols, order, 1), np.take_along_axis(d, order, 1)

    def labelled(self, lab: np.ndarray, k: int):
        """Every donor with `lab` (bool [donors]) true whose distance is at most the k-th such
        distance or ties with it, nearest first. Yields blocks of query rows, one at a time:
        (rows, [len(rows), m] donor indices, their distances, which entries are donors), m >= k,
        the rest of a row padding (index 0, distance inf); the rows searched over every donor
        come in blocks of at most FULL_BLOCK entries. k at most the donors with `lab`."""
        ok = lab[self.cand]  # [queries, candidates]
        pos = np.argsort(~ok, axis=1, kind="stable")  # the labelled ones first, in distance order
        nb, dnb = np.take_along_axis(self.cand, pos, 1), np.take_along_axis(self.d, pos, 1)
        count = np.count_nonzero(ok, axis=1)
        bound = _tie_bound(dnb[:, k - 1])  # a short row's is not its k-th: it is searched again below
        valid = (np.arange(nb.shape[1])[None] < count[:, None]) & (dnb <= bound[:, None])
        short = count < k
        if not self.every:  # a donor beyond the candidates may still tie with the k-th
            short |= self.d[:, -1] <= bound
        served = np.flatnonzero(~short)
        if len(served):
            m = int(valid[served].sum(1).max())
            yield _padded(served, nb[served, :m], dnb[served, :m], valid[served, :m])
        short = np.flatnonzero(short)
        if len(short):
            has = np.flatnonzero(lab)
            step = max(1, FULL_BLOCK // len(has))
            for rows in np.array_split(short, -(-len(short) // step)):
                sd = self.dist[rows][:, has]
                dk = np.partition(sd, k - 1, axis=1)[:, k - 1]
                within = sd <= _tie_bound(dk)[:, None]
                cols, ds = self.smallest(sd, int(within.sum(1).max()))
                yield _padded(rows, has[cols], ds, np.take_along_axis(within, cols, 1))


def tie_weights(d: np.ndarray, valid: np.ndarray, k: int, weights: str) -> np.ndarray:
    """[queries, m] each listed donor's weight in the k-NN mean (_Nearest.labelled's rows, nearest
    first; each row sums to 1). The k places go to the donors nearer than the k-th distance, one
    each, and the places left are split equally among the donors tied with the k-th; with
    distance weights a place weighs 1 / distance, the tied ones' the k-th's (their own differ
    only by rounding)."""
    dk = d[:, k - 1:k]
    lo = np.sqrt(np.maximum(dk ** 2 - TIE_D2, 0.0))
    tied = valid & (d >= lo) & (d <= _tie_bound(dk))
    nearer = valid & (d < lo)
    left = k - nearer.sum(1, keepdims=True)
    w = np.where(nearer, 1.0, np.where(tied, left / np.maximum(tied.sum(1, keepdims=True), 1), 0.0))
    if weights == "distance":
        w /= np.where(tied, dk, d) + 1e-6
    return w / w.sum(axis=1, keepdims=True)


class FrameKNN:
    """k-NN in the query's own frame, over whole poses (the careful nearest-neighbour lookup).

    For a query with observed keypoints O, every donor (a training person with all of O
    labelled) is normalized exactly as the query is: rotated about its shoulders when both are
    in O, centred and scaled by the box of *its keypoints at O* (CONTRACT section 4). Distances
    are taken over O in that space; each hidden keypoint j is the (distance-weighted or plain)
    mean of the k nearest donors that have j labelled, mapped back with the query's frame. So
    donor and query are compared in one frame; donors normalized with their own, larger set of
    keypoints would sit in another. `mirrored` adds every donor mirrored left/right, as the
    trained models see mirrored poses. Donors tied at the k-th distance (integer pixel
    coordinates make such ties: donors with the same coordinates at O in the query's frame)
    share the places left equally, so the answer does not depend on the donors' order.

    With `boxes` (the donors' person boxes [P, 4]) and `box_weight` > 0, a query that comes with
    its box is compared on the box too: the squared distance gains `box_weight` times that of
    the two box corners, each box normalized in its pose's frame as the keypoints are (the
    served model's box row, transforms.box_rows)."""

    def __init__(self, xy: np.ndarray, labelled: np.ndarray, k: int = 10, weights: str = "distance",
                 mirrored: bool = False, part=None, boxes: np.ndarray | None = None, box_weight: float = 0.0):
        from . import transforms as T
        from .wholepose import WHOLE, mirror, mirror_box

        if weights not in ("distance", "uniform"):
            raise ValueError(f"weights must be distance or uniform, got {weights!r}")
        if box_weight > 0 and boxes is None:
            raise ValueError("a box weight needs the donors' boxes")
        xy, labelled = np.asarray(xy, np.float64), np.asarray(labelled, bool)
        if mirrored:
            mxy, (mlab,) = mirror(xy, [labelled], np.ones(len(xy), dtype=bool))
            if boxes is not None:
                boxes = np.concatenate([boxes, mirror_box(boxes, np.ones(len(xy), dtype=bool))])
            xy, labelled = np.concatenate([xy, mxy]), np.concatenate([labelled, mlab])
        self.part = part or WHOLE
        self.T = T
        self.k, self.weights, self.mirrored = k, weights, mirrored
        self.box_weight = float(box_weight)
        self.name = self.variant_name(k, weights, mirrored) + (f", box weight {box_weight:g}" if box_weight > 0 else "")
        self.info = {"k": k, "weights": weights, "mirrored": mirrored, "donors": int(len(xy))}
        if box_weight > 0:
            self.info["box_weight"] = self.box_weight
        self.labelled = labelled
        self.n_plain = len(xy) // 2 if mirrored else len(xy)  # donors before this index are unmirrored
        centre_kp, other_kp = (self.part.indices[a] for a in self.part.anchors)
        both = labelled[:, centre_kp] & labelled[:, other_kp]
        theta, centre = T.rotation(xy, np.where(both[:, None], labelled, False), (centre_kp, other_kp))
        # keypoint-major [18, 2, donors]: the columns of one observed set are contiguous blocks
        self.rotated = np.ascontiguousarray(T.rotate(xy, theta, centre).transpose(1, 2, 0))  # about the anchors
        self.plain = np.ascontiguousarray(xy.transpose(1, 2, 0))
        self.labelled_t = np.ascontiguousarray(labelled.T)
        self.anchors = (centre_kp, other_kp)
        self.box_rotated = self.box_plain = None
        if boxes is not None:  # the two corners as two more points, [2, 2, donors] like the keypoints
            corners = np.asarray(boxes, np.float64).reshape(-1, 2, 2)
            self.box_rotated = np.ascontiguousarray(T.rotate(corners, theta, centre).transpose(1, 2, 0))
            self.box_plain = np.ascontiguousarray(corners.transpose(1, 2, 0))

    @staticmethod
    def variant_name(k: int, weights: str, mirrored: bool) -> str:
        return f"k-NN (k {k}, {weights}{', mirrored donors' if mirrored else ''})"

    def complete(self, xy: np.ndarray, observed: np.ndarray, box: np.ndarray | None = None):
        """(completed [N, 18, 2] with NaN where nothing was found, done [N, 18]: keypoints filled);
        box: the queries' person boxes [N, 4] (NaN rows: none), used with a box weight."""
        return self.complete_variants(xy, observed, [(self.k, self.weights, self.mirrored)], box)[0]

    def complete_variants(self, xy: np.ndarray, observed: np.ndarray, variants, box: np.ndarray | None = None) -> list:
        """complete() for several (k, weights, mirrored[, box weight]) at once: the donors'
        normalization and the keypoints' distances, most of the cost, are computed once per
        observed set and shared (a variant without mirrored donors uses the unmirrored ones only;
        a variant without a box weight takes this k-NN's). One (completed, done) per variant."""
        T, part = self.T, self.part
        variants = [(*v[:3], float(v[3]) if len(v) > 3 else self.box_weight) for v in variants]
        for k, weights, mirrored, box_weight in variants:
            if weights not in ("distance", "uniform") or k < 1:
                raise ValueError(f"k-NN variant needs k >= 1 and weights distance or uniform, got {k}, {weights!r}")
            if mirrored and not self.mirrored:
                raise ValueError("a mirrored variant needs a FrameKNN built with mirrored=True")
            if box_weight > 0 and self.box_plain is None:
                raise ValueError("a box weight needs the donors' boxes")
        xy, observed = np.asarray(xy, np.float64), np.asarray(observed, bool)
        _, _, frame, _ = T.forward(xy, observed, part, "observed")
        ok = frame.status == T.OK
        query = T.expand(T.normalize_with(xy, frame))
        use_box = box is not None and any(v[3] > 0 for v in variants)
        if use_box:
            qbox = T.box_rows(box, frame)  # [N, 5]: corners in the query's frame, then "has a box"
        preds = [np.full(xy.shape, np.nan) for _ in variants]
        code = (observed.astype(np.int64) << np.arange(observed.shape[1])).sum(1)
        anchor_c, anchor_o = self.anchors
        # the distances the variants use (one per box weight, 0 when no box is given) and, per
        # distance, the donor sets: all (mirrored ones included) or the first n_plain;
        # (box weight, mirrored) -> (the set's end, its variants, the most neighbours any takes)
        weight_of = [v[3] if use_box else 0.0 for v in variants]
        pools = {}
        for bw, m in sorted({(weight_of[i], bool(v[2])) for i, v in enumerate(variants)}):
            mine = [i for i, v in enumerate(variants) if weight_of[i] == bw and bool(v[2]) == m]
            pools[bw, m] = (len(self.labelled) if m else self.n_plain, mine, max(variants[i][0] for i in mine))
        for c in np.unique(code[ok]):
            qi = np.flatnonzero((code == c) & ok)
            seen = observed[qi[0]]
            cols = np.flatnonzero(seen)
            rotated = seen[anchor_c] and seen[anchor_o]
            base = self.rotated if rotated else self.plain  # [18, 2, donors]
            donors = np.flatnonzero(self.labelled_t[cols].all(axis=0))
            # the donors' observed columns, [c, 2, donors]; taken block by block (several times
            # faster than a fancy index over the whole [donors, 18, 2] array)
            sub = np.empty((len(cols), 2, len(donors)))
            for i, col in enumerate(cols):
                np.take(base[col], donors, axis=1, out=sub[i])
            lo, hi = sub.min(axis=0), sub.max(axis=0)
            extent = (hi - lo).max(axis=0)
            good = extent >= part.min_extent_px
            if not good.all():
                donors, sub, lo, hi, extent = donors[good], sub[:, :, good], lo[:, good], hi[:, good], extent[good]
            if len(donors) == 0:
                continue
            scale = part.span * extent
            origin = 0.5 * (lo + hi) - 0.5 * scale
            sub -= origin
            sub /= scale
            b = sub.reshape(2 * len(cols), -1)  # rows in the query's order: (keypoint, axis)
            a = query[qi][:, cols].reshape(len(qi), -1)
            d2 = (a ** 2).sum(1)[:, None] + np.einsum("ij,ij->j", b, b)[None] - 2 * a @ b
            dists = {bw: d2 for bw, _ in pools if bw == 0}
            if use_box:  # the donors' corners in the query's frame, [4, donors] as x0, y0, x1, y1
                bb = ((self.box_rotated if rotated else self.box_plain)[:, :, donors] - origin) / scale
                bb = bb.reshape(4, -1)
                qa, qhas = qbox[qi, :4], qbox[qi, 4:5]
                box_d2 = (qa ** 2).sum(1)[:, None] + (bb ** 2).sum(0)[None] - 2 * qa @ bb
                dists.update({bw: d2 + bw * qhas * box_d2 for bw, _ in pools if bw > 0})
            dists = {bw: np.sqrt(np.maximum(d, 0.0)) for bw, d in dists.items()}
            outs = [np.full((len(qi), xy.shape[1], 2), np.nan) for _ in variants]
            hidden = np.flatnonzero(~seen)
            labs = self.labelled_t[hidden][:, donors]  # [hidden keypoints, donors]
            for (bw, _), (end, mine, k_most) in pools.items():
                nend = int(np.searchsorted(donors, end))
                if nend == 0:
                    continue
                near = _Nearest(dists[bw][:, :nend], NEAR_FACTOR * k_most)
                for j, lab_j in zip(hidden, labs[:, :nend]):
                    n_has = int(np.count_nonzero(lab_j))
                    if n_has == 0:
                        continue
                    # nearest first, with the ties of the k_most-th: those of any smaller k too
                    for rows, nb, dnb, valid in near.labelled(lab_j, min(k_most, n_has)):
                        ws = [tie_weights(dnb, valid, min(variants[i][0], n_has), variants[i][1]) for i in mine]
                        # the neighbours' keypoint j in the query's frame, as the distance's
                        # columns, one axis at a time ([rows, m]: a tie can list most donors)
                        at, sc = donors[nb], scale[nb]
                        for ax in range(2):
                            v = (base[j][ax][at] - origin[ax][nb]) / sc
                            v[~valid] = 0.0
                            for i, w in zip(mine, ws):
                                outs[i][rows, j, ax] = (w * v).sum(axis=1)
            # back to pixels with the query's frame (the same inverse the pipeline uses)
            sub_frame = T.Frame(frame.theta[qi], frame.centre[qi], frame.origin[qi], frame.scale[qi], frame.status[qi])
            for pred, out in zip(preds, outs):
                back = T.inverse(T.reduce(np.nan_to_num(out)), sub_frame)
                pred[qi] = np.where(np.isnan(out), np.nan, back)
        result = []
        for pred in preds:
            done = ~observed & np.isfinite(pred[..., 0])
            result.append((np.where(observed[..., None], xy, pred), done))
        return result
