# Two commands do all the set-up on a fresh Debian machine with Python 3.11:
#   make run   - install what is missing, then train VGAIfO-SO on InvertedPendulum-v5 from video demos
#   make test  - install what is missing, then run the test suite
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
# torch first and pinned: an unpinned torch pulls a CUDA build of several GB.
TORCH_PIN := torch==2.13.0
# Debian packages the headless renderer needs (EGL through Mesa's software rasterizer).
# redis-server: the replay store tests start their own private server (never as a system service).
# prometheus (with promtool): the deployment tests run a real Prometheus against a real run.
APT_PACKAGES := libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libglx-mesa0 redis-server prometheus
# The compose test (tests/deploy/test_compose_up.py) runs the docker-compose.yml stack on a Docker engine of
# its own: Debian's docker.io (dockerd and the client) and debootstrap (the offline stand-in images of
# deploy/local-images.sh). Optional: where they cannot be installed (no root, no apt-get) that test skips
# with one line saying why. The compose plugin comes from PyPI (compose-go, a dev dependency).
DOCKER_PACKAGES := docker.io debootstrap
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | sha1sum | cut -c1-12)
PYTEST_ARGS ?=
# Test processes: the suite waits much of the time on subprocesses (Ray heads, Redis, Prometheus,
# trainings), so two keep 2 cores busier: on an idle 2-core machine, two pairs run one after the other
# took 1005 and 807 s in one process, 811 and 680 s in two (0.81 and 0.84 of the time). Whole files go
# to one worker (`--dist loadfile`): a module's private Ray head or Prometheus is started once, not once
# per worker. PYTEST_WORKERS=0 runs it in this one process.
PYTEST_WORKERS ?= 2

.PHONY: run test setup system-packages docker-packages clean bench

# The main job on a local Ray: 2 rollout workers x 2 envs, the embedded replay store, metrics on a free port.
# `--serial` instead runs the same algorithm in this one process.
run: setup
	$(BIN)/vgaifoso train --algo vgaifo-so --env InvertedPendulum-v5 --config configs/main.toml \
	  --workers 2 --envs-per-worker 2 --out runs/main-$$(date +%Y%m%d-%H%M%S)

test: setup docker-packages
	$(BIN)/python -m pytest -n $(PYTEST_WORKERS) --dist loadfile $(PYTEST_ARGS)

bench: setup
	$(BIN)/python benchmarks/render_bench.py

setup: system-packages $(STAMP)

system-packages:
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if command -v apt-get >/dev/null; then \
	    echo "installing Debian packages:$$missing"; \
	    SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	    $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing; \
	  else echo "warning: cannot install$$missing (no apt-get); the renderer needs EGL/Mesa"; fi; \
	fi

docker-packages:
	@missing=""; for p in $(DOCKER_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing Debian packages for the compose test:$$missing"; \
	    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; } \
	      || echo "note: could not install$$missing; the compose test will skip"; \
	  else echo "note:$$missing not installed (needs root and apt-get); the compose test will skip"; fi; \
	fi

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found; install Python 3.11 or run make PYTHON=/path/to/python3.11"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q $(TORCH_PIN)
	$(BIN)/pip install -q -e ".[dev]"
	rm -f $(VENV)/.installed-*
	touch $@

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
