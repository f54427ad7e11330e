"""The ``zebra-cot`` task on a synthetic file in the Zebra-CoT layout that the test writes:
vocabulary, held-out split, chains, training and loading a run, the CLI, skipping bad rows
(``skip_bad`` / ``--skip-bad``), and SigLIP images on a tiny Janus backbone."""

from __future__ import annotations

import json

import pytest
import torch
from PIL import Image

from unildr_lab import runs
from unildr_lab.cli import main
from unildr_lab.datasets.zebra_cot import ZebraCoTError
from unildr_lab.datasets.zebra_cot_sample import sample_rows, write_zebra_cot_sample
from unildr_lab.seeds import HELD_OUT_SEED
from unildr_lab.tasks import get_task
from unildr_lab.tasks.zebra_cot import words_of

SMALL = dict(hidden_size=32, num_layers=1, num_heads=4)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = tmp_path_factory.mktemp("zebra") / "sample.parquet"
    write_zebra_cot_sample(path, sample_rows(30, seed=1))
    return path


def test_words_split_on_punctuation():
    assert words_of("The red square, 12 px.") == ["the", "red", "square", ",", "12", "px", "."]


def test_chains_vocabulary_and_held_out_rows(data):
    task = get_task("zebra-cot", path=str(data))
    assert len(task.rows) == 30
    assert {r.index for r in task.held_out_rows} == {0, 5, 10, 15, 20, 25}
    assert not {r.index for r in task.train_rows} & {r.index for r in task.held_out_rows}
    for w in ("largest", "square", "outline"):
        assert w in task.vocab.stoi
    batch = task.batch(3, 8, seed=0)
    assert [ex.meta["answer"] for ex in batch] == [ex.meta["answer"] for ex in task.batch(3, 8, seed=0)]
    held = {(r.question, r.answer) for r in task.held_out_rows}
    assert all(task.rows[ex.meta["index"]].index % 5 for ex in batch)               # never held out
    assert all((task.rows[ex.meta["index"]].question, ex.meta["answer"]) in held
               for ex in task.sample(6, seed=0))
    ex = next(e for e in (task.example(r) for r in task.rows) if any(s.modality == "image" for s in e.steps))
    assert ex.inputs[0].modality == "image" and ex.inputs[0].data.shape == (4, 48)    # 16 px / 8 px patches
    assert all(s.features.shape == (1, 48) for s in ex.steps if s.modality == "image")  # one pooled token
    assert ex.meta["hops"] == ex.n_steps
    assert task.vocab.decode(ex.output.data) == ex.meta["answer"]


def test_train_and_load_a_run(data, tmp_path):
    task = get_task("zebra-cot", path=str(data))
    runs.train("zebra-cot", "unildr", seed=0, out=tmp_path / "run", steps=3, progress=False,
               batch_size=4, task=task, model_overrides=SMALL)
    model, task2, cfg = runs.load_run(tmp_path / "run")
    assert cfg["task"] == "zebra-cot" and cfg["task_config"]["path"] == str(data)
    a, b = task.sample(4, seed=1), task2.sample(4, seed=1)
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x.inputs[0].data, y.inputs[0].data)
    res = task2.evaluate(model, n=8, data_seed=HELD_OUT_SEED)
    assert res["n"] == 8 and 0.0 <= res["accuracy"] <= 1.0


def test_cli_needs_data_with_zebra_cot(data, tmp_path):
    with pytest.raises(SystemExit, match="--data PATH"):
        main(["train", "--task", "zebra-cot", "--out", str(tmp_path / "x"), "--steps", "1"])
    with pytest.raises(SystemExit, match="--data PATH"):
        main(["train", "--task", "pointer-chase", "--data", str(data), "--out", str(tmp_path / "x")])


def test_missing_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.parquet"):
        get_task("zebra-cot", path=str(tmp_path / "nowhere.parquet"))
    with pytest.raises(ValueError, match="needs path"):
        get_task("zebra-cot")


