"""A pytest plugin: ``pytest --nnsynth DIR`` turns controllers into ordinary test items.

Under each DIR, every ``certificate.json`` (searched recursively) becomes an item that re-verifies it
(:func:`nnsynth_spec.verify.verify`) and passes when every check holds and the controller is
certified; and every entry of a manifest ``nnsynth.toml`` in DIR becomes an item that synthesizes and
certifies a model/spec pair and passes when it is certified. A failure's message is the verdict's
reason. Installed with nnsynth (the ``pytest11`` entry point); inert without ``--nnsynth``.

The manifest (paths relative to it)::

    [[check]]
    model = "models/robot2d/robot2d.nnm"
    spec = "models/robot2d/reach-avoid.ltl"
    mode = "guided"        # or "exhaustive"; default guided
    objective = "centre"   # or "robust" (docs/objectives.md); default centre
    refine = "auto"        # the synthesis grid: K, or auto (1, 2, 4, ... until certified); default auto
    mc = 10000             # Monte Carlo trajectories; default 10000
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

MANIFEST = "nnsynth.toml"
KEYS = {"model", "spec", "mode", "objective", "refine", "mc", "name"}


class NnsynthFailure(Exception):
    """A controller that does not check out: the message is the whole explanation."""


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("nnsynth", "nnsynth controller certificates")
    group.addoption("--nnsynth", action="append", default=[], metavar="DIR",
                    help="collect the certificates under DIR (re-verified) and the checks of DIR/nnsynth.toml "
                         "(synthesized and certified) as test items; may be given more than once")


def _load_manifest(path: Path) -> list[dict[str, Any]]:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise pytest.UsageError(f"{path}: not a readable TOML manifest: {exc}") from None
    checks = data.get("check", [])
    if not isinstance(checks, list) or not all(isinstance(c, dict) for c in checks):
        raise pytest.UsageError(f"{path}: expected [[check]] tables")
    for i, c in enumerate(checks):
        unknown = set(c) - KEYS
        missing = {"model", "spec"} - set(c)
        if unknown or missing:
            raise pytest.UsageError(f"{path}: check {i + 1}: " + "; ".join(
                ([f"unknown keys {', '.join(sorted(unknown))}"] if unknown else [])
                + ([f"missing {', '.join(sorted(missing))}"] if missing else []))
                + f" (keys: {', '.join(sorted(KEYS))})")
        if c.get("mode", "guided") not in ("guided", "exhaustive"):
            raise pytest.UsageError(f"{path}: check {i + 1}: mode is guided or exhaustive")
    return checks


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    for given in config.getoption("nnsynth"):
        folder = Path(given)
        if not folder.is_dir():
            raise pytest.UsageError(f"--nnsynth {given}: not a folder")
        for cert in sorted(folder.rglob("certificate.json")):
            items.append(CertificateItem.from_parent(session, name=f"nnsynth::verify[{cert}]", cert=cert))
        manifest = folder / MANIFEST
        if manifest.is_file():
            for i, check in enumerate(_load_manifest(manifest)):
                label = check.get("name") or f"{Path(check['model']).stem}-{Path(check['spec']).stem}"
                items.append(CheckItem.from_parent(session, name=f"nnsynth::check[{label}]", check=check,
                                                   base=manifest.parent, index=i))


class _Item(pytest.Item):
    def repr_failure(self, excinfo, style=None):
        if isinstance(excinfo.value, NnsynthFailure):
            return str(excinfo.value)
        from .diagnostics import Diagnostic

        if isinstance(excinfo.value, Diagnostic):
            return excinfo.value.render()
        return super().repr_failure(excinfo, style=style)


class CertificateItem(_Item):
    def __init__(self, *, cert: Path, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.cert = cert

    def runtest(self) -> None:
        from .verify import verify

        result = verify(self.cert)
        if not result.ok:
            raise NnsynthFailure(f"{self.cert}: verification failed: " + "; ".join(
                f"{c.name}: {c.detail}" for c in result.failures))
        if not result.certified:
            verdict = next(c for c in result.checks if c.name == "verdict")
            raise NnsynthFailure(f"{self.cert}: verified, but {verdict.detail}")

    def reportinfo(self):
        return self.cert, None, f"nnsynth verify {self.cert}"


class CheckItem(_Item):
    def __init__(self, *, check: dict[str, Any], base: Path, index: int, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.check, self.base, self.index = check, base, index

    def runtest(self) -> None:
        from .certificate import certify
        from .model import load_model
        from .refinement import auto_levels, refine_until_certified
        from .spec import load_spec

        c = self.check
        from .gp import fitted

        model = fitted(load_model(self.base / c["model"]))  # the GP error, if any, fitted once
        spec = load_spec(self.base / c["spec"], model)
        refine = c.get("refine", "auto")
        levels = auto_levels(model) if refine == "auto" else [int(refine)]
        chosen = refine_until_certified(model, spec, levels, mode=c.get("mode", "guided"),
                                        objective=c.get("objective", "centre"))
        cert = certify(chosen, samples=int(c.get("mc", 10_000)))
        if not cert.certified:
            raise NnsynthFailure(f"{c['model']} / {c['spec']}: not certified: {cert.reason}")

    def reportinfo(self):
        return self.base / MANIFEST, self.index, f"nnsynth check {self.check['model']} {self.check['spec']}"
