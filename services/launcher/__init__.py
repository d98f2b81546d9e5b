"""`swervenav up` / `swervenav down` / `swervenav compose`: the whole stack from stack.yaml.

``swervenav up`` reads the declared dataflow (``stack.yaml``, :class:`Stack`), then

1. runs the Zenoh router in-process (router mode on ``tcp/127.0.0.1:<port>``,
   multicast and gossip scouting off, :func:`services.common.bus.open_router`);
2. starts every service as ``python -m <module> <args> --connect tcp/127.0.0.1:<port>``
   (per-robot services once per robot; optional ones - the dashboard and its API - only
   if their module is installed and ``--no-dashboard`` is not given), each in its own
   process group, its output prefixed and coloured (``sim      | ...``);
3. prints which services are up (their liveliness tokens, ``swervenav/alive/**``) and
   the dashboard and API addresses;
4. supervises: a service that exits is restarted - that one only - after a back-off
   that doubles from ``BACKOFF_MIN`` to ``BACKOFF_MAX`` (reset once it stayed up for
   ``BACKOFF_RESET``); exit status 2 (a configuration error) is not retried: the stack
   stops (an optional service is just left down);
5. stops everything on Ctrl-C / SIGTERM or ``swervenav down``: SIGTERM to each process
   group, SIGKILL after ``STOP_GRACE``. Children also get SIGTERM if the launcher dies
   (Linux ``PR_SET_PDEATHSIG``).

Run directory (``--run-dir``, default ``$XDG_CACHE_HOME/swervenav`` or
``~/.cache/swervenav``): ``up.pid`` (the launcher's pid) and ``up.json`` (port, and the
pid, restarts and state of every service, rewritten on every change), which is what
``swervenav down`` and the tests read. One stack per run directory.

With ``--goal X,Y`` or ``--task N`` (the task's start pose for robot 0 and, unless
``--goal`` is given, its goal) the launcher drives robot ``0`` there: it waits until the
required services are up, publishes the goal (again every second until the planner
takes it), and ends on the planner's ``reached`` (exit 0) or ``failed``, a collision,
or ``--timeout`` (exit 1), printing one line: time, path length travelled, modes used.
Plain ``swervenav up`` keeps running until stopped.

Modules, in the order they build on each other:

- :mod:`.stack`: the stack model read from stack.yaml (:class:`Stack`, its services and
  the processes they make);
- :mod:`.compose`: compose.yaml rendered from it (``swervenav compose``);
- :mod:`.supervisor`: the service processes, their output, restarts and back-off;
- :mod:`.rundir`: ``up.pid`` / ``up.json`` in the run directory;
- :mod:`.goal`: the ``--goal`` / ``--task`` run and its summary line;
- :mod:`.up`: :class:`Launcher`, one ``swervenav up`` putting those together;
- :mod:`.cli`: the ``up`` / ``down`` / ``compose`` subcommands.
"""

from services.launcher.cli import add_parser, run_compose, run_down, run_up
from services.launcher.compose import compose_text, render_compose
from services.launcher.goal import GoalRun
from services.launcher.rundir import RunDir, _alive, default_run_dir, read_run_state
from services.common.stack import ROOT, STACK_FILE, Instance, ServiceSpec, Stack
from services.launcher.stack import launch_values
from services.launcher.supervisor import Child, Output, stop_all
from services.launcher.up import Launcher, with_credentials

__all__ = ["ROOT", "STACK_FILE", "Child", "GoalRun", "Instance", "Launcher", "Output", "RunDir", "ServiceSpec",
           "Stack", "_alive", "add_parser", "compose_text", "default_run_dir", "launch_values", "read_run_state",
           "render_compose",
           "run_compose", "run_down", "run_up", "stop_all", "with_credentials"]
