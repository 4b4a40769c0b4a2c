"""Output smoothing filters what the tracker reports, never the state it tracks from."""

from dataclasses import replace

import pytest
import torch

from torchtrack.sensor.scene import default_room
from torchtrack.track.smoothing import OneEuroConfig
from torchtrack.track.tracker import TrackerConfig, create_tracker

pytestmark = pytest.mark.usefixtures("one_thread")


def test_smoothing_leaves_the_tracked_state_alone(body_model, m1, small_db, camera):
    from torchtrack.synth.dataset import render_clip
    from torchtrack.synth.motions import generate_motion, ground_poses, take_seed

    mo = generate_motion("D2", 0.5, take_seed(0, 2, "D2"), model=body_model)
    with torch.no_grad():
        q = ground_poses(body_model, m1.rest_vertices, mo.poses, mo.lift)
    depth = render_clip(body_model, m1, q, camera, planes=default_room()).depth
    plain_cfg = TrackerConfig()
    smooth_cfg = replace(plain_cfg, smoothing=OneEuroConfig(enabled=True, min_cutoff=0.5, beta=0.0))
    plain = create_tracker("personalised", body_model, m1, small_db, camera, plain_cfg)
    smooth = create_tracker("personalised", body_model, m1, small_db, camera, smooth_cfg)
    moved = 0.0
    for t in range(depth.shape[0]):
        a, b = plain.step(depth[t]), smooth.step(depth[t])
        # the smoothed tracker tracks from the same (unfiltered) poses as the plain one ...
        assert torch.equal(plain.batch.streams[0].pose, smooth.batch.streams[0].pose), t
        assert torch.allclose(a.pose, plain.batch.streams[0].pose) or a.lost
        moved = max(moved, float((a.joints - b.joints).norm(dim=-1).max()))
    # ... while what it reports is filtered (a 0.5 Hz cut-off visibly lags a moving arm)
    assert moved > 0.01
