# Two set-up commands (README): `make demo` and `make test`. Both create .venv with the CPU constraints,
# install the system packages they need, and start/stop the services their run needs.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
EXTRAS ?= sim,vlm,worldmodel,adapters,dev
# Where torch comes from: PyTorch's CPU wheel index (PyPI's Linux torch is the multi-GB CUDA build). A
# machine that cannot reach it (one that sees only a package registry) falls back, saying so, to the
# default index with constraints/cpu.txt's pin. GPU machines: TORCH_INDEX=https://download.pytorch.org/whl/cu128.
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
PYTEST_ARGS ?=
export OMP_NUM_THREADS ?= 1
export MKL_NUM_THREADS ?= 1
export MUJOCO_GL ?= egl
export RAY_AUTH_MODE ?= disabled
export TOKENIZERS_PARALLELISM ?= false
export HF_HUB_OFFLINE ?= 1

.PHONY: venv system test test-slow lint proto proto-check demo demo-quick bench clean cluster-demo

$(STAMP): pyproject.toml constraints/cpu.txt constraints/tested.txt scripts/install_torch.sh
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	TORCH_INDEX='$(TORCH_INDEX)' bash scripts/install_torch.sh $(PY)
	$(PY) -m pip install -q -c constraints/cpu.txt -c constraints/tested.txt -e '.[$(EXTRAS)]'
	touch $(STAMP)

venv: $(STAMP)

system:
	bash scripts/install_system_deps.sh

# PYTHONFAULTHANDLER: a crash after the last test (one CI run segfaulted at interpreter exit with all 896
# passed) prints every thread's stack instead of only "Error 139".
test: venv system lint
	$(PY) -m services.common.pb.generate --check
	PYTHONFAULTHANDLER=1 bash scripts/with_redis.sh $(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

test-slow: venv system
	bash scripts/with_redis.sh $(PY) -m pytest -m "slow" $(PYTEST_ARGS)

lint: venv
	$(VENV)/bin/ruff check services tests bench packages
	$(VENV)/bin/ruff format --check services tests bench packages
	$(VENV)/bin/mypy  # the files pyproject.toml's [tool.mypy] names: the orchestrator, common and the serving modules

proto: venv
	$(PY) -m services.common.pb.generate

proto-check: venv
	$(PY) -m services.common.pb.generate --check

demo: venv system
	$(VENV)/bin/robocritic demo $(DEMO_ARGS)

demo-quick: venv system
	$(VENV)/bin/robocritic demo --quick $(DEMO_ARGS)

# The multi-node path with faults (bench/chaos.py): a Ray head and three worker nodes on loopback, the app
# by `serve deploy deploy/serve/serve_config.yaml`, two join-mode orchestrators over a persistent Redis;
# kill -9 an orchestrator, a worker's raylet, restart Redis. Writes bench/results/chaos.json (~10 min).
cluster-demo: venv system
	$(PY) bench/chaos.py $(CHAOS_ARGS)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
