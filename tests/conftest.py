import os
from pathlib import Path

import pytest
import torch

from torchtrack.runtime import keep_freed_memory, torch_threads

torch.set_num_threads(min(2, os.cpu_count() or 1))
keep_freed_memory()

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def body_model():
    from torchtrack.body import BodyModel

    return BodyModel.load()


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
