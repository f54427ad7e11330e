# The kit's commands. Each target sets up .venv first (only when environment.txt changed).
PY      := .venv/bin/python
STAMP   := .venv/.env-stamp
export UNILDR_FAST ?= 0

.PHONY: setup lab test lint reproduce reproduce-quick

$(STAMP): environment.txt pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r environment.txt
	touch $(STAMP)

setup: $(STAMP)

## The main job: JupyterLab on notebooks/, bound to 127.0.0.1 (as root too: containers run as root).
## LAB_DIR and LAB_ARGS (extra jupyter options, e.g. --port=8899) are for tests and other setups.
LAB_DIR  ?= notebooks
LAB_ARGS ?=
JUPYTER  ?= .venv/bin/jupyter
lab: $(STAMP)
	$(JUPYTER) lab --ip=127.0.0.1 --no-browser --notebook-dir=$(LAB_DIR) \
	  $$(if [ "$$(id -u)" = 0 ]; then echo --allow-root; fi) $(LAB_ARGS)

## The whole test suite: unit tests, then every notebook with nbval in fast mode.
test: $(STAMP)
	$(PY) -m ruff check .
	UNILDR_FAST=1 $(PY) -m pytest tests notebooks --nbval-lax --nbval-current-env -p no:cacheprovider --durations=15

lint: $(STAMP)
	$(PY) -m ruff check .

## Every ablation and the intervention table, 3 seeds (resumable): figures/results.*, RESULTS.md
reproduce: $(STAMP)
	$(PY) -m unildr_lab reproduce --jobs 2

reproduce-quick: $(STAMP)
	$(PY) -m unildr_lab reproduce --quick --jobs 2 --runs runs/reproduce-quick --out runs/reproduce-quick/figures
