"""Shared fixtures for the tracking-stage tests: a small pose database and a camera."""

import pytest
import torch


@pytest.fixture(scope="session")
def m1(body_model):
    from torchtrack.body import Actor

    return Actor.benchmark(body_model, "M1")


@pytest.fixture(scope="session")
def small_db(body_model, m1):
    """2,000 poses for actor M1 (motion library take 1, 20 s per class, mirrored, sampler), exact index."""
    from torchtrack.track import PoseDatabase

    return PoseDatabase.build(body_model, m1, size=2000, seed=0, library_seconds=20.0, index="flat", progress=False)


@pytest.fixture(scope="session")
def camera():
    from torchtrack.sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, camera_preset, look_at

    return camera_preset("kinect_v1_320", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))


@pytest.fixture()
def gen():
    return torch.Generator().manual_seed(0)


@pytest.fixture(scope="module")
def one_thread():
    """Run a module's tests on one torch thread: the database tests are many small tensor ops,
    which a second thread slows down (measured 0.5 s vs 11 s for a 300-pose build on a
    loaded 2-core machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
