"""Ctrl-C of a run sharded over Ray (--workers 2), during Ray's start-up and during the synthesis: one
line, exit 130, no output files, and no process of the run's Ray session left once it has exited —
the GCS, the raylet, the workers, the agents (docs/cluster.md, "Faults"). Its own module, so that no
other test's cluster is up when the run starts its own. Slow (each test starts Ray): keep it small."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid

import pytest

from .conftest import MODELS, ROOT

pytest.importorskip("ray", reason="Ray is not installed (pip install 'nnsynth[ray]')")
if not os.path.isdir("/proc"):
    pytest.skip("the run's processes are looked for in /proc", allow_module_level=True)

MARK = "NNSYNTH_TEST_RUN"  # in the run's environment, so in its workers' (the agents overwrite theirs)


class Run:
    """``nnsynth-check thruster3d --workers 2`` with its own Ray folder (RAY_TMPDIR: short, since Ray's
    socket paths must fit in 107 bytes) and a mark in its environment."""

    def __init__(self, tmp_path):
        self.ray_tmp = tempfile.mkdtemp(prefix="nnray", dir="/tmp")
        self.mark = uuid.uuid4().hex
        self.out = tmp_path / "out"
        folder = MODELS / "thruster3d"  # its sharded synthesis takes seconds: time to interrupt it
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "nnsynth_spec", str(folder / "thruster3d.nnm"), str(folder / "reach-avoid.ltl"),
             "--workers", "2", "--mode", "exhaustive", "--out", str(self.out)], cwd=ROOT, text=True,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=dict(os.environ, RAY_TMPDIR=self.ray_tmp,
                                                                     **{MARK: self.mark}))

    def wait_for_line(self, ending: str) -> None:
        """Until the run prints a phase line ending so (one line per phase: stderr is not a terminal)."""
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            if line.rstrip().endswith(ending):
                return
        pytest.fail(f"the run ended before '{ending}'")

    def ours(self, pid: str) -> bool:
        """A process of the run's Ray session: the run's mark in its environment, or the Ray folder in
        its command line or among its open files (the agents rename themselves over both)."""
        try:
            with open(f"/proc/{pid}/environ", "rb") as fh:
                if f"{MARK}={self.mark}".encode() in fh.read():
                    return True
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                if self.ray_tmp.encode() in fh.read():
                    return True
            return any(os.readlink(f"/proc/{pid}/fd/{fd}").startswith(self.ray_tmp)
                       for fd in os.listdir(f"/proc/{pid}/fd"))
        except OSError:  # gone meanwhile, or not ours to read
            return False

    def alive(self, named: str = "") -> list[str]:
        found = []
        for pid in (p for p in os.listdir("/proc") if p.isdigit() and int(p) != os.getpid()):
            if self.ours(pid):
                try:
                    with open(f"/proc/{pid}/cmdline", "rb") as fh:
                        cmdline = fh.read().replace(b"\0", b" ").decode(errors="replace").strip()
                except OSError:
                    continue
                if cmdline and named in cmdline:  # (a zombie has none)
                    found.append(f"{pid} {cmdline[:60]}")
        return found

    def interrupt(self) -> str:
        """Ctrl-C; the run's stderr, once its checks pass: exit 130, the one line, no output, and no
        process of its Ray session alive (polled for up to 5 s after the run exited)."""
        self.proc.send_signal(signal.SIGINT)
        sent = time.monotonic()
        _, err = self.proc.communicate(timeout=120)
        took = time.monotonic() - sent
        assert self.proc.returncode == 130, err
        assert "interrupted: stopped cleanly" in err and "Traceback" not in err
        assert not self.out.exists() or not any(self.out.iterdir())  # nothing written, nothing partial
        deadline = time.monotonic() + 5  # the end of a wait, not a speed asserted
        left = self.alive()
        while left and time.monotonic() < deadline:
            time.sleep(0.2)
            left = self.alive()
        assert left == [], f"processes of the run's Ray session outlived it: {left}"
        print(f"exit {took:.2f} s after Ctrl-C")  # reported (pytest -s), not asserted: a loaded machine is slower
        shutil.rmtree(self.ray_tmp, ignore_errors=True)
        return err


def test_ctrl_c_during_rays_start_up_takes_every_process_it_started_down(tmp_path):
    run = Run(tmp_path)
    run.wait_for_line("Ray cluster ...")
    deadline = time.monotonic() + 120
    while not run.alive("Agent") and time.monotonic() < deadline:  # the raylet has started its agents
        time.sleep(0.05)
    assert run.alive("Agent"), "Ray started no agent"
    err = run.interrupt()
    assert "Ray cluster: interrupted" in err  # it came during Ray's start-up


def test_ctrl_c_during_a_sharded_synthesis_stops_cleanly_and_takes_the_cluster_down(tmp_path):
    run = Run(tmp_path)
    run.wait_for_line("synthesis ...")
    time.sleep(3)  # well inside the sharded synthesis
    run.interrupt()
