"""Per-joint confidence: vertex evidence on constructed depth images, the logistic fit, the tracked run."""

import numpy as np
import pytest
import torch

from torchtrack.body import skeleton as sk
from torchtrack.export import joint_confidence as jc


@pytest.fixture(scope="module")
def scene(body_model, m1, export_camera):
    """The M1 mesh standing 2.6 m from the camera and its own rendered depth (no noise)."""
    from torchtrack.body import poses
    from torchtrack.sensor.render import render_depth

    with torch.no_grad():
        out = body_model.pose_rest(m1.rest_vertices[None], poses.calibration_pose())
    depth = render_depth(out.vertices, body_model.faces, export_camera).depth[0]
    return out.vertices[0], out.normals[0], depth


def _fractions(cats):
    return {c: float((cats == i).float().mean()) for i, c in enumerate(jc.CATEGORIES)}


def test_a_mesh_against_its_own_depth_is_explained_where_it_faces_the_camera(scene, export_camera):
    v, n, depth = scene
    cats = jc.vertex_categories(depth, export_camera, v, n)[0]
    cam = export_camera.position.float()
    facing = ((v - cam) * n).sum(-1) < 0
    f = _fractions(cats[facing])
    assert f["explained"] > 0.85 and f["contradicted"] < 0.02 and f["outside"] == 0.0
    assert (cats[~facing] == jc.CATEGORIES.index("hidden")).all()


def test_occluded_contradicted_missing_and_outside(scene, export_camera):
    v, n, depth = scene
    cats = lambda d, cam=export_camera: _fractions(jc.vertex_categories(d, cam, v, n)[0])  # noqa: E731
    front = ((v - export_camera.position.float()) * n).sum(-1) < 0
    share = float(front.float().mean())
    assert cats(torch.full_like(depth, 1.0))["occluded"] == pytest.approx(share)  # a wall 1 m away
    assert cats(torch.full_like(depth, 6.0))["contradicted"] == pytest.approx(share)  # nothing there
    assert cats(torch.zeros_like(depth))["missing"] == pytest.approx(share)
    T = export_camera.T_cam_from_world.clone()
    T[0, 3] += 5.0  # the camera shifted 5 m sideways: the body is off the image
    assert cats(depth, export_camera.with_extrinsics(T))["outside"] == 1.0


def test_region_fractions_sum_to_one_and_follow_the_skin_weights(body_model):
    W = jc.region_weights(body_model)
    P = body_model.num_vertices
    cats = torch.zeros(1, P, dtype=torch.long)
    left = body_model.template[:, 0] > 0
    cats[0, left] = jc.CATEGORIES.index("occluded")
    fr = jc.region_fractions(cats, W)
    assert torch.allclose(fr.sum(-1), torch.ones(1, sk.NUM_JOINTS, 2, dtype=fr.dtype), atol=1e-6)
    hand_l, hand_r = sk.JOINT_NAMES.index("hand_l"), sk.JOINT_NAMES.index("hand_r")
    occ = jc.CATEGORIES.index("occluded")
    assert fr[0, hand_l, 0, occ] == pytest.approx(1.0, abs=1e-6) and fr[0, hand_r, 0, occ] == 0.0


def test_logistic_fit_recovers_known_coefficients():
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.normal(size=(20000, 3)), np.ones((20000, 1))], 1)
    c = np.array([1.5, -2.0, 0.5, 0.3])
    y = (rng.random(20000) < 1 / (1 + np.exp(-X @ c))).astype(float)
    assert np.allclose(jc.fit_logistic(X, y), c, atol=0.08)


def test_confidence_is_high_on_a_well_explained_frame_and_zero_when_lost(body_model, scene, export_camera):
    v, _, depth = scene
    conf = jc.joint_confidence(body_model, depth, export_camera, v, [0.95])
    assert conf.shape == (1, sk.NUM_JOINTS) and ((conf >= 0) & (conf <= 1)).all()
    assert float(conf[0, list(sk.EVAL_JOINT_INDICES)].min()) > 0.8
    far = jc.joint_confidence(body_model, torch.full_like(depth, 6.0), export_camera, v, [0.95])
    assert (far < conf).all()
    lost = jc.joint_confidence(body_model, depth, export_camera, v, [0.95], lost=[True])
    assert (lost == 0).all()


def test_tracked_run_writes_joint_confidence_to_npz_and_csv(tracked):
    out, res = tracked
    c = res["joint_confidence"]
    assert c.shape == (len(res["frames"]), sk.NUM_JOINTS) and np.isfinite(c).all()
    assert ((c >= 0) & (c <= 1)).all() and c[:, list(sk.EVAL_JOINT_INDICES)].mean() > 0.8
    lines = (out / "joints.csv").read_text().splitlines()
    head = lines[0].split(",")
    assert head[-sk.NUM_JOINTS:] == [f"conf_{n}" for n in sk.JOINT_NAMES]
    table = np.loadtxt(out / "joints.csv", delimiter=",", skiprows=1)
    assert np.allclose(table[:, -sk.NUM_JOINTS:], c, atol=1e-4)
