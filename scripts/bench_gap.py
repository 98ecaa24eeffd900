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
    body = {"layout": case["layout"], "min_confidence": case["min_confidence"],
            "poses": [{"keypoints": case["keypoints"]}]}
    (out / "body-200.json").write_text(json.dumps(body))
    (out / "body-422.json").write_text(json.dumps({**body, "layout": REFUSED_LAYOUT}))


def oha(report: dict) -> dict:
    """p50/p99 (µs), answers per second and statuses of an oha JSON report."""
    pct = report["latencyPercentiles"]
    return {"p50_us": pct["p50"] * 1e6, "p99_us": pct["p99"] * 1e6,
            "per_s": report["summary"]["requestsPerSec"],
            "statuses": report.get("statusCodeDistribution", {}),
            "errors": sum(report.get("errorDistribution", {}).values())}


def load(report: dict) -> dict:
    """The same from a sdr-gain-load report."""
    return {"p50_us": report["latency_us"]["p50"], "p99_us": report["latency_us"]["p99"],
            "per_s": report["achieved"]["ok_per_s"], "statuses": {},
            "errors": report["requests"]["errors"]}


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


def spread(values: list[float]) -> str:
    """median [min–max] over the repeats."""
    if not values:
        return "?"
    med = statistics.median(values)
    return f"{med:.0f}" if len(values) == 1 else f"{med:.0f} [{min(values):.0f}–{max(values):.0f}]"


def table(out: Path, repeat: int, rates: list[str], connections: str) -> None:
    rows, record = [], []
    for tool in ("load", "oha"):
        name = {"load": "sdr-gain-load", "oha": "oha"}[tool]
        for rate in rates:
            gaps50, gaps99, base50, base99, done50, done99, bad = [], [], [], [], [], [], 0
            for rep in range(1, repeat + 1):
                r422 = read(out, f"gap-{rep}-{tool}-open{rate}-422")
                r200 = read(out, f"gap-{rep}-{tool}-open{rate}-200")
                if not r422 or not r200:
                    continue
                bad += r422["errors"] + r200["errors"]
                base50.append(r422["p50_us"]); base99.append(r422["p99_us"])
                done50.append(r200["p50_us"]); done99.append(r200["p99_us"])
                gaps50.append(r200["p50_us"] - r422["p50_us"])
                gaps99.append(r200["p99_us"] - r422["p99_us"])
            g50 = statistics.median(gaps50) if gaps50 else None
            g99 = statistics.median(gaps99) if gaps99 else None
            rows.append((f"{name}, open {rate}/s, p50 (µs)", spread(base50), spread(done50),
                         spread(gaps50), f"<= {TARGET_P50_US:.0f}",
                         "?" if g50 is None else ("yes" if g50 <= TARGET_P50_US else "no"), bad))
            rows.append((f"{name}, open {rate}/s, p99 (µs)", spread(base99), spread(done99),
                         spread(gaps99), f"<= {TARGET_P99_US:.0f}",
                         "?" if g99 is None else ("yes" if g99 <= TARGET_P99_US else "no"), bad))
            record.append({"tool": name, "rate": float(rate), "p50_422_us": base50,
                           "p50_200_us": done50, "p99_422_us": base99, "p99_200_us": done99,
                           "gap_p50_us": gaps50, "gap_p99_us": gaps99, "errors": bad})
        ratios, base, done, bad = [], [], [], 0
        for rep in range(1, repeat + 1):
            r422 = read(out, f"gap-{rep}-{tool}-closed-422")
            r200 = read(out, f"gap-{rep}-{tool}-closed-200")
            if not r422 or not r200:
                continue
            bad += r422["errors"] + r200["errors"]
            base.append(r422["per_s"]); done.append(r200["per_s"])
            ratios.append(r200["per_s"] / r422["per_s"])
        ratio = statistics.median(ratios) if ratios else None
        rows.append((f"{name}, closed {connections} conn. (req/s)", spread(base), spread(done),
                     "?" if ratio is None else f"{ratio:.2f} × [{min(ratios):.2f}–{max(ratios):.2f}]",
                     f">= {TARGET_CLOSED} ×",
                     "?" if ratio is None else ("yes" if ratio >= TARGET_CLOSED else "no"), bad))
        record.append({"tool": name, "closed_connections": int(connections), "per_s_422": base,
                       "per_s_200": done, "ratio": ratios, "errors": bad})
    head = ("what", "422 path", "completion", "gap", "target", "met?", "errors")
    widths = [max(len(str(r[i])) for r in rows + [head]) for i in range(len(head))]
    print(f"wire gap: 1 pose per request, HTTP, median [min–max] over {repeat} run(s); "
          "open loop 64 connections (oha: --latency-correction)")
    for r in [head, tuple("-" * w for w in widths)] + rows:
        print("  ".join(str(v).ljust(w) for v, w in zip(r, widths)))
    (out / "gap.json").write_text(json.dumps({"repeat": repeat, "rows": record}, indent=2) + "\n")


def main(argv: list[str]) -> None:
    cmd = argv[1] if len(argv) > 1 else ""
    if cmd == "bodies":
        bodies(Path(argv[2]), Path(argv[3]))
    elif cmd == "oha-line":
        r = oha(json.loads(Path(argv[2]).read_text()))
        print(f"p50 {r['p50_us']:.0f} us  p99 {r['p99_us']:.0f} us  {r['per_s']:.0f} req/s  "
              f"statuses {r['statuses']}  errors {r['errors']}")
    elif cmd == "table":
        table(Path(argv[2]), int(argv[3]), argv[4].split(), argv[5])
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main(sys.argv)
