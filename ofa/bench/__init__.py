"""Benchmarks (``ofa bench WHAT``): measured side by side in one run, printed with ratios."""

from __future__ import annotations

import json
import sys


def run_bench(what: str, args) -> int:
    if what == "bus":
        from ofa.bench.bus import bench_bus

        result = bench_bus(repeats=args.repeats)
    elif what == "perception":
        from ofa.bench.perception import bench_perception

        result = bench_perception(scenes=args.scenes, seed=args.seed)
    elif what == "planner":
        from ofa.bench.planner import bench_planner

        result = bench_planner(problems=args.problems, seed=args.seed)
    elif what == "sim":
        from ofa.bench.sim import bench_sim

        result = bench_sim(seconds=args.seconds)
    elif what == "pipeline":
        from ofa.bench.pipeline import bench_pipeline

        result = bench_pipeline(tasks=args.tasks_count, task=args.task, seed=args.seed, progress=not args.json)
    else:
        print(f"unknown benchmark {what!r}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "report"}, indent=2, default=str))
    else:
        print(result["report"])
    return 0
