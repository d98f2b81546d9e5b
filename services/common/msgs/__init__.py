"""Every Zenoh key expression and every wire message of swervenav, in one package.

- :mod:`.wire`: the validation engine: :class:`BadMessage`, :class:`Limits`, field specs,
  the :class:`Message` base, :func:`encode` and :func:`decode`;
- :mod:`.messages`: the message types, one frozen dataclass each, and :func:`decode_any`;
- :mod:`.keys`: the key table below as data (:data:`TOPICS`), the key builders and parsers;
- :mod:`.counters`: :class:`Counters` and :class:`DropCounter` (drops by reason).

Import them from here: ``from services.common import msgs``, ``msgs.key("0", "odom")``.

Keys (``<robot>`` is a robot id such as ``0``; rates are nominal):

=====================================  ==========  ==========  ====================  ==========  ==================================================
key                                    message     publisher   subscribers           rate        fields
=====================================  ==========  ==========  ====================  ==========  ==================================================
swervenav/<robot>/scan                 Scan        sim         policy, dashboard     10 Hz       stamp, ranges[36] in [0,1], range_max, min_clearance
swervenav/<robot>/points               ScanPoints  sim         policy, dashboard     10 Hz       stamp, points[[x, y]] (body frame)
swervenav/<robot>/odom                 Odom        sim         policy, planner,      40 Hz       stamp, x, y, yaw, vx, vy, wz
                                                               launcher, dashboard
swervenav/<robot>/imu                  Imu         sim         policy, dashboard     40 Hz       stamp, ax, ay, wz
swervenav/<robot>/goal                 Goal        dashboard,  planner, policy,      on change   stamp, x, y, id
                                                   launcher    dashboard
swervenav/<robot>/path                 Path        planner     policy, dashboard     on replan   stamp, points[[x, y]], length
swervenav/<robot>/waypoint             Waypoint    planner     policy, dashboard     10 Hz       stamp, x, y, index
swervenav/<robot>/cmd_vel              CmdVel      policy      fuzzy, dashboard      10 Hz       stamp, vx, vy, wz, source="policy", origin
swervenav/<robot>/teleop               CmdVel      dashboard   fuzzy, dashboard      10-20 Hz    stamp, vx, vy, wz, source="teleop", origin=0
swervenav/<robot>/control              Control     dashboard   fuzzy, dashboard      on change   stamp, mode "auto"|"teleop"
swervenav/<robot>/wheel_cmd            WheelCmd    fuzzy       sim, dashboard        50 Hz       stamp, steer[4], speed[4], mode, source, origin
swervenav/<robot>/wheel_state          WheelState  sim         fuzzy, dashboard,     40 Hz       stamp, steer[4], speed[4]
                                                               policy
swervenav/<robot>/mode                 ModeMsg     fuzzy       dashboard, policy,    50 Hz       stamp, mode, memberships{SM, OM, LM, RM},
                                                               launcher                          dwell_left, min_dwell, command[3] (optional)
swervenav/<robot>/collision            Collision   sim         dashboard, launcher,  on event    stamp, other
                                                               planner
swervenav/<robot>/progress             Progress    planner     launcher, dashboard   10 Hz       stamp, goal_id, state, remaining, distance, replans,
                                                                                                 detail
swervenav/<robot>/estop                EStop       dashboard   sim, fuzzy, policy,   on change,  stamp, engaged, reason
                                                               dashboard             2 Hz
swervenav/<robot>/cancel               Cancel      dashboard   planner, policy,      on request  stamp, id (the goal's)
                                                               dashboard
swervenav/<robot>/status/<service>     Status      <service>   dashboard, launcher,  on query    stamp, service, state, counters, detail, params
                                       (queryable)             cli
swervenav/<robot>/latch/<service>      EStop       sim, fuzzy, sim, fuzzy, policy,   on query    the service's e-stop latch (services/common/latch.py)
                                       (queryable) policy,     dashboard
                                                   dashboard
swervenav/world/obstacles              Obstacles   sim         planner, dashboard    on change   stamp, circles[[x, y, r]], boxes[[x, y, l, w, yaw]]
swervenav/world/reset                  Reset       dashboard   sim, planner,         on request  stamp, scenario, robots, id
                                                               policy, launcher,
                                                               dashboard
swervenav/alive/<service>/<robot>      liveliness  <service>   launcher, dashboard   -           (token, no payload)
=====================================  ==========  ==========  ====================  ==========  ==================================================

Units: stamps [s] (wall clock or sim time, >= 0), positions [m], angles [rad] wrapped
to [-pi, pi], linear speeds [m/s], yaw rates [rad/s], accelerations [m/s^2]. Body frame
x forward, y left; wheel order fl, fr, rl, rr. Control: while ``control`` is
``teleop`` only fresh ``teleop`` commands drive the robot; while ``auto`` only fresh
``cmd_vel`` commands do (see ``services/fuzzy/node.py``). EStop: while the newest
``estop`` says ``engaged`` the robot must not move whatever the control mode: the sim
refuses its wheel commands, the fuzzy service publishes protective stops, the policy
no ``cmd_vel``, the dashboard refuses goals and teleop; it is latched until an
``EStop(engaged=False)``, and a restarted service adopts it from the others' ``latch``
queryables (``services/common/latch.py``). Cancel: drop goal ``id`` (or any goal, ``id`` 0) and stop.
Reset: restart the world as scenario ``scenario`` with ``robots`` robots (robot 0 at the start of
``task``, optional; -1 or absent: the task it had).
Progress: the planner's view of robot ``<robot>``'s goal ``goal_id``: ``idle`` (no goal,
or cancelled), ``active`` (driving), ``reached`` (within the goal tolerance) or
``failed`` (no path: ``detail`` says why). Scan: ``ranges[k]`` is the policy's sector
``k`` (``services/sim/lidar.py``): the body-frame sector [-180 + 10 k, -170 + 10 k) deg,
its smallest clearance c [m] from the footprint, log-normalised
n = log(1 + c / c0) / log(1 + range_max / c0) with c0 = 0.5 m (``lidar.normalise``;
``lidar.denormalise`` gives metres back); 1 = nothing within ``range_max``. ScanPoints:
the raw LiDAR hit points [m] in the body frame (what DWA and TEB need). Origin: a
policy ``cmd_vel`` carries the ``stamp`` of the scan it answers, the ``wheel_cmd``
that executes it carries the same value, so the sim measures the scan-to-wheel loop
latency (``swervenav bench loop``); 0 where no scan is behind a command.
"""

