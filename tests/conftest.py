"""Shared fixtures: tests run on tiny configurations and data the kit generates itself."""

import atexit
import os
import shutil
import tempfile

import pytest
import torch

os.environ.setdefault("UNILDR_FAST", "1")
# the tabletop frame cache (tasks/tabletop/training_data.py) of this test session only
os.environ["UNILDR_CACHE"] = tempfile.mkdtemp(prefix="unildr-test-cache-")
atexit.register(shutil.rmtree, os.environ["UNILDR_CACHE"], ignore_errors=True)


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


@pytest.fixture
def float64():
    """Build models and draw data in float64 for the test: comparisons of two computation
    orders (packed / alone, cached / recomputed, batched / alone, loop / packed) then differ by
    float64 roundoff, which no processor's kernels can bring near the tolerances the tests
    derive from it (see the tolerance notes in test_model.py and test_distributed.py)."""
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(default)


def _as_float64(model, examples):
    """A float64 copy of a (float32) model, and the examples with their continuous data in float64."""
    import copy
    import dataclasses

    from unildr_lab.chain import Piece

    def cast(p):
        fields = ("data",) if isinstance(p, Piece) else ("features", "target")
        return dataclasses.replace(p, **{f: getattr(p, f).double() for f in fields
                                         if getattr(p, f) is not None and getattr(p, f).is_floating_point()})

    examples = [dataclasses.replace(ex, inputs=[cast(p) for p in ex.inputs],
                                    steps=[cast(s) for s in ex.steps], output=cast(ex.output),
                                    output_context=[cast(p) for p in ex.output_context])
                for ex in examples]
    return copy.deepcopy(model).double(), examples


@pytest.fixture
def as_float64():
    """``as_float64(model, examples) -> (model, examples)`` in float64, for a model that a
    fixture built (and trained) in float32; see :func:`float64`."""
    return _as_float64
