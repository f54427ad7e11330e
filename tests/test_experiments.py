"""experiments/curve.py: the learning-curve script the README cites runs, parses its fields and
prints one evaluation line per interval."""

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def load_curve():
    spec = importlib.util.spec_from_file_location("curve", ROOT / "experiments" / "curve.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_curve_prints_an_evaluation_every_interval(capsys):
    curve = load_curve()
    curve.main(["--variant", "unildr", "--steps", "4", "--every", "2", "--n", "6",
                "t.max_hops=2", "m.hidden_size=32", "m.num_layers=1", "m.num_heads=2",
                "r.batch_size=4"])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("step")]
    assert [int(re.match(r"step\s+(\d+)", ln).group(1)) for ln in lines] == [2, 4]
    for ln in lines:
        acc = float(re.search(r"accuracy (\d\.\d+)", ln).group(1))
        assert 0 <= acc <= 1 and "by hops {" in ln and "'diff'" in ln


def test_curve_fields_are_typed_and_bad_ones_named():
    curve = load_curve()
    t, m, r = curve.parse_fields(["t.grid=3", "t.distinct_colours=false", "m.d_latent=8", "r.lr=0.003",
                                  "r.note=text"])
    assert t == {"grid": 3, "distinct_colours": False} and m == {"d_latent": 8}
    assert r == {"lr": 0.003, "note": "text"}
    with pytest.raises(SystemExit, match="expected t.FIELD=V, m.FIELD=V or r.FIELD=V, got 'x.grid=3'"):
        curve.parse_fields(["x.grid=3"])

