# `make demo` and `make test` each set up .venv on first use (torch's CPU build first), then run.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test paper lint bench clean

$(STAMP): pyproject.toml
	@echo "setup 1/3: creating $(VENV)"
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "setup 2/3: torch, CPU build (about a minute on first use)"
	$(PY) -m pip install -q torch==2.13.0
	@echo "setup 3/3: tnctl and its dependencies (mujoco, dm-control, rerun-sdk, ...)"
	$(PY) -m pip install -q -e '.[dev,ray]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/tnctl simulate --controller lqr --init theta1=0.1,theta2=-0.1 --duration 8 --release-at 3 \
		--rrd runs/lqr_release.rrd --out runs/lqr_release.npz --json runs/lqr_release.json
	$(VENV)/bin/tnctl experiment demo --out runs/demo --force
	@echo "open a recording with: $(VENV)/bin/rerun runs/demo/adaptive/adaptive.rrd"

paper: $(STAMP)
	$(VENV)/bin/tnctl experiment paper --out runs/paper --force -v
	@echo "report: runs/paper/report.md"

test: $(STAMP)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check sim tnctl tools tests

bench: $(STAMP)  # the latency and throughput benchmarks (bench_models, which trains baselines, is separate)
	$(PY) tools/bench_sim.py
	$(PY) tools/bench_estimation.py
	$(PY) tools/bench_control.py
	$(PY) tools/bench_adaptive.py
	$(PY) tools/bench_sweep.py

.PHONY: model
model: $(STAMP)  # the shipped Tustin-Net (assets/models/tn_nominal): collect, train, refine (tools/train_default.sh)
	tools/train_default.sh

clean:
	rm -rf $(VENV) runs build *.egg-info
