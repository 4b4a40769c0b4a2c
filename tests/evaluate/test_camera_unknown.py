"""Camera-unknown evaluation: results in a tracker's own world frame are mapped into the true
one through the T_cam_from_world they report; real-motion windows stay in view."""

import math
from types import SimpleNamespace

import numpy as np
import torch

from torchtrack.evaluate.benchmark import _as_result
from torchtrack.evaluate.real_motion import RealMotionConfig, _window, summary_tables, RealMotionResult
from torchtrack.sensor.camera import camera_preset, transform_points
from torchtrack.sensor.camera_pose import camera_from_angles


def test_results_in_an_estimated_world_map_back_to_the_true_one():
    true_T = camera_from_angles(1.6, math.radians(-15), math.radians(3), position_xy=(0.0, -2.6))
    cam = camera_preset("kinect_v1_320", true_T)
    est_T = camera_from_angles(1.58, math.radians(-14.5), math.radians(2.8), yaw=0.4)  # another world
    g = torch.Generator().manual_seed(0)
    joints_true = torch.randn(51, 3, generator=g, dtype=torch.float64) * 0.3 + torch.tensor([0.0, 0.0, 1.0],
                                                                                          dtype=torch.float64)
    # the tracker saw the same camera-frame joints, but expresses them in its own world
    joints_cam = transform_points(true_T, joints_true)
    est_world_from_cam = torch.linalg.inv(est_T)
    joints_est = transform_points(est_world_from_cam, joints_cam)
    r = SimpleNamespace(pose=torch.zeros(31), joints=joints_est.float(), vertices=joints_est.float(),
                        T_cam_from_world=est_T)
    _, joints, verts = _as_result(r, 0, cam)
    assert torch.allclose(joints.double(), joints_true, atol=1e-5)
    assert torch.allclose(verts.double(), joints_true, atol=1e-5)


def test_real_motion_window_stays_in_view_and_straightens_long_walks():
    cfg = RealMotionConfig(seconds=2.0, start=0.0, fps=30.0)
    T = 300
    walk = torch.zeros(T, 31)
    walk[:, 1] = torch.linspace(0.0, 12.0, T)  # 12 m in 10 s along y: 2.4 m per window
    q, treadmill = _window(walk, cfg)
    assert q.shape == (60, 31) and treadmill
    assert float(q[:, :2].norm(dim=1).max()) < 1e-4  # a straight walk: the drift removed entirely
    still = torch.zeros(T, 31)
    still[:150, 0] = torch.linspace(0.0, 3.0, 150)  # walks 3 m, then stands
    still[150:, 0] = 3.0
    q, treadmill = _window(still, cfg)
    assert not treadmill and float(q[:, :2].abs().max()) < cfg.max_extent  # the compact window is chosen


def test_summary_tables_average_per_trial_and_joint():
    rows = [{"trial": t, "tracker": k, "joint_mm": v, "joint_plain_mm": v + 1, "surface_p97_mm": 2 * v,
             "lost_frames": 1, "per_joint_mm": {"head": v, "hand_l": 3 * v}}
            for t, k, v in (("a", "personalised", 10.0), ("a", "personalised", 20.0), ("a", "baseline", 30.0),
                            ("b", "personalised", 40.0), ("b", "baseline", 50.0))]
    clips, joints = summary_tables(RealMotionResult(RealMotionConfig(), rows))
    a = next(c for c in clips if c["trial"] == "a")
    assert a["personalised_joint_mm"] == 15.0 and a["baseline_surface_mm"] == 60.0 and a["personalised_lost"] == 2
    mean = clips[-1]
    assert mean["trial"] == "mean" and math.isclose(mean["personalised_joint_mm"], np.mean([10, 20, 40]), abs_tol=0.05)
    head = next(j for j in joints if j["joint"] == "head")
    assert math.isclose(head["baseline_mm"], 40.0) and math.isclose(head["personalised_mm"], 23.3, abs_tol=0.05)


def test_summary_tables_with_tracker_seeds_give_the_spread_of_the_seed_means():
    rows = [{"trial": t, "actor": "M1", "tracker": "personalised", "tracker_seed": s, "joint_mm": v,
             "joint_plain_mm": v, "surface_p97_mm": v, "lost_frames": lost, "per_joint_mm": {"head": v}}
            for t, s, v, lost in (("a", 0, 10.0, 2), ("a", 1, 14.0, 0), ("b", 0, 30.0, 4), ("b", 1, 40.0, 2))]
    cfg = RealMotionConfig(trackers=("personalised",), tracker_seeds=(0, 1))
    clips, _ = summary_tables(RealMotionResult(cfg, rows))
    a, mean = clips[0], clips[-1]
    assert a["personalised_joint_mm"] == 12.0 and a["personalised_lost"] == 1.0  # lost frames per seed
    assert math.isclose(a["personalised_seed_sd_mm"], np.std([10, 14], ddof=1), abs_tol=0.05)
    # the seeds' means over both clips are 20 and 27
    assert math.isclose(mean["personalised_seed_sd_mm"], np.std([20.0, 27.0], ddof=1), abs_tol=0.05)


def test_failure_table_pairs_each_seed_run_with_its_clip_conditions():
    from torchtrack.evaluate.real_motion import failure_table

    rows = [{"trial": "a", "actor": "M1", "tracker": "personalised", "tracker_seed": s, "per_frame_joint_mm": e}
            for s, e in ((0, [10.0, 30.0]), (1, [20.0, 50.0]))]
    res = RealMotionResult(RealMotionConfig(trackers=("personalised",), tracker_seeds=(0, 1)), rows,
                           conditions={"a/M1": {"crouch": [False, True]}})
    table = {r["condition"]: r for r in failure_table(res)}
    assert table["crouch"]["frames"] == 2  # one crouched frame per seed run
    assert math.isclose(table["crouch"]["personalised_mm"], 40.0, abs_tol=1e-6)  # (30 + 50) / 2
    assert math.isclose(table["crouch"]["personalised_other_mm"], 15.0, abs_tol=1e-6)
