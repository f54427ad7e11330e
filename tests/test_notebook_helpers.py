"""unildr_lab.notebook: load_or_train, plan, the shipped list; unildr_lab.viz.inline / show_rrd."""

import base64

import pytest

from unildr_lab import notebook as nbh


def test_shipped_lists_the_checkpoints_on_disk():
    found = nbh.shipped()
    on_disk = sorted((p.parent.parent.name, p.parent.name) for p in nbh.CKPT.glob("*/*/model.safetensors"))
    assert found == on_disk
    assert all(t == "pointer-chase" for t, _ in nbh.shipped("pointer-chase"))


@pytest.mark.skipif(not (nbh.CKPT / "pointer-chase" / "unildr" / "model.safetensors").is_file(),
                    reason="no shipped pointer-chase unildr")
def test_load_or_train_loads_the_shipped_checkpoint():
    run = nbh.load_or_train("pointer-chase", "unildr")
    model, task = run
    assert run.source == "shipped" and run.is_result and run.folder == nbh.CKPT / "pointer-chase" / "unildr"
    assert task.name == "pointer-chase" and model.cfg.n_query >= 1
    assert "shipped" in run.note and "NOT a result" not in run.note


def test_load_or_train_smoke_run_is_labelled(monkeypatch):
    monkeypatch.setattr(nbh, "FAST", True)
    monkeypatch.setattr(nbh, "RUNS", nbh.ROOT / "runs" / "no-such-folder")
    run = nbh.load_or_train("pointer-chase", "cosine", smoke_steps=2, smoke={"batch_size": 2},
                            model_overrides=dict(hidden_size=16, num_layers=1, num_heads=2, d_latent=4))
    assert run.source == "smoke run" and not run.is_result and run.folder is None
    assert "NOT a result" in run.note and nbh.smoke_banner(run)


def test_plan_says_what_it_trains(monkeypatch, capsys):
    monkeypatch.setattr(nbh, "FAST", False)
    shipped = nbh.shipped()
    if shipped:
        task, variant = shipped[0]
        assert "shipped" in nbh.plan([(task, variant)])[0]
    lines = nbh.plan([("pointer-chase", "cosine")])
    assert "TRAINS" in lines[0] and "steps" in lines[0]
    assert "TRAINS" in capsys.readouterr().out


def test_estimate_from_a_measured_run():
    if not nbh.shipped("pointer-chase"):
        pytest.skip("no shipped pointer-chase run to estimate from")
    eta, why = nbh.estimate_seconds("pointer-chase", "cosine", 100)
    assert eta is not None and eta > 0 and "s/step" in why


def test_fallback_bundle_has_the_widget_and_a_png():
    import ipywidgets as w

    from unildr_lab.viz.inline import fallback_bundle

    png = b"\x89PNG\r\n\x1a\nfake"
    bundle = fallback_bundle(w.IntSlider(3), png, text="a slider")
    assert "application/vnd.jupyter.widget-view+json" in bundle
    assert base64.b64decode(bundle["image/png"]) == png and bundle["text/plain"] == "a slider"


def test_show_rrd_outside_ipython_prints_the_standalone_command(tmp_path, capsys):
    from unildr_lab.viz.rollout_rerun import show_rrd, viewer_command

    path = tmp_path / "x.rrd"
    path.write_bytes(b"")
    assert show_rrd(path) is None                       # no IPython: nothing displayed
    out = capsys.readouterr().out
    cmd = viewer_command(path)
    assert cmd in out and str(path.resolve()) in cmd and "rerun" in cmd.split()[0]
