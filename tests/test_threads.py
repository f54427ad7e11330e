"""The kit's thread policy (unildr_lab.threads): one thread unless UNILDR_THREADS / OMP_NUM_THREADS."""

import pytest
import torch

from unildr_lab import threads


@pytest.fixture(autouse=True)
def _restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_default_is_one_thread(monkeypatch):
    monkeypatch.delenv("UNILDR_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    torch.set_num_threads(2)
    assert threads.chosen()[0] == 1
    assert threads.set_default() == 1


def test_unildr_threads_wins(monkeypatch):
    monkeypatch.setenv("UNILDR_THREADS", "2")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert threads.set_default() == 2
    assert "UNILDR_THREADS=2" in threads.describe()


def test_omp_num_threads_is_left_alone(monkeypatch):
    monkeypatch.delenv("UNILDR_THREADS", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    torch.set_num_threads(2)
    assert threads.chosen()[0] is None
    assert threads.set_default() == 2          # torch read OMP_NUM_THREADS at start; not overridden


def test_explicit_argument_and_bad_values(monkeypatch):
    assert threads.set_default(2) == 2
    monkeypatch.setenv("UNILDR_THREADS", "zero")
    with pytest.raises(ValueError, match="UNILDR_THREADS"):
        threads.set_default()
    monkeypatch.setenv("UNILDR_THREADS", "0")
    with pytest.raises(ValueError, match="at least one"):
        threads.chosen()


def test_cli_and_notebook_helpers_apply_it(monkeypatch):
    monkeypatch.delenv("UNILDR_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    from unildr_lab.cli import main

    torch.set_num_threads(2)
    assert main(["variants"]) == 0
    assert torch.get_num_threads() == 1
