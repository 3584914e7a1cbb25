"""Shared fixtures and hypothesis profiles."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT / "models"

# every JSON document the CLI prints during the tests (in-process and in subprocesses, which inherit
# it) is validated against the shipped JSON Schema first (nnsynth_spec/contract.py)
os.environ["NNSYNTH_CHECK_JSON"] = "1"
# Under pytest-xdist (`make test` runs two workers on two cores) each worker computes on one thread:
# torch's and the BLAS's own threads would otherwise oversubscribe the cores. Set before numpy and
# torch are first imported; the subprocesses tests start inherit it.
if os.environ.get("PYTEST_XDIST_WORKER"):
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")
DATA = Path(__file__).resolve().parent / "data"

settings.register_profile("default", deadline=None, max_examples=200,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("ci", deadline=None, max_examples=400, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("ci" if os.environ.get("CI") else "default")


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def robot():
    from nnsynth_spec import load_model

    return load_model(MODELS / "robot2d" / "robot2d.nnm")


pytest_plugins = ["pytester"]  # tests/test_ci.py runs pytest with the nnsynth plugin


@contextlib.contextmanager
def inside(folder: Path):
    """The current directory set to ``folder`` for a module-scoped fixture (monkeypatch.chdir is
    function-scoped); restored after."""
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        yield folder
    finally:
        os.chdir(cwd)
