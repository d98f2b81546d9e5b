"""`make compose-check`: compose.yaml's stack built and run for real in podman.

The steps, each podman command printed as it runs (README's compose section is the same
commands without this host's extras):

1. podman and podman-compose: installed where missing (apt-get as root; pip into this
   venv); where no container engine can be installed: SKIPPED, exit 0;
2. the base image: ``scripts/base-image`` (debootstrap, about 3 minutes) only if missing,
   since no registry is reachable here (``COMPOSE_BASE_IMAGE=python:3.11-slim`` elsewhere);
3. ``podman build -t swervenav:latest .`` with this host's pip settings (index, find-links,
   CA bundle, constraints) as build arguments and read-only mounts;
4. ``podman-compose up -d``: one container per service, host network, bus on loopback;
5. robot 0 driven to S1 task 0's goal through the REST API; on the way it is e-stopped,
   and the fuzzy service's process, then the router's, is killed (SIGKILL): compose's
   restart policy must bring each container back while the robot stays still (the new
   fuzzy adopts the latch, every service reconnects); then the robot is released, the
   goal sent again, and it must arrive;
6. ``podman-compose down``, always.

Exit 0 on arrival; else 1 with the failing container's log. Run by ``make compose-check``
(and so by ``make test``); ``--keep`` leaves the stack up for a look.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IMAGE = "swervenav:latest"
LOCAL_BASE = "localhost/swervenav-base:bookworm"  # scripts/base-image's: no registry is reachable here
BASE = os.environ.get("COMPOSE_BASE_IMAGE", LOCAL_BASE)  # e.g. python:3.11-slim, pulled by the build
PROJECT = "swervenav"  # compose.yaml's name: podman-compose labels the containers with it
API = "http://127.0.0.1:8000/api/v1"
PORTS = (7447, 8080, 8000)  # compose.yaml's router, dashboard and API (stack.yaml's defaults)
SCENARIO, TASK = "S1", 0  # compose.yaml's scenario and task (stack.yaml's defaults)
SERVICES = ("sim", "fuzzy", "planner", "policy")  # the ones that announce themselves per robot
KILLED = "fuzzy-0"  # the service that turns twists into wheel commands: the one to kill
STARTUP_S = 120.0  # [s] every service alive on the bus (cold imports of torch, pybullet)
ARRIVAL_S = 180.0  # [s] S1 task 0 takes about 17 s driving; slack for a loaded machine
STILL_M = 0.01  # [m] how far an e-stopped robot may drift (the faults tests' bound)
STILL_RAD_S = 0.01  # [rad/s] the wheel speed it may show meanwhile (a driven wheel: rad/s in tenths and more)

# This host's containers need explicit limits (scripts/podman-limits.conf says why).
ENV = {**os.environ, "CONTAINERS_CONF": os.environ.get("CONTAINERS_CONF",
                                                     str(ROOT / "scripts" / "podman-limits.conf"))}


class Failed(Exception):
    """The check failed; the message says where, ``service`` whose log to show."""

    def __init__(self, message: str, service: str | None = None):
        super().__init__(message)
        self.service = service


def say(text: str) -> None:
    print(f"compose-check: {text}", flush=True)


def sh(cmd: list[str], *, capture: bool = False, check: bool = True, quiet: bool = False
       ) -> subprocess.CompletedProcess:
    """Run one command in the repository root, printed first unless ``quiet`` (a query).
    A failure raises :class:`Failed` with the end of what the command printed."""
    if not quiet:
        say("$ " + " ".join(cmd))
    done = subprocess.run(cmd, cwd=ROOT, env=ENV, text=True, capture_output=capture)
    if check and done.returncode != 0:
        tail = "\n".join(((done.stdout or "") + (done.stderr or "")).strip().splitlines()[-40:])
        raise Failed(f"{' '.join(cmd[:3])} ... exited {done.returncode}" + (f":\n{tail}" if tail else ""))
    return done


def free(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) != 0


# ---- 1. the engine ------------------------------------------------------------------------
def engine() -> list[str] | None:
    """The podman-compose command, installing podman and it where missing; None if impossible."""
    if shutil.which("podman") is None and os.geteuid() == 0 and shutil.which("apt-get"):
        # runc: the default crun refuses hosts with hybrid cgroups like this one.
        install = ["apt-get", "install", "-y", "-q", "podman", "runc"]
        say("$ " + " ".join(install))
        if subprocess.run(install, env=ENV, stdout=subprocess.DEVNULL).returncode != 0:
            subprocess.run(["apt-get", "update", "-q"], env=ENV, stdout=subprocess.DEVNULL)  # stale lists
            subprocess.run(install, env=ENV, stdout=subprocess.DEVNULL)
    if shutil.which("podman") is None:
        return None
    compose = Path(sys.executable).with_name("podman-compose")
    if not compose.exists():
        sh([sys.executable, "-m", "pip", "install", "-q", "podman-compose"])
    return [str(compose)]


# ---- 3. the image -------------------------------------------------------------------------
def host_pip() -> dict[str, str]:
    """This host's pip settings that a build needs: PIP_* variables over the config files."""
    rank = {"global": 0, "install": 1, ":env:": 2}  # pip: [install] over [global], the environment over both
    out = sh([sys.executable, "-m", "pip", "config", "list"], capture=True, quiet=True).stdout
    found: dict[str, tuple[int, str]] = {}
    for line in out.splitlines():  # global.find-links='/opt/wheels'
        m = re.fullmatch(r"(.+)\.(index-url|extra-index-url|find-links|cert|constraint)='(.*)'", line.strip())
        if m and m[2] and rank.get(m[1], -1) >= found.get(m[2], (-1, ""))[0]:
            found[m[2]] = (rank.get(m[1], -1), m[3])
    return {k: v for k, (_, v) in found.items()}


