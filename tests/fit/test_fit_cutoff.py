"""Bodies cut by the frame: a shape fit with the feet (or the head) out of the image stays close to
the fit of the whole body (image borders are unobserved, not empty)."""

import dataclasses
import pytest
import torch

from torchtrack.sensor.segment import SegmentConfig
from torchtrack.fit import FitConfig, fit_shape
from torchtrack.sensor.camera import camera_preset, look_at

from fit_helpers import calibration_poses, pitched_camera

EYE = (0.0, -2.6, 1.0)


@pytest.fixture(scope="module")
def tall_body(model13):
    """The tallest benchmark actor (1.91 m) in the front and back calibration poses, soles on z = 0:
    (rest vertices (P, 3), posed vertices (2, P, 3), height)."""
    rest = model13.actor_vertices("M2")
    verts = model13.pose_rest(rest[None].expand(2, -1, -1), calibration_poses()).vertices
    verts = verts - torch.tensor([0.0, 0.0, 1.0]) * verts[..., 2].amin(-1)[:, None, None]
    return rest, verts, float(rest[:, 2].max() - rest[:, 2].min())


def _fit_error(model, rest, verts, camera) -> tuple[float, object]:
    """Shape error (m: mean vertex distance after pose compensation, heads excluded, as in the
    paper and bench_shape) of a front/back fit to depth by ``camera`` with Kinect v1 noise (no
    floor in the scene, so no floor prior: nothing but the body anchors its height). The noise
    matters: at 2.6 m (sigma about 1 cm) many pairs are point-to-point, which slowed the ICP
    down so much that the feet-cut fit stopped 6 cm short (12 mm error)."""
    from torchtrack.evaluate import shape_v2v_error
    from torchtrack.sensor.noise import KinectV1Noise
    from torchtrack.sensor.render import render_depth

    frames = [KinectV1Noise().apply(render_depth(v, model.faces, camera).depth, camera, seed=k)
              for k, v in enumerate(verts)]
    base = FitConfig()
    config = dataclasses.replace(base, check=False, segment=SegmentConfig(floor=None))
    r = fit_shape(frames, camera, ["front", "back"], model=model, config=config)
    est = model.rest_vertices(r.shape[None])[0]
    return float(shape_v2v_error(model, est, rest).mean), r


@pytest.fixture(scope="module")
def full_view(model13, tall_body):
    """(shape error, fit result) of the whole body in view."""
    rest, verts, _ = tall_body
    return _fit_error(model13, rest, verts, camera_preset("kinect_v1", look_at(EYE, (0.0, 0.0, EYE[2]))))


@pytest.mark.parametrize("border, fraction", [("bottom", 0.15), ("top", 0.86)], ids=["feet_cut", "head_cut"])
def test_cut_off_fit_stays_near_the_full_view(model13, tall_body, full_view, border, fraction):
    """Measured: full view 3.95 mm; feet cut (bottom border at mid-shin) 3.97 mm and 0.4 mm taller
    than the full-view fit; head cut (top border below the chin) 3.99 mm, 1.3 mm shorter. Before
    borders were handled and the first ICP level went point-to-plane up to 5 cm, the feet-cut
    fit was 12.2 mm and 6 cm short."""
    rest, verts, height = tall_body
    err_full, r_full = full_view
    cut_cam = pitched_camera("kinect_v1", EYE, fraction * height, border)
    err_cut, r_cut = _fit_error(model13, rest, verts, cut_cam)
    rows = [int(c.pixels[:, 0].max() if border == "bottom" else c.pixels[:, 0].min()) for c in r_cut.clouds]
    assert rows == [cut_cam.height - 1 if border == "bottom" else 0] * 2  # the body is cut indeed
    rest_both = model13.rest_vertices(torch.stack([r_full.shape, r_cut.shape]))
    stature = (rest_both[..., 2].amax(-1) - rest_both[..., 2].amin(-1)).tolist()
    assert stature[1] > stature[0] - 0.005  # not shortened (the issue: 9 cm short with the feet cut)
    assert err_cut < err_full + 0.001, (err_full, err_cut)  # the target
