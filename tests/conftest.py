import copy
import os
from pathlib import Path

import pytest
import torch

from torchtrack.runtime import keep_freed_memory, torch_threads

torch.set_num_threads(min(2, os.cpu_count() or 1))
keep_freed_memory()

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


# Devices the device-parametrised tests run on: the CPU always, CUDA where one exists (never required).
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
DTYPES = {"float32": torch.float32, "float64": torch.float64}


@pytest.fixture(scope="session")
def body_model():
    """The float32 body model shared by the whole session: never convert it in place (use
    ``body_model64`` or ``model_on``); ``_shared_model_stays_float32`` fails a test that does."""
    from torchtrack.body import BodyModel

    return BodyModel.load()


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    """torch.device("cpu"), and torch.device("cuda") where a GPU exists."""
    return torch.device(request.param)


@pytest.fixture(params=list(DTYPES.values()), ids=list(DTYPES))
def dtype(request) -> torch.dtype:
    """float32 (the default of every API) and float64 (gradchecks, reference comparisons)."""
    return request.param


@pytest.fixture()
def body_model64(body_model):
    """A float64 copy of the session model, for this test only."""
    return copy.deepcopy(body_model).double()


@pytest.fixture()
def model_on(body_model, device, dtype):
    """A copy of the session model on ``device`` in ``dtype``, for this test only (buffers follow
    ``.to``; integer buffers keep their type)."""
    return copy.deepcopy(body_model).to(device=device, dtype=dtype)


@pytest.fixture(autouse=True)
def _shared_model_stays_float32(request):
    """A test that switched the shared session model to another dtype or device fails (it would
    silently change every later test)."""
    yield
    if "body_model" in request.fixturenames:
        m = request.getfixturevalue("body_model")
        assert m.template.dtype == torch.float32 and m.template.device.type == "cpu", \
            f"{request.node.nodeid} left the shared body model in {m.template.dtype} on {m.template.device}"


@pytest.fixture(scope="session")
def shared_data():
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not present at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="module")
def one_thread():
    """Run a module's tests on one torch thread: they are many small tensor ops, which a
    second OpenMP thread slows down on a shared 2-core machine (measured 0.5 s vs 11 s for a
    300-pose database build under load)."""
    with torch_threads(1):
        yield
