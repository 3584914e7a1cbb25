"""Ctrl-C during a synthesis sharded over Ray (--workers 2): one line, exit 130, no output files, and
the cluster the run started goes down with it (no worker process left). Its own module, so that no
other test's cluster is up when the run starts its own."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time

import pytest

from .conftest import MODELS, ROOT

pytest.importorskip("ray")


def test_ctrl_c_during_a_sharded_synthesis_stops_cleanly_and_takes_the_cluster_down(tmp_path):
    out = tmp_path / "out"
    folder = MODELS / "thruster3d"  # its sharded synthesis takes seconds: time to interrupt it
    proc = subprocess.Popen([sys.executable, "-m", "nnsynth_spec.entry", str(folder / "thruster3d.nnm"),
                             str(folder / "reach-avoid.ltl"), "--workers", "2", "--mode", "exhaustive",
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    assert proc.stderr is not None
    started = time.monotonic()
    for line in proc.stderr:  # one line per phase: the synthesis has begun once its line is out
        if line.rstrip().endswith("synthesis ...") or time.monotonic() - started > 180:
            break
    time.sleep(3)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted: stopped cleanly" in err and "Traceback" not in err
    assert not out.exists() or not any(out.iterdir())  # nothing written, nothing partial
    if shutil.which("pgrep"):
        time.sleep(2)
        left = subprocess.run(["pgrep", "-f", "ray::ShardWorker"], capture_output=True, text=True)
        assert left.stdout.strip() == "", "worker processes outlived the run"
