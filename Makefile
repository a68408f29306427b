# make demo: set up .venv if needed, reproduce the paper's Section V (figures + summary)
# make test: set up .venv if needed, run the test suite
# make docs: the docs site (strict: any warning fails), docs/_build/html/index.html
# make lint: ruff, then mypy on the public API (the modules of [tool.mypy] in pyproject.toml)
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
OUT ?= results

.PHONY: demo test docs lint format bench baselines baselines-quick baselines-sb3 sweeps clean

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

# The docs extra on top of the venv; torch stays the build installed above (pinned for pip).
DOCS_STAMP := $(VENV)/.docs-installed
$(DOCS_STAMP): $(STAMP) pyproject.toml
	$(PY) -m pip freeze | grep -i '^torch==' > $(VENV)/torch-pin.txt || true
	$(PY) -m pip install -c $(VENV)/torch-pin.txt -e ".[docs]"
	touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)
	$(PY) -m sphinx -b html -W --keep-going -n -q docs docs/_build/html

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) -m mypy

format: $(STAMP)
	$(VENV)/bin/ruff format .

bench: $(STAMP)
	$(PY) benchmarks/throughput.py

# The learned-controller benchmark (docs/baselines.md): decentralized, centralized and residual
# PPO (true-state, paper's measured and sampled PID base) on tetrahedron and digital_tetrahedron,
# 3 training seeds each (baselines/hyperparams/*.yml), 2 runs at a time; then every trained policy
# and the analytic controllers on 100 held-out seeds per regime, intervals over training seeds,
# learning curves and time-to-threshold: results/baselines/ (96 min measured on 2 cores without
# the sampled PID base's runs, which add 6 of 1M steps).
baselines: $(STAMP)
	$(PY) -m baselines.suite --runs runs/baselines --out-dir $(OUT)/baselines --jobs 2

# SB3 residual SAC (~33 min) and residual PPO (~20 min) on hard_tetrahedron, then the 100-seed
# evaluation against the privileged analytic controllers: baselines/RESULTS.md.
baselines-sb3: $(STAMP)
	$(PY) -m baselines.sac --residual --task hard_tetrahedron --reward abs --obs-u-ref --obs-theta \
	    --max-steps 300 --total-timesteps 150000 \
	    --time-limit-min 33 --seed 0 --no-progress --runs runs/baseline_rsac
	$(PY) -m baselines.ppo --residual --task hard_tetrahedron --reward log --obs-u-ref --obs-theta \
	    --max-steps 300 --total-timesteps 800000 --time-limit-min 20 --n-envs 8 --n-steps 256 \
	    --warmup-steps 20000 --seed 1 --no-progress --runs runs/baseline_rppo
	$(VENV)/bin/formation-env evaluate --scenario hard_tetrahedron --seeds 100 \
	    --policies zero adaptive ida-pbc gradient $$(ls -d runs/baseline_rsac/*/ | tail -1)model.zip \
	    $$(ls -d runs/baseline_rppo/*/ | tail -1)model.zip --labels zero adaptive ida-pbc gradient "residual SAC" \
	    "residual PPO" --out-dir results/hard_tetrahedron --markdown baselines/RESULTS.md

# The agents' information on tetrahedron, 3 training seeds each: residual PPO on the sampled PID
# base (300k formation-steps) and DAgger from the sampled PID (6 rounds of 25k); each learner's
# time to 90% validation success (steps and seconds), then every learned and analytic row
# (privileged, paper-sampled, sampled-data designs) on 100 held-out seeds: results/quick/
# (~9 min on 2 cores).
baselines-quick: $(STAMP)
	$(PY) -m baselines.quick --runs runs/quick --out-dir $(OUT)/quick

# docs/analytic-limits.md: sampled-data analytic controllers (the agents' information) against
# the privileged continuous-time ones, 50 held-out seeds per value.
SWEEP = $(VENV)/bin/formation-env sweep --task tetrahedron --seeds 50 --no-progress \
	--policies sampled:pid sampled:adaptive-zoh sampled:adaptive sampled:ida-pbc \
	sampled:gradient adaptive ida-pbc gradient
AT100HZ = --set dt=0.01 --set substeps=1 --t-final 30
sweeps: $(STAMP)
	$(SWEEP) --axis control_rate --values 5 10 20 50 100 200 --out-dir $(OUT)/sweeps/control_rate
	# the other axes at 100 Hz (dt = 10 ms), where the sampled controllers work without them
	$(SWEEP) $(AT100HZ) --axis obs_delay --values 0 1 2 5 10 --out-dir $(OUT)/sweeps/obs_delay
	$(SWEEP) $(AT100HZ) --axis obs_noise --values 0 0.005 0.01 0.02 0.05 \
	    --out-dir $(OUT)/sweeps/obs_noise
	$(SWEEP) $(AT100HZ) --axis dropout --values 0 0.1 0.2 0.3 0.5 --out-dir $(OUT)/sweeps/dropout

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache .mypy_cache docs/_build docs/_generated docs/tasks docs/_static/tasks
