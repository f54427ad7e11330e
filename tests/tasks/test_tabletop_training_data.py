"""The tabletop frame cache: a run reads the frames a previous process encoded, bit for bit, and
never reads an entry of other data or older code."""

import json
import warnings

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from unildr_lab.checkpoint import save_tensors
from unildr_lab.tasks.tabletop import Tabletop
from unildr_lab.tasks.tabletop import training_data as td

TINY = dict(demos_per_family=3, max_steps=(6, 6, 6))


def _fresh(**kw) -> Tabletop:
    """A task as a new process would make it (nothing shared in memory), its data made."""
    td._SHARED.clear()
    task = Tabletop(**{**TINY, **kw})
    assert task.data.demos
    return task


def _batches(task) -> list:
    return [ex for step in range(3) for ex in task.batch(step, 8, seed=1)]


def _same(a, b) -> bool:
    def tensors(ex):
        return ([p.data for p in ex.inputs] + [s.features for s in ex.steps]
                + [ex.output.data] + [p.data for p in ex.output_context])
    return all(x.meta == y.meta
               and all(torch.equal(s, t) for s, t in zip(tensors(x), tensors(y), strict=True))
               for x, y in zip(a, b, strict=True))


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(td.CACHE_ENV, str(tmp_path))
    yield tmp_path / "tabletop"
    td._SHARED.clear()


def test_the_second_process_reads_the_first_ones_frames_bit_for_bit(cache, monkeypatch):
    monkeypatch.setenv(td.CACHE_ENV, "off")
    lazy = _fresh()
    assert lazy.data.source == "encoded" and td.cache_dir() is None and td.cache_entry(lazy) is None
    reference = _batches(lazy)
    monkeypatch.setenv(td.CACHE_ENV, str(cache.parent))
    td._SHARED.clear()
    entry = td.cache_entry(Tabletop(**TINY))                 # named before any demo is made
    first = _fresh()
    assert first.data.source == "encoded" and not cache.exists()           # nothing read yet
    assert _same(_batches(first), reference)       # past FILL_SHARE of the frames: fills the cache
    assert first.data.source == "built" and list(cache.glob("*.safetensors")) == [entry]
    second = _fresh()
    assert second.data.source == "cache" and _same(_batches(second), reference)
    # every frame of every demo is in the entry, including each demo's final scene
    assert all((d, len(demo.scenes) - 1) in second.data.memo for d, demo in enumerate(second.demos))


def test_a_short_run_encodes_only_its_own_frames_and_writes_nothing(cache, monkeypatch):
    monkeypatch.setattr(td, "FILL_SHARE", 0.9)
    task = _fresh()
    task.batch(0, 2, seed=1)
    assert task.data.source == "encoded" and not cache.exists()
    assert 0 < len([k for k in task.data.memo if isinstance(k[1], int)]) < task.data.n_frames


def test_other_data_or_other_code_names_another_entry(cache, monkeypatch):
    a = _fresh()
    name = a.data.entry_name(a)
    assert _fresh(demo_seed=1).data.entry_name(a) != name                  # other demos
    assert _fresh(cloud_points=128).data.entry_name(a) != name             # other frames
    assert _fresh(observation="decision").data.entry_name(a) == name       # same frames
    monkeypatch.setattr(td, "_source_digest", lambda: "edited")
    assert a.data.entry_name(a) != name                                    # edited source


def test_an_unusable_entry_is_reported_and_rebuilt(cache):
    reference = _batches(_fresh())
    (entry,) = cache.glob("*.safetensors")
    entry.write_bytes(entry.read_bytes()[:100])                             # torn / truncated
    with pytest.warns(UserWarning, match="unusable"):
        again = _fresh()
    assert _same(_batches(again), reference) and again.data.source == "built"
    assert _fresh().data.source == "cache"


def test_an_entry_of_other_demos_is_never_read(cache):
    a = _fresh()
    _batches(a)
    other = _fresh(demo_seed=5)
    _batches(other)
    (cache / f"{other.data.entry_name(other)}.safetensors").unlink()
    # the other config's name now holds this config's frames: their demos do not match
    mine, theirs = (cache / f"{t.data.entry_name(t)}.safetensors" for t in (a, other))
    mine.rename(theirs)
    with pytest.warns(UserWarning, match="not this config's"):
        again = _fresh(demo_seed=5)
    assert again.data.source == "encoded" and not again.data.memo                  # nothing read


def test_a_run_that_reads_an_entry_runs_no_expert(cache, monkeypatch):
    reference = _batches(_fresh())                                      # builds the entry
    td._SHARED.clear()

    def no_expert(*a, **k):
        raise AssertionError("the demos were made although the entry lists them")
    expert = td.make_demos
    monkeypatch.setattr(td, "make_demos", no_expert)
    task = Tabletop(**TINY)
    assert task.data.source == "cache" and _same(_batches(task), reference)
    with pytest.raises(AssertionError, match="were made"):
        _ = task.data.demos                                              # scenes: made on demand
    monkeypatch.setattr(td, "make_demos", expert)
    assert [td.DemoInfo.of(d).row() for d in task.data.demos] == [i.row() for i in task.data.info]


def test_demos_made_later_are_checked_against_the_entrys_table(cache):
    _batches(_fresh())
    (entry,) = cache.glob("*.safetensors")
    with safe_open(str(entry), "pt") as f:
        meta = f.metadata()
    rows = json.loads(meta["demos"])
    rows[0][2] += 1                                                      # another reset seed
    save_tensors(entry, load_file(str(entry)), metadata={**meta, "demos": json.dumps(rows)})
    td._SHARED.clear()
    task = Tabletop(**TINY)
    assert task.data.source == "cache" and task.data.info[0].seed == rows[0][2]
    for _ in range(2):                                                   # and again: never kept
        with pytest.raises(ValueError, match="not the ones the frame cache entry lists"):
            _ = task.data.demos


def test_kept_example_parts_are_the_parts_made_again(cache, monkeypatch):
    # a part is made once per demo, key and config, then the same object
    data, made_now = _fresh().data, []
    keep = data.keeper("config a", 0)
    first = keep(("x", 0), lambda: made_now.append(1) or object())
    assert keep(("x", 0), lambda: made_now.append(1) or object()) is first and made_now == [1]
    assert data.keeper("config b", 0)(("x", 0), object) is not first
    kept = _batches(_fresh()) + _batches(_fresh())      # the second task reads them from memory
    monkeypatch.setattr(td.TrainingData, "keeper", lambda self, scope, d: lambda what, make: make())
    made = _batches(_fresh()) + _batches(_fresh())
    assert _same(kept, made)
    # another example config over the same data keeps its own parts
    a, b = _fresh(), Tabletop(**TINY, action_horizon=2)
    assert a.data is b.data and {ex.output.data.shape[0] for ex in _batches(a)} == {a.cfg.action_horizon}
    assert {ex.output.data.shape[0] for ex in _batches(b)} == {2}


def test_an_unwritable_cache_warns_and_trains_on(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.setenv(td.CACHE_ENV, str(blocker))
    task = _fresh()
    with pytest.warns(UserWarning, match="could not write"):
        assert len(_batches(task)) == 24
    assert task.data.source == "encoded" and len(task.data.memo) > task.data.n_frames   # all encoded
    td._SHARED.clear()


def test_no_cache_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv(td.CACHE_ENV, "off")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _batches(_fresh())
    assert not any(tmp_path.iterdir())
    td._SHARED.clear()
