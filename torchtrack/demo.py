"""The end-to-end demo on built-in data (``torchtrack demo``).

Stage by stage it grows with the pipeline; each step writes into the report
folder and adds its measured numbers to ``summary.md`` and ``summary.json``.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .body import Actor, BodyModel, poses
from .io_utils import atomic_write_text, colorize_depth, write_ply, write_png
from .sensor.camera import camera_preset, look_at
from .sensor.render import render_depth

log = logging.getLogger(__name__)

CAMERA_EYE = (0.0, -2.6, 1.0)


@dataclass
class DemoReport:
    """What the demo wrote (paths relative to ``out``) and the numbers it measured."""

    out: Path
    files: list[str] = field(default_factory=list)
    numbers: dict[str, float] = field(default_factory=dict)
    lines: list[str] = field(default_factory=list)


def benchmark_camera(preset: str = "kinect_v1", eye=CAMERA_EYE):
    """The benchmark camera: ``preset`` intrinsics at ``eye`` looking at the body along +Y."""
    target = (eye[0], 0.0, eye[2])
    return camera_preset(preset, look_at(eye, target))


def run_demo(out: str | Path, quick: bool = False, seed: int = 0, device: str = "cpu") -> DemoReport:
    """Run the demo into folder ``out``; ``quick`` shortens every stage (used by the tests)."""
    report = DemoReport(Path(out))
    report.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    model = BodyModel.load(num_components=13).to(device)
    gen = torch.Generator().manual_seed(seed)
    _body_stage(report, model, gen)
    report.numbers["demo_time_s"] = time.perf_counter() - t0
    _write_summary(report)
    return report


def _body_stage(report: DemoReport, model: BodyModel, gen: torch.Generator) -> None:
    shape = torch.randn(1, model.num_components, generator=gen).to(model.template)
    actor = Actor.from_shape(model, shape[0], "demo")
    pose = poses.calibration_pose("front").to(model.template)
    body = model.pose_rest(actor.rest_vertices[None], pose)
    _add(report, "body.ply", write_ply(report.out / "body.ply", body.vertices[0], model.faces))
    camera = benchmark_camera()
    t = time.perf_counter()
    depth = render_depth(body.vertices, model.faces, camera).depth[0].cpu().numpy()
    report.numbers["render_640x480_ms"] = (time.perf_counter() - t) * 1e3
    _add(report, "body_depth.png", write_png(report.out / "body_depth.png", colorize_depth(depth)))
    height = float(actor.rest_vertices[:, 2].max() - actor.rest_vertices[:, 2].min())
    report.numbers["actor_height_m"] = height
    report.numbers["body_pixels"] = int((depth > 0).sum())
    report.lines.append(f"- Sampled a body (13 shape components, seed-fixed): height {height:.3f} m; "
                        f"posed in the calibration pose and rendered at 2.6 m by a Kinect v1 camera "
                        f"({report.numbers['body_pixels']} body pixels, "
                        f"{report.numbers['render_640x480_ms']:.1f} ms for the 640x480 frame).")


def _add(report: DemoReport, name: str, path: Path) -> None:
    report.files.append(name)
    log.info("wrote %s", path)


def _write_summary(report: DemoReport) -> None:
    text = "# torchtrack demo\n\n" + "\n".join(report.lines) + "\n\n## Files\n\n" + \
        "\n".join(f"- `{f}`" for f in report.files) + "\n"
    atomic_write_text(report.out / "summary.md", text)
    numbers = {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in report.numbers.items()}
    atomic_write_text(report.out / "summary.json", json.dumps({"files": report.files, "numbers": numbers}, indent=2))
