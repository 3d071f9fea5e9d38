import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("DIFFUSERS_OFFLINE", "1")

import pytest  # noqa: E402
import torch  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402


@pytest.fixture
def quiet():
    """A progress-bar factory that prints nothing."""
    return lambda total: tqdm(total=total, disable=True)


@pytest.fixture(autouse=True)
def _deterministic():
    torch.manual_seed(1234)
    yield
