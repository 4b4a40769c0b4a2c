"""Time the quick benchmark on the local executor and on a local Ray with 1 and 2 workers; Ray's start-up cost.

    python scripts/bench_scale.py [--workers 1,2] [--cache cold,warm] [--trackers oracle,trivial]
                                  [--skip-local] [--seconds S --difficulties D1,D2] [--json PATH]

Each configuration runs as its own command, ``torchtrack benchmark --quick --executor ...``, in a
fresh process with OMP_NUM_THREADS=1 (what a user runs; a fresh Ray is started and shut down by
each). Reported per run: the command's wall time, the benchmark's batch time (tasks/run.json),
Ray's start-up inside it (``ray.init``), the batch time without it, and whether the report's
deterministic tables equal the local executor's. ``cold``: an empty clip cache (the clips are
rendered, in the tasks); ``warm``: the clips come from a cache filled beforehand (evaluation only).

Ray's start-up is also measured on its own: ``ray.init`` with two CPUs, then one trivial task per
worker on fresh workers (process start, importing torch) and again on the warm workers.
The 1-minute load average is recorded before and after every run: on a shared machine the
speed-up is only meaningful when the load stays near or below the core count.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from torchtrack.bench_report import print_table, write_json

TABLES = ("surface_mm", "joint_mm", "joint_plain_mm", "lost_frames")


def _names(s: str) -> tuple[str, ...]:
    return tuple(x for x in s.split(",") if x)


def ray_startup(workers: int = 2) -> dict:
    """Seconds: ray.init, a first trivial task on each fresh worker, the same on warm workers, shutdown."""
    import ray

    from torchtrack.scale import RayExecutor, run_tasks
    from torchtrack.scale.probe import probe_tasks

    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    init_s = time.perf_counter() - t0
    ex = RayExecutor(workers=workers, retries=0)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        run_tasks(ex, probe_tasks(Path(d) / "cold", range(workers)), progress=False)
        cold_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        run_tasks(ex, probe_tasks(Path(d) / "warm", range(workers)), progress=False)
        warm_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ray.shutdown()
    return {"workers": workers, "ray_init_s": init_s, "first_tasks_s": cold_s, "warm_tasks_s": warm_s,
            "shutdown_s": time.perf_counter() - t0, "load_before": load, "load_after": os.getloadavg()[0]}


def run_benchmark_command(out: Path, cache: Path, trackers, executor: str, workers: int | None,
                          extra: list[str]) -> dict:
    """One `torchtrack benchmark --quick` command in a fresh process; its timings and tables."""
    cmd = [sys.executable, "-m", "torchtrack", "benchmark", "--quick", "--trackers", ",".join(trackers),
           "--out", str(out), "--cache", str(cache), "--no-progress", "--executor", executor, *extra]
    if workers:
        cmd += ["--workers", str(workers)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    run = json.loads((out / "tasks" / "run.json").read_text())
    numbers = json.loads((out / "results.json").read_text())
    return {"executor": executor, "workers": workers or 1, "command_s": wall, "batch_s": run["wall_s"],
            "startup_s": run["startup_s"], "tasks_s": run["wall_s"] - run["startup_s"],
            "task_s_sum": sum(t["seconds"] for t in run["tasks"]),
            "hosts": len({t["worker"] for t in run["tasks"]}), "load_before": load,
            "load_after": os.getloadavg()[0], "tables": {k: numbers["tables"][k] for k in TABLES},
            "per_joint_mm": numbers["per_joint_mm"], "command": " ".join(cmd[1:])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=lambda s: [int(x) for x in _names(s)], default=[1, 2])
    ap.add_argument("--cache", type=_names, default=("cold", "warm"), help="cache states to time: cold, warm")
    ap.add_argument("--trackers", type=_names, default=("oracle", "trivial"))
    ap.add_argument("--skip-local", action="store_true", help="time Ray only")
    ap.add_argument("--seconds", default=None, help="clip length (default: the quick benchmark's 2 s)")
    ap.add_argument("--difficulties", default=None, help="(default: the quick benchmark's D1-D4)")
    ap.add_argument("--json", default=None, help="JSON path (default bench/scale.json)")
    args = ap.parse_args()
    try:
        import ray  # noqa: F401
    except ImportError:
        print("bench_scale: Ray is not installed (pip install 'torchtrack[ray]'); nothing measured")
        return
    extra = [*(["--seconds", args.seconds] if args.seconds else []),
             *(["--difficulties", args.difficulties] if args.difficulties else [])]
    results: dict = {"startup": ray_startup(max(args.workers)), "runs": []}
    print_table([results["startup"]], list(results["startup"]))
    print()
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as tmp:
        tmp = Path(tmp)
        warm_cache = tmp / "warm_cache"
        if "warm" in args.cache:  # fill it (untimed)
            run_benchmark_command(tmp / "fill", warm_cache, args.trackers, "local", None, extra)
        for state in args.cache:
            configs = ([] if args.skip_local else [("local", None)]) + [("ray", w) for w in args.workers]
            for executor, workers in configs:
                name = f"{state}_{executor}{workers or ''}"
                cache = warm_cache if state == "warm" else tmp / f"cache_{name}"
                r = run_benchmark_command(tmp / name, cache, args.trackers, executor, workers, extra)
                results["runs"].append({"cache": state, **r})
                print(f"{name}: {r['command_s']:.1f} s (batch {r['batch_s']:.1f} s, Ray start-up "
                      f"{r['startup_s']:.1f} s), load {r['load_before']:.1f} -> {r['load_after']:.1f}", flush=True)
    rows = []
    for state in args.cache:
        runs = [r for r in results["runs"] if r["cache"] == state]
        ref = runs[0]
        one = next((r for r in runs if r["executor"] == "ray" and r["workers"] == 1), None)
        for r in runs:
            r["same_tables_as_first"] = r["tables"] == ref["tables"] and r["per_joint_mm"] == ref["per_joint_mm"]
            if one is not None and r["executor"] == "ray":
                r["speedup_vs_ray1"] = one["command_s"] / r["command_s"]
                r["speedup_vs_ray1_without_startup"] = one["tasks_s"] / r["tasks_s"]
            rows.append({"cache": state, **{k: v for k, v in r.items() if k not in ("tables", "per_joint_mm",
                                                                                    "command", "cache")}})
    print()
    print_table(rows, ["cache", "executor", "workers", "command_s", "batch_s", "startup_s", "tasks_s",
                       "speedup_vs_ray1", "speedup_vs_ray1_without_startup", "same_tables_as_first", "load_before",
                       "load_after"])
    for r in results["runs"]:
        r.pop("per_joint_mm")
    results["quick_overrides"] = extra
    path = write_json("scale" if not extra else "scale_reduced", results, args.json)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
