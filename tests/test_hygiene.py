"""Project rules that a grep can check: no eval/exec, every error code documented."""

from __future__ import annotations

import ast
import re

from .conftest import ROOT

PACKAGE = ROOT / "nnsynth_spec"


def test_nothing_calls_eval_or_exec():
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            code = line.split("#", 1)[0]
            if re.search(r"(?<![\w.])(eval|exec|compile)\s*\(", code) or "__import__" in code:
                offenders.append(f"{path.name}:{n}: {line.strip()}")
    assert offenders == []


def test_every_error_code_is_documented():
    used = set()
    for path in PACKAGE.rglob("*.py"):
        used |= set(re.findall(r'code(?::\s*str)?\s*=\s*"([EW]\d{3})"', path.read_text(encoding="utf-8")))
    doc = (ROOT / "docs" / "language.md").read_text(encoding="utf-8")
    documented = set(re.findall(r"\b([EW]\d{3})\b", doc))
    assert used, "no codes found"
    assert sorted(used - documented) == []
    assert sorted(documented - used) == []


def test_grammars_are_lark_files_in_grammars():
    assert sorted(p.name for p in (ROOT / "grammars").glob("*.lark")) == ["expr.lark", "ltl.lark", "nnm.lark"]


def test_the_checker_shares_no_synthesis_code():
    # the certificate's checker (docs/certificate.md) shares only the schema and the kernel with the
    # synthesis: neither it nor what it reads imports the synthesis, or the run's certify
    banned = re.compile(r"from \.(engine|guide|synthesis|certificate|refinement)\b"
                        r"|import nnsynth_spec\.(engine|guide|synthesis|certificate|refinement)")
    for name in ("bound.py", "montecarlo.py", "verdicts.py", "document.py", "bundle.py", "verify.py", "cluster.py",
                 "cost.py"):
        text = (PACKAGE / name).read_text(encoding="utf-8")
        assert not banned.search(text), name


# the repository stands on its own: what its text cites lives in it
TEXT_SUFFIXES = {".py", ".md", ".nnm", ".ltl", ".lark", ".toml", ".sh", ".cfg", ".txt", ".yml", ".yaml"}
OUTSIDE = re.compile(r"\b(DESIGN|LANGUAGE|BENCHMARKS|STYLE)\.md\b|\.\./shared\b|shared/(design|paper|hooks)\b")


def _repository_text_files():
    skip = {".git", ".venv", "node_modules", "__pycache__", ".pytest_cache", ".hypothesis", "build", "dist"}
    for path in ROOT.rglob("*"):
        parts = path.relative_to(ROOT).parts
        if path.is_file() and not (skip & set(parts)) and not any(p.startswith(".venv") for p in parts) and (
                path.suffix in TEXT_SUFFIXES or path.name in ("Makefile", "run")):
            yield path


def test_nothing_cites_a_file_outside_the_repository():
    offenders = []
    for path in _repository_text_files():
        if path == ROOT / "tests" / "test_hygiene.py":
            continue  # the pattern itself
        for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if OUTSIDE.search(line):
                offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert offenders == []


def test_every_cited_doc_exists():
    cited = re.compile(r"\bdocs/([\w./-]+?\.md)\b")
    missing = []
    for path in _repository_text_files():
        for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            for name in cited.findall(line):
                if not (ROOT / "docs" / name).is_file():
                    missing.append(f"{path.relative_to(ROOT)}:{n}: docs/{name}")
    assert missing == []
    assert (ROOT / "docs" / "design.md").is_file() and (ROOT / "docs" / "benchmarks.md").is_file()


# the core's functions stay short enough to read at once; a longer one says why (docs/design.md)
EDGE_MODULES = {"cli.py", "console.py", "report.py", "junit.py", "pytest_plugin.py", "__main__.py", "entry.py"}
LONGEST = 60


def test_no_long_function_in_the_core_without_a_reason():
    import ast

    offenders = []
    for path in sorted(PACKAGE.glob("*.py")):
        if path.name in EDGE_MODULES:
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                doc = ast.get_docstring(node) or ""
                if length > LONGEST and "Long:" not in doc:
                    offenders.append(f"{path.name}:{node.lineno} {node.name} ({length} lines)")
    assert offenders == [], "split these, or say in the docstring why not ('Long: ...')"


# the optional extras (pyproject.toml): `make test` installs none but Ray, and a user may have none
OPTIONAL = {"stormpy", "ray"}


def _top_level_imports(tree):
    for node in tree.body:
        if isinstance(node, ast.Import):
            yield from (alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0]


def test_every_benchmark_script_imports(monkeypatch):
    """The scripts the docs quote still import what they use (one once imported a removed name), in
    the environment the README's `make test` makes; and none imports an optional extra at module
    level (benchmarks/storm.py once did: the import failed wherever stormpy was not installed), which
    this checks by reading the source, so also where the extra is installed."""
    import runpy
    import sys

    for path in sorted((ROOT / "benchmarks").glob("*.py")):
        extras = OPTIONAL & set(_top_level_imports(ast.parse(path.read_text(encoding="utf-8"))))
        assert not extras, f"{path.name} imports {sorted(extras)} at module level: import it where it is used"
        monkeypatch.setattr(sys, "argv", [str(path)])
        namespace = runpy.run_path(str(path), run_name="benchmark_import_check")  # main() is not called
        assert namespace, path.name


def test_the_package_imports_no_optional_extra_at_module_level():
    offenders = [f"{path.name}: {sorted(extras)}" for path in sorted(PACKAGE.rglob("*.py"))
                 if (extras := OPTIONAL & set(_top_level_imports(ast.parse(path.read_text(encoding="utf-8")))))]
    assert offenders == []


def test_one_reader_of_certificates():
    """certificate.json and controller.npz are read in one place (nnsynth_spec/bundle.py): verify,
    report, export and the API all open them there."""
    readers = sorted(p.name for p in PACKAGE.glob("*.py")
                     if re.search(r"np\.load\(|json\.loads?\(", p.read_text(encoding="utf-8")))
    assert readers == ["bundle.py", "contract.py"]  # contract.py reads its own JSON Schema, no certificate
    assert "certificate" not in re.findall(r"json\.loads?\(([^)]*)\)",
                                           (PACKAGE / "contract.py").read_text(encoding="utf-8"))[0]
