"""The benchmark's report folder: tables like Table I and Fig. 6, curves like Fig. 7, JSON.

Files (every one written atomically):

- ``report.md``: settings and timings; surface tracking error per actor and difficulty
  for each tracker (Table I layout, mm, ∅ = mean over the row's sequences); the same
  for the offset-normalised and the plain joint tracking error (Fig. 6 as a table);
  per-joint errors per difficulty (mean over actors) for each tracker; frame rates.
- ``results.json``: every number above plus per-frame curves, per-joint errors,
  timings, settings, machine (metres in the arrays are converted to mm; NaN -> null).
- ``fig6_joint_error.png``: joint error per sequence and tracker (bars, like Fig. 6);
  ``fig6_per_joint.png``: per-joint errors over all sequences.
- ``curves/<actor>_<difficulty>_surface.png`` and ``..._joint.png``: per-frame
  surface and joint error of every tracker over time (like Fig. 7 a).
- ``images/<actor>_<difficulty>.png``: like Fig. 7 b-f at the frame where the
  trackers differ most: the depth image, then per tracker its distance map (cyan
  0 mm to magenta >= 25 mm, grey: no value) and its tracked mesh (rendered depth);
  ``images/<actor>_<difficulty>_<tracker>_distance.png``: the full-size distance maps.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..io_utils import atomic_write_text, colorize_depth, write_png
from . import plots

MM = 1000.0


def _mm(x) -> float | None:
    v = float(x) * MM
    return v if math.isfinite(v) else None


def _mm_list(x) -> list:
    return [_mm(v) for v in torch.as_tensor(x).flatten().tolist()]


def _fmt(v: float | None, digits: int = 1) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _mean(values: Sequence[float | None]) -> float | None:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return sum(vals) / len(vals) if vals else None


# ------------------------------------------------------------------------ numbers
def _result_record(r, every: int) -> dict:
    frames = list(range(0, r.num_frames, every))
    return {
        "tracker": r.tracker, "actor": r.actor, "difficulty": r.difficulty, "frames": r.num_frames,
        "surface_mm": _mm(r.surface_mean), "joint_mm": _mm(r.joint.mean), "joint_plain_mm": _mm(r.joint.mean_plain),
        "fps": r.fps, "step_time_s": r.step_time_s, "setup_time_s": r.setup_time_s,
        "eval_time_s": r.eval_time_s, "lost_frames": r.lost_frames,
        "per_joint_mm": dict(zip(r.joint.joint_names, _mm_list(r.joint.per_joint))),
        "per_joint_plain_mm": dict(zip(r.joint.joint_names, _mm_list(r.joint.per_joint_plain))),
        "joint_offsets_mm": [_mm_list(o) for o in r.joint.offsets],
        "surface_frames": frames, "surface_per_frame_mm": _mm_list(r.surface_per_frame[frames]),
        "joint_per_frame_mm": _mm_list(r.joint.per_frame), "joint_plain_per_frame_mm": _mm_list(r.joint.per_frame_plain),
    }


def sequence_table(records: Sequence[dict], key: str, trackers: Sequence[str], actors: Sequence[str],
                   difficulties: Sequence[str]) -> dict:
    """{tracker: {actor: {difficulty: value, "mean": row mean}, "mean": {difficulty: column mean, "mean": all}}}."""
    by = {(r["tracker"], r["actor"], r["difficulty"]): r[key] for r in records}
    table = {}
    for t in trackers:
        rows = {a: {d: by.get((t, a, d)) for d in difficulties} for a in actors}
        for row in rows.values():
            row["mean"] = _mean([row[d] for d in difficulties])
        cols = {d: _mean([rows[a][d] for a in actors]) for d in difficulties}
        cols["mean"] = _mean([rows[a][d] for a in actors for d in difficulties])
        table[t] = {**rows, "mean": cols}
    return table


def per_joint_table(records: Sequence[dict], tracker: str, difficulties: Sequence[str]) -> dict:
    """{joint: {difficulty: mean over actors (mm), "mean": over all sequences}} of one tracker."""
    recs = [r for r in records if r["tracker"] == tracker]
    if not recs:
        return {}
    names = list(recs[0]["per_joint_mm"])
    out = {}
    for j in names:
        row = {d: _mean([r["per_joint_mm"][j] for r in recs if r["difficulty"] == d]) for d in difficulties}
        row["mean"] = _mean([r["per_joint_mm"][j] for r in recs])
        out[j] = row
    return out


def _machine() -> dict:
    return {"platform": platform.platform(), "cpu_count": os.cpu_count(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
            "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}


def report_numbers(bench) -> dict:
    """Every number of a :class:`~torchtrack.evaluate.benchmark.BenchmarkResult` as JSON-ready data."""
    cfg = bench.config
    records = [_result_record(r, cfg.surface_every) for r in bench.results]
    actors, diffs, trackers = list(cfg.actors), list(cfg.difficulties), list(bench.trackers)
    tables = {key: sequence_table(records, key, trackers, actors, diffs)
              for key in ("surface_mm", "joint_mm", "joint_plain_mm", "fps", "lost_frames")}
    per_joint = {t: per_joint_table(records, t, diffs) for t in trackers}
    return {"config": cfg.to_dict(), "camera": cfg.camera().to_dict(), "trackers": trackers,
            "timings_s": bench.timings, "clips": bench.clips, "tables": tables, "per_joint_mm": per_joint,
            "results": records, "machine": _machine(), "command": " ".join(sys.argv)}


# ------------------------------------------------------------------------ markdown
def _sequence_md(table: dict, trackers: Sequence[str], actors: Sequence[str], diffs: Sequence[str],
                 digits: int = 1) -> list[str]:
    lines = ["| actor | tracker | " + " | ".join(diffs) + " | ∅ |", "|---|---|" + "---:|" * (len(diffs) + 1)]
    for a in [*actors, "mean"]:
        for t in trackers:
            row = table[t][a]
            cells = [_fmt(row[d], digits) for d in [*diffs, "mean"]]
            label = "**all**" if a == "mean" else a
            lines.append(f"| {label} | {t} | " + " | ".join(cells) + " |")
    return lines


def _per_joint_md(table: dict, diffs: Sequence[str]) -> list[str]:
    lines = ["| joint | " + " | ".join(diffs) + " | ∅ |", "|---|" + "---:|" * (len(diffs) + 1)]
    for j, row in table.items():
        lines.append(f"| {j} | " + " | ".join(_fmt(row[d]) for d in [*diffs, "mean"]) + " |")
    return lines


def report_markdown(numbers: dict, files: Sequence[str]) -> str:
    """``report.md`` text from :func:`report_numbers` output."""
    cfg, tab = numbers["config"], numbers["tables"]
    actors, diffs, trackers = cfg["actors"], cfg["difficulties"], numbers["trackers"]
    cam, tim = numbers["camera"], numbers["timings_s"]
    hits = sum(c["cache_hit"] for c in numbers["clips"])
    frames = sum(c["frames"] for c in numbers["clips"])
    out = ["# torchtrack benchmark", "",
           (f"Actors {', '.join(actors)} x difficulties {', '.join(diffs)}, take 2 (evaluation); "
           f"{cfg['seconds']:g} s per clip at {cfg['fps']:g} fps ({frames} frames in all); "
           f"{cam['width']}x{cam['height']} depth camera ({cam['name']}), view {cfg.get('view', 'level')} "
           f"(2.6 m in front of the actor), extrinsics "
           f"{'given to the trackers' if cfg.get('camera_known', True) else 'withheld (estimated from the depth)'}; "
           f"Kinect v1 noise {'on' if cfg['noise']['enabled'] else 'off'}; seed {cfg['seed']}. "
           f"Surface error: {100 * cfg['quantile']:g}% quantile of the foreground-point-to-mesh distances "
           f"on every {cfg['surface_every']}th frame, averaged; joint error over the 20 evaluation joints, "
           f"every frame."), "",
           (f"Run time {tim['total_s']:.1f} s: rendering {tim['render_s']:.1f} s, loading cached clips "
           f"{tim['load_s']:.1f} s ({hits}/{len(numbers['clips'])} clips from the cache), "
           f"evaluation {tim['evaluate_s']:.1f} s."), ""]
    sections = (("Surface tracking error [mm] (like Table I)", "surface_mm", 1),
                ("Joint tracking error [mm], offset-normalised (like Fig. 6)", "joint_mm", 1),
                ("Joint tracking error [mm], without offset normalisation", "joint_plain_mm", 1),
                ("Tracker frame rate [fps] (time inside step only)", "fps", 0),
                ("Frames reported lost (per clip, mean)", "lost_frames", 1))
    for title, key, digits in sections:
        out += [f"## {title}", "", *_sequence_md(tab[key], trackers, actors, diffs, digits), ""]
    for t in trackers:
        out += [f"## Joint tracking error per joint [mm], offset-normalised: {t} (mean over actors)", "",
                *_per_joint_md(numbers["per_joint_mm"][t], diffs), ""]
    out += ["## Files", "", *[f"- `{f}`" for f in files], ""]
    return "\n".join(out)


# ------------------------------------------------------------------------ figures
def _curves(bench, out: Path) -> list[str]:
    files, every, fps = [], bench.config.surface_every, bench.config.fps
    keys = dict.fromkeys((r.actor, r.difficulty) for r in bench.results)
    for a, d in keys:
        rs = [r for r in bench.results if (r.actor, r.difficulty) == (a, d)]
        name = f"curves/{a}_{d}_joint.png"
        plots.plot_error_curves(out / f"curves/{a}_{d}_surface.png", {r.tracker: r.surface_per_frame[::every] for r in rs},
                                fps=fps / every, title=f"{a} {d}: surface tracking error")
        plots.plot_error_curves(out / name, {r.tracker: r.joint.per_frame for r in rs}, fps=fps,
                                ylabel="joint tracking error [mm]", title=f"{a} {d}: joint tracking error")
        files += [f"curves/{a}_{d}_surface.png", name]
    return files


def _bars(bench, numbers: dict, out: Path) -> list[str]:
    cfg = bench.config
    seqs = [(a, d) for a in cfg.actors for d in cfg.difficulties]
    tab = numbers["tables"]["joint_mm"]
    series = {t: np.array([np.nan if tab[t][a][d] is None else tab[t][a][d] / MM for a, d in seqs])
              for t in bench.trackers}
    plots.plot_error_bars(out / "fig6_joint_error.png", [f"{a}{d}" for a, d in seqs], series,
                          title="average joint tracking error per sequence")
    pj = numbers["per_joint_mm"]
    joints = list(next(iter(pj.values())))
    series = {t: np.array([np.nan if pj[t][j]["mean"] is None else pj[t][j]["mean"] / MM for j in joints])
              for t in bench.trackers}
    plots.plot_error_bars(out / "fig6_per_joint.png", joints, series, ylabel="joint tracking error [mm]",
                          title="joint tracking error per joint (all sequences)")
    return ["fig6_joint_error.png", "fig6_per_joint.png"]


def _crop_box(mask: np.ndarray, pad: int = 8) -> tuple[slice, slice]:
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return slice(None), slice(None)
    H, W = mask.shape
    return (slice(max(rows.min() - pad, 0), min(rows.max() + pad + 1, H)),
            slice(max(cols.min() - pad, 0), min(cols.max() + pad + 1, W)))


def _images(bench, faces: torch.Tensor, out: Path) -> list[str]:
    from ..sensor.render import render_depth

    cam, files = bench.config.camera(), []
    for img in bench.images:
        stem = f"images/{img['actor']}_{img['difficulty']}"
        box = _crop_box(img["mask"])
        near, far = 1.8, 3.4
        panels = [colorize_depth(img["depth"], near, far)]
        for name, dmap in img["maps"].items():
            plots.save_distance_map_png(out / f"{stem}_{name}_distance.png", img["mask"], dmap)
            files.append(f"{stem}_{name}_distance.png")
            panels.append(plots.distance_map_image(img["mask"], dmap))
            with torch.no_grad():
                mesh = render_depth(img["vertices"][name][None], faces, cam, visibility=False).depth[0]
            panels.append(colorize_depth(mesh.numpy(), near, far))
        strip = np.concatenate([p[box] for p in panels], axis=1)
        write_png(out / f"{stem}.png", strip)
        files.append(f"{stem}.png")
    return files


def write_report(bench, out: str | os.PathLike, faces: torch.Tensor) -> Path:
    """Write the report folder for a benchmark result; returns the folder."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    numbers = report_numbers(bench)
    files = _bars(bench, numbers, out) + _curves(bench, out) + _images(bench, faces, out)
    files = ["report.md", "results.json", *files]
    numbers["files"] = files
    numbers["images"] = [{"actor": i["actor"], "difficulty": i["difficulty"], "frame": i["frame"],
                          "time_s": i["frame"] / bench.config.fps} for i in bench.images]
    atomic_write_text(out / "results.json", json.dumps(numbers, indent=1, allow_nan=False) + "\n")
    atomic_write_text(out / "report.md", report_markdown(numbers, files))
    return out
