# slipgrip: every target installs what it needs into .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-all bench lint venv clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,lint]'
	touch $(STAMP)

venv: $(STAMP)

# numba's compiled kernels, cached beside their sources (__pycache__): compiled here,
# once per change of their module, not inside the first demo's or test's processes (a
# fresh clone's estimator spent 9 s of CPU compiling them at its start, and on a busy
# machine was not alive within the demo's 60 s)
KERNELS := $(VENV)/.kernels
$(KERNELS): $(STAMP) common/subpixel.py common/mdr.py
	$(BIN)/python -c 'import common.subpixel, common.mdr'
	touch $(KERNELS)

# mypy's files (common services tests bench) and exclusions are pyproject.toml's [tool.mypy]
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

test: lint $(KERNELS)
	$(BIN)/python -m pytest -q

test-all: lint $(KERNELS)
	$(BIN)/python -m pytest -q -m ''

# The dora-rs peer of bench/test_pipeline_latency.py runs in a venv of its own, with the
# project's dependencies pinned to the versions of .venv and dora-rs 1.1 beside them.
DORA_VENV := bench/dora/.venv
DORA_STAMP := $(DORA_VENV)/.installed

$(DORA_STAMP): $(STAMP)
	test -x $(DORA_VENV)/bin/python || $(PY) -m venv $(DORA_VENV)
	$(BIN)/python -m pip freeze --exclude-editable | grep -v '^-e' > $(DORA_VENV)/requirements.txt
	$(DORA_VENV)/bin/python -m pip install -q -r $(DORA_VENV)/requirements.txt 'dora-rs==1.1.*' 'dora-rs-cli==1.1.*'
	touch $(DORA_STAMP)

bench: $(STAMP) $(KERNELS)
	$(MAKE) $(DORA_STAMP) || echo "bench: dora-rs could not be installed; the latency bench skips its peer"
	$(BIN)/python -m pytest -q -s -m bench -p no:cacheprovider bench

demo: $(STAMP) $(KERNELS)
	$(BIN)/slipgrip demo

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
