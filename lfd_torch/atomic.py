"""Atomic file writes: a reader (or a crash) never sees a half-written file.

The data go to a temporary file in the target's directory (same file system), are flushed and
fsynced, get the usual permissions (``mkstemp`` makes 0600), and are moved over the target with
``os.replace``; on any error the temporary file is removed and the target is untouched.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_open", "atomic_write_bytes", "atomic_write_text", "write_all"]


@contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO[Any]]:
    """``with atomic_open(path) as f: ...`` writes ``path`` atomically when the block ends."""
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open writes whole files: mode 'wb' or 'w', got {mode!r}")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    with atomic_open(path, "w") as f:
        f.write(text)
    return Path(path)


def write_all(fd: int, data: bytes) -> int:
    """Write every byte of ``data`` to the file descriptor ``fd``: ``os.write`` may write less
    than it is given (a full disk, a signal, a pipe), so it is called until all of ``data`` is
    out. A write of zero bytes (no progress) raises ``OSError``; what was written before stays
    written, and undoing it is the caller's (e.g. ``os.ftruncate`` back to the old size)."""
    view = memoryview(data)
    done = 0
    while done < len(view):
        n = os.write(fd, view[done:])
        if n <= 0:
            raise OSError(f"short write: {done} of {len(view)} bytes written, then none")
        done += n
    return done
