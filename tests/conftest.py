"""Shared fixtures: tests run on tiny configurations and data the kit generates itself."""

import os

import pytest
import torch

os.environ.setdefault("UNILDR_FAST", "1")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
