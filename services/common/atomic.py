"""Atomic file writes: a reader (or a crash) sees the old file or the new one, never half of one.

Everything is written to a hidden temporary name in the target's own directory (same
file system, so the rename is atomic), flushed to disk, then renamed over the target
with :func:`os.replace`. On an error the temporary file is removed and the old file is
left as it was. The temporary name keeps the target's suffix, so writers that pick the
format from the name (matplotlib's ``savefig``) write the right one.
"""

from __future__ import annotations

import os
import secrets
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def _temp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp{path.suffix}")


def _create_temp(path: Path) -> Path:
    """An empty new temporary file beside ``path``: the old file's mode, else 0666 less the umask."""
    while True:
        tmp = _temp_name(path)
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        try:
            os.fchmod(fd, stat.S_IMODE(path.stat().st_mode))
        except FileNotFoundError:
            pass
        finally:
            os.close(fd)
        return tmp


def _fsync(path: Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s new content to (``torch.save``, ``savefig``);
    it replaces ``path`` when the block ends without an error, and is removed otherwise."""
    path = Path(path)
    tmp = _create_temp(path)
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:
        _fsync(path.parent, directory=True)  # the rename itself reaches the disk
    except OSError:
        pass


def write_bytes(path: str | Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | Path, text: str, encoding: str = "utf-8") -> None:
    """Replace ``path`` with ``text`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding=encoding)
