"""Opt-in: the 12 real Kinect v1 frames (upper body, 0.75-1.45 m, no extrinsics, no floor).

Calibrate from one frame, track all twelve as a sequence (in time order; the frames are
seconds apart, so every frame is close to a re-acquisition), with the camera pose
estimated from the depth. No ground truth: the surface error (97 % quantile of the
segmented person's points to the tracked mesh) is reported per frame. Skips cleanly
without ../shared/data.
"""

from pathlib import Path

import numpy as np
import pytest
import torch

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "kinect-v1-frames"


@pytest.mark.realdata
@pytest.mark.slow
def test_track_real_kinect_frames(body_model, one_thread):
    from torchtrack.evaluate.surface_error import surface_error_frame
    from torchtrack.fit import FitConfig, fit_shape
    from torchtrack.sensor.camera import PinholeCamera
    from torchtrack.sensor.depth_io import read_raw_depth
    from torchtrack.sensor.segment import segment_foreground
    from torchtrack.track import PoseDatabase
    from torchtrack.track.tracker import Tracker

    if not DATA.is_dir():
        pytest.skip(f"real data not present at {DATA}")
    files = sorted((p for p in DATA.iterdir() if p.name.startswith("depth-data")),
                   key=lambda p: int(p.name.split("-")[-1]))
    cam = PinholeCamera(fx=580.0, fy=580.0, cx=319.5, cy=239.5, width=640, height=480)  # intrinsics only
    depth = torch.stack([read_raw_depth(f, 640, 480) for f in files])
    fit = fit_shape([depth[1]], cam, ["front"], model=body_model, config=FitConfig(check=False))
    actor = fit.actor(body_model, "kinect-v1")
    db = PoseDatabase.build(body_model, actor, size=10000, seed=0, progress=False)
    tracker = Tracker(body_model, actor, db, cam)
    lost, p97, found = [], [], []
    for t in range(len(files)):
        r = tracker.step(depth[t])
        assert r.camera_source == "level-fallback"  # no floor in these frames
        seg = segment_foreground(depth[t], cam, floor=None)
        cloud = cam.with_extrinsics(r.T_cam_from_world).camera_to_world(seg.points.double()).float()
        lost.append(r.lost)
        found.append(r.num_points > 0)
        p97.append(1e3 * float(surface_error_frame(cloud, r.vertices, body_model.faces).quantile)
                   if r.vertices is not None else float("nan"))
    print(f"\nreal Kinect v1 frames: {sum(lost)} of {len(lost)} lost; surface error p97 per frame "
          f"{', '.join(f'{v:.0f}' for v in p97)} mm (median {np.nanmedian(p97):.1f} mm)")
    # The frames are seconds apart (each one close to a re-acquisition) and upper-body only: the
    # database lookup stands the unseen feet under the body (torchtrack.track.hypotheses.standing_feet); measured
    # 0 of 12 lost, median surface p97 49 mm (41-398 mm per frame).
    assert len(found) == len(files) and all(found)  # the person is segmented in every frame
    assert sum(lost) == 0
    assert np.nanmedian(p97) < 70.0
