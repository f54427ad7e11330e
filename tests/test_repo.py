"""Repository-level checks: layout, offline defaults, notebook sizes."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_layout():
    for name in ("unildr_lab", "notebooks", "data", "figures", "tests", "environment.txt",
                 "README.md", "pyproject.toml", ".ci/run", "Makefile"):
        assert (ROOT / name).exists(), name


def test_environment_is_pinned():
    lines = [ln.strip() for ln in (ROOT / "environment.txt").read_text().splitlines()]
    reqs = [ln for ln in lines if ln and not ln.startswith("#")]
    assert "torch==2.13.0" in reqs
    for ln in reqs:
        assert ln == "-e ." or "==" in ln, f"unpinned requirement: {ln}"
    names = {ln.split("==")[0] for ln in reqs}
    for pkg in ("torch", "transformers", "jupyterlab", "matplotlib", "viser", "rerun-sdk",
                "scikit-learn", "ipywidgets", "pytest", "nbval", "safetensors"):
        assert pkg in names, pkg


def test_import_sets_offline_defaults():
    env = {k: v for k, v in os.environ.items() if k not in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")}
    code = "import os, unildr_lab; print(os.environ['HF_HUB_OFFLINE'], os.environ['TRANSFORMERS_OFFLINE'])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["1", "1"]
    env["HF_HUB_OFFLINE"] = "0"   # a user's own choice is kept
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[0] == "0"


def test_notebooks_are_small_and_stripped():
    nbs = sorted((ROOT / "notebooks").glob("*.ipynb"))
    assert nbs, "no notebooks"
    for nb in nbs:
        assert nb.stat().st_size < 1024 * 1024, f"{nb.name} is over 1 MiB"
        cells = json.loads(nb.read_text())["cells"]
        for c in cells:
            if c["cell_type"] == "code":
                assert not c.get("outputs"), f"{nb.name}: committed with outputs (run nbstripout)"


def test_console_script_matches_module():
    out = subprocess.run([sys.executable, "-m", "unildr_lab", "--version"], capture_output=True,
                         text=True, check=True).stdout
    import unildr_lab
    assert unildr_lab.__version__ in out
