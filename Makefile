# make demo: set up .venv if needed, reproduce the paper's Section V (figures + summary)
# make test: set up .venv if needed, run the test suite
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
OUT ?= results

.PHONY: demo test lint format bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	# CPU-only torch first, so stable-baselines3 does not pull a multi-GB CUDA build.
	$(PY) -m pip install "torch==2.13.0" || $(PY) -m pip install torch --index-url https://download.pytorch.org/whl/cpu
	$(PY) -m pip install -e ".[all,rllib,torchrl]"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/formation-env reproduce --out-dir $(OUT)

test: $(STAMP)
	$(PY) -m pytest -q -n 2

lint: $(STAMP)
	$(VENV)/bin/ruff check .

format: $(STAMP)
	$(VENV)/bin/ruff format .

bench: $(STAMP)
	$(PY) benchmarks/throughput.py

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache
