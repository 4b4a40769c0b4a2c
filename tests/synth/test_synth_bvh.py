import math

import numpy as np
import pytest

from torchtrack.body import skeleton as sk
from torchtrack.errors import DataFileError
from torchtrack.synth import bvh
from torchtrack.synth.motions import generate_motion, posed_joints
from torchtrack.synth.retarget import SKELETON_MAPS, detect_map, import_bvh

CHAIN = """HIERARCHY
ROOT Hips
{
  OFFSET 1 2 3
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Knee
  {
    OFFSET 0 -10 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 0 0 5
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.1
0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 90 0
"""


def test_reader_conventions_closed_form():
    data = bvh.parse_bvh(CHAIN, "chain.bvh")
    assert data.names == ("Hips", "Knee", "Knee_end") and data.parents == (-1, 0, 1)
    assert data.motion.shape == (2, 9) and data.fps == pytest.approx(10.0)
    pos, rot = bvh.forward_kinematics(data)
    # frame 0: position channels replace the root offset; rest geometry
    np.testing.assert_allclose(pos[0], [[0, 0, 0], [0, -10, 0], [0, -10, 5]], atol=1e-12)
    # frame 1: root at (1,2,3) turned 90 deg about Z: (0,-10,0) -> (10,0,0); the knee then turns
    # 90 deg about its (rotated) Y: the end site (0,0,5) -> Rz(90) Ry(90) (0,0,5) = Rz(90) (5,0,0) = (0,5,0)
    np.testing.assert_allclose(pos[1, 1], [11, 2, 3], atol=1e-12)
    np.testing.assert_allclose(pos[1, 2], [11, 7, 3], atol=1e-12)
    np.testing.assert_allclose(rot[1, 0] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "YZX"])
def test_writer_fk_matches_body_model(tmp_path, body_model, order):
    m = generate_motion("D3", 2.0, 4, model=body_model)
    path = bvh.write_bvh(tmp_path / "m.bvh", body_model, m.poses, order=order)
    data = bvh.read_bvh(path)
    assert [n for n, j in zip(data.names, data.joints) if not j.is_end] == list(sk.JOINT_NAMES)
    pos, _ = bvh.forward_kinematics(data)
    pos = pos[:, [i for i, j in enumerate(data.joints) if not j.is_end]] / bvh.WRITER_UNITS_PER_METRE
    ours, _ = posed_joints(body_model, body_model.template, m.poses)
    np.testing.assert_allclose(pos @ bvh.OURS_TO_YUP, ours.double().numpy(), atol=2e-6)


def test_round_trip_import_within_1mm(tmp_path, body_model):
    """Write our motion as BVH, read it and retarget it onto the same body: joints within 1 mm."""
    m = generate_motion("D4", 1.0, 2, model=body_model)
    q = m.poses[::3].clone()  # 10 frames at 10 fps: wide pose changes per frame
    path = bvh.write_bvh(tmp_path / "rt.bvh", body_model, q, fps=10.0)
    assert detect_map(bvh.read_bvh(path)).name == "torchtrack"
    res = import_bvh(path, body_model, fps=10.0, align_heading=False, recenter=False, ground="none")
    assert res.motion.poses.shape == q.shape and res.scale == pytest.approx(0.01, rel=1e-5)
    a, _ = posed_joints(body_model, body_model.template, q)
    b, _ = posed_joints(body_model, body_model.template, res.motion.poses)
    assert float((a - b).norm(dim=-1).max()) < 1e-3
    assert float(res.joint_error_m.max()) < 1e-3


def test_import_resamples_and_frames(tmp_path, body_model):
    """A 60 fps file imported at 30 fps keeps every second frame; heading alignment turns a
    motion facing +X back to -Y."""
    m = generate_motion("D1", 1.0, 5, model=body_model)
    q = m.poses[:16].clone()
    q[:, 3] += math.pi / 2                                         # faces +X
    path = bvh.write_bvh(tmp_path / "turned.bvh", body_model, q, fps=60.0)
    res = import_bvh(path, body_model, fps=30.0, ground="none", iterations=10)
    assert res.motion.num_frames == 8
    yaw = res.motion.poses[:, 3]
    assert abs(float(yaw[0])) < math.radians(2)
    hips = posed_joints(body_model, body_model.template, res.motion.poses[:1])[0][0, 0]
    assert float(hips[:2].norm()) < 0.03                           # recentred on the origin


