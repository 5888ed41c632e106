"""Writing a file so that no reader ever sees it half-written, and a failed write keeps the old one."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_file", "ordinary_mode"]


def ordinary_mode(*, folder: bool = False) -> int:
    """The permissions an ordinary ``open()`` (``mkdir`` for a folder) would give under this process's umask:
    0o666 (0o777) less the umask. ``tempfile.mkstemp`` and ``mkdtemp`` make 0600 and 0700 instead, which other
    users of a shared machine cannot read."""
    try:
        with open("/proc/self/status") as status:  # Linux: the umask without changing it (thread-safe)
            mask = next(int(line.split()[1], 8) for line in status if line.startswith("Umask:"))
    except (OSError, StopIteration, ValueError, IndexError):
        mask = os.umask(0)
        os.umask(mask)
    return (0o777 if folder else 0o666) & ~mask


@contextmanager
def atomic_file(path: str | Path, *, suffix: str = ".partial") -> Iterator[str]:
    """A temporary file name beside ``path`` (ending in ``suffix``) to write to; renamed onto ``path`` when the
    block ends without an error, removed otherwise. The file gets the permissions ``open()`` would give
    (``ordinary_mode``). IsADirectoryError when ``path`` is a folder."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder; expected a file name")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, ordinary_mode())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
