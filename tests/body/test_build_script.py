"""Tests of scripts/build_body_model.py (pure parts, no anny) and of the built artifact.

The anny-dependent end-to-end check is marked slow and skips without anny.
"""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
ARTIFACT = REPO / "models" / "body_model.npz"


def _script():
    spec = importlib.util.spec_from_file_location("build_body_model", REPO / "scripts" / "build_body_model.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("build_body_model", mod)   # dataclasses look the module up
    spec.loader.exec_module(mod)
    return mod


bb = _script()
from torchtrack.body.skeleton import JOINT_NAMES, JOINT_PARENTS  # noqa: E402

ANNY_BONES = ["Root"] + [n for n in JOINT_NAMES if n != "head"] + ["neck_01", "head"]


def test_joint_map_drops_root_and_merges_neck():
    jmap = bb.joint_map(ANNY_BONES)
    assert jmap[0] == -1
    assert jmap[ANNY_BONES.index("neck_01")] == JOINT_NAMES.index("spine_03")
    for b, name in enumerate(ANNY_BONES[1:], start=1):
        if name != "neck_01":
            assert JOINT_NAMES[jmap[b]] == name


def test_skin_weights_merge_truncate_and_pad():
    import torch

    rng = np.random.default_rng(0)
    P, B = 50, len(ANNY_BONES)
    idx = np.stack([rng.choice(np.arange(1, B), 6, replace=False) for _ in range(P)])
    w = rng.random((P, 6))
    w[:, 4:] = 0.0                                   # some zero influences -> padding
    w /= w.sum(1, keepdims=True)
    neck, sp3 = ANNY_BONES.index("neck_01"), ANNY_BONES.index("spine_03")
    idx[0, :2] = [neck, sp3]
    fake = types.SimpleNamespace(vertex_bone_indices=torch.as_tensor(idx), vertex_bone_weights=torch.as_tensor(w))
    jmap = bb.joint_map(ANNY_BONES)
    sj, sw, dropped = bb.skin_weights(fake, jmap)
    # reference: dense accumulation with a plain loop
    dense = np.zeros((P, len(JOINT_NAMES)))
    for p in range(P):
        for k in range(6):
            dense[p, jmap[idx[p, k]]] += w[p, k]
    back = np.zeros_like(dense)
    for p in range(P):
        for k in range(sj.shape[1]):
            back[p, sj[p, k]] += sw[p, k]
    np.testing.assert_allclose(back, dense / dense.sum(1, keepdims=True), atol=1e-6)
    np.testing.assert_allclose(sw.sum(1), 1.0, atol=1e-6)
    assert dropped < 1e-12
    assert np.isclose(back[0, JOINT_NAMES.index("spine_03")], w[0, 0] + w[0, 1], atol=1e-6)
    assert np.all(sj[sw == 0] == np.broadcast_to(sj[:, :1], sj.shape)[sw == 0])


def test_pca_matches_numpy_svd():
    rng = np.random.default_rng(1)
    verts = rng.normal(size=(60, 40, 3)) * np.linspace(1, 0.01, 120).reshape(1, 40, 3)
    mean, basis, std, sv = bb.pca(verts, 10)
    X = (verts - verts.mean(0)).reshape(60, -1)
    _, s, Vt = np.linalg.svd(X, full_matrices=False)
    np.testing.assert_allclose(mean, verts.mean(0))
    np.testing.assert_allclose(std, s[:10] / np.sqrt(59), rtol=1e-9)
    np.testing.assert_allclose(np.abs(np.sum(basis.reshape(10, -1) * Vt[:10], 1)), 1.0, atol=1e-9)
    # projection error with all components of a rank-k sample is zero
    assert bb.reconstruction_error_mm(verts, mean, bb.pca(verts, 59)[1], 59)[1] < 1e-9


def test_fit_regressor_recovers_convex_weights():
    rng = np.random.default_rng(2)
    N, P, R = 80, 30, 8
    verts = rng.normal(size=(N, P, 3))
    cand = np.stack([rng.choice(P, R, replace=False) for _ in range(len(JOINT_NAMES))])
    W_true = rng.random((len(JOINT_NAMES), R)) * (rng.random((len(JOINT_NAMES), R)) > 0.4)
    W_true[:, 0] += 0.1
    W_true /= W_true.sum(1, keepdims=True)
    heads = np.einsum("njrc,jr->njc", verts[:, cand], W_true)
    W = bb.fit_regressor(verts, heads, cand)
    np.testing.assert_allclose(W, W_true, atol=1e-4)
    assert np.all(W >= 0) and np.allclose(W.sum(1), 1.0)


def test_local_changes_symmetric_clipped_and_excluded():
    import torch

    labels = ["l-foot-scale-incr", "r-foot-scale-incr", "torso-trans-up", "nose-volume-incr"]
    kw = bb.sample_local_changes(labels, 4000, torch.Generator().manual_seed(0))
    assert "torso-trans-up" not in kw
    l, r, n = kw["l-foot-scale-incr"], kw["r-foot-scale-incr"], kw["nose-volume-incr"]
    assert float(torch.stack([l, r, n]).abs().max()) <= bb.LC_CLIP
    assert float(torch.corrcoef(torch.stack([l, r]))[0, 1]) > 0.9        # shared value
    assert abs(float(torch.corrcoef(torch.stack([l, n]))[0, 1])) < 0.1   # independent labels
    assert abs(float(n.std()) - bb.LC_SIGMA) < 0.1 * bb.LC_SIGMA


@pytest.fixture(scope="module")
def artifact():
    if not ARTIFACT.exists():
        pytest.skip("models/body_model.npz not built")
    from torchtrack.body.model_data import load_body_model_data

    return load_body_model_data(ARTIFACT)


def test_artifact_mesh_frame_and_basis(artifact):
    import trimesh

    mesh = trimesh.Trimesh(artifact.template, artifact.faces, process=False)
    assert len(artifact.template) == 6449 and mesh.is_watertight and mesh.euler_number == 2
    assert mesh.volume > 0                                       # faces counter-clockwise from outside
    assert abs(float(artifact.template[:, 2].min())) < 1e-6      # mean body stands on z = 0
    ext = artifact.template.max(0) - artifact.template.min(0)
    assert 1.5 < ext[2] < 1.9 and ext[0] > ext[1]                # upright, A-pose wider than deep
    G = artifact.shape_basis.reshape(artifact.num_components, -1).astype(np.float64)
    np.testing.assert_allclose(G @ G.T, np.eye(len(G)), atol=1e-5)
    assert np.all(np.diff(artifact.shape_std) <= 0) and artifact.shape_std[-1] > 0


def test_artifact_joints_inside_and_ordered(artifact):
    import trimesh

    V = artifact.template.astype(np.float64)
    J = np.einsum("jrc,jr->jc", V[artifact.regressor_vertices], artifact.regressor_weights)
    assert trimesh.Trimesh(V, artifact.faces, process=False).contains(J).all()
    idx = {n: i for i, n in enumerate(JOINT_NAMES)}
    # anatomical order along z and left (+X) / right (-X)
    for a, b in [("head", "spine_03"), ("spine_03", "pelvis"), ("pelvis", "calf_l"), ("calf_l", "foot_l")]:
        assert J[idx[a], 2] > J[idx[b], 2] + 0.05
    assert J[idx["hand_l"], 0] > 0.3 and J[idx["hand_r"], 0] < -0.3
    # each joint's skin-weighted vertices lie near it (skin weights match the joint order)
    for j in range(len(JOINT_NAMES)):
        mask = (artifact.skin_weights * (artifact.skin_joints == j)).sum(1) > 0.5
        if mask.any() and JOINT_PARENTS[j] >= 0:
            d = np.linalg.norm(V[mask] - J[j], axis=1).min()
            assert d < 0.15, JOINT_NAMES[j]


def test_artifact_actors_held_out(artifact):
    assert artifact.actor_names == ("M1", "M2", "M3", "F1", "F2")
    assert artifact.actor_sex == ("male",) * 3 + ("female",) * 2
    B = artifact.shape_basis.reshape(artifact.num_components, -1).astype(np.float64)
    X = (artifact.actor_vertices - artifact.template).reshape(5, -1).astype(np.float64)
    res = np.linalg.norm(X - (X @ B.T) @ B, axis=1)
    assert np.all(res > 1e-4)                                   # not exactly in the PCA span
    h = artifact.actor_vertices[..., 2].max(1) - artifact.actor_vertices[..., 2].min(1)
    assert np.all((h > 1.45) & (h < 2.0)) and len(set(np.round(h, 2))) == 5


@pytest.mark.slow
def test_end_to_end_small_build(tmp_path):
    pytest.importorskip("anny")
    pytest.importorskip("fast_simplification")
    out = tmp_path / "bm.npz"
    assert bb.main(["--out", str(out), "--samples", "120", "--heldout", "40", "--components", "40"]) == 0
    from torchtrack.body.model_data import load_body_model_data

    data = load_body_model_data(out)
    assert data.num_components == 40 and (tmp_path / "MODEL_CARD.md").exists()
