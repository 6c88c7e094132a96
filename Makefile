# The two commands a newcomer needs:  `make demo` (the main job)  and  `make test`.
# Both create the environment first when it is missing (Debian packages + .venv with Python 3.12).
SHELL := /bin/bash
VENV := .venv
STAMP := $(VENV)/.bootstrapped
export MUJOCO_GL ?= osmesa
export PYOPENGL_PLATFORM ?= osmesa
export HF_HUB_OFFLINE := 1
export TOKENIZERS_PARALLELISM := false

.PHONY: demo test env lint clean

env: $(STAMP)

$(STAMP): uv.lock pyproject.toml plugins/lerobot_policy_any2policy/pyproject.toml tools/bootstrap.sh
	bash tools/bootstrap.sh
	touch $@

# Our own modules' bytecode (the environment's is compiled at install; see tools/bootstrap.sh).
PYC := $(VENV)/bin/python -m compileall -q any2policy benchmarks >/dev/null

demo: $(STAMP)
	$(PYC)
	$(VENV)/bin/any2policy demo --out runs/demo

test: $(STAMP)
	$(PYC)
	OMP_NUM_THREADS=1 ANY2POLICY_NO_PROGRESS=1 $(VENV)/bin/python -m pytest -n 2 --dist loadgroup -q tests

lint: $(STAMP)
	$(VENV)/bin/ruff check any2policy tests tools benchmarks

clean:
	rm -rf runs .pytest_cache
