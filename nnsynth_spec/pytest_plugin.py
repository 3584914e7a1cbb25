"""A pytest plugin: ``pytest --nnsynth DIR`` turns controllers into ordinary test items.

Under each DIR (searched recursively, through pytest's own collection: ``pytest_collect_file``),
every ``certificate.json`` is a file with one item, ``verify``, that re-verifies it
(:func:`nnsynth_spec.verify.verify`) and passes when every check holds and the controller is
certified; and every manifest ``nnsynth.toml`` is a file whose ``[[check]]`` entries are items
``check[NAME]`` that synthesize and certify a model/spec pair and pass when it is certified. Node ids
select them (``pytest --nnsynth certs certs/robot/certificate.json::verify``) and ``--collect-only``
lists them. A failure's message is the verdict's reason. Installed with nnsynth (the ``pytest11``
entry point); inert without ``--nnsynth``.

The manifest (paths relative to it)::

    [[check]]
    model = "models/robot2d/robot2d.nnm"
    spec = "models/robot2d/reach-avoid.ltl"
    mode = "auto"          # or "guided" or "exhaustive"; default auto (the cheaper, as the command line)
    objective = "centre"   # or "robust" (docs/objectives.md); default centre
    refine = "auto"        # the synthesis grid: K, or auto (1, 2, 4, ... until certified); default auto
    mc = 10000             # Monte Carlo trajectories; default 10000
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

MANIFEST = "nnsynth.toml"
CERTIFICATE = "certificate.json"
FOLDERS = pytest.StashKey[tuple]()  # the --nnsynth folders, resolved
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
        if c.get("mode", "auto") not in ("auto", "guided", "exhaustive"):
            raise pytest.UsageError(f"{path}: check {i + 1}: mode is auto, guided or exhaustive")
    return checks


def pytest_configure(config: pytest.Config) -> None:
    """The --nnsynth folders join the paths pytest collects from, unless the command line already
    names a path inside one (``pytest --nnsynth certs certs/robot/certificate.json::verify``)."""
    folders = []
    for given in config.getoption("nnsynth"):
        folder = Path(given)
        if not folder.is_dir():
            raise pytest.UsageError(f"--nnsynth {given}: not a folder")
        folders.append(folder.resolve())
    config.stash[FOLDERS] = tuple(folders)
    named = [Path(str(a).split("::")[0]).resolve() for a in config.args]
    for given, folder in zip(config.getoption("nnsynth"), folders):
        if not any(a == folder or folder in a.parents for a in named):
            config.args.append(str(given))


def pytest_collect_file(file_path: Path, parent: pytest.Collector) -> pytest.Collector | None:
    """Under a --nnsynth folder: each certificate.json and each nnsynth.toml is a file of items
    (node ids ``.../certificate.json::verify`` and ``.../nnsynth.toml::check[NAME]``)."""
    folders = parent.config.stash.get(FOLDERS, ())
    if not folders or file_path.name not in (CERTIFICATE, MANIFEST):
        return None
    resolved = file_path.resolve()
    if not any(resolved.parent == f or f in resolved.parents for f in folders):
        return None
    if file_path.name == CERTIFICATE:
        return CertificateFile.from_parent(parent, path=file_path)
    return ManifestFile.from_parent(parent, path=file_path)


class CertificateFile(pytest.File):
    def collect(self):
        yield CertificateItem.from_parent(self, name="verify", cert=self.path)


class ManifestFile(pytest.File):
    def collect(self):
        for i, check in enumerate(_load_manifest(self.path)):
            label = check.get("name") or f"{Path(check['model']).stem}-{Path(check['spec']).stem}"
            yield CheckItem.from_parent(self, name=f"check[{label}]", check=check, base=self.path.parent, index=i)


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
        chosen = refine_until_certified(model, spec, levels, mode=c.get("mode", "auto"),
                                        objective=c.get("objective", "centre"))
        cert = certify(chosen, samples=int(c.get("mc", 10_000)))
        if not cert.certified:
            raise NnsynthFailure(f"{c['model']} / {c['spec']}: not certified: {cert.reason}")

    def reportinfo(self):
        return self.base / MANIFEST, self.index, f"nnsynth check {self.check['model']} {self.check['spec']}"
