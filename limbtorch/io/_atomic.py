"""Writing a file so that no reader ever sees it half-written, and a failed write keeps the old one."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_file(path: str | Path, *, suffix: str = ".partial") -> Iterator[str]:
    """A temporary file name beside ``path`` (ending in ``suffix``) to write to; renamed onto ``path`` when the
    block ends without an error, removed otherwise. IsADirectoryError when ``path`` is a folder."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder; expected a file name")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
