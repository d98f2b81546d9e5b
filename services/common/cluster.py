"""Ray for the commands that fan out (``eval``, ``train --seeds``, ``ablation``): ``--ray [ADDRESS]``.

Ray is optional (the ``cluster`` extra) and only this module imports it, only once a
command was given ``--ray``: without it nothing loads Ray. :func:`runtime` starts a
local Ray runtime on this machine (no address) or joins a running cluster (an
address, e.g. ``127.0.0.1:6379`` of a ``ray start --head``), and yields a
:class:`RayExecutor`, which runs a command's jobs as Ray tasks behind the same
``map(fn, items)`` as the local pool (:mod:`services.common.fanout`).

A local runtime stays on loopback: its node address and every server it opens are on
127.0.0.1, its dashboard is off, its usage telemetry is off, and the workers' output
is not forwarded to the terminal (the command's own progress bar is). Ray on Linux
rewrites 127.0.0.1 into the machine's routable address unless it believes it runs on
a single-machine platform; ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` (read when Ray is
imported) is that switch, so it is set before the import for a local runtime and for
a loopback address. :func:`runtime` checks the result and refuses a runtime that is
not on loopback.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import socket
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from types import ModuleType
from typing import TypeVar

from services.common.robot import ConfigError

T = TypeVar("T")
R = TypeVar("R")

EXTRA = "pip install -e '.[cluster]'"  # what installs Ray
RETRIES = 3  # a task whose worker process died runs again, up to this many times
LOOPBACK = "127.0.0.1"
_SINGLE_MACHINE = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"  # "0": Ray keeps 127.0.0.1 as the node address


class RayMissing(ConfigError):
    """``--ray`` without Ray installed (a ConfigError: the command exits 2 with this message)."""


def add_option(parser, what: str) -> None:
    """The ``--ray [ADDRESS]`` option of a command whose ``what`` run as Ray tasks."""
    parser.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                        help=f"run {what} as Ray tasks: on a local Ray runtime bound to 127.0.0.1 (no ADDRESS), "
                             f"or on the Ray cluster at ADDRESS (host:port of its `ray start --head`); "
                             f"needs the cluster extra ({EXTRA}, docs/cluster.md)")


def is_loopback(address: str) -> bool:
    """Whether a Ray address (``host:port``, ``ray://host:port``) names this machine's loopback."""
    host = address.split("://", 1)[-1].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def import_ray(loopback: bool = False) -> ModuleType:
    """The ``ray`` module, with usage telemetry off (and, ``loopback``, kept on 127.0.0.1);
    :class:`RayMissing`, naming the extra, if Ray is not installed."""
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    if loopback and "ray" not in sys.modules:
        os.environ[_SINGLE_MACHINE] = "0"
    try:
        import ray
    except ImportError:
        raise RayMissing(f"Ray is not installed (the cluster extra): {EXTRA}") from None
    return ray


@contextmanager
def runtime(address: str | None = None, num_cpus: int | None = None) -> Iterator["RayExecutor"]:
    """A Ray runtime for the ``with`` block: a new local one on loopback with ``num_cpus``
    CPUs (``address`` None or ""; ``num_cpus`` None: all of this machine's), or the cluster
    at ``address``; shut down (left) on exit. A runtime this process already has is used
    as it is and left running."""
    ray = import_ray(loopback=not address or is_loopback(address))
    if ray.is_initialized():
        yield RayExecutor(ray)
        return
    if address and (why := _unreachable(address)):
        raise ConfigError(f"no Ray cluster answers at {address}: {why}")
    quiet = dict(log_to_driver=False, logging_level=logging.WARNING)
    try:
        if address:
            ray.init(address=address, **quiet)
        else:
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, _node_ip_address=LOOPBACK, **quiet)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        ray.shutdown()
        raise ConfigError(f"cannot {'join the Ray cluster at ' + address if address else 'start Ray'}: {exc}") from None
    try:
        if not address:
            _check_loopback(ray)
        yield RayExecutor(ray)
    finally:
        ray.shutdown()


def _unreachable(address: str, timeout: float = 5.0) -> str | None:
    """Why nothing listens at a ``host:port`` address, or None (also for Ray's other forms,
    ``auto`` and ``ray://``, which Ray resolves itself): Ray would retry it for minutes."""
    host, sep, port = address.rpartition(":")
    if not sep or "://" in address or not port.isdigit():
        return None
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        return str(exc) or type(exc).__name__
    return None


def _check_loopback(ray: ModuleType) -> None:
    """Refuse a local runtime that Ray put on a routable address (Ray was imported
    before :func:`import_ray` could keep it on loopback)."""
    bound = {n["NodeManagerAddress"] for n in ray.nodes()} | {gcs_host(ray)}
    if bound != {LOOPBACK}:
        raise ConfigError(f"the local Ray runtime is on {', '.join(sorted(bound))}, not {LOOPBACK} only "
                          f"(Ray was imported before {_SINGLE_MACHINE}=0 was set); not running on it")


def gcs_host(ray: ModuleType) -> str:
    """The host of the runtime's GCS (its head's control store), as workers reach it."""
    return ray.get_runtime_context().gcs_address.rsplit(":", 1)[0]


def node_id() -> str:
    """The Ray node this process runs on (a task's worker, or the driver)."""
    import ray  # only called inside a Ray runtime

    return ray.get_runtime_context().get_node_id()


class RayExecutor:
    """``map(fn, items)`` as one Ray task per item, results in the items' order.

    Each task takes ``num_cpus`` CPUs of the cluster. A task whose worker process dies
    (killed, out of memory, its node lost) runs again, up to :data:`RETRIES` times; an
    exception the task itself raises is not retried but raised here as it was raised
    there. Leaving the iteration early (an error, Ctrl-C) cancels the tasks not yet done,
    killing the workers that run them: Ray's gentle cancel raises KeyboardInterrupt in
    the task wherever it is, an import included, and a worker left half-imported fails
    the later tasks it is given.
    ``home`` is the Ray node of this process (the driver): a job that writes files on
    the driver's disk compares it with its own node (:func:`node_id`).
    """

    def __init__(self, ray: ModuleType, num_cpus: float = 1, retries: int = RETRIES):
        self._ray, self.num_cpus, self.retries = ray, num_cpus, retries
        self.home = ray.get_runtime_context().get_node_id()

    def map(self, fn: Callable[[T], R], items: Iterable[T], /) -> Iterator[R]:
        ray = self._ray
        task = ray.remote(num_cpus=self.num_cpus, max_retries=self.retries, retry_exceptions=False)(fn)
        refs = [task.remote(item) for item in items]
        done = 0
        try:
            for ref in refs:
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    raise exc.cause from None  # the job's own exception (PlanningError, ...), not Ray's wrapper
                done += 1
                yield result
        finally:
            for ref in refs[done:]:  # an early exit: what is still queued or running is not wanted
                ray.cancel(ref, force=True)  # (a task interrupted in place could leave its worker half-imported)
