"""The wire-gap part of scripts/bench-load: oha's request bodies, a one-line summary of an oha
report, and the table that sets each completion against the same server's 422 path.

    python3 scripts/bench_gap.py bodies GOLDEN OUT          # OUT/body-200.json, body-422.json
    python3 scripts/bench_gap.py oha-line REPORT            # p50 / p99 / req/s / statuses
    python3 scripts/bench_gap.py table OUT REPEAT "RATES" CONNECTIONS   # gap.txt, gap.json

Only the standard library: it runs outside the measured path, after or between the runs.
"""

import json
import statistics
import sys
from pathlib import Path

# the layout sdr-gain-load's --refused sends (loadgen/src/encode.rs REFUSED_LAYOUT)
REFUSED_LAYOUT = "refused-by-validation"
TARGET_P50_US, TARGET_P99_US, TARGET_CLOSED = 30.0, 100.0, 0.8


def bodies(golden: Path, out: Path) -> None:
    case = json.loads(golden.read_text())["cases"][0]
    body = {
        "layout": case["layout"],
        "min_confidence": case["min_confidence"],
        "poses": [{"keypoints": case["keypoints"]}],
    }
    (out / "body-200.json").write_text(json.dumps(body))
    (out / "body-422.json").write_text(json.dumps({**body, "layout": REFUSED_LAYOUT}))


def oha(report: dict) -> dict:
    """p50/p99 (µs), answers per second and statuses of an oha JSON report."""
    pct = report["latencyPercentiles"]
    return {
        "p50_us": pct["p50"] * 1e6,
        "p99_us": pct["p99"] * 1e6,
        "per_s": report["summary"]["requestsPerSec"],
        "statuses": report.get("statusCodeDistribution", {}),
        # the requests in flight when -z ends are cut off by oha itself, not failed
        "errors": sum(n for e, n in report.get("errorDistribution", {}).items() if e != "aborted due to deadline"),
    }


def load(report: dict) -> dict:
    """The same from a sdr-gain-load report."""
    return {
        "p50_us": report["latency_us"]["p50"],
        "p99_us": report["latency_us"]["p99"],
        "per_s": report["achieved"]["ok_per_s"],
        "statuses": {},
        "errors": report["requests"]["errors"],
    }


def read(out: Path, name: str) -> dict | None:
    path = out / f"{name}.json"
    if not path.exists():
        return None
    report = json.loads(path.read_text())
    if "latencyPercentiles" not in report:
        return load(report)
    r = oha(report)
    # oha counts any status as an answer: the wrong one is an error here
    expected = name.rsplit("-", 1)[1]
    r["errors"] += sum(n for code, n in r["statuses"].items() if code != expected)
    return r


def spread(values: list[float], unit: str = "") -> str:
    """median [min-max] over the repeats."""
    if not values:
        return "?"
    med = statistics.median(values)
    if len(values) == 1:
        return f"{med:.0f}{unit}"
    return f"{med:.0f}{unit} [{min(values):.0f}-{max(values):.0f}]"


def pairs(out: Path, repeat: int, stem: str) -> tuple[list[tuple[dict, dict]], int]:
    """(422 run, completion run) of every repeat that has both, and their errors."""
    found, errors = [], 0
    for rep in range(1, repeat + 1):
        r422, r200 = read(out, f"gap-{rep}-{stem}-422"), read(out, f"gap-{rep}-{stem}-200")
        if r422 and r200:
            found.append((r422, r200))
            errors += r422["errors"] + r200["errors"]
    return found, errors


def verdict(value: float | None, ok: bool) -> str:
    return "?" if value is None else ("yes" if ok else "no")


def table(out: Path, repeat: int, rates: list[str], connections: str) -> None:
    rows, record = [], []
    for tool, name in (("load", "sdr-gain-load"), ("oha", "oha")):
        for rate in rates:
            found, bad = pairs(out, repeat, f"{tool}-open{rate}")
            entry = {"tool": name, "rate": float(rate), "errors": bad}
            for q, target in (("p50", TARGET_P50_US), ("p99", TARGET_P99_US)):
                base = [a[f"{q}_us"] for a, _ in found]
                done = [b[f"{q}_us"] for _, b in found]
                gaps = [d - b for b, d in zip(base, done, strict=True)]
                gap = statistics.median(gaps) if gaps else None
                ok = gap is not None and gap <= target
                what = f"{name}, open {rate}/s, {q} (us)"
                rows.append((what, spread(base), spread(done), spread(gaps), f"<= {target:.0f}", verdict(gap, ok), bad))
                entry |= {f"{q}_422_us": base, f"{q}_200_us": done, f"gap_{q}_us": gaps}
            record.append(entry)
        found, bad = pairs(out, repeat, f"{tool}-closed")
        base = [a["per_s"] for a, _ in found]
        done = [b["per_s"] for _, b in found]
        ratios = [d / b for b, d in zip(base, done, strict=True) if b > 0]
        ratio = statistics.median(ratios) if ratios else None
        shown = "?" if ratio is None else f"{ratio:.2f} x [{min(ratios):.2f}-{max(ratios):.2f}]"
        ok = ratio is not None and ratio >= TARGET_CLOSED
        what = f"{name}, closed {connections} conn. (req/s)"
        rows.append((what, spread(base), spread(done), shown, f">= {TARGET_CLOSED} x", verdict(ratio, ok), bad))
        record.append(
            {
                "tool": name,
                "closed_connections": int(connections),
                "per_s_422": base,
                "per_s_200": done,
                "ratio": ratios,
                "errors": bad,
            }
        )
    head = ("what", "422 path", "completion", "gap", "target", "met?", "errors")
    lines = [head, *rows]
    widths = [max(len(str(r[i])) for r in lines) for i in range(len(head))]
    print(
        f"wire gap: 1 pose per request, HTTP, median [min-max] over {repeat} run(s); "
        "open loop 64 connections (oha: --latency-correction)"
    )
    for r in [head, tuple("-" * w for w in widths), *rows]:
        print("  ".join(str(v).ljust(w) for v, w in zip(r, widths, strict=True)))
    (out / "gap.json").write_text(json.dumps({"repeat": repeat, "rows": record}, indent=2) + "\n")


def main(argv: list[str]) -> None:
    cmd = argv[1] if len(argv) > 1 else ""
    if cmd == "bodies":
        bodies(Path(argv[2]), Path(argv[3]))
    elif cmd == "oha-line":
        r = oha(json.loads(Path(argv[2]).read_text()))
        print(
            f"p50 {r['p50_us']:.0f} us  p99 {r['p99_us']:.0f} us  {r['per_s']:.0f} req/s  "
            f"statuses {r['statuses']}  errors {r['errors']}"
        )
    elif cmd == "table":
        table(Path(argv[2]), int(argv[3]), argv[4].split(), argv[5])
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main(sys.argv)
