"""Shared fixtures for the tracking-stage tests: a small pose database and a camera."""

import pytest
import torch


@pytest.fixture(scope="session")
def m1(body_model):
    from torchtrack.body import Actor

    return Actor.benchmark(body_model, "M1")


@pytest.fixture(scope="session")
def small_db(body_model, m1):
    """2,000 poses for actor M1 (motion library take 1, 20 s per class, mirrored, sampler; without the
    shipped mocap set, which would fill most of so small a database), exact index."""
    from torchtrack.track import PoseDatabase

    return PoseDatabase.build(body_model, m1, size=2000, seed=0, library_seconds=20.0, index="flat", progress=False,
                               mocap=False)


@pytest.fixture(scope="session")
def camera():
    from torchtrack.sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, camera_preset, look_at

    return camera_preset("kinect_v1_320", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))


@pytest.fixture()
def gen():
    return torch.Generator().manual_seed(0)