def local_paths(value: str) -> list[str]:
    """The local files and directories a pip setting names (file:// URLs and paths), to mount."""
    paths = []
    for item in value.split():
        path = item.removeprefix("file://") if item.startswith("file://") else item
        if not path.startswith("/") or not os.path.exists(path):
            continue
        # A PEP 503 index's pages link to its files by relative paths (../../files/x.whl):
        # mount the directory that holds `simple/` with them.
        paths.append(str(Path(path).parent) if Path(path).name == "simple" else path)
    return paths


def build_args(pip: dict[str, str]) -> list[str]:
    """podman build's arguments for this host: its base image, pip settings and mounts."""
    args = ["--build-arg", f"BASE_IMAGE={BASE}"]
    index = pip.get("index-url", "https://pypi.org/simple")  # pip's own default
    # torch from the index this host installs it from (its find-links hold the CPU build).
    values = {"PIP_INDEX_URL": index, "TORCH_INDEX_URL": index, "PIP_EXTRA_INDEX_URL": pip.get("extra-index-url"),
              "PIP_FIND_LINKS": pip.get("find-links"), "PIP_CERT": pip.get("cert"),
              "PIP_CONSTRAINT": pip.get("constraint")}
    mounts: list[str] = []
    for name, value in values.items():
        if value:
            args += ["--build-arg", f"{name}={value}"]
            mounts += [p for p in local_paths(value) if p not in mounts]
    for path in mounts:  # the same path inside, so every setting reads as it does here
        args += ["--volume", f"{path}:{path}:ro"]
    return args


# ---- 5. the API ---------------------------------------------------------------------------
def api(method: str, path: str, body: dict | None = None, token: str | None = None) -> dict | list | None:
    """One API call; None where the API does not answer (yet)."""
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(API + path, data=data, headers=headers, method=method)
    try:
        with urllib.request.urlopen(req, timeout=5.0) as r:
            return json.loads(r.read() or b"null")
    except urllib.error.HTTPError as exc:
        raise Failed(f"{method} {path}: {exc.code} {exc.read().decode(errors='replace')}", "dashboard")
    except (urllib.error.URLError, ConnectionError, TimeoutError):
        return None


def wait(what: str, predicate, timeout: float, service: str | None = None, period: float = 0.25):
    """predicate()'s first truthy value within ``timeout`` seconds, else Failed."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(period)
    raise Failed(f"timed out after {timeout:g} s waiting for {what}", service)


def robot() -> dict:
    return api("GET", "/robots/0") or {}


def alive() -> set[str]:
    health = api("GET", "/health") or {}
    return {a["service"] for a in health.get("alive", []) if a.get("robot") == "0"}


def latch_of(service: str) -> bool | None:
    """What ``service`` itself says of robot 0's latch (its status detail), None if silent."""
    for s in (api("GET", "/health") or {}).get("services", []):
        if s["service"] == service and s["robot"] == "0" and s["alive"]:
            return "estop=True" in s["detail"]
    return None


def reported_since(t: float) -> bool:
    """True once every service's newest status on the bus is younger than monotonic time ``t``."""
    age = {s["service"]: s["age_s"] for s in (api("GET", "/health") or {}).get("services", [])
           if s["robot"] == "0" and s["alive"]}
    return all(name in age and age[name] < time.monotonic() - t for name in SERVICES)


def containers(service: str | None = None) -> list[str]:
    """The names of compose.yaml's containers (of one ``service``), podman-compose's labels."""
    labels = [f"com.docker.compose.project={PROJECT}"] + ([f"com.docker.compose.service={service}"] if service else [])
    cmd = ["podman", "ps", "-a", "--format", "{{.Names}}", *(f"--filter=label={label}" for label in labels)]
    return sh(cmd, capture=True, quiet=True, check=False).stdout.split()


