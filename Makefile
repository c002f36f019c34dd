# The two commands of the README: `make demo` and `make test`. Both bootstrap what they need.
VENV ?= .venv
PY := $(VENV)/bin/python
WORKERS ?= 1
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: setup demo test bench clean-workdir

setup:
	@bash scripts/bootstrap.sh

demo: setup
	$(PY) -m pipeline.cli run SurfaceSplatCycle --scene demo --config configs/demo.yaml --workers $(WORKERS)

test: setup
	$(PY) -m pytest tests

bench: setup
	$(PY) bench/rasterizer.py && $(PY) bench/sdf.py && $(PY) bench/pipeline.py

clean-workdir:
	find workdir -mindepth 1 ! -name .gitkeep -exec rm -rf {} +
