"""The synthetic benchmark as tasks: one task per (actor, difficulty) clip runs every tracker on it.

A task does what one step of :func:`torchtrack.evaluate.benchmark.run_benchmark` does, through
the same public functions (``get_clip``, ``ground_truth``, ``evaluate_clip``, ``clip_image``):
render the clip or load it from the clip cache, build each tracker from its registered name,
evaluate it, and write the clip's results (every :class:`ClipResult` of the clip, the distance
image arrays when the clip gets one, the clip's entry of the report) as one checksummed npz in
``OUT/tasks/``. The driver gathers the files in clip order into a
:class:`~torchtrack.evaluate.benchmark.BenchmarkResult` and writes the usual report, so the
tables do not depend on the executor, the number of workers or the order tasks finish in.

Tasks receive the settings as a JSON file (``OUT/tasks/config-<digest>.json``), tracker names
and paths: nothing live crosses to a worker. A clip that fails is reported with its actor and
difficulty; the report is written from the clips that completed (the missing cells show "–").
``resume=True`` keeps the results of clips finished by an earlier run with the same settings and
trackers (off by default: after a change to a tracker's code the numbers must be recomputed;
the clip cache already spares the rendering).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..errors import TorchtrackError
from ..io_utils import atomic_write_text, load_npz_checked, save_npz_checked
from .executor import RunReport, Task, run_tasks

FORMAT_VERSION = 1
TASK_FUNCTION = "torchtrack.scale.benchmark_tasks:clip_task"


# ------------------------------------------------------------------------ settings as JSON
def config_from_dict(d: dict):
    """A :class:`BenchmarkConfig` from :meth:`BenchmarkConfig.to_dict` output (lists -> tuples)."""
    from ..evaluate.benchmark import BenchmarkConfig
    from ..sensor.noise import KinectV1Noise

    def fix(v):
        return tuple(v) if isinstance(v, list) else v

    names = {f.name for f in dataclasses.fields(BenchmarkConfig)}
    kw = {k: fix(v) for k, v in d.items() if k in names and k != "noise"}
    noise = KinectV1Noise(**{k: fix(v) for k, v in d["noise"].items()})
    return BenchmarkConfig(**kw, noise=noise)


def _settings(cfg, trackers: Sequence[str], quick: bool, device: str) -> dict:
    return {"format": FORMAT_VERSION, "config": cfg.to_dict(), "trackers": list(trackers), "quick": bool(quick),
            "device": device}


def _digest(settings: dict) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()


def benchmark_tasks(trackers: Sequence[str], cfg, out: str | Path, cache_dir: str | Path | None = None,
                    quick: bool = False, device: str = "cpu", resume: bool = False, threads: int = 1) -> list[Task]:
    """One :class:`Task` per clip of ``cfg`` (actors x difficulties, in report order), writing into
    ``out/tasks/``, each on ``threads`` torch threads. Without ``resume`` the clips' earlier
    records are removed (all run again)."""
    settings = _settings(cfg, trackers, quick, device)
    digest = _digest(settings)[:12]
    tasks_dir = Path(out) / "tasks"
    config = tasks_dir / f"config-{digest}.json"  # the digest names the settings: the file never changes
    atomic_write_text(config, json.dumps(settings, indent=1, sort_keys=True) + "\n")
    tasks = []
    pairs = [(a, d) for a in cfg.actors for d in cfg.difficulties]
    for i, (a, d) in enumerate(pairs):
        key = f"clip_{a}_{d}_{digest}"
        record = tasks_dir / f"{key}.json"
        if not resume:
            record.unlink(missing_ok=True)
        params = {"config": str(config.resolve()), "actor": a, "difficulty": d,
                  "cache_dir": None if cache_dir is None else str(Path(cache_dir).resolve()),
                  "result": str((tasks_dir / f"{key}.npz").resolve()), "image": i < cfg.image_clips}
        tasks.append(Task(key, TASK_FUNCTION, params, str(record),
                          f"benchmark clip {a} {d} (trackers {', '.join(trackers)})", threads=threads))
    return tasks


# ------------------------------------------------------------------------ the task
@functools.lru_cache(maxsize=1)
def _model():
    from ..body import BodyModel

    return BodyModel.load()


def clip_task(config: str, actor: str, difficulty: str, cache_dir: str | None, result: str, image: bool,
              progress: bool = False) -> dict:
    """Evaluate the trackers of ``config`` (a settings JSON file) on one clip; write ``result`` (npz).
    Returns the clip's entry of the report, timings (s) and the output path."""
    from ..body import Actor
    from ..evaluate import benchmark as bm
    from ..sensor.scene import default_room, render_planes

    settings = json.loads(Path(config).read_text())
    cfg = config_from_dict(settings["config"])
    model, cam = _model(), cfg.camera()
    body = Actor.benchmark(model, actor)
    t0 = time.perf_counter()
    clip = bm.get_clip(model, body, difficulty, cfg, None if cache_dir is None else Path(cache_dir), progress)
    clip_s = time.perf_counter() - t0
    info = bm.ClipInfo(actor, difficulty, bm.EVAL_TAKE, body, cam, cfg.fps, clip.poses.shape[0],
                       bm.ground_truth(model, body, clip.poses, clip.labels),
                       render_planes(cam, default_room(cfg.wall_y))[0], model, cfg)
    entry = {"actor": actor, "difficulty": difficulty, "frames": info.num_frames, "cache_hit": clip.cache_hit,
             "file": None if clip.path is None else str(clip.path),
             "foreground_points_mean": float(clip.body.reshape(info.num_frames, -1).sum(1).mean())}
    t0 = time.perf_counter()
    factories = bm.tracker_factories(settings["trackers"], quick=settings["quick"], device=settings["device"])
    kept, results = {}, []
    for name, factory in factories.items():
        r, kept[name] = bm.evaluate_clip(name, factory, info, clip, progress)
        results.append(r)
    img = bm.clip_image(clip, results, info, kept) if image else None
    eval_s = time.perf_counter() - t0
    save_clip_results(result, results, img)
    timings = {"render_s": 0.0 if clip.cache_hit else clip_s, "load_s": clip_s if clip.cache_hit else 0.0,
               "evaluate_s": eval_s}
    return {"clip": entry, "timings_s": timings, "outputs": [result]}


