"""Exploration for issue 12, not part of the trainer: which split-conformal calibration keeps
the 90 % radius within 88-92 % in every cell (benchmark kind x part), not only per kind?

The shipped radii are b x c_j: b the network's scale, c_j one factor per keypoint, fitted on the
validation persons' completions of every benchmark kind pooled. The test split's body under
real COCO patterns came out at 87.7 %. Each scheme below is scored out of sample: the validation
persons' images are split in two halves; factors are fitted on one half and the coverage is
read on the other, both ways round. The schemes:

- `per-keypoint`: the shipped one, a factor per keypoint;
- `hidden-count`: a factor per keypoint and per bucket of how many keypoints the pose misses
  (Mondrian conformal; the server knows that count, unlike the benchmark's kind);
- `kinds-equal`: a factor per keypoint, every kind weighted alike (the real occlusions, with
  four times the rows of the others, no longer decide alone).

    cd trainer && ../.venv/bin/python experiments/calibration.py [--model DIR]

Ten seconds on one core. The test split is not read.

Result (2026-12-18, sdr-gain-coco 2.2.0; 48,344 scored validation keypoints; 90 % coverage in %,
each cell read on the half its factors were not fitted on):

| scheme | occluded | box given | keypoint | legs | arm | real | outside 88-92 |
|---|---|---|---|---|---|---|---|
| per-keypoint | 90.1 / 90.0 | 89.0 / 90.0 | 92.7 / 91.3 | 90.2 | 90.7 | 88.6 / 89.0 | 1 |
| hidden-count | 90.9 / 90.0 | 89.4 / 89.9 | 92.5 / 90.5 | 90.6 | 89.8 | 89.0 / 88.6 | 1 |
| kinds-equal | 90.1 / 89.9 | 88.7 / 89.8 | 92.1 / 90.9 | 90.2 | 90.6 | 88.5 / 88.8 | 1 |

(head / body where both are scored; the shipped scheme is per-keypoint; the hidden-count edges
2, 4, 7.) No scheme is better: each leaves one cell just outside (the head under random keypoints,
92.1-92.7 %), and the body under real patterns, 87.7 % on the test split, is 88.6-89.0 % here
under every scheme: the test split's cell sits ~1.3 points below what validation predicts (a
few thousand keypoints of ~1,650 persons; the spread of one such cell), not a bias a
finer calibration removes. The shipped calibration stays.

Rerun 2026-12-24 on sdr-gain-coco 2.4.0 (the same 48,344 keypoints; 90 % level; head / body):

| scheme | occluded | box given | keypoint | legs | arm | real | outside 88-92 |
|---|---|---|---|---|---|---|---|
| per-keypoint | 89.0 / 89.8 | 87.9 / 90.1 | 92.1 / 91.2 | 89.9 | 90.4 | 90.3 / 88.6 | 2 |
| hidden-count | 89.6 / 89.8 | 88.7 / 90.2 | 92.3 / 90.9 | 90.1 | 89.9 | 90.3 / 88.6 | 1 |
| kinds-equal | 88.9 / 89.7 | 87.6 / 89.9 | 91.5 / 91.0 | 89.7 | 90.4 | 89.5 / 88.5 | 1 |

The same picture: every scheme leaves cells at the edges, and the body under real patterns
(87.4 % on the test split, 95 % interval [86.0, 88.7]) is 88.5-88.6 % under all three.
"""

import json
import sys

import _common  # puts the trainer on the path: first
import numpy as np

from sdrgain import benchmarks as BM
from sdrgain import cli
from sdrgain import evaluate as EV

EDGES = (2, 4, 7)  # hidden-count buckets: 1-2, 3-4, 5-7, 8+


def bucket(hidden: np.ndarray) -> np.ndarray:
    return np.searchsorted(np.asarray(EDGES), hidden, side="left")


def quantile(r: np.ndarray, q: float, w: np.ndarray | None = None) -> float:
    """The conformal ceil((n + 1) q)-th smallest (weighted: the weighted quantile)."""
    if w is None:
        return float(np.quantile(r, min(1.0, q * (len(r) + 1) / len(r))))
    o = np.argsort(r)
    cw = np.cumsum(w[o]) / w.sum()
    return float(r[o][min(len(r) - 1, np.searchsorted(cw, q))])


