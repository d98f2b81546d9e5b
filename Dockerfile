# One image for every process of stack.yaml; compose.yaml (generated from stack.yaml by
# `swervenav compose`) runs one container per service on the host network, so the Zenoh
# bus stays on loopback (tcp/127.0.0.1:7447, scouting off) exactly as with `swervenav up`.
#
#   docker build -t swervenav:latest .
#   docker run --rm --network host swervenav:latest swervenav up --method dwa --task 0
#   docker compose up -d         # the same stack, a container per service
#
# Build arguments, defaults for a host that reaches Docker Hub and PyPI:
#   BASE_IMAGE       any Debian-like image with python3.11 and its venv module
#                    (scripts/base-image makes one where no registry is reachable)
#   PIP_INDEX_URL    the package index
#   TORCH_INDEX_URL  where the CPU build of torch 2.13.0 is found
# and, empty unless given, PIP_EXTRA_INDEX_URL, PIP_FIND_LINKS, PIP_CERT, PIP_CONSTRAINT:
# pip reads them all from the environment. They are build arguments, not ENV, so no
# host's index settles in the image. scripts/compose_check.py passes this host's.
# tests/test_stack.py checks that the ports below and the stack file agree with stack.yaml.
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG PIP_INDEX_URL=https://pypi.org/simple
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG PIP_EXTRA_INDEX_URL=
ARG PIP_FIND_LINKS=
ARG PIP_CERT=
ARG PIP_CONSTRAINT=

# A venv, so `python`, `pip` and `swervenav` are the same on python:3.11-slim and on a
# bare Debian base (whose interpreter is python3 and whose system pip is locked).
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH
RUN python3 -m venv /opt/venv
WORKDIR /app

# torch first and pinned to the CPU build (an unpinned torch pulls a multi-GB CUDA build).
RUN pip install torch==2.13.0 --index-url "$TORCH_INDEX_URL"

# The dependencies from pyproject.toml alone (no package is found without the sources),
# so editing the code rebuilds only the last two layers.
COPY pyproject.toml /app/
RUN pip install /app && pip uninstall -y swervenav

COPY . /app
RUN pip install --no-deps -e /app

# The dashboard and its API (stack.yaml: services.dashboard.ports).
EXPOSE 8080 8000

# `swervenav up` reads /app/stack.yaml and starts every service of it.
CMD ["swervenav", "up"]
