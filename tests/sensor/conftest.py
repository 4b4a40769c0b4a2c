import math

import pytest
import torch

from torchtrack.sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, camera_preset, look_at
from torchtrack.sensor.mannequin import mannequin_mesh


@pytest.fixture(scope="session")
def bench_camera_320():
    return camera_preset("kinect_v1_320", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))


@pytest.fixture(scope="session")
def bench_camera_640():
    return camera_preset("kinect_v1", look_at(BENCHMARK_EYE, BENCHMARK_TARGET))


@pytest.fixture(scope="session")
def mannequin():
    return mannequin_mesh()


@pytest.fixture(scope="session")
def sensor_body_model(body_model):
    """The shared body model: models/body_model.npz is part of the repository, so a load error is a
    failure, never a skip."""
    return body_model


def random_poses(batch: int, seed: int = 0, scale: float = 0.6) -> torch.Tensor:
    """Random 31-DoF poses (B, 31): rotational DoF uniform in scale x their limits
    (around zero), a random yaw, no translation."""
    from torchtrack.body import skeleton

    lo, hi = skeleton.dof_limits()
    lo = torch.nan_to_num(lo, posinf=0.0, neginf=0.0)
    hi = torch.nan_to_num(hi, posinf=0.0, neginf=0.0)
    g = torch.Generator().manual_seed(seed)
    pose = torch.zeros(batch, 31)
    pose[:, 4:] = scale * (lo[4:] + (hi[4:] - lo[4:]) * torch.rand(batch, 27, generator=g))
    pose[:, 3] = (torch.rand(batch, generator=g) * 2 - 1) * math.pi
    return pose


@pytest.fixture(scope="session")
def posed_bodies(sensor_body_model):
    """(vertices (4, P, 3), faces (F, 3)) of random shapes in random poses."""
    g = torch.Generator().manual_seed(1)
    shape = 0.8 * torch.randn(4, 13, generator=g)
    out = sensor_body_model(shape, random_poses(4, seed=2))
    return out.vertices, sensor_body_model.faces
