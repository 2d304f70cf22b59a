# `make demo` and `make test` each set up .venv on first use (torch's CPU build first), then run.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test test-fast paper lint bench constraints clean

$(STAMP): pyproject.toml constraints.txt
	@echo "setup 1/3: creating $(VENV)"
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "setup 2/3: torch, CPU build (about a minute on first use)"
	$(PY) -m pip install -q torch==2.13.0
	@echo "setup 3/3: tnctl and its dependencies (mujoco, dm-control, rerun-sdk, ...), at the versions of constraints.txt"
	$(PY) -m pip install -q -c constraints.txt -e '.[dev,ray]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/tnctl simulate --controller lqr --duration 8 --release-at 3 \
		--rrd runs/lqr_release.rrd --out runs/lqr_release.npz --json runs/lqr_release.json
	$(VENV)/bin/tnctl experiment demo --out runs/demo --force
	@echo "open a recording with: $(VENV)/bin/rerun runs/demo/adaptive/adaptive.rrd"

paper: $(STAMP)
	$(VENV)/bin/tnctl experiment paper --out runs/paper --force -v
	@echo "report: runs/paper/report.md"

# The suite runs on every core (pytest-xdist; work stealing keeps the long end-to-end tests from trailing). On 2 cores
# `make test` took 187-201 s on a fresh clone (1047 tests, 2026-12-22 around 03:00, a quiet hour: the commit before
# took 202 s between the two runs; the same VM ran it in 304-314 s an hour earlier) and `make test-fast` 31 s (838).
# Tests of 1 s or more are marked slow.
PYTEST := $(PY) -m pytest -q -n auto --dist worksteal

test: $(STAMP)  # the whole suite
	$(PYTEST)

test-fast: $(STAMP)  # the suite without the tests marked slow (end-to-end runs, any test of 1 s or more)
	$(PYTEST) -m "not slow"

lint: $(STAMP)  # lint, format check and type check (CI runs it before the tests)
	$(VENV)/bin/ruff check tnctl tools tests
	$(VENV)/bin/ruff format --check tnctl tools tests
	$(VENV)/bin/mypy

constraints: $(STAMP)  # record the versions the suite passes on (run after `make test` passes on new versions)
	{ echo "# The versions the suite last passed on (make constraints writes this from .venv); make and CI install with them."; \
	  echo "# pyproject.toml keeps open ranges for users elsewhere."; \
	  $(PY) -m pip freeze --exclude-editable | sed 's/^torch==\([0-9.]*\)+cpu$$/torch==\1/'; } > constraints.txt

bench: $(STAMP)  # the latency and throughput benchmarks (bench_models, which trains baselines, is separate)
	$(PY) tools/bench_sim.py
	$(PY) tools/bench_estimation.py
	$(PY) tools/bench_control.py
	$(PY) tools/bench_adaptive.py
	$(PY) tools/bench_sweep.py

.PHONY: model
model: $(STAMP)  # a shipped model: collect, then train (tn_nominal; MECHANISM=cart_double_pendulum) or identify (MECHANISM=acrobot|pendubot: rigid_NAME; MECHANISM=PATH: runs/models/rigid_NAME)
	MECHANISM=$(or $(MECHANISM),double_pendulum) tools/train_default.sh

clean:
	rm -rf $(VENV) runs build *.egg-info
