"""Writing outputs: files whole or not at all, devices and pipes in place, never over what is not ours.

Where outputs go (docs/cli.md, "Where outputs go"). Every output nnsynth writes (certificate,
controller, report, JUnit, export) goes through :func:`atomic_write`, which looks at what the name
given already is before it writes (:func:`output_target`):

* nothing yet, or a regular file: a temporary file in the target's folder, flushed and synced, then
  renamed over the target, so that a reader sees the previous file or the new one, never half of
  one. ``tempfile.mkstemp`` creates files 0600; the final file gets ``0666 & ~umask`` like any file a
  program opens for writing;
* a character or block device, a FIFO or a Unix socket: written in place (opened for writing, or
  connected to, a socket), with no temporary file and no rename, so that ``/dev/null`` stays a
  device and a pipe's reader gets the bytes; a FIFO's open waits for its reader, as a shell's does;
* an open file descriptor of this process (``/dev/stdout``, ``/dev/fd/N``, ``/proc/self/fd/N``):
  written through a copy of that descriptor, wherever it leads (a terminal, a pipe, the file a shell
  redirected it to, at the offset the shell left);
* a symbolic link: followed (a chain of them too) and the rule applied to what it points to; a link
  to a regular file keeps the link and replaces the file it resolves to, a link to nothing yet
  creates that file;
* a folder: an error (IsADirectoryError).

The CLI's ``-o -`` (:data:`STDOUT`) is standard output: :func:`write_text_output`.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import stat
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Callable, Iterator, TextIO

STDOUT = "-"  # the name of standard output in an output option (report -o -, export -o -)
MAX_LINKS = 40  # the symbolic links followed from one output name, as the kernel's ELOOP limit


def _umask() -> int:
    # the only portable way to read the umask is to set it; set it straight back
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@dataclass(frozen=True)
class Target:
    """What an output name leads to. ``kind``: "new" (nothing there yet), "file" (a regular file),
    "special" (a device, FIFO or socket), "fd" (this process's open descriptor ``fd``) or "folder";
    ``path`` is where the chain of symbolic links from the name ends."""

    kind: str
    path: Path
    fd: int | None = None


def _where(name: str) -> str:
    """``name`` as an absolute path whose folder has every link resolved, its last part kept as is."""
    head, tail = os.path.split(name)
    if tail in ("", ".", ".."):
        return os.path.realpath(name)
    return os.path.join(os.path.realpath(head or "."), tail)


def _descriptor(path: str) -> int | None:
    """N where ``path`` is /proc/self/fd/N (or /dev/fd/N, which resolves to it), else None."""
    head, tail = os.path.split(path)
    own = (f"/proc/{os.getpid()}/fd", "/proc/self/fd", "/dev/fd")
    return int(tail) if tail.isdigit() and head in own else None


def output_target(path: Path | str) -> Target:
    """Follow ``path`` through its symbolic links to what an output written there would reach."""
    where = _where(os.fspath(path))
    for _ in range(MAX_LINKS):
        fd = _descriptor(where)
        if fd is not None:
            return Target("fd", Path(where), fd)
        try:
            mode = os.lstat(where).st_mode
        except FileNotFoundError:
            return Target("new", Path(where))
        if stat.S_ISREG(mode):
            return Target("file", Path(where))
        if stat.S_ISDIR(mode):
            return Target("folder", Path(where))
        if not stat.S_ISLNK(mode):
            return Target("special", Path(where))
        where = _where(os.path.join(os.path.dirname(where), os.readlink(where)))
    raise OSError(errno.ELOOP, os.strerror(errno.ELOOP), os.fspath(path))


def unwritable(target: Target) -> str | None:
    """Why the device, pipe or descriptor ``target`` cannot take an output, or None (a socket and a
    FIFO are not tried: connecting or opening would be seen, or wait, at the other end)."""
    if target.kind == "fd":
        assert target.fd is not None
        try:
            import fcntl

            flags = fcntl.fcntl(target.fd, fcntl.F_GETFL)
        except ImportError:  # pragma: no cover - POSIX only
            return None
        except OSError:
            return f"file descriptor {target.fd} is not open"
        if flags & os.O_ACCMODE not in (os.O_WRONLY, os.O_RDWR):
            return f"file descriptor {target.fd} is not open for writing"
        return None
    if target.kind == "special" and not os.access(target.path, os.W_OK):
        return os.strerror(errno.EACCES)
    return None


def _open_in_place(target: Target) -> int:
    """A descriptor open for writing on the device, FIFO, socket or descriptor ``target``."""
    if target.fd is not None:
        for stream in (sys.stdout, sys.stderr):  # what the process printed before comes first
            with contextlib.suppress(Exception):
                if stream.fileno() == target.fd:
                    stream.flush()
        return os.dup(target.fd)
    if stat.S_ISSOCK(os.stat(target.path).st_mode):
        import socket

        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
            sock.connect(os.fspath(target.path))
            return os.dup(sock.fileno())
    return os.open(target.path, os.O_WRONLY | getattr(os, "O_NOCTTY", 0))


def _write_in_place(target: Target, write: Callable[[IO[Any]], object], binary: bool) -> bool:
    """Write to ``target`` in place; False (nothing written) where a regular file has taken the
    place of the device meanwhile, which is then replaced as a file is."""
    fd = _open_in_place(target)
    if target.kind == "special" and stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        return False
    fh: IO[Any] = os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", encoding="utf-8")
    with fh:
        write(fh)
        fh.flush()
    return True


def _replace(path: Path, write: Callable[[IO[Any]], object], binary: bool) -> None:
    """Call ``write(fh)`` on a temporary file beside ``path`` and rename it over ``path``."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        fh: IO[Any] = os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", encoding="utf-8")
        with fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write(path: Path, write: Callable[[IO[Any]], object], *, binary: bool) -> None:
    """Call ``write(fh)`` on the output ``path``: a regular file (or none yet) is replaced whole, a
    device, pipe or descriptor is written in place, a link is followed (see the module's docstring)."""
    target = output_target(path)
    if target.kind == "folder":
        raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), os.fspath(path))
    if target.kind in ("fd", "special") and _write_in_place(target, write, binary):
        return
    _replace(target.path, write, binary)


