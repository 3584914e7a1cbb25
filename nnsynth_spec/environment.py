"""The environment's faults while nnsynth writes (docs/cli.md, "Exit codes"): a full disk, a quota, a
read-only file system, a folder one may not write to, an I/O error, a standard output that is closed
(``| head``, ``| true``) or full (``> /dev/full``).

None of them is a bug in nnsynth, so none ends in exit 3 ("internal error"). Writing an output file
(:func:`writing`), the refusal becomes one E010 line that names the file and the cause, exit 2. On
standard output and standard error, :class:`Guarded` turns a failed write into
:class:`OutputClosed` — a reader that went away, or a standard error that takes nothing more: exit 2,
nothing more said, since there is no one to say it to — or, for a full standard output, E010.
:func:`silence` then points the failed stream at /dev/null, so that the interpreter's last flush has
nowhere to fail. Nothing here prints.
"""

from __future__ import annotations

import contextlib
import errno
import os
import sys
from pathlib import Path
from typing import IO, Any, Iterator

from .diagnostics import InputFileError

# what the environment refuses a writer: never nnsynth's mistake, always the user's to fix
REFUSALS = frozenset(code for code in (errno.ENOSPC, getattr(errno, "EDQUOT", None), errno.EFBIG, errno.EROFS,
                                       errno.EACCES, errno.EPERM, errno.EIO) if code is not None)


class StreamError(InputFileError):
    """Standard output (or error) refused a write (E010); ``stream`` is the stream."""

    def __init__(self, message: str, stream: Any) -> None:
        super().__init__(message, code="E010")
        self.stream = stream


class OutputClosed(StreamError):
    """A standard stream whose reader went away (a closed pipe), or a standard error that takes
    nothing more: the command ends with exit 2 and prints nothing more."""


def refused(target: str, exc: OSError, stream: Any = None) -> InputFileError:
    """E010 for an output (a file's path, or "standard output") the environment would not take."""
    message = f"cannot write {target}: {exc.strerror or os.strerror(exc.errno or 0)}"
    return StreamError(message, stream) if stream is not None else InputFileError(message, code="E010")


@contextlib.contextmanager
def writing(path: Path | str) -> Iterator[None]:
    """Around the writing of one output file: a refusal of the environment (REFUSALS) becomes E010
    naming ``path``; every other error passes through."""
    try:
        yield
    except OSError as exc:
        if exc.errno not in REFUSALS:
            raise
        raise refused(str(path), exc) from None


def environment_error(exc: BaseException) -> InputFileError | None:
    """What an OSError that no :func:`writing` named is, when the environment caused it (E010, with
    the file where the error knows it; a broken pipe ends quietly); None for anything else."""
    if not isinstance(exc, OSError):
        return None
    if isinstance(exc, BrokenPipeError):
        return OutputClosed("a pipe was closed", None)
    if exc.errno not in REFUSALS:
        return None
    where = f"cannot write or read {exc.filename}" if exc.filename else "cannot write an output"
    return InputFileError(f"{where}: {exc.strerror or os.strerror(exc.errno or 0)}", code="E010")


class Guarded:
    """A text stream (standard output or error) whose failed writes are the environment's: a broken
    pipe (and on a ``quiet`` stream, every refusal) is :class:`OutputClosed`, another refusal E010.
    Everything else is the stream's own."""

    def __init__(self, stream: IO[str] | None, name: str, *, quiet: bool = False) -> None:
        self.stream, self.name, self.quiet = stream, name, quiet  # None: its descriptor was closed (>&-)

    def write(self, text: str) -> int:
        with self._guard():
            if self.stream is None:
                raise BrokenPipeError(errno.EPIPE, "closed")
            return self.stream.write(text)

    def flush(self) -> None:
        with self._guard():
            if self.stream is not None:
                self.stream.flush()

    def __getattr__(self, name: str) -> Any:  # isatty, fileno, encoding ...: the stream's
        return getattr(self.stream, name)

    @contextlib.contextmanager
    def _guard(self) -> Iterator[None]:
        try:
            yield
        except OSError as exc:
            if exc.errno == errno.EPIPE or (self.quiet and exc.errno in REFUSALS):
                raise OutputClosed(f"{self.name} was closed", self.stream) from None
            if exc.errno in REFUSALS:
                raise refused(self.name, exc, self.stream) from None
            raise


def silence(stream: Any) -> None:
    """Point the process's own standard output or error at /dev/null once a write to it failed (the
    Python documentation's advice for SIGPIPE): what is still buffered goes nowhere, and the
    interpreter's final flush prints no "Exception ignored ... BrokenPipeError". A stream that is
    not the process's own (a test's StringIO) is left as it is."""
    if stream is None or stream not in (sys.__stdout__, sys.__stderr__):
        return
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, stream.fileno())
        finally:
            os.close(null)
    except (OSError, ValueError):
        pass