def fit(scheme: str, ratio, kp, hb, kind, levels):
    """Factors: {(level, keypoint, bucket or None): factor}."""
    out = {}
    w = None
    if scheme == "kinds-equal":
        counts = {k: np.sum(kind == k) for k in np.unique(kind)}
        w = np.array([1.0 / counts[k] for k in kind])
    for li, q in enumerate(levels):
        pooled = quantile(ratio, q, w)
        for j in range(18):
            s = kp == j
            base = quantile(ratio[s], q, None if w is None else w[s]) if s.sum() >= 50 else pooled
            out[li, j, None] = base
            if scheme == "hidden-count":
                for b in range(len(EDGES) + 1):
                    sb = s & (hb == b)
                    out[li, j, b] = quantile(ratio[sb], q) if sb.sum() >= 50 else base
    return out


def apply(f, scheme, li, kp, hb):
    if scheme == "hidden-count":
        return np.array([f[li, j, b] for j, b in zip(kp, hb, strict=True)])
    return np.array([f[li, j, None] for j in kp])


def main() -> int:
    args = _common.parse(__doc__)
    _, _, _, _, val = cli.fit_split(args)
    benches = BM.build(val, seed=args.val_seed + 1, repeat=2, box=True)  # as `train` calibrates
    method = EV.model_method("model", args.model)
    manifest = json.loads((args.model / "manifest.json").read_text())
    factors = np.asarray(manifest["parts"][0]["calibration"]["factors"])  # [levels, 18]
    levels = manifest["parts"][0]["calibration"]["levels"]
    rows = {k: [] for k in ("err", "b", "kp", "hidden", "kind", "group")}
    for kind, b in benches.items():
        xy, done, radius = method.complete(b.xy, b.observed, b.box)  # b.box None: no box
        sel = b.scored & done
        e = BM.errors(xy, b) * b.diag[:, None]
        r, c = np.nonzero(sel)
        rows["err"].append(e[r, c])
        rows["b"].append(radius[r, c, 0] / factors[0, c])
        rows["kp"].append(c)
        rows["hidden"].append((~b.observed).sum(1)[r])
        rows["kind"].append(np.full(len(r), kind))
        rows["group"].append(b.group[r])
    R = {k: np.concatenate(v) for k, v in rows.items()}
    ratio = R["err"] / np.maximum(R["b"], 1e-12)
    hb = bucket(R["hidden"])
    part = np.where(np.isin(R["kp"], BM.HEAD_KEYPOINTS), "head", "body")
    rng = np.random.default_rng(0)
    groups = np.unique(R["group"])
    half = np.isin(R["group"], rng.choice(groups, len(groups) // 2, replace=False))
    print(f"{len(ratio)} scored keypoints; rows per hidden-count bucket "
          f"{np.bincount(hb).tolist()} (edges {EDGES})")
    cells = [(k, p) for k in benches for p in ("head", "body") if np.any((R["kind"] == k) & (part == p))]
    print("| scheme | level | " + " | ".join(f"{k} {p}" for k, p in cells) + " | cells outside |")
    print("|---" * (len(cells) + 3) + "|")
    for scheme in ("per-keypoint", "hidden-count", "kinds-equal"):
        for li, q in enumerate(levels):
            inside = np.zeros(len(ratio), dtype=bool)
            for fit_on in (half, ~half):
                f = fit(scheme, ratio[fit_on], R["kp"][fit_on], hb[fit_on], R["kind"][fit_on], levels)
                test = ~fit_on
                inside[test] = ratio[test] <= apply(f, scheme, li, R["kp"][test], hb[test])
            cov = [inside[(R["kind"] == k) & (part == p)].mean() for k, p in cells]
            lo, hi = (0.88, 0.92) if q == 0.9 else (0.45, 0.55)
            bad = sum(not lo <= c <= hi for c in cov)
            print(f"| {scheme} | {q:g} | " + " | ".join(f"{100 * c:.1f}" for c in cov) + f" | {bad} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
