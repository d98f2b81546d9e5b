"""`swervenav compose`: compose.yaml of the declared graph, one container per process."""

from __future__ import annotations

from typing import Any

import yaml

from services.common.stack import Stack
from services.launcher.stack import launch_values


def render_compose(stack: Stack, robots: int = 1) -> dict[str, Any]:
    """compose.yaml for the graph: one container per process, host network (loopback bus)."""
    values = launch_values(stack, robots=robots)
    endpoint = stack.endpoint(values)
    base = {"image": "swervenav:latest", "network_mode": "host", "init": True, "working_dir": "/app"}
    services: dict[str, Any] = {
        # restarted like the others: under `swervenav up` the router lives and dies with the
        # launcher, here a crashed router left every service waiting (they reconnect to a new one).
        "router": {**base, "build": ".",
                   "command": ["python", "-m", "services.common.router", "--listen", endpoint],
                   "restart": "on-failure"},
    }
    for inst in stack.instances(values, robots, optional=True, installed_only=False):
        services[inst.name.replace(".", "-")] = {
            **base, "command": ["python", "-m", *inst.argv], "depends_on": ["router"], "restart": "on-failure"}
    return {"name": "swervenav", "services": services}


COMPOSE_HEADER = ("# Generated from stack.yaml by `swervenav compose --out compose.yaml`; do not edit\n"
                  "# (tests/test_stack.py checks that the two agree). Build once: `docker build -t\n"
                  "# swervenav:latest .` (or `docker compose build`), then `docker compose up`.\n"
                  "# The bus stays on loopback: every container shares the host network.\n")


def compose_text(stack: Stack, robots: int = 1) -> str:
    body = yaml.safe_dump(render_compose(stack, robots), sort_keys=False, default_flow_style=None, width=200)
    return COMPOSE_HEADER + body
