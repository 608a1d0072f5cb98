# The two-command promise: `make book` and `make test` each set up .venv from environment.lock
# when it is missing (or the lock changed), then do their job.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.carrl-installed
CACHE  := $(CURDIR)/.cache

# Keep tools from writing into the home folder, and matplotlib headless.
export MPLBACKEND         := Agg
export MPLCONFIGDIR       := $(CACHE)/matplotlib
export IPYTHONDIR         := $(CACHE)/ipython
export JUPYTER_CONFIG_DIR := $(CACHE)/jupyter/config
export JUPYTER_DATA_DIR   := $(CACHE)/jupyter/data
export JUPYTER_RUNTIME_DIR:= $(CACHE)/jupyter/runtime
export SB3_LOGDIR         := $(CACHE)/sb3
export PYDEVD_DISABLE_FILE_VALIDATION := 1

.PHONY: env test lint book figures train bench clean

env: $(STAMP)

$(STAMP): environment.lock pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r environment.lock
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -m pip check
	touch $(STAMP)

lint: $(STAMP)
	$(PY) -m ruff check .

test: $(STAMP) lint
	$(PY) -m pytest -q

# Execute every notebook (jupytext -> papermill, quick mode) into book/_generated, then build
# the book into book/_build/html. A failing notebook fails the build.
book: $(STAMP)
	$(PY) tools/build_book.py --mode quick

# The same with the paper's protocol (5 seeds x 100 episodes per point): make figures FULL=1
figures: $(STAMP)
	$(PY) tools/build_book.py --mode $(if $(FULL),full,quick)

# Retrain the shipped models (models/*.zip + CSV logs + JSON run records) with their configs'
# seeds. `make train STEPS=2000` is a quick smoke run; it writes to .cache/train-smoke instead of
# models/ unless TRAIN_OUT is given.
STEPS     ?=
TRAIN_OUT ?= $(if $(STEPS),$(CACHE)/train-smoke,models)

train: $(STAMP)
	$(PY) -m carrl.train cartpole $(if $(STEPS),--steps $(STEPS)) --out $(TRAIN_OUT)
	$(PY) -m carrl.train collision-avoidance $(if $(STEPS),--steps $(STEPS)) --out $(TRAIN_OUT)

# Speed claims, each measured side by side in one run (see each script's docstring).
bench: $(STAMP)
	for script in benchmarks/bench_*.py; do echo "== $$script"; $(PY) $$script || exit 1; done

clean:
	rm -rf book/_build book/_generated build .pytest_cache .ruff_cache
