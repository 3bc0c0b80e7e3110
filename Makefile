# Two entry points: `make demo` (install + SLAM on the built-in simulated town) and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/pip install -q -c constraints.txt

# OpenMP's default busy-waiting makes every parallel torch op spin when the cores are shared with other jobs
# (a 2-thread MinkUNeXt forward cost 5-20x the CPU of 1 thread); passive waiting removes that.
OMP_WAIT_POLICY ?= PASSIVE
export OMP_WAIT_POLICY

.PHONY: install demo test lint format bench campaign gpu-wheels clean

$(BIN)/activate:
	$(PYTHON) -m venv $(VENV)

$(VENV)/.installed: $(BIN)/activate pyproject.toml constraints.txt
	$(PIP) torch==2.13.0
	$(PIP) -e ".[dev]"
	touch $@

install: $(VENV)/.installed

demo: install
	$(BIN)/loopclosure slam

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: install
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

test: install lint
	$(BIN)/python -m pytest -q

bench: install
	for topic in sparse descriptor sim slam recall; do $(BIN)/python -m eval.bench.$$topic --quick || exit 1; done

# The background training campaign: nice 19 (threads: the config's), resumes from its checkpoint in ~/.cache/loopclosure.
campaign: install
	mkdir -p ~/.cache/loopclosure/campaign
	nice -n 19 $(BIN)/loopclosure train loopclosure/configs/campaign_sim_multisensor.yaml \
		>> ~/.cache/loopclosure/campaign/sim_multisensor_v10.log 2>&1

# What a bare CUDA image (Python 3.12, torch, numba, scipy) lacks for `python -m eval.bench.gpu`, as wheels in
# .whl/ (git-ignored) to carry to a GPU machine; the README's Training section has the command to run there.
GPU_WHEELS := pydantic==2.14.4 pydantic-core==2.50.5 annotated-types typing-inspection==0.4.5 \
	embreex==4.4.0.post1 trimesh==5.2.5
gpu-wheels: install
	$(BIN)/python -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
		--platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
		--platform manylinux2014_x86_64 -d .whl $(GPU_WHEELS)

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
