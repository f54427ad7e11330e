"""Shared fixtures: tests run on tiny configurations and data the kit generates itself."""

import os

import pytest
import torch

os.environ.setdefault("UNILDR_FAST", "1")


@pytest.fixture(scope="session", autouse=True)
def one_thread():
    """Tiny matrices: one thread is faster, and immune to other jobs on a 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
