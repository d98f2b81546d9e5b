"""The stack model: stack.yaml's router endpoint, default values and services, and the
processes they make (:meth:`Stack.instances`, with their template values filled in).

stack.yaml is the one home of the dataflow; this reads it for everyone who needs it -
the launcher, compose rendering, and the secure bus profile's ACL (which is why it sits
in the bottom layer). Values that come from a service itself (the fuzzy controller's
default dwell) are the launcher's to add: ``services/launcher/stack.py``."""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.common.recipe import read_yaml
from services.common.robot import ConfigError

ROOT = Path(__file__).resolve().parents[2]
STACK_FILE = ROOT / "stack.yaml"
FUZZY_HZ = 50.0  # [Hz sim] the fuzzy service's control rate


@dataclass(frozen=True)
class ServiceSpec:
    """One service of stack.yaml."""

    name: str
    module: str | None  # None: builtin (the launcher itself)
    args: tuple[str, ...] = ()
    per_robot: bool = False
    optional: bool = False
    builtin: bool = False
    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    ports: tuple[str, ...] = ()
    urls: dict[str, str] = field(default_factory=dict)

    def available(self) -> bool:
        """The module is importable (optional services are skipped otherwise)."""
        if self.module is None:
            return False
        try:
            return importlib.util.find_spec(self.module) is not None
        except (ImportError, ValueError):
            return False


@dataclass(frozen=True)
class Instance:
    """One process to run: a service, for one robot if it is per robot."""

    name: str  # e.g. "sim", "fuzzy.0"
    service: ServiceSpec
    robot: str | None
    argv: tuple[str, ...]  # after ``python -m``


@dataclass(frozen=True)
class Stack:
    """stack.yaml: the router endpoint, the default values and the services in start order."""

    version: int
    router_listen: str
    defaults: dict[str, str]
    services: dict[str, ServiceSpec]
    source: str = "<memory>"

    @classmethod
    def load(cls, path: str | Path = STACK_FILE) -> "Stack":
        return cls.parse(read_yaml(path, "stack file not found"), str(path))

    @classmethod
    def parse(cls, raw: Any, source: str = "<dict>") -> "Stack":
        def fail(msg: str) -> ConfigError:
            return ConfigError(f"{source}: {msg}")

        if not isinstance(raw, dict):
            raise fail("expected a mapping at the top level")
        if raw.get("version") != 1:
            raise fail(f"version must be 1, got {raw.get('version')!r}")
        router = raw.get("router")
        if not isinstance(router, dict) or not isinstance(router.get("listen"), str):
            raise fail("router.listen must be an endpoint string")
        defaults = raw.get("defaults") or {}
        if not isinstance(defaults, dict):
            raise fail("defaults must be a mapping")
        services_raw = raw.get("services")
        if not isinstance(services_raw, dict) or not services_raw:
            raise fail("services must be a non-empty mapping")
        known = {"module", "args", "per_robot", "optional", "builtin", "publishes", "subscribes", "ports", "urls"}
        services: dict[str, ServiceSpec] = {}
        for name, s in services_raw.items():
            where = f"services.{name}"
            if not isinstance(s, dict):
                raise fail(f"{where} must be a mapping")
            unknown = sorted(set(s) - known)
            if unknown:
                raise fail(f"{where}: unknown field(s) {', '.join(unknown)}")
            builtin = bool(s.get("builtin", False))
            module = s.get("module")
            if not builtin and not isinstance(module, str):
                raise fail(f"{where}.module must be a module name (or builtin: true)")

            def strings(fld: str) -> tuple[str, ...]:
                v = s.get(fld, [])
                if not isinstance(v, list) or not all(isinstance(x, (str, int, float)) for x in v):
                    raise fail(f"{where}.{fld} must be a list of strings")
                return tuple(str(x) for x in v)

            urls = s.get("urls", {})
            if not isinstance(urls, dict):
                raise fail(f"{where}.urls must be a mapping")
            services[str(name)] = ServiceSpec(
                str(name), None if builtin else module, strings("args"), bool(s.get("per_robot", False)),
                bool(s.get("optional", False)), builtin, strings("publishes"), strings("subscribes"),
                strings("ports"), {str(k): str(v) for k, v in urls.items()})
        return cls(1, router["listen"], {str(k): _default_text(v) for k, v in defaults.items()}, services, source)

    # ---- rendering ---------------------------------------------------------------------
    def variables(self, **overrides: Any) -> dict[str, str]:
        """Template values: the defaults, then ``overrides`` (None: keep), then derived ones."""
        values = dict(self.defaults)
        values.update({k: str(v) for k, v in overrides.items() if v is not None})
        rate = float(values.get("rate", "1"))
        values["fuzzy_hz"] = f"{FUZZY_HZ * rate:g}"
        return values

    @staticmethod
    def fill(template: str, values: dict[str, str]) -> str:
        try:
            return template.format(**values)
        except (KeyError, IndexError, ValueError) as exc:
            raise ConfigError(f"stack.yaml: cannot fill {template!r}: unknown value {exc}") from None

    def endpoint(self, values: dict[str, str]) -> str:
        return self.fill(self.router_listen, values)

    def instances(self, values: dict[str, str], robots: int, optional: bool = True,
                  installed_only: bool = True) -> list[Instance]:
        """The processes to start, in order; optional ones only if ``optional`` (and, with
        ``installed_only``, only if their module is installed here)."""
        out: list[Instance] = []
        connect = self.endpoint(values)
        for spec in self.services.values():
            if spec.builtin or (spec.optional and not optional):
                continue
            if spec.optional and installed_only and not spec.available():
                continue
            for rid in ([str(i) for i in range(robots)] if spec.per_robot else [None]):
                vals = {**values, "robot": rid or "0"}
                args = tuple(self.fill(a, vals) for a in spec.args)
                name = f"{spec.name}.{rid}" if rid is not None else spec.name
                out.append(Instance(name, spec, rid, (spec.module, *args, "--connect", connect)))
        return out

    def topics(self) -> set[str]:
        return {t for s in self.services.values() for t in (*s.publishes, *s.subscribes)}


def _default_text(value: Any) -> str:
    """A stack.yaml default as text; YAML 1.1 reads unquoted on / off / yes / no as booleans,
    which mean the switch words here (``shield: off``), not "True" / "False"."""
    if isinstance(value, bool):
        return "on" if value else "off"
    return str(value)

