"""Silencing what C/C++ libraries (open3d, PyBullet, V-HACD) print straight to a file descriptor."""

from __future__ import annotations

import contextlib
import os
import sys
from typing import Iterator


@contextlib.contextmanager
def silenced(fd: int) -> Iterator[None]:
    """Point file descriptor ``fd`` (1 = stdout, 2 = stderr) at /dev/null for the duration.

    Where there is no real descriptor (output captured by a test runner, an embedded interpreter),
    nothing is silenced.
    """
    stream = sys.stdout if fd == 1 else sys.stderr if fd == 2 else None
    try:
        if stream is not None:
            stream.flush()
        saved = os.dup(fd)
    except (OSError, ValueError, AttributeError):
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)
