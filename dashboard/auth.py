"""The dashboard's credentials: two roles, as the bus's TLS certificates have them.

- ``operator`` drives: goals, teleop, control, release, reset (an e-stop needs no role:
  anyone who can reach the API may engage one, see dashboard/api.py);
- ``monitor`` only watches.

Both tokens live in one file (default ``$XDG_CONFIG_HOME/swervenav/api-token``, else
``~/.config/swervenav/api-token``; ``--token-file`` elsewhere), one ``<role> <token>``
line each, ``#`` comments and blank lines ignored::

    # swervenav API tokens (swervenav token show / rotate); keep this file private (0600)
    operator 3q2Jx...
    monitor Zk81a...

A file holding one bare token (the format before roles) is read as the operator's, with
the monitor role off. The rules:

- a new file is created 0600 with ``O_CREAT | O_EXCL`` (its directory 0700);
- an existing file that group or others can read or write (``mode & 0o077``) is refused
  with the ``chmod`` fix, never used and never chmod'ed behind the user's back;
- a token is at least :data:`MIN_TOKEN_LENGTH` printable ASCII characters, no whitespace;
  the two roles' tokens differ;
- ``swervenav token rotate`` writes new tokens atomically (a 0600 temporary file, then
  ``os.replace``); ``swervenav token show`` prints them - the one place a token is ever
  printed. The dashboard prints the file's path, never a token.

Stdlib only: ``swervenav token`` must not import the dashboard's dependencies.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import secrets
import stat
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

Role = Literal["operator", "monitor"]
ROLES: tuple[Role, ...] = ("operator", "monitor")
MIN_TOKEN_LENGTH = 24  # characters; a generated one has 43 (32 random bytes)
MAX_FILE_BYTES = 64 * 1024  # a token file is a few lines: anything larger is not one
HEADER = "# swervenav API tokens (swervenav token show / rotate); keep this file private (0600)\n"


class TokenError(ValueError):
    """A token or token file that must not be used; the message says why and what to do."""


def default_token_file() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "swervenav" / "api-token"


def check_token(token: str, what: str) -> str:
    """``token`` if it is a usable token, else :class:`TokenError` (naming ``what``, never the token)."""
    if len(token) < MIN_TOKEN_LENGTH:
        raise TokenError(f"{what} has {len(token)} characters; a token needs at least {MIN_TOKEN_LENGTH} "
                         "(`swervenav token rotate` generates good ones)")
    if not all("!" <= c <= "~" for c in token):  # printable ASCII without space: safe in a header
        raise TokenError(f"{what} contains whitespace or a character outside printable ASCII")
    return token


def _bytes(token: str) -> bytes:
    return token.encode("utf-8", "surrogatepass")  # any str a request can carry, never an exception


@dataclass(frozen=True)
class Credentials:
    """The operator's token and the monitor's (``None``: that role is off)."""

    operator: str = field(repr=False)
    monitor: str | None = field(default=None, repr=False)
    source: str = ""  # where they came from (a path, "--token"), for messages

    def __post_init__(self) -> None:
        check_token(self.operator, "the operator token")
        if self.monitor is not None:
            check_token(self.monitor, "the monitor token")
            if secrets.compare_digest(_bytes(self.operator), _bytes(self.monitor)):
                raise TokenError("the operator and monitor tokens are the same; the roles need different tokens")

    def role_of(self, token: str | None) -> Role | None:
        """The role ``token`` grants, or ``None``; compares against both tokens in constant time."""
        if not token:
            return None
        given = _bytes(token)
        operator = secrets.compare_digest(given, _bytes(self.operator))
        # Compare with the monitor's too even when the operator's matched: the time taken
        # must not say which one did.
        monitor = secrets.compare_digest(given, _bytes(self.monitor or "\0"))
        if operator:
            return "operator"
        return "monitor" if monitor and self.monitor is not None else None

    @property
    def roles(self) -> tuple[Role, ...]:
        return ("operator", "monitor") if self.monitor is not None else ("operator",)

    # ---- the token file ------------------------------------------------------------
    @classmethod
    def generate(cls, source: str = "") -> "Credentials":
        return cls(secrets.token_urlsafe(32), secrets.token_urlsafe(32), source)

    def to_text(self) -> str:
        lines = [HEADER, f"operator {self.operator}\n"]
        if self.monitor is not None:
            lines.append(f"monitor {self.monitor}\n")
        return "".join(lines)

    @classmethod
    def parse(cls, text: str, source: str) -> "Credentials":
        tokens: dict[str, str] = {}
        lines = [(n, line.strip()) for n, line in enumerate(text.splitlines(), 1)]
        lines = [(n, line) for n, line in lines if line and not line.startswith("#")]
        if len(lines) == 1 and len(lines[0][1].split()) == 1:  # the format before roles
            return cls(check_token(lines[0][1], f"the token in {source}"), None, source)
        for n, line in lines:
            parts = line.split()
            if len(parts) != 2 or parts[0] not in ROLES:
                raise TokenError(f"{source} line {n}: expected `operator <token>` or `monitor <token>`")
            if parts[0] in tokens:
                raise TokenError(f"{source} line {n}: a second {parts[0]} token")
            tokens[parts[0]] = check_token(parts[1], f"the {parts[0]} token in {source}")
        if "operator" not in tokens:
            raise TokenError(f"{source} holds no operator token (`swervenav token rotate --token-file {source}` "
                             "writes new ones)")
        return cls(tokens["operator"], tokens.get("monitor"), source)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> "Credentials":
        """The tokens in ``path``; :class:`TokenError` if others can read it or it is malformed,
        ``FileNotFoundError`` if there is none."""
        path = Path(path)
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | os.O_NONBLOCK)  # a FIFO must not block the start
        try:
            st = os.fstat(fd)  # of what was opened: a symlink's target, no race with a swap
            if not stat.S_ISREG(st.st_mode):
                raise TokenError(f"{path} is not a regular file")
            if st.st_mode & 0o077:
                raise TokenError(
                    f"{path} can be read or written by group or others (mode {stat.S_IMODE(st.st_mode):04o}); "
                    f"it is not used: make it private with `chmod 600 {path}`, and if others may have read "
                    f"it, replace the tokens with `swervenav token rotate --token-file {path}`")
            data = os.read(fd, MAX_FILE_BYTES + 1)
        finally:
            os.close(fd)
        if len(data) > MAX_FILE_BYTES:
            raise TokenError(f"{path} is over {MAX_FILE_BYTES} bytes: not a token file")
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            raise TokenError(f"{path} is not UTF-8 text") from None
        return cls.parse(text, str(path))

    @classmethod
    def create(cls, path: str | os.PathLike[str]) -> "Credentials":
        """New tokens in a new file ``path`` (0600, its directory 0700); ``FileExistsError`` if it exists."""
        path = Path(path)
        _private_dir(path.parent)
        creds = cls.generate(str(path))
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(creds.to_text())
                f.flush()
                os.fsync(f.fileno())
        except BaseException:
            path.unlink(missing_ok=True)  # never leave a half-written file to be read as one
            raise
        return creds

    @classmethod
    def load_or_create(cls, path: str | os.PathLike[str]) -> tuple["Credentials", bool]:
        """(the tokens in ``path``, whether they were created now)."""
        try:
            return cls.load(path), False
        except FileNotFoundError:
            pass
        try:
            return cls.create(path), True
        except FileExistsError:  # another process made it between the two calls
            return cls.load(path), False

    @classmethod
    def rotate(cls, path: str | os.PathLike[str]) -> "Credentials":
        """New tokens written over ``path`` (see :meth:`save`)."""
        creds = cls.generate(str(path))
        creds.save(path)
        return creds

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write these tokens over ``path`` atomically (readers see the old file or the new one), 0600."""
        path = Path(path)
        _private_dir(path.parent)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")  # 0600, O_EXCL
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(self.to_text())
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        _fsync_dir(path.parent)


