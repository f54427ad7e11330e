"""``import unildr_lab.viz`` is cheap: rerun, viser and matplotlib load only when a name is used."""

import subprocess
import sys

import pytest

import unildr_lab.viz as viz

HEAVY = ("rerun", "viser", "matplotlib", "sklearn", "ipywidgets")


def _loaded_after(code: str) -> set[str]:
    probe = f"import sys\n{code}\nprint(','.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True,
                         timeout=60).stdout.strip()
    return set(filter(None, out.split(",")))


def test_package_import_loads_no_viewer():
    assert _loaded_after("import unildr_lab.viz") == set()


def test_a_name_loads_only_its_module():
    loaded = _loaded_after("from unildr_lab.viz import metrics_to_rrd")
    assert "rerun" in loaded and "viser" not in loaded


@pytest.mark.parametrize("name", viz.__all__)
def test_every_exported_name_resolves(name):
    assert getattr(viz, name) is not None
    assert name in dir(viz)


def test_unknown_name():
    with pytest.raises(AttributeError, match="no attribute"):
        viz.not_a_plot  # noqa: B018
