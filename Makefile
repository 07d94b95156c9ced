# Two commands set everything up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
IBR    := $(VENV)/bin/ibr
STAMP  := $(VENV)/.ibr-installed

.PHONY: demo test env clean-demo

env: $(STAMP)

# (Re)create the environment when it is missing or the dependencies changed.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first and pinned: the CPU build on this machine's disk, not a CUDA download.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test,cluster,heic]'
	touch $(STAMP)

demo: $(STAMP)
	$(IBR) sample demo/sample
	# 3D Gaussian Splatting, fast preset: about 5 minutes on 2 CPU cores
	$(IBR) run demo/sample --workdir demo/work --config fast --eval
	@echo "fly-through: demo/work/out/flythrough.mp4"

test: $(STAMP)
	# two workers, one per core; a module's tests stay on one worker, so its fixtures are computed once
	$(PY) -m pytest -q -n 2 --dist loadscope

clean-demo:
	rm -rf demo