from services.common.msgs.counters import Counters, DropCounter
from services.common.msgs.keys import (PREFIX, ROBOT_TOPICS, TOPICS, WORLD_OBSTACLES, WORLD_RESET, Topic, alive_key,
                                       any_robot_key, any_status_key, check_robot_id, key, latch_key, message_of,
                                       parse_key, parse_latch_key, status_key)
from services.common.msgs.messages import (MAX_EXTENT, MAX_OBSTACLES, MAX_PATH_POINTS, MAX_ROBOTS, MAX_SCAN_POINTS,
                                           MESSAGES, MODE_NAMES, N_WHEELS, SCAN_BEAMS, Cancel, CmdSource, CmdVel,
                                           Collision, Control, ControlMode, EStop, Goal, Imu, ModeMsg, ModeName,
                                           Obstacles, Odom, ParamValue, Path, Progress, ProgressState, Reset, Scan,
                                           ScanPoints, ServiceState, Status, Waypoint, WheelCmd, WheelSource,
                                           WheelState, decode_any)
from services.common.msgs.wire import (DEFAULT_TOLERANCE, MAX_MAP, MAX_PAYLOAD, MAX_STR, SCHEMA_VERSION, BadMessage,
                                       Limits, Message, decode, encode, spec)

__all__ = [
    # wire
    "DEFAULT_TOLERANCE", "MAX_MAP", "MAX_PAYLOAD", "MAX_STR", "SCHEMA_VERSION", "BadMessage", "Limits", "Message",
    "decode", "encode", "spec",
    # messages
    "MAX_EXTENT", "MAX_OBSTACLES", "MAX_PATH_POINTS", "MAX_ROBOTS", "MAX_SCAN_POINTS", "MESSAGES", "MODE_NAMES",
    "N_WHEELS", "SCAN_BEAMS", "Cancel", "CmdSource", "CmdVel", "Collision", "Control", "ControlMode", "EStop", "Goal",
    "Imu", "ModeMsg", "ModeName", "Obstacles", "Odom", "ParamValue", "Path", "Progress", "ProgressState", "Reset",
    "Scan", "ScanPoints", "ServiceState", "Status", "Waypoint", "WheelCmd", "WheelSource", "WheelState", "decode_any",
    # keys
    "PREFIX", "ROBOT_TOPICS", "TOPICS", "WORLD_OBSTACLES", "WORLD_RESET", "Topic", "alive_key", "any_robot_key",
    "any_status_key", "check_robot_id", "key", "latch_key", "message_of", "parse_key", "parse_latch_key", "status_key",
    # counters
    "Counters", "DropCounter",
]