def _truncate(path, keep_lines):
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:keep_lines]) + "\n")


def test_reader_errors_name_the_file(tmp_path, body_model):
    m = generate_motion("D1", 0.5, 0, model=body_model)
    good = bvh.write_bvh(tmp_path / "good.bvh", body_model, m.poses)
    n = len(good.read_text().splitlines())
    cut = tmp_path / "cut_frames.bvh"
    cut.write_text(good.read_text())
    _truncate(cut, n - 5)
    with pytest.raises(DataFileError, match="cut_frames.bvh.*truncated.*15 frames.*10 frame lines"):
        bvh.read_bvh(cut)
    head = tmp_path / "cut_hierarchy.bvh"
    head.write_text(good.read_text())
    _truncate(head, 40)
    with pytest.raises(DataFileError, match="cut_hierarchy.bvh.*(truncated|no MOTION)"):
        bvh.read_bvh(head)
    short_line = tmp_path / "short_line.bvh"
    lines = good.read_text().splitlines()
    lines[-1] = " ".join(lines[-1].split()[:-3])
    short_line.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataFileError, match=r"short_line.bvh: line \d+: frame 14 has 153 values.*156"):
        bvh.read_bvh(short_line)
    bad_channel = CHAIN.replace("Yrotation Zrotation\n", "Yrotation Wrotation\n")
    with pytest.raises(DataFileError, match="x.bvh: line 9: joint 'Knee': unknown channel 'Wrotation'"):
        bvh.parse_bvh(bad_channel, "x.bvh")
    with pytest.raises(DataFileError, match="missing.bvh.*cannot read"):
        bvh.read_bvh(tmp_path / "missing.bvh")


def _cmu_files(shared_data):
    files = sorted((shared_data / "cmu-mocap").glob("131_0*.bvh"))
    if not files:
        pytest.skip("no CMU BVH files")
    return files


def _plausible(body_model, res):
    q = res.motion.poses
    lo, hi = sk.dof_limits()
    assert bool(((q >= lo) & (q <= hi)).all())
    joints, _ = posed_joints(body_model, body_model.template, q)
    feet = joints[:, [sk.JOINT_NAMES.index(n) for n in ("foot_l", "ball_l", "foot_r", "ball_r")], 2].min(1).values
    head = joints[:, sk.JOINT_NAMES.index("head"), 2]
    assert float(feet.min()) > -0.02 and float(np.percentile(feet.numpy(), 50)) < 0.1
    assert 1.4 < float(head.median()) < 1.8
    assert float(res.direction_error_deg.mean()) < 10.0
    print(f"retarget: joint error {1000 * float(res.joint_error_m.mean()):.1f} mm (hip joints; proportions "
          f"differ), bone direction error {float(res.direction_error_deg.mean()):.1f} deg")


@pytest.mark.realdata
def test_cmu_import_short(shared_data, body_model):
    data = bvh.read_bvh(_cmu_files(shared_data)[-1])
    assert detect_map(data).name == "cmu"
    cropped = bvh.BvhData(data.joints, data.motion[:80], data.frame_time, data.path)  # 2/3 s at 120 fps
    res = import_bvh(cropped, body_model, iterations=12)
    assert res.motion.num_frames == 20 and res.source_fps == pytest.approx(120.0, rel=1e-3)
    # CMU units are 0.056444 m; our mean body's bones are longer than subject 131's
    assert 1.0 < res.scale / 0.056444 < 1.4
    _plausible(body_model, res)


@pytest.mark.realdata
@pytest.mark.slow
def test_cmu_import_full(shared_data, body_model):
    for path in _cmu_files(shared_data):
        res = import_bvh(path, body_model)
        _plausible(body_model, res)
    assert SKELETON_MAPS["cmu"].head == ("Head",)
