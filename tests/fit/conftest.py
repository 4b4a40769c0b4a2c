"""Fixtures for the shape-fitting tests: the body model, a camera, one in-span fit."""

import dataclasses

import pytest
import torch

from torchtrack.sensor.segment import SegmentConfig
from torchtrack.body import BodyModel
from torchtrack.sensor.camera import camera_preset, look_at

from fit_helpers import NEAR_EYE, NEAR_TARGET, render_frames


@pytest.fixture(autouse=True, scope="module")
def _fit_on_one_thread(one_thread):
    """Every fit test runs on one torch thread (see ``one_thread``)."""


@pytest.fixture(scope="session")
def model13():
    return BodyModel.load(num_components=13)


@pytest.fixture(scope="session")
def near_camera():
    return camera_preset("kinect_v1", look_at(NEAR_EYE, NEAR_TARGET))


@pytest.fixture(scope="session")
def span_case(model13, near_camera):
    """A body inside the 13-component span (phi ~ N(0, 1)), its front/back frames and the fit."""
    from torchtrack.fit import FitConfig, fit_shape

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # session fixtures run outside the per-test one_thread fixture
    phi = torch.randn(1, 13, generator=torch.Generator().manual_seed(2))
    frames = render_frames(model13, phi, near_camera)
    base = FitConfig()
    # noise-free data: no pose prior, a negligible shape prior, no floor in the scene
    config = dataclasses.replace(base, check=False, pose_prior=0.0, segment=SegmentConfig(floor=None),
                                 solver=dataclasses.replace(base.solver, shape_prior=1e-9))
    try:
        result = fit_shape(frames, near_camera, ["front", "back"], model=model13, config=config)
    finally:
        torch.set_num_threads(threads)
    return phi, frames, result
