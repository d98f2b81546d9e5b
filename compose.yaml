# Generated from stack.yaml by `swervenav compose --out compose.yaml`; do not edit
# (tests/test_stack.py checks that the two agree). Build once: `docker build -t
# swervenav:latest .` (or `docker compose build`), then `docker compose up`.
# The bus stays on loopback: every container shares the host network.
name: swervenav
services:
  router:
    image: swervenav:latest
    network_mode: host
    init: true
    working_dir: /app
    build: .
    command: [python, -m, services.common.router, --listen, 'tcp/127.0.0.1:7447']
    restart: on-failure
  sim:
    image: swervenav:latest
    network_mode: host
    init: true
    working_dir: /app
    command: [python, -m, services.sim, --scenario, S1, --robots, '1', --task, '0', --rate, '1.0', --connect, 'tcp/127.0.0.1:7447']
    depends_on: [router]
    restart: on-failure
  fuzzy-0:
    image: swervenav:latest
    network_mode: host
    init: true
    working_dir: /app
    command: [python, -m, services.fuzzy, --robot-id, '0', --rate-hz, '50', --time-scale, '1.0', --min-dwell, '0.5', --connect, 'tcp/127.0.0.1:7447']
    depends_on: [router]
    restart: on-failure
  planner:
    image: swervenav:latest
    network_mode: host
    init: true
    working_dir: /app
    command: [python, -m, services.planner, --scenario, S1, --robots, '1', --rate, '1.0', --connect, 'tcp/127.0.0.1:7447']
    depends_on: [router]
    restart: on-failure
  policy:
    image: swervenav:latest
    network_mode: host
    init: true
    working_dir: /app
    command: [python, -m, services.policy, --method, proposed, --policy, services/policy/trained, --robots, '1', --rate, '1.0', --shield, 'off', --connect, 'tcp/127.0.0.1:7447']
    depends_on: [router]
    restart: on-failure
  dashboard:
    image: swervenav:latest
    network_mode: host
    init: true
    working_dir: /app
    command: [python, -m, dashboard, --scenario, S1, --robots, '1', --port, '8080', --api-port, '8000', --connect, 'tcp/127.0.0.1:7447']
    depends_on: [router]
    restart: on-failure
