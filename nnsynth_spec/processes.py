"""The processes a local Ray cluster of this run started, found and ended at once (cluster.py, on
Ctrl-C; docs/cluster.md, "Interrupting a run").

``ray.shutdown`` ends the processes ``ray.init`` started one after the other, giving each a second to
exit, and leaves the agents the raylet started to notice, up to a minute later, that it is gone. An
interrupted run cannot wait for that. :func:`end_processes` finds them all — the subtrees of this
process's children that run Ray's code (the GCS, the raylet and, under the raylet, its workers and
agents) and every process holding a file of the Ray session (a worker whose raylet died first) —
stops each (a stopped raylet starts no more workers), looks again until no new one turns up, then
kills them all. Only Linux's /proc is read: elsewhere nothing is found, and Ray's own shutdown is all
there is. Nothing here prints.
"""

from __future__ import annotations

import os
import signal

PROC = "/proc"
ROUNDS = 20  # the most looks for processes started meanwhile (one is enough once everything is stopped)


def _pids() -> list[int]:
    try:
        return [int(name) for name in os.listdir(PROC) if name.isdigit()]
    except OSError:
        return []


def _read(pid: int, name: str) -> bytes:
    try:
        with open(f"{PROC}/{pid}/{name}", "rb") as fh:
            return fh.read()
    except OSError:
        return b""


def _parent(pid: int) -> int | None:
    stat = _read(pid, "stat")  # "pid (comm) state ppid ...": comm may hold spaces and parentheses
    try:
        return int(stat.rsplit(b")", 1)[1].split()[1])
    except (IndexError, ValueError):
        return None


def ray_processes(root: int, code: str) -> set[int]:
    """The children of ``root`` whose command line names ``code`` (Ray's package folder), and all
    their descendants."""
    children: dict[int, list[int]] = {}
    for pid in _pids():
        parent = _parent(pid)
        if parent is not None:
            children.setdefault(parent, []).append(pid)
    needle = os.fsencode(code)
    stack = [pid for pid in children.get(root, []) if needle in _read(pid, "cmdline")]
    found = set(stack)
    while stack:
        for child in children.get(stack.pop(), []):
            if child not in found:
                found.add(child)
                stack.append(child)
    return found


def holding(folder: str) -> set[int]:
    """The processes (other than this one) whose command line names ``folder`` or that hold a file
    inside it open; only this user's processes can be read."""
    needle = os.fsencode(os.path.abspath(folder))
    found = set()
    for pid in _pids():
        if pid == os.getpid():
            continue
        cmdline = _read(pid, "cmdline")
        if needle + b"/" in cmdline or needle + b"\0" in cmdline:
            found.add(pid)
            continue
        try:
            fds = os.listdir(f"{PROC}/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.fsencode(os.readlink(f"{PROC}/{pid}/fd/{fd}"))
            except OSError:
                continue
            if target.startswith(needle + b"/"):
                found.add(pid)
                break
    return found


def _send(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except OSError:  # gone already, or not ours
        pass


def end_processes(code: str, session: str | None) -> set[int]:
    """Stop, then kill, this process's Ray processes (:func:`ray_processes` of Ray's folder ``code``)
    and those holding files of the Ray ``session`` folder; returns their ids."""
    victims: set[int] = set()
    for _ in range(ROUNDS):
        new = (ray_processes(os.getpid(), code) | (holding(session) if session else set())) - victims
        if not new:
            break
        for pid in new:
            _send(pid, signal.SIGSTOP)
        victims |= new
    for pid in victims:
        _send(pid, signal.SIGKILL)
    return victims
