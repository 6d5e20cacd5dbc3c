"""Benchmarks (``ofa bench WHAT``): measured side by side in one run, printed with ratios."""

from __future__ import annotations

import json
import sys


def run_bench(what: str, args) -> int:
    if what == "bus":
        from ofa.bench.bus import bench_bus

        result = bench_bus(repeats=args.repeats)
    else:
        print(f"unknown benchmark {what!r}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(result["report"])
    return 0