def _private_dir(directory: Path) -> None:
    # Only a directory made here gets 0700; an existing one is the user's to set.
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# ---- who is local (the API's read endpoints and its WebSocket) -------------------------
def is_loopback(host: str | None) -> bool:
    """Whether ``host`` is a loopback IP address (a socket's peer, not a name: no ``localhost``,
    no ``testclient``, nothing read from a header)."""
    if not host:
        return False
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


# ---- `swervenav token` -------------------------------------------------------------------
def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("token", help="the dashboard API's tokens (operator, monitor): show or rotate",
                       description="The dashboard API's tokens: `operator` drives, `monitor` only watches.")
    tsub = p.add_subparsers(dest="token_command", required=True, metavar="ACTION")
    file_help = f"the token file (default: {default_token_file()})"
    show = tsub.add_parser("show", help="print the tokens (the only command that prints one)")
    show.add_argument("--token-file", default=None, metavar="FILE", help=file_help)
    show.add_argument("--role", choices=ROLES, default=None, help="print only this role's token, bare")
    rotate = tsub.add_parser("rotate", help="replace both tokens with new ones (atomically, mode 0600)")
    rotate.add_argument("--token-file", default=None, metavar="FILE", help=file_help)
    p.set_defaults(func=run_token)


def run_token(args: argparse.Namespace) -> int:
    path = Path(args.token_file) if args.token_file else default_token_file()
    try:
        if args.token_command == "rotate":
            creds = Credentials.rotate(path)
            print(f"wrote new {' and '.join(creds.roles)} tokens to {path} (mode 0600); a running dashboard "
                  f"keeps the old ones until it restarts; {show_hint(path)} prints them")
            return 0
        creds = Credentials.load(path)
    except FileNotFoundError:
        print(f"error: no token file at {path} (the dashboard creates it at its first start; "
              f"`swervenav token rotate{_file_option(path)}` makes one now)", file=sys.stderr)
        return 2
    except (TokenError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.role is not None:
        token = creds.operator if args.role == "operator" else creds.monitor
        if token is None:
            print(f"error: {path} holds no {args.role} token (`swervenav token rotate` writes both)",
                  file=sys.stderr)
            return 2
        print(token)
    else:
        print(f"operator {creds.operator}")
        print(f"monitor {creds.monitor}" if creds.monitor is not None else "monitor (off: none in the file)")
    return 0


def _file_option(path: Path) -> str:
    return "" if path == default_token_file() else f" --token-file {path}"


def show_hint(path: Path) -> str:
    """How to print the tokens of ``path``: the dashboard's message instead of the tokens."""
    return f"`swervenav token show{_file_option(path)}`"


__all__ = ["Credentials", "MIN_TOKEN_LENGTH", "ROLES", "Role", "TokenError", "check_token",
           "default_token_file", "is_loopback", "show_hint"]
