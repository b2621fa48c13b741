"""The one error type the CLI turns into a one-line message and exit code 2."""

from __future__ import annotations

import os
from pathlib import Path


class TaxposeError(Exception):
    """A user-facing error: names the file (or setting) at fault and the problem.

    The CLI prints ``str(err)`` on one line and exits with ``err.exit_code``
    (2 unless a command defines its own outcome codes); the traceback only with ``--debug``.
    """

    exit_code = 2

    def __init__(self, where: str | os.PathLike | None, problem: str):
        self.where = None if where is None else str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}" if self.where else problem)


def atomic_path(final: str | os.PathLike) -> Path:
    """A temporary path beside ``final``: write there, then ``os.replace`` it onto ``final``."""
    final = Path(final)
    return final.with_name(f".{final.name}.tmp{os.getpid()}")


def check_writable(final: str | os.PathLike) -> Path:
    """Refuse (TaxposeError) a target that is a directory or whose folder cannot be made or written: what
    :class:`atomic_write` checks first, for a command to check before hours of work. Makes the folder."""
    final = Path(final)
    if final.is_dir():
        raise TaxposeError(final, "is a directory: name the file to write")
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise TaxposeError(final, f"cannot create its folder: {err.strerror or err}") from None
    if not os.access(final.parent, os.W_OK):
        raise TaxposeError(final, "cannot write here: the folder is not writable")
    return final


class atomic_write:
    """Context manager yielding a temporary path that is renamed onto ``final`` on success.

    On an exception the temporary file is removed, so no half-written output is ever left.
    A target that exists but is not a regular file (``/dev/null``, a FIFO) is never replaced:
    the finished temporary file's bytes are copied into it.
    """

    def __init__(self, final: str | os.PathLike):
        self.final = Path(final)
        self.tmp = atomic_path(self.final)

    def __enter__(self) -> Path:
        check_writable(self.final)
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None:
                if self.final.exists() and not self.final.is_file() and not self.final.is_dir():
                    with open(self.final, "wb") as f:
                        f.write(self.tmp.read_bytes())
                    self.tmp.unlink()
                else:
                    os.replace(self.tmp, self.final)
                return False
        except OSError as err:
            self.tmp.unlink(missing_ok=True)
            raise TaxposeError(self.final, f"cannot write: {err.strerror or err}") from None
        self.tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):  # the writer failed (a full disk, a read-only or special file system)
            raise TaxposeError(self.final, f"cannot write: {exc.strerror or exc}") from None
        return False
