# The VGAIfO-SO image: the project with its `vgaifoso` CLI, Ray, the GL libraries of the headless
# renderer, run as a non-root user. docker-compose.yml runs every one of its own services from it
# (ray-head, ray-worker, trainer); deploy/ray/cluster.yaml and deploy/k8s/ use it as well.
#
# CPU image (the default):
#   docker build -f deploy/Dockerfile -t vgaifoso:0.1.0 .
# GPU image, same file: a CUDA base and PyPI's torch wheel, which on Linux is a CUDA build:
#   docker build -f deploy/Dockerfile -t vgaifoso:0.1.0-gpu \
#     --build-arg BASE_IMAGE=nvidia/cuda:12.8.1-runtime-ubuntu24.04 \
#     --build-arg TORCH_INDEX_URL=https://pypi.org/simple .
# The CUDA base has no Python 3.11; uv installs a standalone one then (below), the slim base has its own.
#
# It needs no registry but the base images' and the package indexes (Debian's or Ubuntu's, PyPI, the
# torch index), so it builds behind a mirror or offline (README.md, "Offline or behind a proxy"):
# - no `# syntax=` line: that would make BuildKit pull its Dockerfile frontend from Docker Hub. The
#   built-in frontend of BuildKit (Docker >= 20.10, compose v2) reads this file as it is.
# - uv comes from PyPI, installed by pip in a stage of its own (PIP_IMAGE: any image with Python 3
#   and pip), not copied from its ghcr.io image.
# - BASE_IMAGE and PIP_IMAGE are build arguments (the public images are the defaults), and so are the
#   package indexes: PACKAGE_INDEX_URL (PyPI or a mirror of it) and TORCH_INDEX_URL.
# - behind a TLS-intercepting proxy, the proxy's CA bundle (PEM) is the optional build secret
#   `extra_ca`, trusted by pip and uv on top of the image's own CAs, and in no layer of the image:
#     docker build --secret id=extra_ca,src=/path/to/proxy-ca.pem -f deploy/Dockerfile .
#   (docker compose: VGAIFOSO_EXTRA_CA_FILE in .env)

ARG BASE_IMAGE=python:3.11-slim-bookworm
ARG PIP_IMAGE=python:3.11-slim-bookworm

FROM ${PIP_IMAGE} AS uv
ARG UV_VERSION=0.8.14
ARG PACKAGE_INDEX_URL=https://pypi.org/simple
# PIP_BREAK_SYSTEM_PACKAGES: a Debian Python's pip refuses --target installs otherwise (PEP 668);
# nothing of this stage but uv's binary reaches the image.
RUN --mount=type=secret,id=extra_ca --mount=type=bind,source=deploy/with-extra-ca.sh,target=/usr/local/bin/with-extra-ca \
    PIP_BREAK_SYSTEM_PACKAGES=1 PIP_ROOT_USER_ACTION=ignore PIP_DISABLE_PIP_VERSION_CHECK=1 \
    sh /usr/local/bin/with-extra-ca python3 -m pip install --no-cache-dir --index-url "${PACKAGE_INDEX_URL}" \
       --target /uv "uv==${UV_VERSION}" \
    && /uv/bin/uv --version

FROM ${BASE_IMAGE}

ARG PYTHON_VERSION=3.11
# Pinned like the Makefile's TORCH_PIN. The CPU index serves the CPU-only build (2.13.0+cpu); an
# unpinned torch from PyPI is a CUDA build of several GB, useless in a CPU image.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG PACKAGE_INDEX_URL=https://pypi.org/simple
# The version pyproject.toml pins: every node of a cluster and the submitting client must run the same Ray.
ARG RAY_VERSION=2.61.0
# Not 1000: Ubuntu 24.04 bases already have a user (ubuntu) with that uid.
ARG USER_UID=10001

