"""Checkpoints (unildr_lab.checkpoint, docs/design.md#what-counts-as-working "nothing lost"):
safetensors + JSON round trip, a checkpoint of another configuration or a missing / unreadable file is a clear
``CheckpointError``, writes are atomic, and no pickle is ever loaded."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import unildr_lab
from unildr_lab import UniLaDiR, UniLaDiRConfig
from unildr_lab import checkpoint as ckpt
from unildr_lab.checkpoint import CheckpointError, load_model, load_state, save_model

CFG = dict(hidden_size=32, num_layers=1, num_heads=2, d_latent=8, n_query=2, vocab_size=24,
           feature_dims={"image": 6}, max_positions=64, max_blocks=4, max_answer_tokens=2)
PACKAGE = Path(unildr_lab.__file__).parent


def model_for(seed: int = 0, **kw) -> UniLaDiR:
    torch.manual_seed(seed)
    return UniLaDiR(UniLaDiRConfig(**{**CFG, **kw}))


def assert_same_weights(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def leftovers(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if p.name.startswith(".") or p.name.endswith(".tmp")]


# --- round trip ---------------------------------------------------------------------------------

def test_save_load_round_trip(tmp_path):
    model = model_for(seed=3)
    save_model(tmp_path, model, {"task": "pointer-chase", "step": 7})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json", "model.safetensors"]
    loaded, cfg_json = load_model(tmp_path)
    assert loaded.cfg == model.cfg and not loaded.training
    assert (cfg_json["task"], cfg_json["step"]) == ("pointer-chase", 7)
    assert cfg_json["model"] == model.cfg.to_dict()
    assert_same_weights(loaded, model)
    other = model_for(seed=4)
    assert any(not torch.equal(p, q) for p, q in zip(other.parameters(), model.parameters(), strict=True))
    load_state(other, tmp_path)                           # into an existing model of the same config
    assert_same_weights(other, model)


def test_the_weights_file_is_plain_safetensors(tmp_path):
    model = model_for()
    save_model(tmp_path, model)
    state = load_file(str(tmp_path / "model.safetensors"))
    assert state.keys() == model.state_dict().keys()
    header = (tmp_path / "model.safetensors").read_bytes()
    size = int.from_bytes(header[:8], "little")           # safetensors: u64 length, then JSON
    assert json.loads(header[8: 8 + size]).keys() >= state.keys()


def test_save_tensors_round_trip_with_metadata(tmp_path):
    t = {"a": torch.arange(6.0).reshape(2, 3).t(), "b": torch.tensor([1, 2], dtype=torch.int64)}
    ckpt.save_tensors(tmp_path / "x.safetensors", t, metadata={"note": "hi"})
    back = load_file(str(tmp_path / "x.safetensors"))
    assert torch.equal(back["a"], t["a"]) and torch.equal(back["b"], t["b"])   # non-contiguous is fine


# --- another configuration ----------------------------------------------------------------------

def test_another_width_is_a_shape_mismatch_naming_the_tensor(tmp_path):
    save_model(tmp_path, model_for())
    with pytest.raises(CheckpointError, match="another configuration") as err:
        load_state(model_for(hidden_size=48), tmp_path)
    msg = str(err.value)
    assert "shape mismatch" in msg and "backbone.blocks.0" in msg and "(32" in msg and "(48" in msg
    assert str(tmp_path / "model.safetensors") in msg


def test_more_layers_names_the_missing_tensors_fewer_the_unexpected(tmp_path):
    save_model(tmp_path / "one", model_for())
    save_model(tmp_path / "two", model_for(num_layers=2))
    with pytest.raises(CheckpointError, match=r"missing \['backbone\.blocks\.1\."):
        load_state(model_for(num_layers=2), tmp_path / "one")
    with pytest.raises(CheckpointError, match=r"unexpected \['backbone\.blocks\.1\."):
        load_state(model_for(), tmp_path / "two")


def test_a_failed_load_leaves_the_model_untouched(tmp_path):
    save_model(tmp_path, model_for(seed=1, num_layers=2))
    target = model_for(seed=2)
    before = {k: v.clone() for k, v in target.state_dict().items()}
    with pytest.raises(CheckpointError):
        load_state(target, tmp_path)
    assert all(torch.equal(v, before[k]) for k, v in target.state_dict().items())


def test_config_json_that_disagrees_with_the_weights(tmp_path):
    save_model(tmp_path, model_for())
    cfg = json.loads((tmp_path / "config.json").read_text())
    cfg["model"]["num_layers"] = 2
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="missing"):
        load_model(tmp_path)


@pytest.mark.parametrize("edit,match", [
    (lambda c: c.pop("model"), "has no 'model' section"),
    (lambda c: c["model"].update(n_query=0), "n_query"),
    (lambda c: c["model"].update(no_such_field=1), "no_such_field"),
])
def test_a_bad_config_json_is_a_checkpoint_error(tmp_path, edit, match):
    save_model(tmp_path, model_for())
    cfg = json.loads((tmp_path / "config.json").read_text())
    edit(cfg)
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=match):
        load_model(tmp_path)


# --- missing and unreadable files ---------------------------------------------------------------

def test_a_missing_folder_or_file_names_the_path(tmp_path):
    with pytest.raises(CheckpointError, match=re.escape(str(tmp_path / "nowhere" / "config.json"))
                       + " does not exist"):
        load_model(tmp_path / "nowhere")
    save_model(tmp_path, model_for())
    (tmp_path / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="model.safetensors does not exist"):
        load_model(tmp_path)


def test_invalid_json_is_a_checkpoint_error(tmp_path):
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="config.json is not valid JSON"):
        ckpt.read_json(tmp_path / "config.json")
    assert issubclass(CheckpointError, ValueError)        # the CLI reports it as an error, exit 2


class _Marker:
    """Unpickling this object would create ``path``: the test that nothing unpickles."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (Path.touch, (Path(self.path),))


