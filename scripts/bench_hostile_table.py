"""The tables of scripts/bench-hostile, from the reports its runs leave (per case:
CASE-http.json and CASE-grpc.json from sdr-gain-load, CASE-hostile.json from
bench_hostile.py, CASE-server-cpu.txt and CASE-steal.txt in ms).

    python3 scripts/bench_hostile_table.py run RUN CASE...    # one run's table (RUN/)
    python3 scripts/bench_hostile_table.py over OUT CASE...   # over OUT/run-1/, OUT/run-2/, ...

One run: per case the attempts and how many got the documented answer, the well-behaved
p50 / p99 / max (µs) per protocol, failed well-behaved requests, whether both p99s are within
the target, the CPU seconds of the server and of the hostile client, and the seconds the
hypervisor stole. Over the runs: the attempts summed, the p50 (median of the runs, µs) and p99
(median [min, max] of the runs, ms), in how many runs the target held, and the most stolen in
one run.

Only the standard library: it runs after the measurements.
"""

import json
import statistics
import sys
from pathlib import Path

TARGET_P99_US = 2000.0
PROTOS = ("http", "grpc")


def read(run: Path, case: str) -> dict:
    """One case of one run: the load reports per protocol, the hostile tally (None for the
    baseline), the server's CPU and the stolen time in seconds."""
    hostile = run / f"{case}-hostile.json"
    return {
        "load": {p: json.loads((run / f"{case}-{p}.json").read_text()) for p in PROTOS},
        "hostile": json.loads(hostile.read_text()) if hostile.exists() else None,
        "server_cpu": int((run / f"{case}-server-cpu.txt").read_text()) / 1000,
        "steal": int((run / f"{case}-steal.txt").read_text()) / 1000,
    }


def documented(hostile: dict) -> int:
    return hostile["attempts"] - sum(hostile["unexpected"].values())


def within(r: dict) -> bool:
    return all(r["load"][p]["latency_us"]["p99"] <= TARGET_P99_US for p in PROTOS)


def errors(r: dict) -> int:
    return sum(r["load"][p]["requests"]["errors"] for p in PROTOS)


def run_table(run: Path, cases: list[str]) -> None:
    print(
        "| hostile case | attempts | answered as documented | HTTP p50 / p99 / max µs | gRPC p50 / p99 / max µs "
        f"| well-behaved errors | p99 ≤ {TARGET_P99_US / 1000:g} ms | CPU s: server / hostile client | steal s |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for case in cases:
        r = read(run, case)
        h = r["hostile"]
        lat = [r["load"][p]["latency_us"] for p in PROTOS]
        cells = [f"{x['p50']} / {x['p99']} / {x['max']}" for x in lat]
        tally = (str(h["attempts"]), str(documented(h))) if h else ("—", "—")
        client = f"{h['cpu_s']}" if h else "—"
        print(
            f"| {case} | {tally[0]} | {tally[1]} | {cells[0]} | {cells[1]} | {errors(r)} | "
            f"{'yes' if within(r) else 'no'} | {r['server_cpu']:.2f} / {client} | {r['steal']:.2f} |"
        )


def spread(values: list[float]) -> str:
    return f"{statistics.median(values):.2f} [{min(values):.2f}\N{EN DASH}{max(values):.2f}]"


def over_table(out: Path, cases: list[str]) -> None:
    runs = sorted(out.glob("run-*"), key=lambda p: int(p.name.split("-")[1]))
    if not runs:
        sys.exit(f"{out}: no run-N folders")
    print(
        "| hostile case | attempts / answered as documented | HTTP p50 µs | HTTP p99 ms | gRPC p50 µs | "
        f"gRPC p99 ms | well-behaved errors | p99 ≤ {TARGET_P99_US / 1000:g} ms | steal s (most in a run) |"
    )
    print("|---|---|---:|---|---:|---|---|---|---|")
    for case in cases:
        rs = [read(run, case) for run in runs]
        lat = {p: [r["load"][p]["latency_us"] for r in rs] for p in PROTOS}
        hostile = [r["hostile"] for r in rs if r["hostile"]]
        tally = f"{sum(h['attempts'] for h in hostile):,} / {sum(documented(h) for h in hostile):,}" if hostile else "—"
        cells = [
            f"{statistics.median(x['p50'] for x in lat[p]):.0f} | {spread([x['p99'] / 1000 for x in lat[p]])}"
            for p in PROTOS
        ]
        print(
            f"| {case} | {tally} | {cells[0]} | {cells[1]} | {sum(errors(r) for r in rs)} | "
            f"{sum(within(r) for r in rs)} of {len(rs)} | {max(r['steal'] for r in rs):.2f} |"
        )


def main(argv: list[str]) -> int:
    if len(argv) < 3 or argv[0] not in ("run", "over"):
        sys.exit(__doc__)
    {"run": run_table, "over": over_table}[argv[0]](Path(argv[1]), argv[2:])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
