"""The secure bus profile: Zenoh user-password authentication and an access-control list
(default deny) derived from the declared dataflow, so that who may send what has one home.

- **Identities**: one Zenoh user per service of stack.yaml (``sim``, ``fuzzy``, ``planner``,
  ``policy``, ``dashboard``, ``launcher``), plus the remote roles ``operator`` and
  ``monitor`` (:data:`REMOTE_ROLES`). :func:`ensure_credentials` writes, in a directory of
  mode 0700, the router's dictionary ``users.txt`` and one ``<identity>.cred``
  (``user:password``) per identity, every file 0600; a session reads only its own
  (``--zenoh-credentials``, :mod:`services.common.bus`). Existing credentials are kept
  (remove the directory to rotate them all).
- **Rights** (:func:`rights`): a service may be the *source* (put, delete, answer queries)
  of the keys it publishes and a *sink* (subscribe, query) of those it subscribes, as
  stack.yaml declares them, keys from msgs.TOPICS' patterns. Keys stack.yaml does not name
  (the ``status`` queryables, the ``alive`` liveliness tokens, ...) follow msgs.TOPICS'
  publisher and subscribers: ``<service>`` means every service, each on its own
  ``{service}`` key only.
- **Subjects**: a service identity counts only over TCP on the loopback interface (a
  stolen service password is no use from another host); ``operator`` has the dashboard's
  rights and ``monitor`` its sink rights only, each over TLS / QUIC *and* with the
  certificate of its common name (configs/zenoh-remote.json5).

The router reads it with :func:`apply` (``python -m services.common.router --secure DIR``,
``swervenav up --secure``). A session local to the router process (the launcher's own)
is not filtered by Zenoh's ACL: that process is trusted.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.common import msgs
from services.common.stack import STACK_FILE, Stack

USERS_FILE = "users.txt"  # the router's user-password dictionary
CRED_SUFFIX = ".cred"


@dataclass(frozen=True)
class RemoteRole:
    """A role for another host: the rights of ``like`` (sinks only unless ``sends``), over TLS,
    for the certificate whose common name is ``cert_cn`` and the user of the role's name."""

    cert_cn: str
    like: str
    sends: bool


REMOTE_ROLES: dict[str, RemoteRole] = {
    "operator": RemoteRole("operator.swervenav.local", "dashboard", sends=True),  # goals, teleop, e-stop
    "monitor": RemoteRole("monitor.swervenav.local", "dashboard", sends=False),  # observes only
}
LOCAL_SUBJECT = {"interfaces": ["lo"], "link_protocols": ["tcp"]}
REMOTE_PROTOCOLS = ["tls", "quic"]

# The Zenoh ACL rules of each right: (right, flow seen from the router, message kinds,
# whether on the source's own keys). Zenoh matches a message if a rule's key expression
# includes the message's: what a source puts or declares is checked against its own keys
# (``swervenav/*/status/sim``); what reaches it (declarations, queries such as
# ``swervenav/0/status/*``) and its replies, which Zenoh checks against the *query's* key,
# against the topic's keys for every service.
_RULES: tuple[tuple[str, str, tuple[str, ...], bool], ...] = (
    ("sources", "ingress", ("put", "delete", "declare_queryable"), True),
    ("sources", "ingress", ("reply",), False),
    ("sources", "egress", ("declare_subscriber", "query"), False),
    ("sinks", "ingress", ("declare_subscriber", "query"), False),
    ("sinks", "egress", ("put", "delete", "reply", "declare_queryable"), False),
    ("tokens", "ingress", ("liveliness_token",), True),
    ("tokens", "egress", ("declare_liveliness_subscriber", "liveliness_query"), False),
    ("watches", "ingress", ("declare_liveliness_subscriber", "liveliness_query"), False),
    ("watches", "egress", ("liveliness_token",), False),
)


@dataclass
class Rights:
    """Key expressions an identity may source, sink, hold as a token, or watch; a source or
    a token is (its own key, the topic's key for every service)."""

    sources: set[tuple[str, str]] = field(default_factory=set)
    sinks: set[str] = field(default_factory=set)
    tokens: set[tuple[str, str]] = field(default_factory=set)
    watches: set[str] = field(default_factory=set)

    def keys(self, right: str, own: bool) -> list[str]:
        keys = getattr(self, right)
        if right in ("sources", "tokens"):
            keys = {mine if own else every for mine, every in keys}
        return sorted(keys)


def _key(topic: msgs.Topic, service: str = "*") -> str:
    return topic.pattern.format(robot="*", service=service)


def _own(topic: msgs.Topic, service: str) -> tuple[str, str]:
    return _key(topic, service), _key(topic)


