"""The ``nnsynth-check`` executable: the command line behind a guard that nothing can get past.

This module imports nothing heavy, so that an interrupt (Ctrl-C) at any moment — during the imports
of numpy, torch and the rest too — ends with one line and exit status 130, never a traceback.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from typing import Iterator

INTERRUPTED = 130
MESSAGE = ("interrupted: stopped cleanly. Files are written whole or not at all; a certificate.json in "
           "the output folder exists only once everything it names is complete.")


def interrupted() -> int:
    """Say so once; a second Ctrl-C while saying it changes nothing."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        print(MESSAGE, file=sys.stderr, flush=True)
    except (OSError, ValueError):  # stderr closed or a broken pipe: the status says it
        pass
    return INTERRUPTED


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold Ctrl-C back while modules load: an interrupt inside a C extension's import (numpy, torch)
    surfaces as an ImportError with a traceback, not as KeyboardInterrupt. It is delivered on leaving."""
    block = hasattr(signal, "pthread_sigmask") and threading.current_thread() is threading.main_thread()
    if block:
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        if block:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def main() -> None:
    try:
        with deferred_interrupts():
            from .cli import main as run
        code = run()
    except KeyboardInterrupt:
        code = interrupted()
    for stream in (sys.stdout, sys.stderr):  # None where the descriptor was closed (>&-)
        try:
            if stream is not None:
                stream.flush()
        except (OSError, ValueError, KeyboardInterrupt):  # the command's status already says it (cli.main)
            pass
    # skip the interpreter's shutdown, where a late interrupt would print "Exception ignored ..."
    # after our one line; everything we wrote is flushed and every file is complete by now
    os._exit(code)


if __name__ == "__main__":
    main()
