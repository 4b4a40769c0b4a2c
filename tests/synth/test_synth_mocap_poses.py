"""The packaged real-motion pose set (torchtrack/assets/mocap_poses.npz) and its loader."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

import torchtrack
from torchtrack.body import skeleton as sk
from torchtrack.errors import DataFileError
from torchtrack.io_utils import save_npz_checked
from torchtrack.synth.mocap_poses import MocapPoses, asset_path, load_mocap_poses, save_mocap_poses
from torchtrack.synth.motions import posed_joints

HELD_OUT = (7, 131)


@pytest.fixture(scope="module")
def mocap():
    return load_mocap_poses()


def test_asset_ships_inside_the_package():
    path = asset_path()
    assert path.is_file() and Path(torchtrack.__file__).parent in path.resolve().parents
    assert path.stat().st_size < 4e6


def test_shapes_subjects_and_limits(mocap):
    n = mocap.num_poses
    assert 3000 <= n <= 15000 and mocap.poses.shape == (n, sk.NUM_DOF) and mocap.poses.dtype == torch.float32
    for t in (mocap.lift, mocap.subject, mocap.trial, mocap.frame):
        assert t.shape == (n,)
    assert mocap.subjects == (1, 3, 6) and not set(mocap.subjects) & set(HELD_OUT)
    assert mocap.fps == 60.0 and 0 < mocap.min_distance <= 0.05
    lo, hi = sk.dof_limits()
    assert bool(((mocap.poses >= lo) & (mocap.poses <= hi)).all())
    assert bool((mocap.poses[:, :2] == 0).all())
    assert bool(((mocap.poses[:, 3] >= -math.pi) & (mocap.poses[:, 3] < math.pi)).all())
    assert bool((mocap.lift >= 0).all()) and float(mocap.lift.max()) < 2.0  # subject 1 climbs a playground frame
    # every pose's trial belongs to its subject
    trial_subject = torch.tensor([int(name.split("_")[0]) for name in mocap.trial_names])
    assert bool((trial_subject[mocap.trial] == mocap.subject).all())
    assert len(mocap.trial_descriptions) == len(mocap.trial_names) and all(mocap.trial_descriptions)


def test_poses_stand_on_the_floor(mocap, body_model):
    q = mocap.poses[:: max(1, mocap.num_poses // 400)]
    joints, _ = posed_joints(body_model, body_model.template, q)
    head = joints[:, sk.JOINT_NAMES.index("head"), 2]
    feet = joints[:, [sk.JOINT_NAMES.index(n) for n in ("foot_l", "ball_l", "foot_r", "ball_r")], 2].min(1).values
    assert float(feet.min()) > -0.03 and 1.2 < float(head.median()) < 1.8


def test_subject_filter(mocap):
    six = load_mocap_poses(subjects=[6])
    assert six.subjects == (6,) and six.num_poses == int((mocap.subject == 6).sum())
    assert six.trial_names == mocap.trial_names
    both = load_mocap_poses(subjects=(1, 3))
    assert both.subjects == (1, 3) and both.num_poses == int((mocap.subject != 6).sum())
    with pytest.raises(DataFileError, match=r"mocap_poses.npz: mocap pose set holds subjects \[1, 3, 6\], not \[7\]"):
        load_mocap_poses(subjects=[7])


def _tiny(n=5) -> MocapPoses:
    g = torch.Generator().manual_seed(0)
    return MocapPoses(torch.rand(n, sk.NUM_DOF, generator=g) * 0.1, torch.zeros(n), torch.tensor([2] * n),
                      torch.zeros(n, dtype=torch.long), torch.arange(n), ("002_01",), ("test",), 30.0, 0.01)


def test_round_trip_and_env_override(tmp_path, monkeypatch):
    path = save_mocap_poses(tmp_path / "tiny.npz", _tiny(), np.array([5]))
    monkeypatch.setenv("TORCHTRACK_MOCAP_POSES", str(path))
    assert asset_path() == path
    back = load_mocap_poses()
    assert back.num_poses == 5 and back.subjects == (2,) and back.trial_names == ("002_01",)
    assert torch.equal(back.poses, _tiny().poses) and back.path == str(path)


def test_bad_files_name_the_file(tmp_path):
    with pytest.raises(DataFileError, match="nowhere.npz: mocap pose set not found"):
        load_mocap_poses(path=tmp_path / "nowhere.npz")
    good = save_mocap_poses(tmp_path / "good.npz", _tiny(), np.array([5]))
    with np.load(good, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "checksum_sha256"}
    other = dict(arrays, dof_names=np.array(["x"] * sk.NUM_DOF))
    with pytest.raises(DataFileError, match="layout.npz: mocap pose set: made for another DoF layout"):
        load_mocap_poses(path=save_npz_checked(tmp_path / "layout.npz", other))
    short = dict(arrays, lift=np.zeros(3, np.float32))
    with pytest.raises(DataFileError, match="short.npz: mocap pose set: lift has 3 rows, poses 5"):
        load_mocap_poses(path=save_npz_checked(tmp_path / "short.npz", short))
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[:200])
    with pytest.raises(DataFileError, match="cut.npz: mocap pose set is truncated"):
        load_mocap_poses(path=cut)
