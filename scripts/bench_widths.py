"""What the default model's width costs at serving time: the network of the shipped recipe
(4 residual layers, the box input, the radius head) at several widths, each timed by the
server's own in-process benchmark (`cargo bench --bench pipeline -- --model DIR`, about 50 s a
width and round; `--quick` passes it on: 20 s, but too short to tell neighbouring widths apart
on a shared VM).

    .venv/bin/python scripts/bench_widths.py [--widths 96,128,...] [--rounds 3] [--quick]

Timing depends on the graph's shape, not on its weights, so every width but the shipped ones
is a shape-only model: `python -m sdrgain train --hidden W` for a few hundred steps (seconds),
written to target/bench/widths/wW/ and never shipped. A shipped model's width reads that model
(models/sdr-gain-coco, 160; its `wide` profile models/sdr-gain-coco-wide, 256). Rounds
interleave the widths so that the machine's drift falls on all of them alike. Prints, per
width: the parameters (about one multiply-add each per pose), the 1-pose completion's median
and one inference thread's poses/s at 512 (each the median [min, max] over the rounds),
against the issue-12 budget (≤ 20 µs, ≥ 250 k poses/s). What a width costs in accuracy is a
training question: `scripts/ablations narrow-96 narrow-128 narrow-192` (validation persons;
the ablations' short recipe), or `python -m sdrgain compare --on validation` between two
models trained with the whole recipe.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = [ROOT / "models" / "sdr-gain-coco", ROOT / "models" / "sdr-gain-coco-wide"]
OUT = ROOT / "target" / "bench" / "widths"
BUDGET_US, BUDGET_POSES_S = 20.0, 250_000.0


def shipped_widths() -> dict[int, Path]:
    """The width of each shipped whole-pose model, with its directory."""
    return {
        json.loads((d / "train-whole.json").read_text())["student"]["config"]["hidden"]: d
        for d in SHIPPED
        if (d / "train-whole.json").exists()
    }


def shape_only_model(width: int) -> Path:
    """A model directory with the shipped recipe's graph at this width (a few hundred steps)."""
    out = OUT / f"w{width}"
    if not (out / "manifest.json").exists():
        cmd = [sys.executable, "-m", "sdrgain", "train", "--hidden", str(width), "--steps", "300"]
        cmd += ["--box-steps", "100", "--out", str(out), "--fixtures", str(out / "golden.json"), "--quiet"]
        subprocess.run(cmd, cwd=ROOT / "trainer", check=True, stdout=subprocess.DEVNULL)
    return out


def bench(model: Path, into: Path, quick: bool) -> dict:
    """One pass of the pipeline benchmark: the 1-pose completion median and the 512-pose
    inference throughput."""
    cmd = ["cargo", "bench", "--locked", "--bench", "pipeline", "--", "--model", str(model), "--json", str(into)]
    cmd += ["--quick"] if quick else []
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    cells = json.loads(into.read_text())["cells"]

    def cell(stage: str, batch: int) -> dict:
        return next(c for c in cells if c["stage"].startswith(stage) and c["batch"] == batch and c["gap"] == "none")

    return {
        "one_pose_us": cell("complete (server default)", 1)["call_p50_us"],
        "poses_per_s_512": cell("inference", 512)["poses_per_s_p50"],
    }


def parameters(width: int) -> int:
    """Weights and biases of the shipped recipe's network at this width (trainer/sdrgain/
    wholepose.py, PoseNet): the input layer (36 values, 36 mask, 5 box), three hidden layers,
    one output layer (36 coordinates, 18 log-scales). About one multiply-add each per pose."""
    inputs, outputs = 36 + 36 + 5, 36 + 18
    return (inputs + 1) * width + 3 * (width + 1) * width + (width + 1) * outputs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--widths", default="96,128,160,192,224,256")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="the pipeline benchmark's short pass")
    a = p.parse_args()
    widths = [int(w) for w in a.widths.split(",")]
    OUT.mkdir(parents=True, exist_ok=True)
    own = shipped_widths()
    models = {w: own.get(w) or shape_only_model(w) for w in widths}
    runs: dict[int, list[dict]] = {w: [] for w in widths}
    for r in range(a.rounds):
        for w in widths:
            runs[w].append(bench(models[w], OUT / f"w{w}-round{r + 1}.json", a.quick))
            print(f"round {r + 1} width {w}: {runs[w][-1]}", file=sys.stderr)
    print(f"machine: {os.uname().machine}, {os.cpu_count()} CPUs; one intra-op thread, one inference thread,")
    kind = " -- --quick" if a.quick else ""
    print(f"max batch 512; {a.rounds} rounds of `cargo bench --bench pipeline{kind}`, median [min, max]\n")
    print("| width | parameters (float32) | 1 pose, completion p50 µs | ≤ 20 µs | 512 a batch, poses/s | ≥ 250 k |")
    print("|---:|---:|---:|---|---:|---|")
    for w in widths:
        us = [x["one_pose_us"] for x in runs[w]]
        ps = [x["poses_per_s_512"] for x in runs[w]]
        n = parameters(w)
        mu, mp = statistics.median(us), statistics.median(ps)
        name = f"{w} ({own[w].name})" if w in own else str(w)
        print(
            f"| {name} | {n / 1e3:.0f} k ({4 * n / 1024:.0f} KiB) | {mu:.1f} [{min(us):.1f}, {max(us):.1f}] "
            f"| {'yes' if mu <= BUDGET_US else 'no'} | {mp / 1e3:.0f} k [{min(ps) / 1e3:.0f}, {max(ps) / 1e3:.0f}] "
            f"| {'yes' if mp >= BUDGET_POSES_S else 'no'} |"
        )


if __name__ == "__main__":
    main()
