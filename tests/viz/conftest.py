"""Tiny random models and examples shared by the viz tests (headless matplotlib)."""

import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402
import torch  # noqa: E402

from unildr_lab.model import UniLaDiR  # noqa: E402
from unildr_lab.runs import model_config  # noqa: E402
from unildr_lab.tasks import get_task  # noqa: E402

TINY = dict(hidden_size=32, num_layers=1, num_heads=2, d_latent=8, n_query=4)


def tiny_model(task, variant: str = "unildr", seed: int = 0, **kw) -> UniLaDiR:
    torch.manual_seed(seed)
    return UniLaDiR(model_config(task, variant, **{**TINY, **kw})).eval()


@pytest.fixture(scope="session")
def make_model():
    """``make_model(task, variant="unildr", seed=0, **config_overrides)``: a tiny random model."""
    return tiny_model


@pytest.fixture(scope="session")
def pc_task():
    return get_task("pointer-chase")


@pytest.fixture(scope="session")
def pc_model(pc_task):
    return tiny_model(pc_task)


@pytest.fixture(scope="session")
def pc_examples(pc_task):
    """12 examples with text and image steps (K = 1..6)."""
    return pc_task.sample(12, seed=0)


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    import matplotlib.pyplot as plt

    plt.close("all")
