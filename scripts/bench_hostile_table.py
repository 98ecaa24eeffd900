"""The table over the runs of scripts/bench-hostile: per hostile case, the attempts and how
many got the documented answer (summed over the runs), the well-behaved p50 (median of the
runs, µs) and p99 (median [min, max] of the runs, ms) per protocol, failed well-behaved
requests, in how many runs both p99s were within the target, and the most CPU time the
hypervisor stole during one run of the case.

    python3 scripts/bench_hostile_table.py OUT CASE...   # OUT/run-1/, OUT/run-2/, ...

Only the standard library: it runs after the measurements.
"""

import json
import statistics
import sys
from pathlib import Path

TARGET_P99_MS = 2.0


def spread(values: list[float]) -> str:
    return f"{statistics.median(values):.2f} [{min(values):.2f}\N{EN DASH}{max(values):.2f}]"


def row(runs: list[Path], case: str) -> str:
    protos = ("http", "grpc")
    p50 = {proto: [] for proto in protos}
    p99 = {proto: [] for proto in protos}
    errors = met = attempts = documented = 0
    steal = []
    for run in runs:
        within = True
        for proto in protos:
            report = json.loads((run / f"{case}-{proto}.json").read_text())
            p50[proto].append(report["latency_us"]["p50"])
            p99[proto].append(report["latency_us"]["p99"] / 1000)
            errors += report["requests"]["errors"]
            within &= p99[proto][-1] <= TARGET_P99_MS
        met += within
        steal.append(int((run / f"{case}-steal.txt").read_text()) / 1000)
        hostile = run / f"{case}-hostile.json"
        if hostile.exists():
            h = json.loads(hostile.read_text())
            attempts += h["attempts"]
            documented += h["attempts"] - sum(h["unexpected"].values())
    tally = f"{attempts:,} / {documented:,}" if case != "none" else "—"
    return (
        f"| {case} | {tally} | {statistics.median(p50['http']):.0f} | {spread(p99['http'])} | "
        f"{statistics.median(p50['grpc']):.0f} | {spread(p99['grpc'])} | {errors} | {met} of {len(runs)} | "
        f"{max(steal):.2f} |"
    )


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        sys.exit(__doc__)
    out, cases = Path(argv[0]), argv[1:]
    runs = sorted(out.glob("run-*"), key=lambda p: int(p.name.split("-")[1]))
    if not runs:
        sys.exit(f"{out}: no run-N folders")
    print(
        "| hostile case | attempts / answered as documented | HTTP p50 µs | HTTP p99 ms | gRPC p50 µs | "
        f"gRPC p99 ms | well-behaved errors | p99 ≤ {TARGET_P99_MS:g} ms | steal s (most in a run) |"
    )
    print("|---|---|---:|---|---:|---|---|---|---|")
    for case in cases:
        print(row(runs, case))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