# EGL through Mesa (llvmpipe on CPU): the renderer's only system dependency (docs/background.md).
# These are the Makefile's APT_PACKAGES for rendering; both Debian and Ubuntu bases carry them.
# wget: KubeRay's default liveness and readiness probes run it inside the Ray containers.
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
       libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libglx-mesa0 ca-certificates wget \
    && rm -rf /var/lib/apt/lists/*

COPY --from=uv /uv/bin/uv /usr/local/bin/uv
ENV UV_PYTHON_INSTALL_DIR=/opt/python \
    UV_COMPILE_BYTECODE=1 \
    UV_LINK_MODE=copy \
    UV_NO_CACHE=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH
# The slim base's own python3.11 is found; on a base without one, uv downloads a standalone build.
RUN --mount=type=secret,id=extra_ca --mount=type=bind,source=deploy/with-extra-ca.sh,target=/usr/local/bin/with-extra-ca \
    sh /usr/local/bin/with-extra-ca uv venv --python ${PYTHON_VERSION} /opt/venv

# torch first, from its index, so that the project's torch range is already met when the project installs.
# uv takes each package from the first index that has it: torch from TORCH_INDEX_URL, and its
# dependencies from there too, or from the package index where that one has only torch (a local one).
RUN --mount=type=secret,id=extra_ca --mount=type=bind,source=deploy/with-extra-ca.sh,target=/usr/local/bin/with-extra-ca \
    sh /usr/local/bin/with-extra-ca uv pip install --index "${TORCH_INDEX_URL}" --default-index "${PACKAGE_INDEX_URL}" \
       "torch==${TORCH_VERSION}"

# The dependencies in a layer of their own (kept while only the code changes): an editable install
# of stub packages, which the real code below then fills. Editable because the shipped experts and
# configs are found relative to the checkout (vgaifoso_core/paths.py REPO_ROOT = /app).
WORKDIR /app
COPY pyproject.toml README.md ./
RUN --mount=type=secret,id=extra_ca --mount=type=bind,source=deploy/with-extra-ca.sh,target=/usr/local/bin/with-extra-ca \
    for p in vgaifoso_core vgaifoso_demonstrators vgaifoso_experiments vgaifoso_reporting vgaifoso_cli services; do \
      mkdir -p $p && touch $p/__init__.py; done \
    && sh /usr/local/bin/with-extra-ca uv pip install --default-index "${PACKAGE_INDEX_URL}" \
       "ray[default]==${RAY_VERSION}" -e . \
    && python -c "import ray, torch; assert ray.__version__ == '${RAY_VERSION}', ray.__version__; print('ray', ray.__version__, 'torch', torch.__version__)"

COPY vgaifoso_core ./vgaifoso_core
COPY vgaifoso_demonstrators ./vgaifoso_demonstrators
COPY vgaifoso_experiments ./vgaifoso_experiments
COPY vgaifoso_reporting ./vgaifoso_reporting
COPY vgaifoso_cli ./vgaifoso_cli
COPY services ./services
COPY configs ./configs
COPY experts ./experts

# The profile.d line: the Ray cluster launcher runs its commands in a login shell, whose /etc/profile
# resets PATH and would lose the venv.
RUN useradd --create-home --uid ${USER_UID} --user-group --shell /bin/bash vgaifoso \
    && mkdir -p /app/runs /home/vgaifoso/.cache/vgaifoso \
    && chown -R vgaifoso:vgaifoso /app/runs /home/vgaifoso \
    && echo 'export PATH=/opt/venv/bin:$PATH' > /etc/profile.d/vgaifoso-venv.sh

# MUJOCO_GL must be set before mujoco is imported, in every Ray worker too (they inherit it from
# `ray start`). "graphics" lets the NVIDIA container runtime mount its EGL driver into a GPU container;
# without it, or on CPU, EGL falls back to Mesa.
ENV MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    PYTHONUNBUFFERED=1 \
    RAY_USAGE_STATS_ENABLED=0 \
    VGAIFOSO_CACHE=/home/vgaifoso/.cache/vgaifoso \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics

USER vgaifoso
CMD ["vgaifoso", "--help"]