def atomic_write_text(path: Path, text: str) -> None:
    """Write a text file whole or not at all (its folder is created when missing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda fh: fh.write(text), binary=False)


def write_text_output(name: str | Path, text: str, out: TextIO) -> None:
    """``text`` to the output ``name``: ``out`` (the command's standard output) for "-", else the file."""
    if os.fspath(name) == STDOUT:
        out.write(text)
    else:
        atomic_write_text(Path(name), text)


def discard(path: Path) -> None:
    """Remove an earlier output at ``path`` that would outlive what replaces it: a regular file (the
    one a link resolves to; the link stays). A device, pipe, descriptor or folder is left alone."""
    target = output_target(path)
    if target.kind == "file":
        target.path.unlink(missing_ok=True)


def sha256(path: Path) -> str:
    """The file's sha256, hex, read in blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


LOCK_FILE = ".nnsynth.lock"


@contextlib.contextmanager
def exclusive(folder: Path, option: str = "--out") -> Iterator[None]:
    """Hold the output ``folder`` for one run: a second run into it meanwhile is refused at once (E021)
    instead of interleaving its files with this one's. An advisory lock (flock) on ``LOCK_FILE`` in the
    folder, removed on leaving; where flock does not exist (Windows) nothing is held."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - POSIX only
        yield
        return
    from .diagnostics import InputFileError

    path = Path(folder) / LOCK_FILE
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666 & ~_umask())
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode("ascii", "replace").strip()
            os.close(fd)
            raise InputFileError(f"{option} {folder} is in use by another nnsynth-check run"
                                 + (f" (pid {holder})" if holder.isdigit() else ""), code="E021",
                                 hint=f"wait for it to finish, or give this run another {option}") from None
        try:  # the run before may have removed the file between our open and our lock: lock the one there
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        yield
    finally:
        Path(path).unlink(missing_ok=True)
        os.close(fd)
