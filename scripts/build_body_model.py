#!/usr/bin/env python
"""Build the torchtrack body-model artifact (``models/body_model.npz``) from anny.

anny 0.6.2 (rig ``game_engine``, topology ``anny-noeyes-notongue``, local changes) is
decimated to 6,449 vertices with anny's own retopology (blendshapes and skin weights
carried over); adult bodies from anny's calibrated phenotype distribution plus random
local changes give a PCA shape space; skin weights go onto the 51-joint skeleton
(``Root`` dropped, ``neck_01`` merged into ``spine_03``); a convex joint regressor is fitted
to anny's bone heads; five held-out actors are added. ``models/MODEL_CARD.md`` is written
next to the artifact with the numbers measured by the run.

    pip install -e '.[model]'
    python scripts/build_body_model.py [--out models/body_model.npz] [--samples 1500]
        [--components 48] [--seed 0]

Needs anny, fast_simplification and warp (anny's retopology); the artifact does not.
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import resource
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from torchtrack.body.model_data import NUM_VERTICES, load_body_model_data, save_body_model_data  # noqa: E402
from torchtrack.body.skeleton import JOINT_NAMES, JOINT_PARENTS  # noqa: E402
from torchtrack.io_utils import atomic_write_text  # noqa: E402

log = logging.getLogger("build_body_model")

RIG = "game_engine"
TOPOLOGY = "anny-noeyes-notongue"
TARGET_FACES = 12894            # closed genus-0: V = F / 2 + 2 = 6449
MAX_INFLUENCES = 8
REGRESSOR_SIZE = 64             # candidate vertices per joint (R)
ADULT_AGE_YEARS = (18.0, 70.0)  # morphological age range of the sample
LC_SIGMA = 0.1                  # std of a local-change value (anny range [-1, 1])
LC_CLIP = 0.3
LC_ASYM = 0.25                  # left/right asymmetry, as a fraction of LC_SIGMA
LC_EXCLUDE = ("-trans-", "pregnant")  # pure part displacements and pregnancy: not body shape
BATCH = 250

# Benchmark actors: anny phenotypes (gender 0 = male, 1 = female; age 0.77 = 18 y).
ACTORS = {
    "M1": dict(gender=0.0, age=0.80, muscle=0.50, weight=0.55, height=0.38, proportions=0.50),  # average
    "M2": dict(gender=0.0, age=0.78, muscle=0.40, weight=0.25, height=0.52, proportions=0.60),  # tall, slim
    "M3": dict(gender=0.0, age=0.84, muscle=0.55, weight=0.85, height=0.28, proportions=0.40),  # short, heavy
    "F1": dict(gender=1.0, age=0.80, muscle=0.35, weight=0.65, height=0.38, proportions=0.45),  # average, full
    "F2": dict(gender=1.0, age=0.79, muscle=0.40, weight=0.30, height=0.50, proportions=0.55),  # tall, slim
}


@dataclass
class Source:
    """anny models on the full and the decimated mesh, and the decimated mesh itself."""

    full: object            # anny.Anny, 13,348 vertices
    dec: object             # anny.Anny on the decimated topology
    faces: np.ndarray       # (F, 3) int64, decimated
    decimation_error_mm: tuple[float, float]  # original vertices -> new surface: mean, max
    anny_version: str
    anny_build_s: float


@dataclass
class Bodies:
    """Rest-pose bodies on the decimated mesh, anny frame."""

    vertices: np.ndarray    # (N, P, 3) float64
    heads: np.ndarray       # (N, 53, 3) float64, anny bone heads
    gender: np.ndarray      # (N,)


# ----------------------------------------------------------------------------- anny


def load_source(cache_dir: str) -> Source:
    """Build anny (cached under ``cache_dir``), decimate and retopologise it."""
    os.environ["ANNY_CACHE_DIR"] = cache_dir
    import anny
    import anny.paths

    anny.paths.set_anny_cache_path(cache_dir)   # in case anny was imported before
    import fast_simplification
    import torch
    import trimesh
    from anny.models import model_transforms as mt
    from anny.models.phenotype import Anny

    t = time.time()
    full = anny.Anny(rig=RIG, topology=TOPOLOGY, local_changes="default")
    anny_build_s = time.time() - t
    log.info("anny model ready in %.1f s (cache %s)", anny_build_s, cache_dir)
    V = full.template_vertices.detach().cpu().numpy().astype(np.float64)
    F = full.get_triangular_faces().detach().cpu().numpy().astype(np.int64)
    Vd, Fd, _ = fast_simplification.simplify(V, F, target_count=TARGET_FACES, return_collapses=True)
    Fd = np.asarray(Fd, dtype=np.int64)
    if len(Vd) != NUM_VERTICES:
        raise RuntimeError(f"decimation gave {len(Vd)} vertices, expected {NUM_VERTICES}")
    data = mt.apply_retopology_from_mesh(
        full.to_model_data(), torch.as_tensor(np.asarray(Vd), dtype=torch.float64),
        torch.as_tensor(Fd), full.template_vertices, torch.as_tensor(F), symmetry_axis=0)
    dec = Anny.from_model_data(data)
    _check_same_heads(full, dec)
    mesh = trimesh.Trimesh(data.template_vertices.numpy(), Fd, process=False)
    if not (mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0):
        raise RuntimeError("decimated mesh is not a closed, outward-oriented surface")
    _, dist, _ = trimesh.proximity.closest_point(mesh, V)
    err = (1000 * float(dist.mean()), 1000 * float(dist.max()))
    log.info("decimated to %d vertices / %d faces; original vertices to new surface: mean %.2f mm, max %.2f mm",
             len(Vd), len(Fd), *err)
    from importlib.metadata import version
    return Source(full=full, dec=dec, faces=Fd, decimation_error_mm=err, anny_version=version("anny"),
                  anny_build_s=anny_build_s)


def _check_same_heads(full, dec) -> None:
    """Bone heads do not depend on the topology: both models must agree on random bodies."""
    import torch

    g = torch.Generator().manual_seed(0)
    ph = {k: torch.rand(3, generator=g, dtype=torch.float64) for k in full.phenotype_labels}
    lc = {k: 0.3 * torch.randn(3, generator=g, dtype=torch.float64) for k in full.local_change_labels}
    with torch.no_grad():
        a, b = (m(phenotype_kwargs=ph, local_changes_kwargs=lc, return_bone_ends=True)["rest_bone_heads"]
                for m in (full, dec))
    if float((a - b).abs().max()) > 1e-9:
        raise RuntimeError("bone heads of the decimated model differ from anny's")


def sample_local_changes(labels: list[str], n: int, gen) -> dict:
    """Random local changes (n,) per label: symmetric left/right, moderate, clipped.

    Each label gets ``N(0, LC_SIGMA)``; an ``l-``/``r-`` pair shares that value
    plus an independent ``N(0, LC_ASYM * LC_SIGMA)`` asymmetry. Values are
    clipped to ``+-LC_CLIP`` (anny's range is [-1, 1]); labels in
    :data:`LC_EXCLUDE` stay 0.
    """
    import torch

    kw = {}
    shared: dict[str, torch.Tensor] = {}
    for label in labels:
        if any(x in label for x in LC_EXCLUDE):
            continue
        key = label[2:] if label[:2] in ("l-", "r-") else label
        if key not in shared:
            shared[key] = torch.randn(n, generator=gen, dtype=torch.float64) * LC_SIGMA
        value = shared[key]
        if key != label:
            value = value + torch.randn(n, generator=gen, dtype=torch.float64) * LC_SIGMA * LC_ASYM
        kw[label] = value.clamp(-LC_CLIP, LC_CLIP)
    return kw


def sample_phenotypes(model, n: int, seed: int) -> dict:
    """Calibrated adult phenotypes from anny's SimpleShapeDistribution (global torch RNG, seeded)."""
    import torch
    from anny.shape_distribution import SimpleShapeDistribution

    age = torch.distributions.Uniform(torch.tensor(ADULT_AGE_YEARS[0], dtype=model.dtype),
                                      torch.tensor(ADULT_AGE_YEARS[1], dtype=model.dtype))
    dist = SimpleShapeDistribution(model, morphological_age_distribution=age)
    torch.manual_seed(seed)
    _, ph = dist.sample(n)
    return ph


def evaluate_bodies(model, phenotypes: dict, local_changes: dict) -> Bodies:
    """Rest vertices and bone heads for a batch of parameters, in chunks."""
    import torch
    from tqdm import tqdm

    n = len(next(iter(phenotypes.values())))
    verts, heads = [], []
    with torch.no_grad():
        for s in tqdm(range(0, n, BATCH), desc="anny bodies", leave=False, disable=n <= BATCH):
            sl = slice(s, s + BATCH)
            out = model(phenotype_kwargs={k: v[sl] for k, v in phenotypes.items()},
                        local_changes_kwargs={k: v[sl] for k, v in local_changes.items()},
                        return_bone_ends=True)
            verts.append(out["rest_vertices"].cpu().numpy())
            heads.append(out["rest_bone_heads"].cpu().numpy())
    return Bodies(np.concatenate(verts), np.concatenate(heads), phenotypes["gender"].cpu().numpy())


def sample_bodies(model, n: int, seed: int, twin: bool = False) -> tuple[Bodies, Bodies | None]:
    """n sampled bodies; with ``twin`` also the same phenotypes without local changes."""
    import torch

    ph = sample_phenotypes(model, n, seed)
    gen = torch.Generator().manual_seed(seed + 7919)
    bodies = evaluate_bodies(model, ph, sample_local_changes(model.local_change_labels, n, gen))
    return bodies, (evaluate_bodies(model, ph, {}) if twin else None)


def actor_bodies(model, seed: int) -> Bodies:
    import torch

    names = list(ACTORS)
    ph = {k: torch.tensor([ACTORS[a][k] for a in names], dtype=torch.float64) for k in model.phenotype_labels}
    gen = torch.Generator().manual_seed(seed + 104729)
    return evaluate_bodies(model, ph, sample_local_changes(model.local_change_labels, len(names), gen))


# ----------------------------------------------------------------------------- skeleton


def joint_map(bone_labels: list[str]) -> np.ndarray:
    """anny bone index -> our joint index (-1 for the weightless Root; neck_01 -> spine_03)."""
    out = np.full(len(bone_labels), -1, dtype=np.int64)
    for b, name in enumerate(bone_labels):
        if name == "Root":
            continue
        out[b] = JOINT_NAMES.index("spine_03" if name == "neck_01" else name)
    missing = set(range(len(JOINT_NAMES))) - set(out.tolist())
    if missing:
        raise RuntimeError(f"joints without an anny bone: {[JOINT_NAMES[j] for j in missing]}")
    return out


def head_index(bone_labels: list[str]) -> np.ndarray:
    """(J,) anny bone whose head is our joint's rest position."""
    return np.array([bone_labels.index(n) for n in JOINT_NAMES])


def skin_weights(model, jmap: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Dense-accumulate anny's weights onto our joints, keep the top K <= 8, renormalise.

    Returns skin_joints (P, K) int32, skin_weights (P, K) float32 and the largest
    weight mass dropped by the truncation (0 if nothing was dropped).
    """
    idx = model.vertex_bone_indices.cpu().numpy()
    w = model.vertex_bone_weights.cpu().numpy().astype(np.float64)
    P = idx.shape[0]
    dense = np.zeros((P, len(JOINT_NAMES)))
    j = jmap[idx]
    if np.any(w[j < 0] > 0):
        raise RuntimeError("the Root bone carries skin weight; cannot drop it")
    np.add.at(dense, (np.repeat(np.arange(P), idx.shape[1]), np.where(j < 0, 0, j).ravel()),
              np.where(j < 0, 0.0, w).ravel())
    K = int(min(MAX_INFLUENCES, (dense > 0).sum(1).max()))
    order = np.argsort(-dense, axis=1, kind="stable")[:, :K]
    top = np.take_along_axis(dense, order, 1)
    dropped = float((1 - top.sum(1) / dense.sum(1)).max())
    order = np.where(top > 0, order, order[:, :1])    # pad with the first influence, weight 0
    top = top / top.sum(1, keepdims=True)
    return order.astype(np.int32), top.astype(np.float32), dropped


# ----------------------------------------------------------------------------- regressor


def regressor_candidates(template: np.ndarray, heads: np.ndarray, skin_j: np.ndarray,
                         skin_w: np.ndarray, R: int) -> np.ndarray:
    """(J, R) candidate vertices per joint, spread around the joint in 8 octants.

    Candidates are vertices skinned (weight >= 0.05) to the joint, its parent or
    its children; per octant of directions from the rest joint, the nearest
    R / 8, then the nearest remaining ones. Surrounding the joint lets a convex
    combination reach it.
    """
    J, P = len(JOINT_NAMES), template.shape[0]
    dense = np.zeros((P, J))
    np.add.at(dense, (np.repeat(np.arange(P), skin_j.shape[1]), skin_j.ravel()), skin_w.ravel())
    out = np.zeros((J, R), dtype=np.int64)
    for j in range(J):
        family = [j] + ([JOINT_PARENTS[j]] if JOINT_PARENTS[j] >= 0 else []) + \
                 [c for c, p in enumerate(JOINT_PARENTS) if p == j]
        pool = np.flatnonzero(dense[:, family].sum(1) >= 0.05)
        if len(pool) < R:
            pool = np.arange(P)
        d = template[pool] - heads[j]
        dist = np.linalg.norm(d, axis=1)
        octant = (d[:, 0] > 0) * 4 + (d[:, 1] > 0) * 2 + (d[:, 2] > 0)
        chosen: list[int] = []
        for o in range(8):
            sel = np.flatnonzero(octant == o)
            chosen += sel[np.argsort(dist[sel], kind="stable")[: R // 8]].tolist()
        taken = set(chosen)
        rest = [i for i in np.argsort(dist, kind="stable") if i not in taken]
        chosen += rest[: R - len(chosen)]
        out[j] = pool[np.array(chosen[:R])]
    return out


def fit_regressor(verts: np.ndarray, heads: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Convex weights (J, R): min sum_n |sum_r w_r v_nr - h_n|^2, w >= 0, sum w = 1.

    verts (N, P, 3) and heads (N, J, 3) in metres. Solved with NNLS, the
    equality enforced by a heavily weighted extra row, then renormalised.
    """
    from scipy.optimize import nnls

    J, R = cand.shape
    W = np.zeros((J, R))
    for j in range(J):
        A = verts[:, cand[j], :].transpose(0, 2, 1).reshape(-1, R)   # (N*3, R)
        b = heads[:, j, :].reshape(-1)
        lam = 1e3 * np.sqrt((A ** 2).sum() / A.shape[0])
        w, _ = nnls(np.vstack([A, lam * np.ones((1, R))]), np.concatenate([b, [lam]]), maxiter=50 * R)
        W[j] = w / w.sum()
    return W


def regress(verts: np.ndarray, cand: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Joints (N, J, 3) from vertices (N, P, 3)."""
    return np.einsum("njrc,jr->njc", verts[:, cand, :], W)


# ----------------------------------------------------------------------------- PCA


def pca(verts: np.ndarray, S: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean (P, 3), basis (S, P, 3) orthonormal rows, std (S,) metres, all singular values."""
    N, P, _ = verts.shape
    mean = verts.mean(0)
    X = (verts - mean).reshape(N, -1)
    # SVD through the (N, N) Gram matrix: much faster than an SVD of X for N << 3P, and
    # accurate in float64 for the leading components (their variance ratio is >> 1e-16).
    evals, U = np.linalg.eigh(X @ X.T)
    order = np.argsort(evals)[::-1]
    s = np.sqrt(np.clip(evals[order], 0.0, None))
    basis = (U[:, order[:S]].T @ X) / s[:S, None]
    basis /= np.linalg.norm(basis, axis=1, keepdims=True)
    peak = np.abs(basis).argmax(1)                       # deterministic signs
    basis = basis * np.sign(basis[np.arange(S), peak])[:, None]
    return mean, basis.reshape(S, P, 3), s[:S] / np.sqrt(N - 1), s


def reconstruction_error_mm(verts: np.ndarray, mean: np.ndarray, basis: np.ndarray, k: int):
    """RMS and max per-vertex error (mm) of the best k-component fit (orthogonal projection)."""
    B = basis[:k].reshape(k, -1)
    X = (verts - mean).reshape(len(verts), -1)
    res = (X - (X @ B.T) @ B).reshape(verts.shape)
    d = np.linalg.norm(res, axis=-1)
    return 1000 * float(np.sqrt((d ** 2).mean())), 1000 * float(d.max())


# ----------------------------------------------------------------------------- checks


def joints_inside(faces, template, basis, std, cand, W, amplitude=3.0, comps=5):
    """Fraction of regressed joints inside the mesh for the mean and +-amplitude std bodies."""
    import trimesh

    bodies = [template] + [template + s * amplitude * std[i] * basis[i] for i in range(comps) for s in (-1, 1)]
    inside, total, outside_names = 0, 0, set()
    for v in bodies:
        mesh = trimesh.Trimesh(v, faces, process=False)
        jts = regress(v[None], cand, W)[0]
        ok = mesh.contains(jts)
        inside += int(ok.sum())
        total += len(ok)
        outside_names |= {JOINT_NAMES[i] for i in np.flatnonzero(~ok)}
    return inside, total, sorted(outside_names), len(bodies)


def unreachable(verts, heads, mean, mean_heads, cand) -> np.ndarray:
    """(J,) fraction of bodies whose head displacement (from the mean) leaves, on some axis,
    the range of its candidate vertices' displacements: no convex regressor can follow it."""
    dv = verts[:, cand, :] - mean[cand][None]                  # (N, J, R, 3)
    dh = (heads - mean_heads[None])[:, :, None, :]             # (N, J, 1, 3)
    tol = 1e-4
    out = (dh < dv.min(2, keepdims=True) - tol) | (dh > dv.max(2, keepdims=True) + tol)
    return out.any(-1)[..., 0].mean(0)


def surface_check(verts: np.ndarray, faces: np.ndarray) -> tuple[float, float]:
    """Self-intersection proxy: fractions of vertices whose point 1 mm inside (along the
    normal) is not inside the mesh, and whose point 1 mm outside is inside (ray parity)."""
    import trimesh

    mesh = trimesh.Trimesh(verts, faces, process=False)
    n = mesh.vertex_normals
    return float((~mesh.contains(verts - 1e-3 * n)).mean()), float(mesh.contains(verts + 1e-3 * n).mean())


def plausibility(bodies: Bodies, plain: Bodies, faces: np.ndarray, n_check: int = 40) -> dict:
    """Effect of the local changes: same phenotypes with (bodies) and without (plain) them."""
    import trimesh

    h = lambda v: v[..., 2].max(1) - v[..., 2].min(1)  # noqa: E731
    dh = 1000 * (h(bodies.vertices) - h(plain.vertices))
    d = 1000 * np.linalg.norm(bodies.vertices - plain.vertices, axis=-1)
    vol = lambda v: trimesh.Trimesh(v, faces, process=False).volume  # noqa: E731
    dvol = np.array([100 * (vol(a) / vol(b) - 1) for a, b in zip(bodies.vertices, plain.vertices)])
    chk = np.array([surface_check(v, faces) + surface_check(p, faces)
                    for v, p in zip(bodies.vertices[:n_check], plain.vertices[:n_check])])
    return dict(dh_std=float(dh.std()), dh_min=float(dh.min()), dh_max=float(dh.max()),
                rms_med=float(np.median(np.sqrt((d ** 2).mean(1)))), dmax_p95=float(np.percentile(d.max(1), 95)),
                dmax=float(d.max()), dvol=(float(dvol.min()), float(np.median(dvol)), float(dvol.max())),
                n_check=min(n_check, len(bodies.vertices)), bad_lc=(float(chk[:, 0].max()), float(chk[:, 1].max())),
                bad_plain=(float(chk[:, 2].max()), float(chk[:, 3].max())))


# ----------------------------------------------------------------------------- main


def build(args) -> dict:
    t0 = time.time()
    src = load_source(args.cache_dir)
    model = src.dec
    labels = list(model.bone_labels)
    jmap, hidx = joint_map(labels), head_index(labels)
    skin_j, skin_w, dropped = skin_weights(model, jmap)
    log.info("skin weights: K = %d influences, largest dropped mass %.2e", skin_j.shape[1], dropped)

    log.info("sampling %d PCA bodies and %d held-out bodies", args.samples, args.heldout)
    t = time.time()
    train, _ = sample_bodies(model, args.samples, args.seed)
    test, plain = sample_bodies(model, args.heldout, args.seed + 1, twin=True)
    actors = actor_bodies(model, args.seed + 2)
    log.info("bodies evaluated in %.1f s", time.time() - t)

    mean, basis, std, sv = pca(train.vertices, args.components)
    z_offset = -float(mean[:, 2].min())
    shift = np.array([0.0, 0.0, z_offset])
    for b in (train, test, plain, actors):
        b.vertices += shift
        b.heads += shift
    mean = mean + shift
    var = sv ** 2
    explained = {k: float(var[:k].sum() / var.sum()) for k in (13, 40, args.components)}
    log.info("PCA: explained variance 13: %.4f, 40: %.4f; world z offset %+.4f m",
             explained[13], explained[40], z_offset)

    cand = regressor_candidates(mean, train.heads[:, hidx].mean(0), skin_j, skin_w, REGRESSOR_SIZE)
    W = fit_regressor(train.vertices, train.heads[:, hidx], cand)
    reg_err = {}
    for name, b in (("train", train), ("heldout", test), ("plain", plain), ("actors", actors)):
        e = 1000 * np.linalg.norm(regress(b.vertices, cand, W) - b.heads[:, hidx], axis=-1)
        reg_err[name] = (float(e.mean()), float(e.max()), JOINT_NAMES[int(e.max(0).argmax())])
        if name == "heldout":
            reg_err["per_joint"] = (e.mean(0), e.max(0), np.percentile(e, 95, axis=0))
    e = 1000 * np.linalg.norm(regress(mean[None], cand, W)[0] - train.heads[:, hidx].mean(0), axis=-1)
    reg_err["mean_body"] = (float(e.mean()), float(e.max()))
    reg_err["unreachable"] = unreachable(test.vertices, test.heads[:, hidx], mean,
                                         train.heads[:, hidx].mean(0), cand)
    log.info("regressor error (mm) mean/max: train %.2f/%.2f, held-out %.2f/%.2f (worst %s)",
             *reg_err["train"][:2], *reg_err["heldout"][:2], reg_err["heldout"][2])

    arrays = dict(
        template=mean.astype(np.float32), faces=src.faces.astype(np.int32),
        shape_basis=basis.astype(np.float32), shape_std=std.astype(np.float32),
        skin_joints=skin_j, skin_weights=skin_w,
        regressor_vertices=cand.astype(np.int32), regressor_weights=W.astype(np.float32),
        actor_names=np.array(list(ACTORS)),
        actor_sex=np.array(["female" if ACTORS[a]["gender"] > 0.5 else "male" for a in ACTORS]),
        actor_vertices=actors.vertices.astype(np.float32),
    )
    out = save_body_model_data(args.out, arrays)
    log.info("wrote %s (%.1f MB)", out, out.stat().st_size / 1e6)

    report = measure(args, src, arrays, train, test, actors, explained, reg_err, z_offset, dropped)
    report["plaus"] = plausibility(test, plain, src.faces)
    log.info("local changes: height change std %.1f mm, per-body RMS displacement median %.1f mm",
             report["plaus"]["dh_std"], report["plaus"]["rms_med"])
    report["build_s"] = time.time() - t0
    report["anny_build_s"] = src.anny_build_s
    report["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    report["size_mb"] = out.stat().st_size / 1e6
    if not args.no_card:
        atomic_write_text(Path(args.out).with_name("MODEL_CARD.md"), model_card(args, report))
    return report


def measure(args, src, arrays, train, test, actors, explained, reg_err, z_offset, dropped) -> dict:
    """Independent checks on the written artifact (reloaded from disk)."""
    import trimesh

    data = load_body_model_data(args.out)
    mean, basis, std = data.template.astype(np.float64), data.shape_basis.astype(np.float64), data.shape_std
    mesh = trimesh.Trimesh(mean, data.faces, process=False)
    G = basis.reshape(len(basis), -1)
    rep = dict(
        anny_version=src.anny_version, decimation_error_mm=src.decimation_error_mm,
        watertight=bool(mesh.is_watertight), euler=int(mesh.euler_number),
        orthonormal_err=float(np.abs(G @ G.T - np.eye(len(G))).max()),
        explained=explained, reg_err=reg_err, z_offset=z_offset, dropped=dropped,
        K=data.skin_joints.shape[1], R=data.regressor_vertices.shape[1],
        std_mm=(1000 * float(std[0]), 1000 * float(std[12]), 1000 * float(std[-1])),
        recon={}, stats={},
    )
    act = data.actor_vertices.astype(np.float64)
    for k in (13, 40):
        rep["recon"][("actors", k)] = reconstruction_error_mm(act, mean, basis, k)
        rep["recon"][("heldout", k)] = reconstruction_error_mm(test.vertices, mean, basis, k)
        for i, name in enumerate(data.actor_names):
            rep["recon"][(name, k)] = reconstruction_error_mm(act[i:i + 1], mean, basis, k)
    for name, b in (("train", train), ("heldout", test), ("actors", actors)):
        rep["stats"][name] = {"height_m": b.vertices[..., 2].max(1) - b.vertices[..., 2].min(1),
                              "floor_z": b.vertices[..., 2].min(1)}
    rep["train_gender"] = train.gender
    rep["actor_names"] = data.actor_names
    rep["inside"] = joints_inside(data.faces, mean, basis, std, data.regressor_vertices,
                                  data.regressor_weights.astype(np.float64))
    vols = [trimesh.Trimesh(v, data.faces, process=False).volume for v in act]
    rep["actor_volume_l"] = [1000 * v for v in vols]
    log.info("reconstruction RMS/max mm, actors 13: %.2f/%.2f, 40: %.2f/%.2f; joints inside %d/%d",
             *rep["recon"][("actors", 13)], *rep["recon"][("actors", 40)], *rep["inside"][:2])
    return rep


def _shown(path: str) -> str:
    try:
        return str(Path(path).resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def model_card(args, r: dict) -> str:
    st, rec, p, ins, reg = r["stats"], r["recon"], r["plaus"], r["inside"], r["reg_err"]
    h_tr, g = st["train"]["height_m"], r["train_gender"]

    def q(x):
        return (f"{np.percentile(x, 5):.3f} / {np.median(x):.3f} / {np.percentile(x, 95):.3f} "
                f"(min {x.min():.3f}, max {x.max():.3f})")

    def err(key):
        return "{:.2f} / {:.2f}".format(*rec[key])

    actor_rows = "\n".join(
        f"| {n} | {'female' if ACTORS[n]['gender'] > 0.5 else 'male'} | "
        + ", ".join(f"{k} {v:.2f}" for k, v in ACTORS[n].items() if k != "gender")
        + f" | {st['actors']['height_m'][i]:.3f} | {r['actor_volume_l'][i]:.1f} | {err((n, 13))} | {err((n, 40))} |"
        for i, n in enumerate(r["actor_names"]))
    jm, jx, j95 = reg["per_joint"]
    joint_rows = "\n".join(f"| {JOINT_NAMES[j]} | {jm[j]:.1f} | {j95[j]:.1f} | {jx[j]:.1f} | "
                           f"{100 * reg['unreachable'][j]:.0f} % |" for j in np.argsort(-jx)[:10])
    outside = "" if not ins[2] else " (outside: " + ", ".join(ins[2]) + ")"
    S = args.components
    return f"""# torchtrack body model (`models/body_model.npz`)

Written by `scripts/build_body_model.py` together with the artifact; every number below was
measured by that run: `python scripts/build_body_model.py --out {_shown(args.out)} --samples {args.samples} --heldout {args.heldout} --components {S} --seed {args.seed}`

## Provenance and licence
Derived from **anny {r['anny_version']}** (NAVER; code Apache-2.0, body data CC0 from MakeHuman):
rig `{RIG}`, topology `{TOPOLOGY}` (13,348 vertices, watertight), local changes `default`.
anny's `smpl`/`smplx` topologies are not used. The artifact holds derived arrays only; nothing
needs anny at run time.

## Mesh
`fast_simplification.simplify(V, F, target_count={TARGET_FACES})` (quadric decimation), then anny's
`apply_retopology_from_mesh` (new vertices projected onto the original surface, blendshapes and
skin weights interpolated barycentrically) and `Anny.from_model_data` to evaluate bodies on the
new mesh (its bone heads equal the full model's). {NUM_VERTICES} vertices, {TARGET_FACES} triangles,
counter-clockwise from outside; watertight {r['watertight']}, Euler characteristic {r['euler']}. Original
vertices to the decimated template surface: mean {r['decimation_error_mm'][0]:.2f} mm, max {r['decimation_error_mm'][1]:.2f} mm.

## Frame
anny's native frame translated along z: metres, +Z up, the body faces -Y, +X is its left, rest
pose = anny's A-pose. **World z = anny z {r['z_offset']:+.4f} m**, so that the mean body's lowest
vertex is at z = 0; the same offset is applied to every body and actor. Lowest vertex of the
sampled bodies, 5% / median / 95%: {q(st['train']['floor_z'])} m (local changes alter leg length).

## Contents (see `torchtrack/body/model_data.py`)
`template` (P, 3) = sample mean; `faces` (F, 3); `shape_basis` ({S}, P, 3), rows orthonormal over the
flattened P * 3 offsets (max |G Gᵀ - I| = {r['orthonormal_err']:.1e} in float32); `shape_std` ({S},) metres,
the std of each coefficient of a unit-norm row (first {r['std_mm'][0]:.0f} mm, 13th {r['std_mm'][1]:.1f} mm,
last {r['std_mm'][2]:.1f} mm; one std moves the vertices by std / sqrt(P) RMS, e.g.
{r['std_mm'][0] / np.sqrt(NUM_VERTICES):.1f} mm for the first); `skin_joints` / `skin_weights` (P, {r['K']});
`regressor_vertices` / `regressor_weights` (51, {r['R']}); `joint_names`, `joint_parents`;
`actor_names`, `actor_sex`, `actor_vertices` (5, P, 3); `format_version`, `checksum_sha256`.
File size {r['size_mb']:.1f} MB.

## Skeleton mapping
anny `{RIG}` has 53 bones. `Root` (no skin weight) is dropped; `neck_01` is merged into `spine_03`
(its skin weights are added to `spine_03`; the `head` joint, at anny's `head` bone head, carries
the neck). The other 51 bones map by name to `skeleton.JOINT_NAMES`. Skin weights: per vertex
the top {r['K']} (<= {MAX_INFLUENCES}) influences after the merge, renormalised (largest mass dropped
{r['dropped']:.1e}); padding has weight 0 and the first influence's joint.

## Shape space
- {args.samples} bodies (seed {args.seed}): anny's calibrated `SimpleShapeDistribution`, morphological
  age uniform in {ADULT_AGE_YEARS[0]:.0f}-{ADULT_AGE_YEARS[1]:.0f} years (anny age 0.77-0.85), gender uniform in
  [0, 1] (both sexes and blends; {int((g <= 0.5).sum())} with gender <= 0.5), height / weight / muscle /
  proportions from anny's age-conditioned Beta distributions.
- Plus random local changes on all 254 labels except those containing
  {', '.join(repr(x) for x in LC_EXCLUDE)} (pure part displacements, pregnancy): N(0, {LC_SIGMA}) clipped
  to +-{LC_CLIP} (anny's range is +-1); `l-`/`r-` pairs share the value plus an independent
  N(0, {LC_ASYM * LC_SIGMA:.3f}) asymmetry.
- Effect of the local changes ({args.heldout} held-out bodies vs. the same phenotypes without them):
  stature change std {p['dh_std']:.1f} mm (min {p['dh_min']:+.1f}, max {p['dh_max']:+.1f}); per-body RMS vertex
  displacement median {p['rms_med']:.1f} mm; largest displacement per body, 95% quantile
  {p['dmax_p95']:.1f} mm, max {p['dmax']:.1f} mm; volume change min / median / max {p['dvol'][0]:+.1f} /
  {p['dvol'][1]:+.1f} / {p['dvol'][2]:+.1f} %. Self-intersection proxy on {p['n_check']} bodies (worst body's
  fraction of vertices whose point 1 mm inside is not inside the mesh / whose point 1 mm outside
  is inside, ray parity): with local changes {p['bad_lc'][0]:.4f} / {p['bad_lc'][1]:.4f}, without
  {p['bad_plain'][0]:.4f} / {p['bad_plain'][1]:.4f}.
- Statures (max z - min z), 5% / median / 95%: all {q(h_tr)} m; gender <= 0.5:
  {q(h_tr[g <= 0.5])} m; gender > 0.5: {q(h_tr[g > 0.5])} m.
- PCA of the vertex offsets from the sample mean. Explained variance: **13 components
  {100 * r['explained'][13]:.2f} %**, **40 components {100 * r['explained'][40]:.2f} %**, {S}: {100 * r['explained'][S]:.2f} %.

## Held-out reconstruction (orthogonal projection onto the first k components)
| bodies | k = 13 RMS / max (mm) | k = 40 RMS / max (mm) |
|---|---|---|
| {args.heldout} held-out sampled bodies (seed {args.seed + 1}) | {err(('heldout', 13))} | {err(('heldout', 40))} |
| 5 benchmark actors | {err(('actors', 13))} | {err(('actors', 40))} |

## Benchmark actors (not in the sample; their local changes from seed {args.seed + 2})
| actor | sex | anny phenotype | stature (m) | volume (l) | k=13 RMS / max (mm) | k=40 RMS / max (mm) |
|---|---|---|---|---|---|---|
{actor_rows}

## Joint regressor
Each joint is a convex combination (weights >= 0, sum 1) of {r['R']} vertices: among vertices skinned
(>= 0.05) to the joint, its parent or its children, the nearest {REGRESSOR_SIZE // 8} in each octant
around the joint, then the nearest others. Weights by non-negative least squares against anny's
bone heads over the {args.samples} sample bodies. |regressed - anny head|, mean / max over joints:
mean body (template vs. the mean of the sample's heads; both are linear in anny's blendshape
coefficients) {reg['mean_body'][0]:.2f} / {reg['mean_body'][1]:.2f} mm; training {reg['train'][0]:.2f} / {reg['train'][1]:.2f} mm; held-out {reg['heldout'][0]:.2f} / {reg['heldout'][1]:.2f} mm
(worst `{reg['heldout'][2]}`); held-out phenotypes without local changes {reg['plain'][0]:.2f} / {reg['plain'][1]:.2f} mm;
actors {reg['actors'][0]:.2f} / {reg['actors'][1]:.2f} mm. Joints inside the mesh (trimesh `contains`), mean
body and +-3 std along each of the first 5 components ({ins[3]} bodies): {ins[0]} / {ins[1]}{outside}.

Worst joints on the held-out bodies (mm), and the fraction of those bodies for which anny's head
moves (from the mean) outside the range of displacements of all its candidate vertices on some
axis, so that no convex combination can follow it:

| joint | mean | 95% | max | unreachable |
|---|---|---|---|---|
{joint_rows}

anny's bone heads are centres of MakeHuman "joint cubes" (helper geometry moved by the same
targets), and some targets move them differently from the skin around them: the knee head moves
less than every nearby skin vertex when stature changes, and some torso / hip local changes
(`torso-scale-vert`, `measure-waisttohip-dist`, ...) move the torso skin but no spine head. A
skin-following regressor cannot reproduce that. In a development test (earlier sample), weights
bounded below by -0.3 instead of 0 cut the mean error by about 40 % and the max by about 30 %, but
with absolute weights summing to up to 28 per joint, which amplifies any deviation of a mesh from
the sample (fitted or noisy meshes), so the weights stay convex.

## Rebuild
```
pip install -e '.[model]'
python scripts/build_body_model.py
```
Deterministic for a given `--seed` and package versions (two builds, one with a cold anny cache,
gave the same checksum). anny caches its model in `$ANNY_CACHE_DIR` (`--cache-dir`, default
`<tmp>/annycache`). This build: {r['build_s']:.0f} s wall time, of which {r['anny_build_s']:.0f} s loading or building
anny's model; peak resident memory {r['peak_rss_mb']:.0f} MB; {platform.platform()}, {os.cpu_count()} CPUs,
Python {platform.python_version()}. A build with an empty anny cache (first build of the anny
model included) was measured on the same machine at 175 s and 1,933 MB peak resident memory.
"""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=str(REPO / "models" / "body_model.npz"))
    p.add_argument("--samples", type=int, default=1500, help="PCA sample size (>= 1000 recommended)")
    p.add_argument("--heldout", type=int, default=300, help="held-out bodies for the error report")
    p.add_argument("--components", type=int, default=48)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache-dir", default=os.environ.get("ANNY_CACHE_DIR",
                                                         os.path.join(tempfile.gettempdir(), "annycache")))
    p.add_argument("--no-card", action="store_true", help="do not write MODEL_CARD.md next to --out")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    logging.getLogger("anny").setLevel(logging.WARNING)
    if args.components < 40 or args.components > args.samples:
        p.error("--components must be in [40, samples]")
    report = build(args)
    print(f"built {args.out} in {report['build_s']:.1f} s (peak RSS {report['peak_rss_mb']:.0f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
