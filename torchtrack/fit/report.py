"""Calibration report: the fitted mesh (PLY), a residual image (PNG) and the figures (JSON).

All files are written atomically (temp file, then rename) through
:mod:`torchtrack.io_utils`. The residual image shows, for every foreground pixel of
each input frame, the distance of its point to the visible fitted surface
(0 to ``vmax_mm``, turbo colour map; black: no foreground), frames side by side.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from ..io_utils import atomic_write_bytes, atomic_write_text
from .shape_fit import FitResult

__all__ = ["ReportFiles", "mesh_ply_bytes", "save_mesh_ply", "residual_images", "residual_png_bytes",
           "write_report"]


class ReportFiles(NamedTuple):
    """Paths written by :func:`write_report`."""

    actor: Path
    mesh: Path
    residuals: Path | None
    figures: Path


def mesh_ply_bytes(vertices: torch.Tensor, faces: torch.Tensor) -> bytes:
    """Binary PLY of a mesh: vertices (P, 3) metres, faces (F, 3)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices.detach().cpu().double().numpy(), faces.detach().cpu().numpy(), process=False)
    return mesh.export(file_type="ply")


def save_mesh_ply(path: str | os.PathLike, vertices: torch.Tensor, faces: torch.Tensor) -> Path:
    """Write a mesh (vertices (P, 3), faces (F, 3)) as binary PLY, atomically."""
    return atomic_write_bytes(path, mesh_ply_bytes(vertices, faces))


def residual_images(result: FitResult) -> list[np.ndarray | None]:
    """Per frame: residual (H, W) float32 millimetres, NaN off the foreground (None for cloud input)."""
    out: list[np.ndarray | None] = []
    for cloud, res in zip(result.clouds, result.residuals):
        if cloud.pixels is None:
            out.append(None)
            continue
        img = np.full(cloud.camera.shape, np.nan, dtype=np.float32)
        px = cloud.pixels.cpu().numpy()
        img[px[:, 0], px[:, 1]] = res.detach().cpu().float().numpy() * 1000.0
        out.append(img)
    return out


def residual_png_bytes(images: list[np.ndarray], vmax_mm: float = 30.0) -> bytes:
    """PNG of residual images (H, W) mm side by side, colour-mapped 0..vmax_mm, with a scale bar."""
    import cv2

    tiles = []
    for img in images:
        scaled = np.clip(np.nan_to_num(img, nan=0.0) / vmax_mm, 0, 1)
        rgb = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
        rgb[~np.isfinite(img)] = 0
        tiles.append(rgb)
    h = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, h - t.shape[0]), (0, 4), (0, 0))) for t in tiles]
    canvas = np.concatenate(tiles, axis=1)
    bar = cv2.applyColorMap(np.tile(np.linspace(0, 255, canvas.shape[1]).astype(np.uint8), (12, 1)),
                            cv2.COLORMAP_TURBO)
    canvas = np.concatenate([canvas, bar], axis=0)
    cv2.putText(canvas, f"0 .. {vmax_mm:.0f} mm", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2)
    ok, buf = cv2.imencode(".png", canvas)
    if not ok:  # pragma: no cover - cv2 encodes any uint8 image
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def write_report(out_dir: str | os.PathLike, result: FitResult, model, name: str = "actor",
                 extra: dict | None = None) -> ReportFiles:
    """Write ``<name>.actor.npz``, ``<name>.ply`` (the fitted rest mesh), ``<name>_residuals.png``
    (depth inputs only) and ``<name>_report.json`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    actor = result.actor(model, name)
    actor_path = actor.save(out / f"{name}.actor.npz")
    mesh_path = save_mesh_ply(out / f"{name}.ply", actor.rest_vertices, model.faces)
    images = [img for img in residual_images(result) if img is not None]
    png = atomic_write_bytes(out / f"{name}_residuals.png", residual_png_bytes(images)) if images else None
    figures = {"name": name, **result.figures(), "files": {"actor": actor_path.name, "mesh": mesh_path.name,
                                                           "residuals": png.name if png else None},
               "model_checksum": model.model_checksum, "num_components": int(result.shape.numel()),
               "poses": result.poses.tolist(), **(extra or {})}
    js = atomic_write_text(out / f"{name}_report.json", json.dumps(figures, indent=2) + "\n")
    return ReportFiles(actor_path, mesh_path, png, js)
