import math

import numpy as np
import pytest
import torch

from torchtrack.body import skeleton as sk
from torchtrack.errors import TorchtrackError
from torchtrack.synth import motions as mo
from torchtrack.synth.actors import benchmark_actor
from torchtrack.synth.primitives import CLASS_PRIMITIVES

SECONDS = 8.0
# Largest per-frame change of any rotational DoF (rad) at 30 fps, per class: D3 is fast by design.
MAX_STEP = {"D1": 0.12, "D2": 0.25, "D3": 0.5, "D4": 0.3}


@pytest.fixture(scope="module")
def library(body_model):
    return {d: mo.generate_motion(d, SECONDS, 3, model=body_model) for d in mo.MOTION_CLASSES}


def _feet(joints):
    idx = [sk.JOINT_NAMES.index(n) for n in mo.FOOT_JOINTS]
    return joints[:, idx]


def test_classes_and_primitives_documented():
    assert list(mo.MOTION_CLASSES) == ["D1", "D2", "D3", "D4"]
    from torchtrack.synth import primitives
    for d, prims in CLASS_PRIMITIVES.items():
        assert set(mo.MOTION_CLASSES[d].primitives) == set(prims)
        for name in prims:
            assert f"{d}     {name}" in primitives.__doc__, name


@pytest.mark.parametrize("difficulty", ["D1", "D2", "D3", "D4"])
def test_within_limits_and_smooth(library, difficulty):
    m = library[difficulty]
    assert m.poses.shape == (round(SECONDS * 30), 31) and m.fps == 30.0
    assert len(m.labels) == m.num_frames and m.lift.shape == (m.num_frames,)
    lo, hi = sk.dof_limits()
    assert bool(((m.poses >= lo) & (m.poses <= hi)).all())
    step = (m.poses[1:] - m.poses[:-1]).abs()
    assert float(step[:, 3:].max()) < MAX_STEP[difficulty]
    assert float(step[:, :3].max()) < 0.08          # pelvis: < 2.4 m/s
    accel = (m.poses[2:] - 2 * m.poses[1:-1] + m.poses[:-2]).abs()
    assert float(accel[:, 3:].max()) < 0.6 * MAX_STEP[difficulty]
    # every class actually moves, and more than one primitive appears
    assert float(m.poses[:, 3:].std(0).max()) > math.radians(10)
    assert len({s[0] for s in m.segments()} - {"neutral"}) >= 2


def test_deterministic_and_takes_differ(body_model):
    a = mo.generate_motion("D2", 3.0, 11, model=body_model)
    b = mo.generate_motion("D2", 3.0, 11, model=body_model)
    assert torch.equal(a.poses, b.poses) and a.labels == b.labels
    lib1 = mo.motion_library(1, seconds_per_class=3.0, seed=0, model=body_model)
    lib2 = mo.motion_library(2, seconds_per_class=3.0, seed=0, model=body_model)
    for d in mo.MOTION_CLASSES:
        assert lib1[d].seed != lib2[d].seed
        diff = (lib1[d].poses[:, 3:] - lib2[d].poses[:, 3:]).abs().mean()
        assert float(diff) > math.radians(2), d


def test_grounding_matches_skinned_feet(body_model, library):
    """The lowest foot joint stands at its rest height above z = 0, plus the lift (jumps);
    checked with joints from full skinning (BodyModel.pose_rest), not the joints-only FK."""
    for d in ("D2", "D3", "D4"):
        m = library[d]
        with torch.no_grad():
            out = body_model.pose_rest(body_model.template[None], m.poses[::5], normals=False)
        rest = body_model.rest_joints(body_model.template[None])
        floor = body_model.template[:, 2].min()
        clearance = (_feet(out.joints)[..., 2] - (_feet(rest)[..., 2] - floor)).min(1).values
        torch.testing.assert_close(clearance, m.lift[::5], atol=1e-4, rtol=0)
    assert float(library["D3"].lift.max()) > 0.1   # jumps leave the floor
    assert float(library["D1"].lift.abs().max()) < 1e-6


def test_planted_feet_do_not_slide(body_model):
    for prim, side in (("squat", None), ("leg_raise_side", "stance")):
        m = mo.generate_motion("D2", 4.0, 1, model=body_model, primitives=(prim,))
        assert set(m.labels) == {"neutral", prim}
        joints, _ = mo.posed_joints(body_model, body_model.template, m.poses)
        feet = _feet(joints)[..., :2]          # (T, 4, 2): ankle and ball of both feet
        moved = (feet - feet[:1]).norm(dim=-1)  # horizontal drift from the first frame
        if side is None:
            assert float(moved.max()) < 0.015, prim
        else:  # one foot is lifted; the other carries the body and stays put
            assert float(moved.view(-1, 2, 2).amax(2).min(1).values.max()) < 0.015, prim
    with pytest.raises(TorchtrackError, match="has primitives"):
        mo.generate_motion("D2", 1.0, 0, model=body_model, primitives=("jump",))


def test_reground_for_actor(body_model, library):
    actor = benchmark_actor(body_model, "F2")  # sole 2 cm below z = 0 at rest
    m = library["D4"]
    q = mo.ground_poses(body_model, actor.rest_vertices, m.poses, m.lift)
    torch.testing.assert_close(mo.lift_of(body_model, actor.rest_vertices, q), m.lift, atol=1e-5, rtol=0)
    verts = body_model.pose_rest(actor.rest_vertices[None], q[:1], normals=False).vertices
    assert abs(float(verts[0, :, 2].min())) < 0.01  # soles on the floor in the first (standing) frame


def test_keytrack_pchip_stays_within_keys():
    k = mo.KeyTrack(np.zeros(len(mo.CHANNELS)))
    k.key(0.5, "a", shoulder_l_flex=90)
    k.key(0.2, "a", shoulder_l_flex=10)
    k.key(0.4, "a", shoulder_l_flex=100)
    values, labels = k.sample(30, 30)
    i = sk.dof_index("shoulder_l_flex")
    assert values[:, i].min() >= -1e-12 and values[:, i].max() <= math.radians(100) + 1e-12
    assert labels[0] == "neutral" and labels[-1] == "a"
    np.testing.assert_allclose(values[15, i], math.radians(90), atol=1e-12)  # a key lands on frame 15
    with pytest.raises(ValueError):
        k.key(0.0, "b")


def test_motion_save_load(tmp_path, library):
    m = library["D1"]
    path = m.save(tmp_path / "d1.motion.npz")
    m2 = mo.Motion.load(path)
    assert torch.equal(m.poses, m2.poses) and m.labels == m2.labels and m2.seed == m.seed
    with pytest.raises(TorchtrackError):
        mo.generate_motion("D9", 1.0, 0)