@pytest.mark.parametrize("payload", ["pickle", "truncated"])
def test_a_pickle_or_truncated_file_is_refused_not_executed(tmp_path, payload):
    model = model_for()
    save_model(tmp_path, model)
    weights = tmp_path / "model.safetensors"
    marker = tmp_path / "unpickled"
    if payload == "pickle":                              # a torch.save file under the safetensors name
        torch.save({"state": model.state_dict(), "trap": _Marker(marker)}, weights)
    else:
        weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="model.safetensors is not a readable safetensors file"):
        load_state(model_for(), tmp_path)
    assert not marker.exists()


PICKLE_IMPORT = re.compile(r"^\s*(?:import|from)\s+(pickle|cPickle|_pickle|dill|joblib|cloudpickle)\b", re.M)
PICKLE_CALLS = re.compile(r"\bpickle\.loads?\(|allow_pickle\s*=\s*True")


def pickle_uses(src: str) -> list[str]:
    """Every ``torch.load(...)`` without ``weights_only=True``, pickle-family import, or pickle call."""
    bad = []
    for m in re.finditer(r"\btorch\.load\(", src):
        call = src[m.start(): src.find(")", m.end()) + 1]        # to the first ')': enough for this
        if "weights_only=True" not in call:
            bad.append(call)
    bad += [f"import {m.group(1)}" for m in PICKLE_IMPORT.finditer(src)]
    bad += [m.group(0) for m in PICKLE_CALLS.finditer(src)]
    return bad


def test_the_pickle_scan_flags_what_it_should():
    src = ("import pickle\nfrom dill import x\na = torch.load(f)\nb = torch.load(f, weights_only=True)\n"
           "c = np.load(f, allow_pickle=True)\nd = pickle.loads(s)\n")
    assert pickle_uses(src) == ["torch.load(f)", "import pickle", "import dill",
                                "allow_pickle=True", "pickle.loads("]


def test_no_pickle_anywhere_in_the_package():
    """``torch.load`` only with ``weights_only=True``; no pickle, dill or joblib
    (docs/design.md#what-counts-as-working)."""
    files = sorted(PACKAGE.rglob("*.py"))
    assert len(files) > 20 and PACKAGE / "checkpoint.py" in files
    bad = {str(f.relative_to(PACKAGE)): u for f in files if (u := pickle_uses(f.read_text()))}
    assert bad == {}


# --- atomic writes ------------------------------------------------------------------------------

def _failing_writer(tmp: str) -> None:
    Path(tmp).write_text('{"half": ')                   # a partial write, then the crash
    raise OSError("disk full")


def test_atomic_write_keeps_the_old_file_when_the_writer_fails(tmp_path):
    path = tmp_path / "config.json"
    ckpt.write_json(path, {"version": 1})
    with pytest.raises(OSError, match="disk full"):
        ckpt.atomic_write(path, _failing_writer)
    assert ckpt.read_json(path) == {"version": 1}
    assert leftovers(tmp_path) == []


def test_atomic_write_without_an_old_file_leaves_nothing(tmp_path):
    with pytest.raises(OSError, match="disk full"):
        ckpt.atomic_write(tmp_path / "sub" / "new.json", _failing_writer)
    assert list((tmp_path / "sub").iterdir()) == []


def test_a_crash_while_saving_weights_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    old = model_for(seed=1)
    save_model(tmp_path, old)

    def crash(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"\x00" * 64)
        raise OSError("killed")

    monkeypatch.setattr(ckpt, "save_file", crash)
    with pytest.raises(OSError, match="killed"):
        save_model(tmp_path, model_for(seed=2))
    monkeypatch.undo()
    loaded, _ = load_model(tmp_path)
    assert_same_weights(loaded, old)
    assert leftovers(tmp_path) == []


def test_write_json_replaces_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "m.json"
    ckpt.write_json(path, {"a": 1})
    ckpt.write_json(path, {"b": [1, 2]})
    assert ckpt.read_json(path) == {"b": [1, 2]}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json"]
