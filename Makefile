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
# carrl's own caches and training runs are not set here: they go to the per-user cache folder
# (carrl.io.cache_dir; $CARRL_CACHE_DIR if set), the same for make, tools/ and the carrl command.
# Small matrices everywhere: one BLAS thread each (a second only spins; on a busy 2-core machine
# multi-threaded OpenBLAS made GA3C-CADRL's forward pass 300x slower, measured).
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: env test test-fast lint book serve figures train ship ship-highway bench clean

env: $(STAMP)

# environment.lock pins packages for CPython 3.11 (any 3.11.x; pyproject.toml: requires-python
# >=3.11). Checked before the venv is made: an older Python stops here with what to do, a newer one
# gets a warning (some pins may have no wheel for it).
CHECK_PYTHON := import sys; v = "%d.%d.%d" % sys.version_info[:3]; \
  sys.exit("make: carrl needs Python 3.11 or newer (environment.lock pins packages for CPython \
  3.11), but " + sys.executable + " is Python " + v + ". Install Python 3.11 and run make \
  PYTHON=python3.11 (or delete a .venv made with an older Python).") \
  if sys.version_info < (3, 11) else None; \
  sys.version_info[:2] > (3, 11) and sys.stderr.write("make: warning: environment.lock was made \
  for Python 3.11; " + sys.executable + " is Python " + v + "\n")

$(STAMP): environment.lock pyproject.toml
	@if test -x $(PY); then $(PY) -c '$(CHECK_PYTHON)'; else $(PYTHON) -c '$(CHECK_PYTHON)'; fi
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r environment.lock
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -m pip check
	touch $(STAMP)

lint: $(STAMP)
	$(PY) -m ruff check .

# The whole suite on TEST_WORKERS processes (pytest-xdist; results do not depend on it).
TEST_WORKERS ?= 2
test: $(STAMP) lint
	$(PY) -m pytest -q -n $(TEST_WORKERS)

# The unit tests alone (no notebooks, installs or slow recomputations; 25 examples per property
# test): the core in a minute or two. `make test` stays the whole suite.
test-fast: $(STAMP) lint
	HYPOTHESIS_PROFILE=fast $(PY) -m pytest -q -n $(TEST_WORKERS) -m "not slow and not notebook and not install"

# Execute every notebook (jupytext -> papermill) into book/_generated, then build the book into
# book/_build/html. A failing notebook fails the build. MODE=full (default) is the paper's
# protocol, 5 seeds x 100 episodes per point; MODE=quick for development. ARGS go to
# tools/build_book.py, e.g. make book ARGS="--only 05_trajectories -p sigma 0.3 --out /tmp/mine"
MODE ?= full
ARGS ?=
book: $(STAMP)
	$(PY) tools/build_book.py --mode $(MODE) $(ARGS)

# Serve the built book on http://127.0.0.1:$(PORT)/ until Ctrl-C (the standard library only, so
# no venv needed): the rerun viewer in the pages needs HTTP, browsers do not run it from file://.
PORT ?= 8000
serve:
	$(PYTHON) tools/serve_book.py --port $(PORT)

# Kept for older instructions (`make figures FULL=1`): the same as make book.
figures: book

# Train both models with their configs' seeds into new run folders under runs/ in the per-user
# cache (<name>-seed<S>-<time>); the shipped models are not touched. `make train STEPS=2000` is a
# smoke run; TRAIN_OUT=DIR writes into DIR instead. `make ship` replaces the shipped models.
STEPS     ?=
TRAIN_OUT ?=
TRAIN_ARGS = $(if $(STEPS),--steps $(STEPS)) $(if $(TRAIN_OUT),--out $(TRAIN_OUT))

train: $(STAMP)
	$(PY) -m carrl train cartpole $(TRAIN_ARGS)
	$(PY) -m carrl train collision-avoidance $(TRAIN_ARGS)

# Retrain the shipped models over carrl/data/models (package data, about 25 minutes), measure the
# training benchmark and rewrite both model cards from the new files (a sweep each).
ship: $(STAMP)
	$(PY) -m carrl train cartpole --ship
	$(PY) -m carrl train collision-avoidance --ship
	$(PY) benchmarks/bench_train.py --json $(CACHE)/bench_train.json
	$(PY) -m carrl card cartpole --ship
	$(PY) -m carrl card collision-avoidance --ship --benchmark $(CACHE)/bench_train.json

# Our highway driver (beyond the paper; hours on a shared 2-core machine): retrain it over the
# shipped model, re-card it, and regenerate its shipped sweep rows (carrl/data/results) on 2 cores.
ship-highway: $(STAMP)
	$(PY) -m carrl train highway --ship
	$(PY) -m carrl card highway --ship
	$(PY) -m carrl results highway --regenerate --jobs 2

# Speed claims, each measured side by side in one run (see each script's docstring).
bench: $(STAMP)
	for script in benchmarks/bench_*.py; do echo "== $$script"; $(PY) $$script || exit 1; done

clean:
	rm -rf book/_build book/_generated build .pytest_cache .ruff_cache
