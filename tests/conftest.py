import os
from pathlib import Path

import pytest
import torch

from torchtrack.runtime import keep_freed_memory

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