def container(service: str) -> str:
    names = containers(service)
    if not names:
        raise Failed(f"no container for service {service}")
    return names[0]


def inspect(name: str) -> dict:
    out = sh(["podman", "inspect", "--format", "{{json .State}}|{{.RestartCount}}", name],
             capture=True, quiet=True).stdout
    state, restarts = out.strip().rsplit("|", 1)
    return {**json.loads(state), "RestartCount": int(restarts)}


def adopted(name: str) -> int:
    """How often the service in container ``name`` (all its runs) adopted an engaged latch."""
    out = sh(["podman", "logs", name], capture=True, quiet=True, check=False)
    return (out.stdout + out.stderr).count("adopted the e-stop latch")


def crash(name: str) -> None:
    """SIGKILL the service's own process in container ``name``, as a crash or the OOM killer would.

    Not ``podman kill``: podman and docker take that for an operator's stop and no restart
    policy restarts such a container (podman 4.3 here; 4.7 made it explicit). A container
    stopped that way comes back with ``podman start`` and adopts the latch just the same.
    """
    rows = sh(["podman", "top", name, "hpid", "args"], capture=True, quiet=True).stdout.splitlines()[1:]
    pid = next(int(r.split()[0]) for r in rows if r.split()[1] == "python")  # not the init process
    say(f"$ kill -KILL {pid}  # {name}'s service process")
    os.kill(pid, signal.SIGKILL)


def task_goal() -> tuple[float, float]:
    from services.sim.scenario import load_scenario

    return tuple(float(v) for v in load_scenario(SCENARIO).tasks[TASK].goal)


class Held:
    """How far robot 0 moved from where it stood e-stopped, and its fastest wheel, over a window."""

    def __init__(self):
        pose = robot()["pose"]
        self.x0 = (pose["x"], pose["y"])
        self.moved = self.wheels = 0.0

    def sample(self, done=lambda: False) -> bool:
        """Take one sample of the robot; then ``done()`` (so it serves as a wait predicate)."""
        r = robot()
        if r.get("pose"):
            self.moved = max(self.moved, math.dist((r["pose"]["x"], r["pose"]["y"]), self.x0))
        self.wheels = max([self.wheels, *map(abs, (r.get("wheels") or {}).get("speed") or [])])
        return done()

    def __str__(self) -> str:
        return f"robot moved at most {self.moved * 1e3:.1f} mm, wheel speed at most {self.wheels:.4f} rad/s"

    def still(self) -> bool:
        return self.moved <= STILL_M and self.wheels <= STILL_RAD_S


def restarted(name: str, held: Held, service: str) -> None:
    """Kill the service in container ``name``; wait until its restart policy starts it again."""
    before = inspect(name)["RestartCount"]
    crash(name)
    def back() -> bool:
        state = inspect(name)
        return state["Running"] and state["RestartCount"] > before
    wait(f"{name} restarted by its restart policy", lambda: held.sample(back), 60.0, service, 0.1)


def fuzzy_crash(held: Held) -> None:
    """The fuzzy service crashes while e-stopped: the new one must adopt the latch from the
    sim and keep the robot still (tests/test_estop.py, here across containers)."""
    name = container(KILLED)
    adopted_before = adopted(name)
    t = time.monotonic()
    restarted(name, held, KILLED)
    # Its own word that it read the latch (services/common/process.py logs it), not a
    # status of the killed process that the dashboard still holds.
    wait("the restarted fuzzy service to adopt the latch",
         lambda: held.sample(lambda: adopted(name) > adopted_before), 60.0, KILLED, 0.1)
    back = time.monotonic() - t
    # then the window in which a fuzzy that forgot the latch drove before (tests/test_estop.py)
    end = time.monotonic() + 2.0
    while not held.sample(lambda: time.monotonic() > end):
        time.sleep(0.1)
    engaged, shown = latch_of("fuzzy"), robot()["estop"]
    say(f"{name} crashed: restarted and adopted the latch in {back:.1f} s (restarts {inspect(name)['RestartCount']}), "
        f"its latch {'engaged' if engaged else 'RELEASED'}; until 2 s after: {held}, e-stop shown {shown}")
    if not (engaged and shown and held.still()):
        raise Failed("the robot was not held still through the fuzzy service's restart", KILLED)


def router_crash(held: Held) -> None:
    """The router crashes while e-stopped: every service must find the new one
    (tests/test_faults.py), the robot still meanwhile."""
    name = container("router")
    t = time.monotonic()
    restarted(name, held, "router")
    t_up = time.monotonic()
    wait("every service's status through the new router", lambda: held.sample(lambda: reported_since(t_up)),
         60.0, "router", 0.1)
    say(f"{name} crashed: restarted, every service back on the bus in {time.monotonic() - t:.1f} s; {held}")
    if not held.still():
        raise Failed("the robot was not held still through the router's restart", "sim")


