"""Reading ``.npz`` archives safely: member by member, sizes checked before anything is inflated.

``numpy.load`` trusts an archive: a small compressed file may declare arrays of many gigabytes,
two members may share a name (the last one wins), and a file that is not a plain zip archive is
handed to the unpickler, whose error then names "pickled data" as the cause. :func:`read_npz`
reads the zip directory itself, refuses duplicate names and members that are not ``.npy``
arrays, reads each array's header to check its dtype (never an object array) and declared size
against a budget, and only then reads the array (``allow_pickle=False``). Every problem is a
:class:`NpzError` whose message names the real cause in one line.
"""

from __future__ import annotations

import os
import stat
import zipfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

__all__ = ["DEFAULT_MAX_BYTES", "NpzError", "read_npz"]

DEFAULT_MAX_BYTES = 4 * 2**30
"""The largest total of declared array bytes an archive may hold (4 GiB); pass ``max_bytes``
to read larger ones."""


class NpzError(ValueError):
    """An archive that cannot be read safely; the message says why and how to fix it."""


def _check_path(path: Path) -> None:
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise NpzError(f"no such file: {str(path)!r}; check the path") from None
    except PermissionError:
        raise NpzError(f"{str(path)!r}: permission denied; check the file's permissions") from None
    except OSError as err:
        raise NpzError(f"{str(path)!r}: cannot be read ({err.strerror or err})") from None
    if stat.S_ISDIR(mode):
        raise NpzError(f"{str(path)!r} is a directory, not an .npz file; name the file itself")
    if not stat.S_ISREG(mode):
        raise NpzError(
            f"{str(path)!r} is not a regular file (a pipe or device); save the archive to a file"
        )
    if not os.access(path, os.R_OK):
        raise NpzError(f"{str(path)!r}: permission denied; check the file's permissions")


def _header(f, name: str, path: Path) -> tuple[tuple[int, ...], bool, np.dtype]:
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            return np.lib.format.read_array_header_1_0(f)
        if version in ((2, 0), (3, 0)):
            return np.lib.format.read_array_header_2_0(f)
    except ValueError as err:
        raise NpzError(
            f"{str(path)!r}: member {name!r} is not a .npy array ({err}); write the archive "
            "with numpy.savez"
        ) from None
    raise NpzError(f"{str(path)!r}: member {name!r} has unknown .npy format version {version}")


def read_npz(
    path: str | os.PathLike[str],
    *,
    names: Iterable[str] | None = None,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` archive, by name (``names``: only those, when present).

    Raises :class:`NpzError` for a missing, unreadable or non-regular file, a file that is not
    a zip archive (or has bytes before it), a member that is not a ``.npy`` array, two members of
    one name, an object (pickled) array, or declared sizes above ``max_bytes`` in total.
    """
    path = Path(path)
    _check_path(path)
    with open(path, "rb") as fh:
        head = fh.read(4)
    if head[:2] != b"PK":
        kind = "a pickle" if head[:1] == b"\x80" else "not a zip archive"
        if head == b"\x93NUM":
            kind = "a single .npy array"
        raise NpzError(
            f"{str(path)!r} is {kind}, not an .npz archive (or it has bytes before the archive); "
            "write it with numpy.savez (Transitions.save, Garnet.save)"
        )
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        raise NpzError(
            f"{str(path)!r} is not an .npz archive that can be read ({err}); it is damaged or "
            "truncated, re-create it"
        ) from None
    wanted = None if names is None else set(names)
    with archive:
        infos = archive.infolist()
        seen: set[str] = set()
        for info in infos:
            if info.filename in seen:
                raise NpzError(
                    f"{str(path)!r} has two members named {info.filename!r}; numpy would keep "
                    "the last one silently, so the archive is refused: re-create it"
                )
            seen.add(info.filename)
        selected = []
        for info in infos:
            if not info.filename.endswith(".npy"):
                raise NpzError(
                    f"{str(path)!r}: member {info.filename!r} is not a .npy array; an .npz "
                    "archive holds only arrays"
                )
            key = info.filename[: -len(".npy")]
            if wanted is None or key in wanted:
                selected.append((key, info))
        total = 0
        for key, info in selected:
            try:
                with archive.open(info) as f:
                    shape, _, dtype = _header(f, info.filename, path)
            except NpzError:
                raise
            except Exception as err:  # zlib, CRC, truncation: a damaged member
                raise _damaged(path, info, err) from None
            if dtype.hasobject:
                raise NpzError(
                    f"{str(path)!r}: {key!r} is an object array (pickled data), which is never "
                    "loaded because unpickling can run code; store plain numeric arrays"
                )
            total += int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
            if total > max_bytes:
                raise NpzError(
                    f"{str(path)!r}: its arrays declare more than {max_bytes / 2**30:.1f} GiB "
                    f"(at {key!r}, shape {tuple(shape)}); refusing to inflate it (raise "
                    "max_bytes to read it anyway)"
                )
        out: dict[str, np.ndarray] = {}
        for key, info in selected:
            try:
                with archive.open(info) as f:
                    out[key] = np.lib.format.read_array(f, allow_pickle=False)
            except Exception as err:
                raise _damaged(path, info, err) from None
    return out


def _damaged(path: Path, info: zipfile.ZipInfo, err: Exception) -> NpzError:
    return NpzError(
        f"cannot read {str(path)!r}: member {info.filename!r} is damaged "
        f"({type(err).__name__}: {err}); re-create the file"
    )
