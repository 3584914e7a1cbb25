"""What a run read: the sha256 of the very bytes each input file gave it.

A certificate names its files with their sha256. Hashing them again when the certificate is written
would describe the files as they are then, not as the run read them: a model edited during a long
synthesis would be certified with a digest of bytes the run never saw. So every reader of an input
file (:meth:`nnsynth_spec.diagnostics.Source.read` for the model and the spec,
:func:`nnsynth_spec.datafile.read_columns` for the expert and GP data) records the digest of what it
read in the ledger of the run in progress (:func:`recording`), and the certificate takes its digests
from there, after checking that every file still holds those bytes (:meth:`Ledger.digest`; the
certificate's writer refuses with E020 otherwise).

Outside a :func:`recording` block (the API, the tests) nothing is recorded and nothing is checked.
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator


@dataclass
class Ledger:
    """The digest of each file read (by resolved path); ``changed`` the files read twice with
    different bytes."""

    digests: dict[Path, str] = field(default_factory=dict)
    changed: set[Path] = field(default_factory=set)

    def note(self, path: Path | str, data: bytes) -> None:
        key = Path(os.path.realpath(path))
        digest = hashlib.sha256(data).hexdigest()
        if self.digests.setdefault(key, digest) != digest:
            self.changed.add(key)

    def digest(self, path: Path | str, current: str) -> str | None:
        """The digest of the bytes the run read from ``path``, given the file's ``current`` digest;
        None when the file changed since the run read it (or between two reads): a certificate would
        then name bytes the run never used. A file the run did not read through a recorded reader
        keeps its current digest."""
        key = Path(os.path.realpath(path))
        read = self.digests.get(key)
        if key in self.changed or (read is not None and read != current):
            return None
        return current if read is None else read


_LEDGER: contextvars.ContextVar[Ledger | None] = contextvars.ContextVar("nnsynth_reads", default=None)


def note(path: Path | str, data: bytes) -> None:
    """Record that ``data`` was read from ``path``, in the run's ledger if one is open."""
    ledger = _LEDGER.get()
    if ledger is not None:
        ledger.note(path, data)


def current() -> Ledger | None:
    return _LEDGER.get()


@contextlib.contextmanager
def recording() -> Iterator[Ledger]:
    """Open a ledger for the reads of one run."""
    ledger = Ledger()
    token = _LEDGER.set(ledger)
    try:
        yield ledger
    finally:
        _LEDGER.reset(token)
