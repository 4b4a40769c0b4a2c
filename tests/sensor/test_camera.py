import json
import math

import numpy as np
import pytest
import torch

from torchtrack.errors import DataFileError, TorchtrackError
from torchtrack.sensor.camera import (BENCHMARK_EYE, BENCHMARK_TARGET, CAMERA_PRESETS, PinholeCamera,
                                      camera_preset, look_at)


def test_presets():
    expect = {"kinect_v1": (640, 480, 580), "kinect_v1_320": (320, 240, 290), "kinect_v2": (512, 424, 365),
              "azure_kinect_nfov": (640, 576, 504), "realsense_d435": (848, 480, 421)}
    assert set(expect) <= set(CAMERA_PRESETS)
    for name, (w, h, f) in expect.items():
        cam = camera_preset(name)
        assert (cam.width, cam.height, cam.fx, cam.fy) == (w, h, f, f)
        assert (cam.cx, cam.cy) == ((w - 1) / 2, (h - 1) / 2)
    # The half-resolution Kinect preset is the VGA one resized.
    assert camera_preset("kinect_v1").resized(320, 240).intrinsics_tuple() == \
        camera_preset("kinect_v1_320").intrinsics_tuple()
    with pytest.raises(TorchtrackError, match="unknown camera preset"):
        camera_preset("kinect_v9")


def test_look_at_frames():
    T = look_at(BENCHMARK_EYE, BENCHMARK_TARGET)
    cam = camera_preset("kinect_v1", T)
    # The eye maps to the origin, the target onto the optical axis, world up to image up (-y).
    f64 = torch.float64
    assert torch.allclose(cam.world_to_camera(torch.tensor(BENCHMARK_EYE, dtype=f64)), torch.zeros(3, dtype=f64))
    tgt = cam.world_to_camera(torch.tensor(BENCHMARK_TARGET, dtype=f64))
    assert torch.allclose(tgt, torch.tensor([0.0, 0.0, 2.6]).double(), atol=1e-12)
    R = T[:3, :3]
    assert torch.allclose(R @ torch.tensor([0.0, 0.0, 1.0]).double(), torch.tensor([0.0, -1.0, 0.0]).double())
    assert torch.allclose(R @ R.T, torch.eye(3).double(), atol=1e-12) and torch.det(R) > 0
    # World +X (the body's left, facing -Y) appears on the image's right.
    assert cam.world_to_camera(torch.tensor([1.0, 0.0, 1.0]).double())[0] > 0
    assert torch.allclose(cam.position, torch.tensor(BENCHMARK_EYE, dtype=f64))
    with pytest.raises(TorchtrackError):
        look_at((0, 0, 0), (0, 0, 1))                    # looking along up


def test_project_backproject_roundtrip():
    cam = camera_preset("kinect_v1", look_at((0.3, -2.0, 1.4), (0.0, 0.0, 0.9)))
    g = torch.Generator().manual_seed(0)
    depth = 1.0 + 3.0 * torch.rand(2, 480, 640, generator=g)
    pts_cam = cam.backproject(depth)                       # (2, H, W, 3)
    assert torch.allclose(pts_cam[..., 2], depth)
    world = cam.camera_to_world(pts_cam)
    proj = cam.project(world.reshape(2, -1, 3))
    v, u = torch.meshgrid(torch.arange(480.0), torch.arange(640.0), indexing="ij")
    assert torch.allclose(proj.pixels.reshape(2, 480, 640, 2), torch.stack((u, v), -1).expand(2, -1, -1, -1),
                          atol=2e-3)
    assert torch.allclose(proj.depth.reshape(2, 480, 640), depth, atol=1e-5)
    # Closed form for one point.
    p = torch.tensor([[0.5, -0.25, 2.0]])
    pr = camera_preset("kinect_v1").project_camera(p)
    assert torch.allclose(pr.pixels, torch.tensor([[580 * 0.25 + 319.5, -580 * 0.125 + 239.5]]))


def test_resized_keeps_rays():
    cam = camera_preset("kinect_v1")
    small = cam.resized(64, 48)
    p = torch.tensor([[0.3, -0.2, 2.5], [-0.7, 0.4, 1.5]])
    u = cam.project_camera(p).pixels
    # Pixel edges line up: u' + 0.5 = (u + 0.5) * s.
    assert torch.allclose(small.project_camera(p).pixels + 0.5, (u + 0.5) * 0.1, atol=1e-4)


def test_json_roundtrip(tmp_path):
    cam = camera_preset("azure_kinect_nfov", look_at((1.0, -2.0, 1.5), (0.0, 0.0, 1.0)))
    path = cam.save_json(tmp_path / "intrinsics.json")
    back = PinholeCamera.load_json(path)
    assert back == cam and hash(back) == hash(cam)
    assert PinholeCamera.from_dict(json.loads(json.dumps(cam.to_dict()))) == cam
    assert back != cam.with_extrinsics(np.eye(4))


def test_json_errors(tmp_path):
    with pytest.raises(DataFileError, match="nothere.json"):
        PinholeCamera.load_json(tmp_path / "nothere.json")
    bad = tmp_path / "broken.json"
    bad.write_text("{ not json")
    with pytest.raises(DataFileError, match="broken.json"):
        PinholeCamera.load_json(bad)
    partial = tmp_path / "partial.json"
    partial.write_text(json.dumps({"width": 640, "height": 480, "fx": 580}))
    with pytest.raises(DataFileError, match="partial.json.*lacks fy, cx, cy"):
        PinholeCamera.load_json(partial)
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({**camera_preset("kinect_v1").to_dict(), "T_cam_from_world": [[1, 0], [0, 1]]}))
    with pytest.raises(DataFileError, match="wrong.json.*4, 4"):
        PinholeCamera.load_json(wrong)


def test_validation():
    with pytest.raises(TorchtrackError):
        PinholeCamera(-1.0, 1.0, 0.0, 0.0, 10, 10)
    with pytest.raises(TorchtrackError):
        PinholeCamera(1.0, 1.0, math.nan, 0.0, 10, 10)
    cam = camera_preset("kinect_v1_320")
    with pytest.raises(TorchtrackError, match="240x320"):
        cam.backproject(torch.zeros(480, 640))
