# One entry point for setup, tests and the demo. See README.md.
SHELL := /bin/bash
VENV  ?= .venv
PY    := $(VENV)/bin/python
STAMP := $(VENV)/.setup-done
APT_PACKAGES := libegl1 libgl1 libgl1-mesa-dri libosmesa6 libxrender1 chromium
export PYOPENGL_PLATFORM ?= egl
export PYGLET_HEADLESS ?= 1

.PHONY: setup test demo bench clean models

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

clean:
	rm -rf demo_out .pytest_cache
