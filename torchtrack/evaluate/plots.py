"""Figures like the paper's: error curves (Fig. 7 a), bar charts (Fig. 6), distance
maps (Fig. 7 c, e) and per-vertex shape-error renderings (Fig. 3).

Everything is drawn on matplotlib ``Figure`` objects with the Agg canvas (no pyplot
state, no display needed) and written atomically as PNG. Inputs are in metres;
figures label millimetres.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..io_utils import atomic_write_bytes

# Paper colours: Kinect SDK black, Baak et al. red, the personalised tracker yellow.
PAPER_COLORS = ("black", "tab:red", "gold", "tab:blue", "tab:green", "tab:purple")
DISTANCE_MAP_MAX = 0.025  # Fig. 7: cyan at 0 mm, magenta at 25 mm and above


def _array(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Render a matplotlib figure to PNG and write it atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return atomic_write_bytes(path, buf.getvalue())


def plot_error_curves(path: str | os.PathLike, curves: Mapping[str, Sequence[float]], fps: float = 30.0,
                      ylabel: str = "surface tracking error [mm]", title: str | None = None,
                      marker_time: float | None = None, colors: Sequence[str] = PAPER_COLORS) -> Path:
    """Per-frame error curves (metres, (T,) each, NaN = gap) over time in seconds, like Fig. 7 (a).

    marker_time draws a vertical line at that time (s).
    """
    fig = _figure(8.0, 3.0)
    ax = fig.add_subplot()
    for (label, values), color in zip(curves.items(), _cycle(colors, len(curves))):
        v = _array(values)
        ax.plot(np.arange(v.shape[0]) / fps, 1000.0 * v, label=label, color=color, linewidth=1.2)
    if marker_time is not None:
        ax.axvline(marker_time, color="black", linewidth=1.0)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    if title:
        ax.set_title(title)
    if len(curves) > 1:
        ax.legend(loc="upper right")
    return save_figure(fig, path)


def plot_error_bars(path: str | os.PathLike, categories: Sequence[str], series: Mapping[str, Sequence[float]],
                    ylabel: str = "average joint tracking error [mm]", title: str | None = None,
                    colors: Sequence[str] = PAPER_COLORS, annotate: bool = False) -> Path:
    """Grouped bar chart like Fig. 6: one group per category (e.g. sequence or joint), one
    bar per series (e.g. tracker); values in metres, NaN bars are left out."""
    fig = _figure(max(6.0, 0.45 * len(categories) * max(1, len(series)) + 2.0), 3.5)
    ax = fig.add_subplot()
    width = 0.8 / max(1, len(series))
    x = np.arange(len(categories))
    for k, ((label, values), color) in enumerate(zip(series.items(), _cycle(colors, len(series)))):
        v = 1000.0 * _array(values)
        if v.shape != (len(categories),):
            raise ValueError(f"series {label!r} has {v.shape} values for {len(categories)} categories")
        bars = ax.bar(x + (k - (len(series) - 1) / 2) * width, v, width, label=label, color=color)
        if annotate:
            ax.bar_label(bars, fmt="%.0f", fontsize=7)
    many = len(categories) > 8
    ax.set_xticks(x, list(categories), rotation=45 if many else 0, ha="right" if many else "center")
    ax.set_ylabel(ylabel)
    ax.grid(True, axis="y", alpha=0.3)
    if title:
        ax.set_title(title)
    if len(series) > 1:
        ax.legend()
    return save_figure(fig, path)


def plot_joint_errors(path: str | os.PathLike, results: Mapping[str, object], title: str | None = None,
                      colors: Sequence[str] = PAPER_COLORS) -> Path:
    """Per-joint bars of normalised joint errors: results maps tracker name -> JointError."""
    first = next(iter(results.values()))
    names = list(first.joint_names)
    series = {label: _array(r.per_joint) for label, r in results.items()}
    return plot_error_bars(path, names, series, ylabel="joint tracking error [mm]", title=title, colors=colors)


def _cycle(colors: Sequence[str], n: int) -> list[str]:
    return [colors[i % len(colors)] for i in range(n)]


def distance_colors(distances, max_distance: float = DISTANCE_MAP_MAX) -> np.ndarray:
    """RGB uint8 (N, 3) for distances (N,) in metres: cyan (0) to magenta (>= max_distance)."""
    t = np.clip(_array(distances) / max_distance, 0.0, 1.0)
    rgb = np.stack([t, 1.0 - t, np.ones_like(t)], axis=-1)
    return np.round(255.0 * rgb).astype(np.uint8)


def distance_map_image(mask, distances, max_distance: float = DISTANCE_MAP_MAX,
                       background: tuple[int, int, int] = (255, 255, 255)) -> np.ndarray:
    """Distance-map picture (H, W, 3) RGB uint8 like Fig. 7 (c, e).

    mask (H, W) bool foreground pixels; distances either (N,) for the foreground pixels
    in row-major order (N = mask.sum(), the order of ``mask.nonzero()``) or (H, W).
    Non-finite distances (no value) are drawn grey.
    """
    m = _array(mask).astype(bool)
    d = _array(distances)
    if d.shape == m.shape:
        d = d[m]
    if d.shape != (int(m.sum()),):
        raise ValueError(f"distances {d.shape} do not match the {int(m.sum())} foreground pixels")
    img = np.empty((*m.shape, 3), dtype=np.uint8)
    img[:] = background
    colors = distance_colors(np.nan_to_num(d, nan=0.0), max_distance)
    colors[~np.isfinite(d)] = (128, 128, 128)
    img[m] = colors
    return img


def save_distance_map_png(path: str | os.PathLike, mask, distances,
                          max_distance: float = DISTANCE_MAP_MAX,
                          background: tuple[int, int, int] = (255, 255, 255)) -> Path:
    """Write :func:`distance_map_image` as a PNG (atomically)."""
    import cv2

    img = distance_map_image(mask, distances, max_distance, background)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1]))
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {path}")
    return atomic_write_bytes(path, buf.tobytes())


# View name -> (image-right axis, image-up axis, towards-viewer axis), world frame
# (+Z up, the body faces -Y): the front view looks along +Y, the back view along -Y.
_VIEWS = {
    "front": (np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, -1.0, 0])),
    "back": (np.array([-1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, 1.0, 0])),
}


def project_view(vertices: np.ndarray, faces: np.ndarray, view: str):
    """Orthographic painter's algorithm: visible faces back to front.

    vertices (P, 3), faces (F, 3) counter-clockwise from outside. Returns (polygons
    (F', 3, 2) image coordinates, face ids (F',), shading (F',) in [0, 1]).
    """
    right, up, toward = _VIEWS[view]
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True).clip(1e-20)
    facing = n @ toward
    keep = np.nonzero(facing > 0)[0]  # back-face culling
    depth = tri[keep].mean(axis=1) @ toward
    keep = keep[np.argsort(depth)]  # far (small "toward" coordinate) first
    poly = np.stack([tri[keep] @ right, tri[keep] @ up], axis=-1)
    return poly, keep, facing[keep]


def render_vertex_errors(path: str | os.PathLike, vertices, faces, errors, mask=None,
                         views: Sequence[str] = ("front", "back"), max_error: float | None = None,
                         title: str | None = None, cmap: str = "jet", shade: float = 0.25) -> Path:
    """Per-vertex error picture like Fig. 3: the mesh from the front and back, colour bar in mm.

    vertices (P, 3), faces (F, 3), errors (P,) metres; mask (P,) bool vertices that count
    (others, e.g. the head, are drawn grey); max_error caps the colour scale (default:
    the maximum over masked vertices). ``shade`` darkens faces turned away from the viewer.
    """
    import matplotlib
    from matplotlib.collections import PolyCollection

    v, f, e = _array(vertices), np.asarray(_array(faces), dtype=np.int64), _array(errors)
    m = np.ones(e.shape, bool) if mask is None else _array(mask).astype(bool)
    vmax = float(max_error) if max_error is not None else float(np.max(e[m])) if m.any() else 1.0
    norm = matplotlib.colors.Normalize(0.0, 1000.0 * max(vmax, 1e-9))
    colormap = matplotlib.colormaps[cmap]
    face_err = 1000.0 * e[f].mean(axis=1)
    face_ok = m[f].all(axis=1)
    fig = _figure(3.0 * len(views) + 1.2, 5.0)
    axes = fig.subplots(1, len(views), squeeze=False)[0]
    for ax, view in zip(axes, views):
        poly, ids, facing = project_view(v, f, view)
        rgba = colormap(norm(face_err[ids]))
        rgba[~face_ok[ids]] = (0.75, 0.75, 0.75, 1.0)
        rgba[:, :3] *= (1.0 - shade) + shade * facing[:, None]
        ax.add_collection(PolyCollection(poly, facecolors=rgba, edgecolors="none", antialiased=False))
        ax.set_xlim(poly[..., 0].min(), poly[..., 0].max())
        ax.set_ylim(poly[..., 1].min(), poly[..., 1].max())
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(view)
    sm = matplotlib.cm.ScalarMappable(norm=norm, cmap=colormap)
    fig.colorbar(sm, ax=list(axes), label="vertex-to-vertex distance [mm]", shrink=0.8)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def _bones(joints: np.ndarray, indices: Sequence[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Bone segments (parent, child) among the kept joint indices, parents walked up to a kept one."""
    from ..body import skeleton as sk

    kept = set(indices)
    segs = []
    for j in indices:
        p = sk.JOINT_PARENTS[j]
        while p >= 0 and p not in kept:
            p = sk.JOINT_PARENTS[p]
        if p >= 0:
            segs.append((joints[p], joints[j]))
    return segs


def plot_skeleton_frame(path: str | os.PathLike, depth, camera, skeletons: Mapping[str, object],
                        title: str | None = None, colors: Sequence[str] = ("tab:green", "tab:red", "tab:blue")
                        ) -> Path:
    """One frame: the depth image (H, W) metres with every skeleton (J, 3) world joints projected,
    and a top view (x-y) and a side view (depth along the line of sight against height) of
    the same skeletons in the camera's frame, so an error in depth shows. The evaluation joints
    and the bones between them are drawn; ``skeletons`` e.g. {"truth": ..., "ours": ...}."""
    import torch

    from ..body import skeleton as sk

    idx = [0, *sk.EVAL_JOINT_INDICES]
    fig = _figure(12.0, 4.2)
    ax_img, ax_top, ax_side = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.4, 1, 1]})
    d = _array(depth)
    ax_img.imshow(np.where(d > 0, d, np.nan), cmap="gray_r")
    for (label, joints), color in zip(skeletons.items(), _cycle(colors, len(skeletons))):
        jw = torch.as_tensor(_array(joints))
        cam = _array(camera.world_to_camera(jw.double()))
        px = _array(camera.project(jw.double()[None]).pixels[0])
        for ax, pts in ((ax_img, px), (ax_top, cam[:, [0, 2]]), (ax_side, cam[:, [2, 1]])):
            for a, b in _bones(pts, idx):
                ax.plot([a[0], b[0]], [a[1], b[1]], color=color, linewidth=1.5)
            ax.scatter(pts[idx, 0], pts[idx, 1], s=8, color=color, label=label if ax is ax_img else None)
    ax_img.set_xlim(-0.5, camera.width - 0.5)
    ax_img.set_ylim(camera.height - 0.5, -0.5)
    ax_img.legend(loc="lower right", fontsize=8)
    ax_img.set_title("depth, joints projected")
    ax_top.set_title("top view (camera x, depth z) [m]")
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.invert_yaxis()
    ax_side.set_title("side view (depth z, camera y down) [m]")
    ax_side.set_aspect("equal", adjustable="datalim")
    ax_side.invert_yaxis()
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)
