import argparse
import json

import numpy as np
import pytest
import torch

from torchtrack.body import skeleton as sk
from torchtrack.sensor.depth_io import Sequence
from torchtrack.sensor.noise import KinectV1Noise
from torchtrack.synth import dataset as ds
from torchtrack.synth.actors import benchmark_actor
from torchtrack.synth.motions import generate_motion, ground_poses


@pytest.fixture(scope="module")
def clip_setup(body_model):
    actor = benchmark_actor(body_model, "M1")
    m = generate_motion("D2", 0.4, 1, model=body_model)
    q = ground_poses(body_model, actor.rest_vertices, m.poses, m.lift)[::4]   # 3 frames
    return actor, q, ds.benchmark_camera("kinect_v1_320")


def test_render_clip_person_in_view(body_model, clip_setup):
    actor, q, cam = clip_setup
    clip = ds.render_clip(body_model, actor, q, cam, chunk=2)
    assert clip.depth.shape == (3, 240, 320) and clip.body_mask.shape == (3, 240, 320)
    gt = ds.ground_truth(body_model, actor, q)
    for t in range(3):
        n, median = ds.person_depth_stats(clip.depth[t])
        assert n > 2000 and torch.equal(clip.depth[t] > 0, clip.body_mask[t])
        # the person stands at the origin, 2.6 m from the camera (their front is nearer)
        assert 2.3 < median < 2.8
        # ground-truth joints project onto body pixels at about their own depth
        proj = cam.project(torch.as_tensor(gt.joints[t])[None].float())
        for name in ("head", "pelvis", "spine_02"):
            u, v = proj.pixels[0, sk.JOINT_NAMES.index(name)].round().long().tolist()
            assert bool(clip.body_mask[t, v, u]), name
            z = float(proj.depth[0, sk.JOINT_NAMES.index(name)])
            assert 0.0 < z - float(clip.depth[t, v, u]) < 0.2, name   # the joint lies inside the body
    assert gt.pose.shape == (3, 31) and gt.joints.shape == (3, 51, 3) and gt.rotations.shape == (3, 51, 3, 3)
    R = torch.as_tensor(gt.rotations)
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=1e-5, rtol=0)


def test_noise_is_seeded_per_frame(body_model, clip_setup):
    actor, q, cam = clip_setup
    noise = KinectV1Noise()
    q = q[:2]
    a = ds.render_clip(body_model, actor, q, cam, noise=noise, seed=5, chunk=1).depth
    b = ds.render_clip(body_model, actor, q, cam, noise=noise, seed=5, chunk=2).depth
    c = ds.render_clip(body_model, actor, q[1:], cam, noise=noise, seed=6, chunk=2).depth
    clean = ds.render_clip(body_model, actor, q, cam, chunk=2).depth
    assert torch.equal(a, b) and not torch.equal(a[1:], c)
    both = (a > 0) & (clean > 0)
    diff = (a - clean)[both].abs()
    assert 0.0005 < float(diff.median()) < 0.03       # a few millimetres at 2.6 m


def test_cli_writes_dataset(tmp_path, body_model):
    from torchtrack.cli import synth as cli

    parser = argparse.ArgumentParser(prog="torchtrack")
    cli.add_parser(parser.add_subparsers(dest="command"))
    out = tmp_path / "run"
    args = parser.parse_args(["synth", "--actor", "F1", "--difficulty", "D3", "--seconds", "0.2", "--take", "2",
                              "--camera", "kinect_v1_320", "--no-noise", "--floor", "--out", str(out)])
    assert args.func(args) == 0
    for sub in ("calibration/front", "calibration/back", "sequence"):
        seq = Sequence(out / sub)
        gt = ds.load_ground_truth(out / sub)
        assert len(seq) == len(gt.pose) and gt.rotations is not None
        assert seq.camera.shape == (240, 320) and seq.ground_truth is not None
    front, back = (ds.load_ground_truth(out / "calibration" / v) for v in ("front", "back"))
    assert front.pose[0, 3] == 0.0 and abs(back.pose[0, 3] - np.pi) < 1e-6
    seq = Sequence(out / "sequence")
    assert len(seq) == 6
    depth = seq[0].depth
    # with the floor rendered, the bottom rows see the floor; the person covers the centre column
    assert float(depth[-1].min()) > 0 and 2.3 < float(depth[120, 160]) < 2.8
    manifest = json.loads((out / "synth.json").read_text())
    assert manifest["actor"] == "F1" and manifest["difficulty"] == "D3" and manifest["take"] == 2
    assert manifest["options"]["floor"] and not manifest["options"]["noise"]
    with pytest.raises(Exception, match="exists"):
        args.func(args)


def test_seat_box_under_seated_body(body_model):
    actor = benchmark_actor(body_model, "M3")
    m = generate_motion("D4", 6.0, 0, model=body_model, primitives=("sit_down",))
    q = ground_poses(body_model, actor.rest_vertices, m.poses, m.lift)
    boxes = ds.seat_boxes(body_model, actor, q, m.labels)
    assert len(boxes) >= 1
    box = boxes[0]
    assert all(lab == "sit_down" for lab in m.labels[box.start:box.stop])
    assert 0.3 < box.hi[2] < 0.55 and box.lo[2] == 0.0
    # in the deepest-seated frame the pelvis is above the box; the body touches but does not enter it
    joints, _ = ds.posed_joints(body_model, actor.rest_vertices, q[box.start:box.stop])
    k = box.start + int(joints[:, 0, 2].argmin())
    verts = body_model.pose_rest(actor.rest_vertices[None], q[k:k + 1], normals=False).vertices[0]
    pelvis = joints[k - box.start, 0]
    assert box.lo[0] < float(pelvis[0]) < box.hi[0] and box.lo[1] < float(pelvis[1]) < box.hi[1]
    inside = ((verts > torch.tensor(box.lo)) & (verts < torch.tensor(box.hi) - torch.tensor([0, 0, 0.002]))).all(1)
    assert int(inside.sum()) == 0
    # rendered from the side, the box adds pixels but stays out of the body mask
    from torchtrack.sensor.camera import camera_preset, look_at
    side = camera_preset("kinect_v1_320", look_at((-3.0, 0.2, 0.8), (0.0, 0.2, 0.8)))
    plain = ds.render_clip(body_model, actor, q[k:k + 1], side)
    boxed = ds.render_clip(body_model, actor, q[k:k + 1], side, boxes=[ds.SeatBox(0, 1, box.lo, box.hi)])
    assert int((boxed.depth > 0).sum()) > int((plain.depth > 0).sum()) + 500
    hidden = plain.body_mask & ~boxed.body_mask          # body pixels the box covers
    assert bool((boxed.body_mask <= plain.body_mask).all()) and int(hidden.sum()) < 0.1 * int(plain.body_mask.sum())
    assert bool((boxed.depth[hidden] < plain.depth[hidden]).all())
