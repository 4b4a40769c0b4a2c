import numpy as np
import pytest
import torch

from torchtrack.errors import TorchtrackError
from torchtrack.sensor.camera import PinholeCamera, camera_preset, look_at
from torchtrack.sensor.noise import KinectV1Noise
from torchtrack.sensor.scene import LABEL_BODY, default_room, floor_plane, render_planes, render_scene
from torchtrack.sensor.segment import segment_foreground


def test_planes_closed_form(bench_camera_320):
    depth, labels = render_planes(bench_camera_320, default_room(wall_y=1.0), dtype=torch.float64)
    cam = bench_camera_320
    # Camera 1 m above the floor looking along +Y: the wall is 3.6 m away everywhere it is seen...
    assert torch.allclose(depth[labels == 3], torch.tensor(3.6, dtype=torch.float64))
    # ...and the floor at image row v is at depth 1 m * fy / (v - cy).
    v = torch.arange(240.0, dtype=torch.float64)[:, None].expand(240, 320)
    floor = labels == 2
    assert floor.sum() > 1000 and (v[floor] > cam.cy).all()
    assert torch.allclose(depth[floor], cam.fy / (v[floor] - cam.cy))
    assert (labels[: int(cam.cy)] == 3).all()               # above the horizon: wall only
    # Points rendered on the floor lie on z = 0 in the world.
    world = cam.backproject_world(depth)
    assert world[floor][:, 2].abs().max() < 1e-9
    # Plane.in_camera agrees with transforming points.
    p = floor_plane(0.0).in_camera(cam)
    assert p.signed_distance(cam.backproject(depth)[floor]).abs().max() < 1e-9


def test_scene_composites_nearest(mannequin, bench_camera_320):
    V, F = mannequin
    room = default_room(wall_y=1.0)
    sc = render_scene(V, F, bench_camera_320, room)
    planes, plane_labels = render_planes(bench_camera_320, room)
    body = sc.body.depth
    assert torch.equal(sc.body_mask, sc.labels == LABEL_BODY)
    assert torch.equal(sc.depth[sc.body_mask], body[sc.body_mask])
    assert (body[sc.body_mask] <= planes[sc.body_mask]).all()
    rest = ~sc.body_mask
    assert torch.equal(sc.depth[rest], planes[rest]) and torch.equal(sc.labels[rest], plane_labels[rest])
    # The soles stand on z = 0, so almost no body surface lies behind the floor plane.
    assert sc.body_mask.sum() > 3000 and ((body > 0) & ~sc.body_mask).sum() < 0.01 * sc.body_mask.sum()


def body_scene(vertices, faces, camera, noise=False, seed=0):
    sc = render_scene(vertices, faces, camera, default_room(wall_y=1.0))
    if not noise:
        return sc.depth, sc.body_mask
    depth, labels = KinectV1Noise().apply_with_labels(sc.depth, sc.labels, camera, seed=seed)
    return depth, labels == LABEL_BODY


def iou(a, b):
    return ((a & b).sum() / (a | b).sum()).item()


@pytest.mark.parametrize("noise", [False, True])
@pytest.mark.parametrize("floor", ["auto", "ransac"])
def test_segmentation_isolates_body(sensor_body_model, bench_camera_320, noise, floor):
    from torchtrack.body import poses

    out = sensor_body_model(torch.zeros(1, 13), poses.calibration_pose())
    depth, truth = body_scene(out.vertices[0], sensor_body_model.faces, bench_camera_320, noise)
    cam = bench_camera_320 if floor == "auto" else bench_camera_320.with_extrinsics(np.eye(4))
    seg = segment_foreground(depth, cam, floor=floor)
    assert seg.person_found, seg.reason
    assert iou(seg.mask, truth) > 0.95
    assert [p.name for p in seg.planes] == ["floor", "background"]
    assert seg.points.shape == (int(seg.mask.sum()), 3)
    assert torch.allclose(seg.points[:, 2], depth[seg.mask])


def test_segmentation_random_poses(posed_bodies, bench_camera_320):
    V, F = posed_bodies
    for b in range(2):
        # Random poses may sink below the floor plane: stand each body on z = 0.
        v = V[b] - torch.tensor([0.0, 0.0, float(V[b, :, 2].min())])
        depth, truth = body_scene(v, F, bench_camera_320, noise=True, seed=b)
        seg = segment_foreground(depth, bench_camera_320)
        assert seg.person_found and iou(seg.mask, truth) > 0.9


def test_mannequin_tilted_camera(mannequin):
    V, F = mannequin
    cam = camera_preset("kinect_v1_320", look_at((1.0, -2.5, 1.8), (0.0, 0.0, 0.8)))
    depth, truth = body_scene(V, F, cam, noise=True)
    for floor in ("auto", "ransac"):
        c = cam if floor == "auto" else cam.with_extrinsics(np.eye(4))
        seg = segment_foreground(depth, c, floor=floor)
        assert seg.person_found and iou(seg.mask, truth) > 0.9


def test_no_person(bench_camera_320):
    cam = bench_camera_320
    empty = segment_foreground(torch.zeros(240, 320), cam)
    assert not empty.person_found and "no person" in empty.reason
    assert empty.points.shape == (0, 3) and not empty.mask.any()
    room, _ = render_planes(cam, default_room(wall_y=1.0))
    only_room = segment_foreground(room, cam)
    assert not only_room.person_found and "no person" in only_room.reason
    nan = torch.full((240, 320), float("nan"))
    assert not segment_foreground(nan, cam).person_found
    with pytest.raises(TorchtrackError, match="one frame"):
        segment_foreground(torch.zeros(2, 240, 320), cam)
    with pytest.raises(TorchtrackError, match="camera"):
        segment_foreground(torch.zeros(480, 640), cam)


def test_depth_jump_separates_touching_objects():
    """Two boxes side by side in the image, 0.5 m apart in depth, no planes: the nearer,
    larger one wins and the other is not merged into it."""
    cam = PinholeCamera(290.0, 290.0, 159.5, 119.5, 320, 240)
    d = torch.zeros(240, 320)
    d[40:200, 60:160] = 2.0
    d[60:180, 160:220] = 2.5
    seg = segment_foreground(d, cam, floor=None, max_background_planes=0)
    assert seg.person_found
    assert seg.mask[40:200, 60:160].all() and not seg.mask[:, 160:].any()


@pytest.mark.realdata
def test_real_kinect_frames(shared_data):
    """Opt-in: the twelve real Kinect v1 frames (background already removed)."""
    from torchtrack.sensor.depth_io import RawSequence

    seq = RawSequence.from_folder(shared_data / "kinect-v1-frames", camera_preset("kinect_v1"),
                                  pattern="depth-data-*")
    assert len(seq) == 12
    kept = []
    for frame in seq:
        seg = segment_foreground(frame.depth, seq.camera)
        assert seg.person_found, seg.reason
        near = (frame.depth > 0) & (frame.depth < 1.6)      # the main person stands at 0.75-1.45 m
        kept.append(seg.mask[near].float().mean().item())
        assert (frame.depth[seg.mask] < 1.8).all()            # the second person (~2 m) stays out
    # One frame holds two fists whose forearms have no depth, 0.4 m in front of the body:
    # they are separate blobs and are dropped (measured: 0.88 kept there, 1.0 elsewhere).
    assert min(kept) > 0.85 and np.mean(kept) > 0.95