def arrive(goal: tuple[float, float], token: str) -> dict:
    """Send the goal; the planner's progress once it says ``reached`` (Failed on failed, collisions)."""
    api("POST", "/robots/0/goal", {"x": goal[0], "y": goal[1]}, token)

    def reached():
        p = robot().get("progress") or {}
        if p.get("state") == "failed":
            raise Failed(f"the planner failed: {p.get('detail')}", "planner")
        return p.get("state") == "reached" and p
    p = wait(f"arrival at {SCENARIO} task {TASK}'s goal", reached, ARRIVAL_S, "policy")
    if robot().get("collisions"):
        raise Failed(f"arrived after {robot()['collisions']} collision(s)", "sim")
    return p


def drive(compose: list[str]) -> str:
    goal = task_goal()
    say(f"waiting for {', '.join(SERVICES)} and the dashboard (up to {STARTUP_S:g} s)")
    wait("every service alive on the bus (API /health)", lambda: set(SERVICES) <= alive(), STARTUP_S, "dashboard")
    try:  # the dashboard made its tokens inside its container: read the operator's there
        token = sh(compose + ["exec", "-T", "dashboard", "swervenav", "token", "show", "--role", "operator"],
                   capture=True, quiet=True).stdout.strip()
    except Failed as exc:
        raise Failed(str(exc), "dashboard") from None
    say(f"goal of {SCENARIO} task {TASK}: ({goal[0]:.3f}, {goal[1]:.3f}) through POST {API}/robots/0/goal")
    api("POST", "/robots/0/goal", {"x": goal[0], "y": goal[1]}, token)
    wait("robot 0 to move", lambda: ((robot().get("twist") or {}).get("speed") or 0) > 0.1, 60.0, "policy")

    api("POST", "/robots/0/estop", {"reason": "compose-check"})
    wait("the latch engaged in sim and fuzzy", lambda: latch_of("sim") and latch_of("fuzzy"), 10.0, "sim")
    time.sleep(1.0)  # let it come to rest: the stop is protective, not instant
    held = Held()
    fuzzy_crash(held)
    router_crash(held)

    api("POST", "/robots/0/release", {}, token)
    wait("the release in sim and fuzzy", lambda: latch_of("sim") is False and latch_of("fuzzy") is False, 10.0, "sim")
    t0 = time.monotonic()
    p = arrive(goal, token)  # sent again: the release leaves the robot in teleop
    return (f"REACHED {SCENARIO} task {TASK} in containers: {time.monotonic() - t0:.1f} s after the release, "
            f"{p['distance_to_goal']:.2f} m from the goal; fuzzy and router crashed and restarted while "
            f"e-stopped, robot held within {held.moved * 1e3:.1f} mm")


def logs(service: str | None) -> None:
    """The failing container's log (all of them when it is not known), for the report."""
    names = containers(service)
    for name in names:
        print(f"---- podman logs {name} (last 60 lines) ----", flush=True)
        subprocess.run(["podman", "logs", "--tail", "60", name], env=ENV)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--keep", action="store_true", help="leave the stack running (podman-compose down stops it)")
    args = p.parse_args()
    t_start = time.monotonic()
    compose = engine()
    if compose is None:
        say("SKIPPED: no container engine here and none can be installed (needs podman, or root with apt-get)")
        return 0
    try:
        if BASE == LOCAL_BASE and sh(["podman", "image", "exists", BASE], check=False, capture=True,
                                     quiet=True).returncode != 0:
            t = time.monotonic()
            sh(["scripts/base-image", BASE])
            say(f"base image built in {time.monotonic() - t:.0f} s")
        t = time.monotonic()
        say("building the image (about 5 minutes without a build cache, seconds with one)")
        sh(["podman", "build", "-t", IMAGE, *build_args(host_pip()), "."], capture=True)
        say(f"image built in {time.monotonic() - t:.0f} s")
        sh(compose + ["down", "-t", "5"], capture=True, check=False)  # what a killed check left behind
        # The containers share the host's network: a stack already running here would
        # answer in their place (or make them fail to bind), so it must be stopped first.
        busy = [port for port in PORTS if not free(port)]
        if busy:
            raise Failed(f"127.0.0.1 port(s) {busy} in use: another stack running? (`swervenav down`)")
        sh(compose + ["up", "-d"], capture=True)
        try:
            summary = drive(compose)
        except Failed as exc:
            print(f"compose-check: FAILED: {exc}", flush=True)
            logs(exc.service)
            return 1
        finally:
            if not args.keep:
                sh(compose + ["down", "-t", "5"], capture=True, check=False)
    except Failed as exc:
        print(f"compose-check: FAILED: {exc}", flush=True)
        return 1
    say(f"{summary}; {time.monotonic() - t_start:.0f} s in all")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