# ------------------------------------------------------------------------ result files
_SCALARS = ("num_frames", "surface_mean", "step_time_s", "fps", "setup_time_s", "eval_time_s", "lost_frames")


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def save_clip_results(path: str | Path, results: Sequence, image: dict | None) -> Path:
    """Every :class:`ClipResult` of a clip (tensors bit for bit) and its image arrays, as npz."""
    from ..evaluate.joint_error import JointError

    a: dict[str, np.ndarray] = {"format_version": np.array(FORMAT_VERSION), "count": np.array(len(results))}
    for k, r in enumerate(results):
        p = f"r{k}_"
        a.update({p + "tracker": np.array(r.tracker), p + "actor": np.array(r.actor),
                  p + "difficulty": np.array(r.difficulty), p + "surface_per_frame": _np(r.surface_per_frame),
                  p + "tracked_poses": _np(r.tracked_poses)})
        a.update({p + s: np.array(getattr(r, s)) for s in _SCALARS})
        for f in dataclasses.fields(JointError):
            v = getattr(r.joint, f.name)
            a[p + "joint_" + f.name] = np.array(v, dtype=str) if f.name == "joint_names" else _np(v)
    if image is not None:
        names = list(image["maps"])
        a.update({"image_frame": np.array(image["frame"]), "image_depth": np.asarray(image["depth"]),
                  "image_mask": np.asarray(image["mask"]), "image_names": np.array(names, dtype=str)})
        for k, n in enumerate(names):
            a[f"image_map_{k}"] = np.asarray(image["maps"][n])
            a[f"image_vertices_{k}"] = _np(image["vertices"][n])
    return save_npz_checked(path, a)


