# One entry point for setup, tests and the demo. See README.md.
SHELL := /bin/bash
VENV  ?= .venv
PY    := $(VENV)/bin/python
STAMP := $(VENV)/.setup-done
APT_PACKAGES := libegl1 libgl1 libgl1-mesa-dri libosmesa6 libxrender1 chromium
export PYOPENGL_PLATFORM ?= egl
export PYGLET_HEADLESS ?= 1

CLUSTER_APT := slurm-wlm munge
.PHONY: setup test demo bench clean models cluster-setup cluster-test

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	@if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	  missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	  if [ -n "$$missing" ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; fi; \
	fi
	test -x $(PY) || python3 -m venv $(VENV)
	# torch first and alone: pip then takes the CPU wheel that lies on disk.
	$(PY) -m pip install -q torch==2.13.0
	echo "torch==2.13.0" > $(VENV)/constraints.txt
	$(PY) -m pip install -q -c $(VENV)/constraints.txt -e '.[test,bench,fit]'
	$(PY) tools/fetch_pose_model.py
	touch $(STAMP)

test: setup
	$(PY) -m pytest -q

demo: setup
	PATH="$(abspath $(VENV))/bin:$$PATH" bash tools/demo.sh demo_out

bench: setup
	for b in bench/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

# MobileSAM for the labeller (downloads ~38 MB once; make test never needs it). docs/models.md
models: setup
	$(VENV)/bin/hcdata models get mobile-sam

# A throwaway single-node Slurm (tools/slurm_local.sh) runs the chain as job arrays and a
# 2-process training under srun torchrun (tests/test_cluster_slurm.py, docs/cluster.md).
# Its apt packages are installed here only, never by `make setup`.
cluster-setup: setup
	@if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	  missing=""; for p in $(CLUSTER_APT); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	  if [ -n "$$missing" ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; fi; \
	fi

cluster-test: cluster-setup
	HCDATA_SLURM_TEST=1 $(PY) -m pytest -q -rs tests/test_cluster_slurm.py

clean:
	rm -rf demo_out .pytest_cache