def rights(stack: Stack) -> dict[str, Rights]:
    """Every identity's rights: stack.yaml's services, then :data:`REMOTE_ROLES`."""
    services = stack.services
    out = {name: Rights() for name in services}
    declared = stack.topics()
    for spec in services.values():
        r = out[spec.name]
        for t in spec.publishes:
            (r.tokens if msgs.TOPICS[t].message is None else r.sources).add(_own(msgs.TOPICS[t], spec.name))
        for t in spec.subscribes:
            (r.watches if msgs.TOPICS[t].message is None else r.sinks).add(_key(msgs.TOPICS[t]))
    for topic in msgs.TOPICS.values():
        if topic.name in declared:
            continue  # stack.yaml says who
        live = topic.message is None
        named = {p.strip() for p in topic.publisher.split(",")}
        holders = [s for s in services if not services[s].builtin] if "<service>" in named else named
        for s in holders:
            if s in out:
                (out[s].tokens if live else out[s].sources).add(_own(topic, s))
        for s in topic.subscribers:
            if s in out:
                (out[s].watches if live else out[s].sinks).add(_key(topic))
    for role, spec in REMOTE_ROLES.items():
        like = out[spec.like]
        out[role] = Rights(set(like.sources) if spec.sends else set(), set(like.sinks),
                           set(like.tokens) if spec.sends else set(), set(like.watches))
    return out


def identities(stack: Stack) -> list[str]:
    return list(rights(stack))


def access_control(stack: Stack) -> dict[str, Any]:
    """The router's ``access_control`` section: default deny, one policy per identity."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for who, r in rights(stack).items():
        ids = []
        for right, flow, kinds, own in _RULES:
            keys = r.keys(right, own)
            if keys:
                ids.append(f"{who} {right} {flow} {' '.join(kinds)}")
                rules.append({"id": ids[-1], "permission": "allow", "flows": [flow], "messages": list(kinds),
                              "key_exprs": keys})
        role = REMOTE_ROLES.get(who)
        if role is None:
            subjects.append({"id": who, "usernames": [who], **LOCAL_SUBJECT})
        else:
            subjects.append({"id": who, "usernames": [who], "cert_common_names": [role.cert_cn],
                             "link_protocols": REMOTE_PROTOCOLS})
        if ids:
            policies.append({"id": who, "rules": ids, "subjects": [who]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ---- credentials -------------------------------------------------------------------
class CredentialError(ValueError):
    """A credentials file or directory that is missing, malformed or readable by others."""


def _check_private(path: Path) -> None:
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise CredentialError(f"{path}: mode {stat.S_IMODE(mode):04o}, others may read it (chmod "
                              f"{'700' if path.is_dir() else '600'} it, or remove it to make new ones)")


def _write_private(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.unlink(missing_ok=True)  # a stale one may have another mode
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def read_credentials(path: str | Path) -> tuple[str, str]:
    """(user, password) of a ``user:password`` file of mode 0600."""
    path = Path(path)
    if not path.is_file():
        raise CredentialError(f"{path}: credentials file not found")
    _check_private(path)
    user, sep, password = path.read_text().strip().partition(":")
    if not sep or not user or not password or "\n" in password:
        raise CredentialError(f"{path}: expected one line user:password")
    return user, password


def ensure_credentials(directory: str | Path, names: list[str]) -> Path:
    """Make (or keep) one password per name in ``directory``; the dictionary's path."""
    directory = Path(directory)
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    _check_private(directory)
    users = directory / USERS_FILE
    known: dict[str, str] = {}
    if users.exists():
        _check_private(users)
        for line in users.read_text().splitlines():
            user, sep, password = line.partition(":")
            if sep and user and password:
                known[user] = password
    changed = False
    for name in names:
        if name not in known:
            known[name] = secrets.token_urlsafe(24)
            changed = True
        cred = directory / f"{name}{CRED_SUFFIX}"
        if not cred.exists() or read_credentials(cred) != (name, known[name]):
            _write_private(cred, f"{name}:{known[name]}\n")
    if changed or not users.exists():
        _write_private(users, "".join(f"{u}:{p}\n" for u, p in known.items()))
    return users


def credentials_path(directory: str | Path, name: str) -> Path:
    return Path(directory) / f"{name}{CRED_SUFFIX}"


def apply(config: Any, directory: str | Path, stack: "Stack | str | Path | None" = None) -> None:
    """Make a router ``config`` (a zenoh.Config) require the users of ``directory`` and
    enforce :func:`access_control` of ``stack`` (default stack.yaml), making missing
    credentials first. Rules, subjects and policies the config already has are kept
    (configs/zenoh-remote.json5 has none)."""
    if not isinstance(stack, Stack):
        stack = Stack.load(stack or STACK_FILE)
    users = ensure_credentials(directory, identities(stack))
    acl = access_control(stack)
    current = json.loads(config.get_json("access_control"))
    for part in ("rules", "subjects", "policies"):
        acl[part] = list(current.get(part) or []) + acl[part]
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(users.resolve())))
    config.insert_json5("access_control", json.dumps(acl))


def main(argv: list[str] | None = None) -> int:
    """``python -m services.common.secure DIR [--stack FILE]``: make the credentials and
    print the access-control list they go with."""
    p = argparse.ArgumentParser(prog="python -m services.common.secure", description=main.__doc__)
    p.add_argument("directory")
    p.add_argument("--stack", default=str(STACK_FILE))
    args = p.parse_args(argv)
    stack = Stack.load(args.stack)
    try:
        users = ensure_credentials(args.directory, identities(stack))
    except CredentialError as exc:
        print(f"error: {exc}")
        return 2
    print(f"credentials: {users.parent}/<identity>{CRED_SUFFIX} ({', '.join(identities(stack))})")
    print(json.dumps(access_control(stack), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