def load_clip_results(path: str | Path) -> tuple[list, dict | None]:
    """The :class:`ClipResult` list and the image dict (or None) of :func:`save_clip_results`."""
    from ..evaluate.benchmark import ClipResult
    from ..evaluate.joint_error import JointError

    a = load_npz_checked(path, {"count": 0}, what="benchmark clip result")
    if int(a.get("format_version", -1)) != FORMAT_VERSION:
        raise TorchtrackError(f"{path}: clip result format {a.get('format_version')}, expected {FORMAT_VERSION}")
    results = []
    for k in range(int(a["count"])):
        p = f"r{k}_"
        jkw = {f.name: (tuple(str(s) for s in a[p + "joint_" + f.name]) if f.name == "joint_names"
                        else torch.from_numpy(a[p + "joint_" + f.name].copy())) for f in dataclasses.fields(JointError)}
        scal = {s: a[p + s].item() for s in _SCALARS}
        results.append(ClipResult(str(a[p + "tracker"]), str(a[p + "actor"]), str(a[p + "difficulty"]),
                                  int(scal["num_frames"]), JointError(**jkw), float(scal["surface_mean"]),
                                  torch.from_numpy(a[p + "surface_per_frame"].copy()),
                                  torch.from_numpy(a[p + "tracked_poses"].copy()), float(scal["step_time_s"]),
                                  float(scal["fps"]), float(scal["setup_time_s"]), float(scal["eval_time_s"]),
                                  int(scal["lost_frames"])))
    if "image_frame" not in a:
        return results, None
    names = [str(n) for n in a["image_names"]]
    image = {"frame": int(a["image_frame"]), "depth": a["image_depth"], "mask": a["image_mask"].astype(bool),
             "maps": {n: a[f"image_map_{k}"] for k, n in enumerate(names)},
             "vertices": {n: torch.from_numpy(a[f"image_vertices_{k}"].copy()) for k, n in enumerate(names)}}
    return results, image


# ------------------------------------------------------------------------ the driver
def gather(cfg, trackers: Sequence[str], tasks: Sequence[Task], report: RunReport):
    """A :class:`BenchmarkResult` from the finished tasks' files, in clip order (failed clips left out)."""
    from ..evaluate.benchmark import BenchmarkResult

    results, clips, images = [], [], []
    timings = {"render_s": 0.0, "load_s": 0.0, "evaluate_s": 0.0}
    for task, o in zip(tasks, report.outcomes):
        if not o.ok:
            continue
        rs, img = load_clip_results(task.params["result"])
        results.extend(rs)
        clips.append(o.result["clip"])
        for k in timings:
            timings[k] += o.result["timings_s"][k]
        if img is not None:
            images.append({"actor": task.params["actor"], "difficulty": task.params["difficulty"], **img})
    timings["total_s"] = report.wall_s
    timings["startup_s"] = report.startup_s
    return BenchmarkResult(cfg, results, timings, clips, tuple(trackers), images)


def run_benchmark_tasks(executor, trackers: Sequence[str], cfg, out: str | Path, cache_dir: str | Path | None = None,
                        quick: bool = False, device: str = "cpu", resume: bool = False, threads: int = 1,
                        progress: bool = True):
    """Run the benchmark of ``cfg`` on ``executor``, write the report into ``out`` (also
    ``out/tasks/run.json``: the tasks and how they ended) and return (BenchmarkResult, RunReport)."""
    from ..evaluate.benchmark import load_tracker_builder
    from ..evaluate.report import write_report
    from .executor import write_run_report

    if not trackers:
        raise TorchtrackError("no trackers to benchmark")
    for name in trackers:  # unknown or unimportable trackers fail here, before any task starts
        load_tracker_builder(name)
    tasks = benchmark_tasks(trackers, cfg, out, cache_dir, quick, device, resume, threads)
    report = run_tasks(executor, tasks, progress=progress, desc="benchmark clips")
    bench = gather(cfg, trackers, tasks, report)
    write_run_report(Path(out) / "tasks" / "run.json", report)
    if bench.results:
        bench.out = write_report(bench, out, _model().faces)
    return bench, report
