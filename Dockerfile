# One image for every process of stack.yaml; compose.yaml (generated from stack.yaml by
# `swervenav compose`) runs one container per service on the host network, so the Zenoh
# bus stays on loopback (tcp/127.0.0.1:7447, scouting off) exactly as with `swervenav up`.
#
#   docker build -t swervenav:latest .
#   docker run --rm --network host swervenav:latest swervenav up --method dwa --task 0
#   docker compose up            # the same stack, a container per service
#
# tests/test_stack.py checks that the ports below and the stack file agree with stack.yaml.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app

# torch first and pinned to the CPU build (an unpinned torch pulls a multi-GB CUDA build).
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY . /app
RUN pip install -e /app

# The dashboard and its API (stack.yaml: services.dashboard.ports).
EXPOSE 8080 8000

# `swervenav up` reads /app/stack.yaml and starts every service of it.
CMD ["swervenav", "up"]
