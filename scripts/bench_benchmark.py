"""Time the synthetic benchmark with the reference trackers (oracle, trivial) and print their tables.

    python scripts/bench_benchmark.py [--quick] [--seconds S] [--actors M1,F1] [--threads N]
                                      [--cache DIR] [--out DIR] [--json PATH]

Runs :func:`torchtrack.evaluate.benchmark.run_benchmark` (default: the full benchmark,
5 actors x D1-D4, 20 s clips, 640x480), prints the run time split (rendering, cache
loading, evaluation) and per-tracker means, and writes bench/benchmark.json (or
bench/benchmark_quick.json with --quick). A second run with the same cache measures
evaluation alone.
"""

from __future__ import annotations

import argparse
import os

import torch

from torchtrack.bench_report import print_table, write_json
from torchtrack.evaluate.benchmark import run_benchmark, tracker_factories
from torchtrack.evaluate.report import report_numbers


def _names(s: str) -> tuple[str, ...]:
    return tuple(x for x in s.split(",") if x)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--actors", type=_names, default=None)
    ap.add_argument("--difficulties", type=_names, default=None)
    ap.add_argument("--trackers", type=_names, default=("oracle", "trivial"))
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: fastest on shared cores)")
    ap.add_argument("--cache", default=".cache/benchmark")
    ap.add_argument("--out", default=None, help="report folder (default out/bench_benchmark[_quick])")
    ap.add_argument("--json", default=None, help="JSON path (default bench/benchmark[_quick].json)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    stage = "benchmark_quick" if args.quick else "benchmark"
    out = args.out or f"out/bench_{stage}"
    load0 = os.getloadavg()[0]
    bench = run_benchmark(tracker_factories(args.trackers, quick=args.quick), actors=args.actors,
                          difficulties=args.difficulties, seconds=args.seconds, quick=args.quick,
                          cache_dir=args.cache, out=out)
    numbers = report_numbers(bench)
    t = bench.timings
    print_table([{"total_s": t["total_s"], "render_s": t["render_s"], "load_s": t["load_s"],
                  "evaluate_s": t["evaluate_s"], "clips": len(bench.clips),
                  "frames": sum(c["frames"] for c in bench.clips),
                  "cache_hits": sum(c["cache_hit"] for c in bench.clips)}],
                ["total_s", "render_s", "load_s", "evaluate_s", "clips", "frames", "cache_hits"])
    print()
    rows = []
    for name in bench.trackers:
        mine = [r for r in numbers["results"] if r["tracker"] == name]
        rows.append({"tracker": name, "surface_mm": numbers["tables"]["surface_mm"][name]["mean"]["mean"],
                     "joint_mm": numbers["tables"]["joint_mm"][name]["mean"]["mean"],
                     "joint_plain_mm": numbers["tables"]["joint_plain_mm"][name]["mean"]["mean"],
                     "eval_time_s": sum(r["eval_time_s"] for r in mine),
                     "step_time_s": sum(r["step_time_s"] for r in mine)})
    print_table(rows, ["tracker", "surface_mm", "joint_mm", "joint_plain_mm", "eval_time_s", "step_time_s"])
    print(f"\nreport: {bench.out / 'report.md'}")
    results = {"timings_s": t, "trackers": rows, "tables": numbers["tables"], "config": numbers["config"],
               "load_average_start_1min": load0, "load_average_end_1min": os.getloadavg()[0], "report": str(bench.out)}
    print(f"wrote {write_json(stage, results, args.json)}")


if __name__ == "__main__":
    main()
