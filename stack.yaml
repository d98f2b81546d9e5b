# The declared dataflow of swervenav: the services `swervenav up` starts (in this order),
# how each is started, and the topics (names of services/common/msgs TOPICS) each
# publishes and subscribes. tests/test_stack.py checks that every subscribed topic has a
# publisher, that every topic is in msgs.TOPICS, that the services' own declarations agree,
# and that compose.yaml (generated: `swervenav compose --out compose.yaml`) and the
# Dockerfile are in step with this file.
#
# Every service is started as `python -m <module> <args> --connect <router endpoint>`;
# `{name}` in args is a value of `defaults`, overridden by `swervenav up` options, or a
# derived one: `robot` (the robot id of a per_robot instance), `fuzzy_hz`
# (= 50 x rate: the fuzzy controller's 50 Hz held in sim time) and `min_dwell` (the
# fuzzy controller's default, or for the proposed method the dwell the policy's
# policy.json says it was trained with; `swervenav up --min-dwell S` overrides it).
#
#   goal -> planner -> waypoint -> policy -> cmd_vel -> fuzzy -> wheel_cmd -> sim
#              ^                     ^                   ^                     |
#              +-- odom, collision --+-- scan, points, --+---- wheel_state ----+
#                                        imu, odom
#
# estop (dashboard) reaches every service that can move a robot: sim (the drive
# controller), fuzzy and policy each hold the latch and answer swervenav/<robot>/latch/<service>.
version: 1

router:
  listen: tcp/127.0.0.1:{port}

defaults:
  port: 7447
  scenario: S1
  robots: 1
  task: 0
  rate: 1.0
  method: proposed
  policy: services/policy/trained
  shield: "off"            # on: the policy service's safety shield; dwa: DWA as its fallback (proposed only; not the method's)
  dashboard_port: 8080
  api_port: 8000

services:
  sim:
    module: services.sim
    args: [--scenario, "{scenario}", --robots, "{robots}", --task, "{task}", --rate, "{rate}"]
    publishes: [odom, imu, wheel_state, scan, points, collision, obstacles]
    subscribes: [wheel_cmd, estop, reset]

  fuzzy:
    module: services.fuzzy
    per_robot: true
    args: [--robot-id, "{robot}", --rate-hz, "{fuzzy_hz}", --time-scale, "{rate}", --min-dwell, "{min_dwell}"]
    publishes: [wheel_cmd, mode]
    subscribes: [cmd_vel, teleop, control, wheel_state, estop]

  planner:
    module: services.planner
    args: [--scenario, "{scenario}", --robots, "{robots}", --rate, "{rate}"]
    publishes: [path, waypoint, progress]
    subscribes: [goal, cancel, odom, collision, obstacles, reset]

  policy:
    module: services.policy
    args: [--method, "{method}", --policy, "{policy}", --robots, "{robots}", --rate, "{rate}", --shield, "{shield}"]
    publishes: [cmd_vel]
    subscribes: [scan, points, imu, odom, waypoint, wheel_state, mode, cancel, estop, reset]

  dashboard:
    module: dashboard
    optional: true  # started only if the module exists; `swervenav up --no-dashboard` skips it
    args: [--scenario, "{scenario}", --robots, "{robots}", --port, "{dashboard_port}",
           --api-port, "{api_port}"]
    ports: ["{dashboard_port}", "{api_port}"]
    urls:
      dashboard: "http://127.0.0.1:{dashboard_port}"
      api: "http://127.0.0.1:{api_port}/api/v1"
    publishes: [goal, teleop, control, estop, cancel, reset]
    subscribes: [odom, mode, wheel_state, wheel_cmd, scan, points, goal, path, waypoint, progress,
                 cmd_vel, teleop, control, estop, collision, imu, cancel, reset, obstacles]

  launcher:
    builtin: true  # `swervenav up` itself: the router, and the goal of --goal / --task
    publishes: [goal]
    subscribes: [progress, collision, odom, mode, reset]
