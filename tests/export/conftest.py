"""Shared fixtures of the export tests: a short clip of actor M1 tracked by the CLI with exports."""

import numpy as np
import pytest
import torch

FRAMES = 12


@pytest.fixture(scope="session")
def m1(body_model):
    from torchtrack.body import Actor

    return Actor.benchmark(body_model, "M1")


@pytest.fixture(scope="session")
def export_camera():
    from torchtrack.sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, camera_preset, look_at

    return camera_preset("kinect_v1_320", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))


@pytest.fixture(scope="session")
def export_clip(body_model, m1, export_camera):
    """FRAMES frames of take 2 of D2 (noise-free, in the room): depth (T, H, W), poses (T, 31),
    true joints (T, 51, 3)."""
    from torchtrack.sensor.scene import default_room
    from torchtrack.synth.dataset import render_clip
    from torchtrack.synth.motions import generate_motion, ground_poses, take_seed

    mo = generate_motion("D2", FRAMES / 30.0, take_seed(0, 2, "D2"), model=body_model)
    with torch.no_grad():
        q = ground_poses(body_model, m1.rest_vertices, mo.poses, mo.lift)[:FRAMES]
        joints = body_model.pose_rest(m1.rest_vertices[None], q, normals=False).joints
    return render_clip(body_model, m1, q, export_camera, planes=default_room()).depth, q, joints.numpy()


@pytest.fixture(scope="session")
def export_inputs(tmp_path_factory, body_model, m1, export_clip, export_camera):
    from torchtrack.sensor.depth_io import write_sequence
    from torchtrack.track import PoseDatabase

    root = tmp_path_factory.mktemp("export_inputs")
    db = PoseDatabase.build(body_model, m1, size=1000, seed=0, library_seconds=10.0, index="flat",
                            progress=False, mocap=False)
    return {"seq": write_sequence(root / "seq", export_clip[0], export_camera, fps=30.0),
            "actor": m1.save(root / "m1.actor.npz"), "db": db.save(root / "m1.posedb.npz"), "root": root}


def run_cli(argv) -> int:
    from torchtrack.cli import build_parser

    args = build_parser().parse_args(argv)
    return args.func(args)


def track(inputs, out, *extra) -> int:
    return run_cli(["track", str(inputs["seq"]), "--actor", str(inputs["actor"]), "--db", str(inputs["db"]),
                    "--out", str(out), "--no-progress", "--overlay-frames", "1", *extra])


@pytest.fixture(scope="session")
def tracked(export_inputs, tmp_path_factory):
    """The clip tracked with every export: meshes of every frame, GLB, the three joint sets."""
    out = tmp_path_factory.mktemp("tracked") / "out"
    assert track(export_inputs, out, "--mesh-every", "1", "--gltf", str(out / "track.glb"),
                 "--joints", "k4a", "coco17", "smpl24", "--chunk", "5") == 0
    with np.load(out / "tracking.npz", allow_pickle=False) as z:
        res = {k: z[k] for k in z.files}
    return out, res
