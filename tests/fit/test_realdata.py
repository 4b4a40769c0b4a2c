"""Opt-in: fit one real Kinect v1 frame (upper body, one view, unknown camera orientation).

Skips cleanly when ../shared/data is absent. The frames show a person 0.75-1.45 m away,
cut off at the bottom of the image, in arm poses other than the calibration pose; there
is no ground truth, so the test checks that the fit does not diverge and reports the
surface error (97% quantile of the depth-point-to-mesh distance).
"""

from pathlib import Path

import pytest
import torch

from torchtrack.fit import FitConfig, fit_shape
from torchtrack.sensor.camera import PinholeCamera
from torchtrack.sensor.depth_io import read_raw_depth

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "kinect-v1-frames"
FRAME = "depth-data-1028894671"


@pytest.mark.realdata
def test_fit_real_kinect_frame(model13):
    if not (DATA / FRAME).exists():
        pytest.skip(f"real data not present at {DATA}")
    cam = PinholeCamera(fx=580.0, fy=580.0, cx=319.5, cy=239.5, width=640, height=480)  # no extrinsics
    depth = read_raw_depth(DATA / FRAME, 640, 480)
    r = fit_shape([depth], cam, ["front"], model=model13, config=FitConfig(check=False))
    out = model13(r.shape[None], r.poses)
    try:
        from torchtrack.evaluate.surface_error import surface_error_frame
        p97 = float(surface_error_frame(r.clouds[0].points, out.vertices[0], model13.faces).quantile) * 1000
    except ImportError:  # pragma: no cover - the evaluate stage is optional here
        p97 = r.residual_p97_mm
    print(f"\nreal frame {FRAME}: surface error p97 {p97:.1f} mm, residual mean {r.residual_mean_mm:.1f} mm, "
          f"explained {100 * r.explained:.1f}%, {r.rounds} rounds, {r.fit_time_s:.1f} s")
    assert torch.isfinite(r.shape).all() and float(r.shape.abs().max()) < 4
    assert r.residual_mean_mm < 12 and p97 < 35 and r.explained > 0.9
    # the body stands 0.75-1.45 m in front of the (level) camera
    assert 0.7 < float(r.poses[0, 1]) < 1.6