def test_janus_images_are_siglip_tokens(data):
    pytest.importorskip("transformers")
    from unildr_lab.backbones.janus_images import SiglipImageEncoder
    task = get_task("zebra-cot", path=str(data))
    runs.train("zebra-cot", "direct", seed=0, out=None, steps=1, progress=False, batch_size=2,
               task=task, backbone="janus-tiny", model_overrides=SMALL)
    assert isinstance(task.encoder, SiglipImageEncoder) and task.feature_dims == {"image": 32}
    ex = task.sample(1, seed=0)[0]
    assert ex.inputs[0].data.shape == (4, 32)                   # the tiny tower: 16 px / 8 px patches


def folder_with_bad_rows(root):
    """Two shards of six sample rows; row 2 of the first has the reviewer's broken marker (a pair
    around text that spans two THOUGHTs), row 4 of the second a reasoning image nothing uses."""
    rows = sample_rows(12, seed=2)
    rows[2]["Text Reasoning Trace"] = ("THOUGHT 0: Draw <image_start>[reasoning_image_1] "
                                       "THOUGHT 1: done. <image_end>")
    rows[2]["reasoning_image_2"] = None
    rows[10]["reasoning_image_3"] = Image.new("RGB", (17, 33), (9, 99, 199))
    write_zebra_cot_sample(root / "train-00000-of-00002.parquet", rows[:6])
    write_zebra_cot_sample(root / "train-00001-of-00002.parquet", rows[6:])
    return root


def test_skip_bad_from_the_task_config_reaches_the_reader(tmp_path, capsys):
    folder = folder_with_bad_rows(tmp_path)
    with pytest.raises(ZebraCoTError, match=r"train-00000-of-00002.parquet, row 2: Text Reasoning "
                                            r"Trace: .*--skip-bad") as err:
        get_task("zebra-cot", path=str(folder))
    assert (err.value.row, err.value.column) == (2, "Text Reasoning Trace")
    task = get_task("zebra-cot", path=str(folder), skip_bad=True)
    assert task.cfg.skip_bad is True
    assert len(task.rows) == 10 and task.read_stats.skipped == 2
    assert task.read_stats.by_reason == {"not_a_placeholder": 1, "unreferenced_image": 1}
    assert [(e.source.name, e.row, e.column) for e in task.read_stats.errors] == [
        ("train-00000-of-00002.parquet", 2, "Text Reasoning Trace"),
        ("train-00001-of-00002.parquet", 4, "reasoning_image_3")]
    assert {(r.source.name, r.index) for r in task.rows}.isdisjoint(
        {("train-00000-of-00002.parquet", 2), ("train-00001-of-00002.parquet", 4)})
    err_text = capsys.readouterr().err
    assert "read 10 rows, skipped 2 bad rows" in err_text
    assert "1 not_a_placeholder" in err_text and "1 unreferenced_image" in err_text


def test_cli_skip_bad_reaches_the_reader_and_the_run(tmp_path, capsys):
    folder = folder_with_bad_rows(tmp_path / "data")
    base = ["train", "--task", "zebra-cot", "--data", str(folder), "--steps", "1", "--batch-size", "2",
            "--quiet"]
    assert main([*base, "--out", str(tmp_path / "stop")]) == 2
    err_text = capsys.readouterr().err
    assert "train-00000-of-00002.parquet, row 2: Text Reasoning Trace" in err_text
    assert "--skip-bad" in err_text
    assert main([*base, "--out", str(tmp_path / "run"), "--skip-bad"]) == 0
    assert "read 10 rows, skipped 2 bad rows: " in capsys.readouterr().err
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["task_config"]["skip_bad"] is True
    _, task, _ = runs.load_run(tmp_path / "run")          # the reloaded run skips the same rows
    assert len(task.rows) == 10 and task.read_stats.by_reason["unreferenced_image"] == 1
    with pytest.raises(SystemExit, match="--skip-bad"):
        main(["train", "--task", "pointer-chase", "--skip-bad", "--out", str(tmp_path / "x")])
