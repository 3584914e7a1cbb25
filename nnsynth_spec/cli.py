"""``nnsynth-check``: the command line. The only module that prints; it owns the exit codes.

Exit codes: 0 certified (verify: every check passed and the verdict is certified) · 1 not certified
(or a failed check) · 2 bad input · 3 internal error.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, NoReturn, Sequence, TextIO, cast

from . import __version__
from .abstraction import Labelling, UniformGrid, label_cells
from .automaton import Automaton, to_automaton
from .contract import JSON_SCHEMA_VERSION, RUN_SCHEMA, VERIFY_SCHEMA, diagnostic_json, write_json
from .diagnostics import (
    EXIT_BAD_INPUT,
    EXIT_NOT_CERTIFIED,
    EXIT_OK,
    Diagnostic,
    InputFileError,
    InternalError,
    ResourceError,
    UsageError,
    exit_code,
    printable,
    split_lines,
    too_deep,
)
from .environment import Guarded, OutputClosed, environment_error, silence, writing
from .formula import to_source as format_formula
from .limits import DEFAULT_MAX_CELLS, GUIDE_CAPS, MAX_SEED
from .model import Model, ProbabilityCutoff, RadiusCutoff, format_model, load_model
from .product import Product
from .spec import Spec, format_spec, load_spec

if TYPE_CHECKING:
    import numpy as np


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors raised as :class:`UsageError` (E011) instead of printed and exited
    on: the one place that maps errors to exit codes (:func:`main`) sees them too."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(message, hint=f"'{self.prog} --help' lists the options", usage=self.format_usage())


USAGE = ("nnsynth-check MODEL SPEC [options]          synthesize, certify, write the certificate\n"
         "       nnsynth-check {parse,automaton,verify,report,export,examples} ...")
EXIT_CODES = ("exit codes: 0 certified (verify: every check passed and certified) · 1 not certified, or a\n"
              "check failed · 2 bad input, a wrong option or a limit · 3 internal error · 130 interrupted")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="nnsynth-check", usage=USAGE, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="NN-guided controller synthesis for stochastic systems, with certificates.\n\n"
                    "The main job: nnsynth-check MODEL SPEC synthesizes a controller for MODEL (.nnm) that "
                    "maximises the\nprobability of SPEC (.ltl), certifies it and writes certificate.json, "
                    "controller.npz and report.html\n('nnsynth-check MODEL SPEC --help' lists its options).",
        epilog="Run 'nnsynth-check COMMAND --help' for the options of a command.\n" + EXIT_CODES,
    )
    p.add_argument("--version", action="version", version=f"nnsynth {__version__}")
    p.add_argument("--debug", action="store_true", help="show a traceback on internal errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    parse = sub.add_parser(
        "parse", help="validate a model (.nnm) or a spec (.ltl) and pretty-print it",
        description="Validate a model or a specification, print it in canonical form (it parses back "
                    "to the same thing) with its grid sizes as comments. A spec is checked against its "
                    "model: give --model, or keep exactly one .nnm file in the spec's folder.",
    )
    parse.add_argument("file", metavar="FILE", help="a .nnm model or a .ltl specification")
    parse.add_argument("--model", metavar="MODEL", help="the model a spec refers to")
    parse.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)

    auto = sub.add_parser(
        "automaton", help="show the automaton of a spec's formula and the product's layers",
        description="Translate the spec's formula into a deterministic automaton (by formula "
                    "progression) and show its states, transitions and the live states of each time "
                    "layer of the product with the model's grid. --dot prints Graphviz DOT instead.",
    )
    auto.add_argument("spec", metavar="SPEC", help="a .ltl specification")
    auto.add_argument("--model", metavar="MODEL", help="its model (default: the one .nnm beside it)")
    auto.add_argument("--dot", action="store_true", help="print the automaton as Graphviz DOT")
    auto.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)

    ver = sub.add_parser(
        "verify", help="re-derive every verdict of a certificate from its files",
        description="Check certificate.json: the sha256 of the model, spec and controller files, then "
                    "re-derive V, the margin, the interval bound, the Monte Carlo run and the verdicts "
                    "by policy evaluation of the stored controller (no synthesis). Exit 0 when every "
                    "check passes and the controller is certified, 1 otherwise.",
    )
    ver.add_argument("certificate", metavar="CERT", help="a certificate.json written by nnsynth-check")
    ver.add_argument("--json", action="store_true", help="print the checks as JSON")
    ver.add_argument("--junit", metavar="FILE", type=_file_name,
                     help="also write the checks as JUnit XML (one case per check)")
    ver.add_argument("--root", action="append", default=[], metavar="DIR",
                     help="a folder whose files the certificate may name, besides its own folder's tree and "
                          "the current directory's (repeatable)")
    ver.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)

    ex = sub.add_parser(
        "examples", help="copy the shipped benchmark models and specs into a folder",
        description="Copy the models shipped with nnsynth (each a folder with its .nnm, its .ltl specs and "
                    "expert or GP data; docs/benchmarks.md) into DIR, to run and edit. Existing files are "
                    "never overwritten.",
    )
    ex.add_argument("folder", metavar="DIR", nargs="?", default="nnsynth-examples",
                    help="where the model folders go (default: nnsynth-examples)")
    ex.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)

    rep = sub.add_parser(
        "report", help="write a certificate's report: self-contained HTML, or Markdown for CI logs",
        description="Lay out a certificate for people: inputs and parameters, each verdict and its "
                    "derivation, the V_avg history, heat maps of V and V_lo, closed-loop trajectories and "
                    "the automaton. HTML with the plots embedded (default: report.html beside the "
                    "certificate), or --markdown (default: on standard output).",
    )
    rep.add_argument("certificate", metavar="CERT", help="a certificate.json written by nnsynth-check")
    rep.add_argument("-o", "--output", metavar="FILE", help="where to write the report (-: standard output)")
    rep.add_argument("--markdown", action="store_true", help="Markdown (text tables, no plots) instead of HTML")
    rep.add_argument("--slice", metavar="A,B", help="the one or two states the plots show (default: the first two)")
    rep.add_argument("--at", metavar="NAME=VALUE,...", help="where the other states are held (default: their "
                     "middle cell), e.g. --at T3=20,T4=20")
    rep.add_argument("--trajectories", type=_count, default=30, metavar="N",
                     help="closed-loop trajectories drawn (default 30)")
    rep.add_argument("--seed", type=_seed, default=0, metavar="S", help="seed of the drawn trajectories")
    rep.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)

    exp = sub.add_parser(
        "export", help="write the product MDP (or a controller's Markov chain) for Storm or PRISM",
        description="Write the time-unrolled product of MODEL and SPEC in Storm's DRN format or PRISM's "
                    "explicit format (.tra/.lab), and print the property to check (docs/interop.md).",
    )
    exp.add_argument("model", metavar="MODEL")
    exp.add_argument("spec", metavar="SPEC")
    exp.add_argument("--format", choices=("drn", "prism"), default="drn")
    exp.add_argument("-o", "--output", metavar="FILE", required=True,
                     help="the DRN file (-: standard output), or the stem of the .tra and .lab files")
    exp.add_argument("--controller", metavar="CERT", help="a certificate of this model and spec")
    exp.add_argument("--actions", choices=("all", "guided", "controller"),
                     help="every input grid point (default without --controller), the guided run's windows, "
                          "or the certificate's controller: its Markov chain (default with --controller)")
    exp.add_argument("--max-memory", metavar="SIZE", type=parse_size,
                     help="memory budget, e.g. 8G or 512M (default: half of the available memory)")
    exp.add_argument("--debug", action="store_true", help=argparse.SUPPRESS)
    return p


def _is_spec(path: Path) -> bool:
    if path.suffix == ".ltl":
        return True
    if path.suffix == ".nnm":
        return False
    try:  # other names: a model starts with the keyword 'model'
        with path.open(encoding="utf-8", errors="replace") as fh:
            head = fh.read(1 << 16)  # the first declaration is near the top; never the whole file
        for line in split_lines(head.lstrip("\ufeff")):
            stripped = line.split("#", 1)[0].strip()
            if stripped:
                return not stripped.startswith("model")
    except (OSError, UnicodeDecodeError):
        return False
    return False


def _model_for(spec_path: Path, given: str | None) -> Path:
    if given is not None:
        return Path(given)
    candidates = sorted(spec_path.parent.glob("*.nnm"))
    if len(candidates) == 1:
        return candidates[0]
    where = spec_path.parent or Path(".")
    found = "none" if not candidates else ", ".join(c.name for c in candidates)
    raise InputFileError(f"a specification needs its model to resolve names ({where} holds {found})",
                         hint=f"give it: nnsynth-check parse {spec_path} --model MODEL.nnm", code="E002")


def grid_summary(model: Model) -> str:
    cells = " x ".join(str(n) for n in model.cell_counts)
    points = " x ".join(str(n) for n in model.input_counts)
    return (f"{model.n_cells} cells x {model.n_inputs} inputs "
            f"(cells {cells}; input points {points}; {model.n_cells * model.n_inputs} state-action pairs)")


def emit(diagnostic: Diagnostic, err: TextIO) -> None:
    """Print a diagnostic; in colour (rich) on a terminal unless NO_COLOR is set."""
    text = diagnostic.render()
    if not (hasattr(err, "isatty") and err.isatty()) or os.environ.get("NO_COLOR"):
        print(text, file=err)
        return
    from rich.console import Console
    from rich.text import Text

    console = Console(file=err, highlight=False, soft_wrap=True)
    for line in split_lines(text):
        styled = Text(line)
        styled.highlight_regex(r"error\[E\d+\]", "bold red")
        styled.highlight_regex(r"warning\[W\d+\]", "bold yellow")
        styled.highlight_regex(r"\^+$", "bold red")
        styled.highlight_regex(r"^  hint:", "cyan")
        console.print(styled)


def _plural(n: int, noun: str) -> str:
    """'1 state', '2 states'."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _print_warnings(items: Sequence[Diagnostic], err: TextIO) -> None:
    for w in items:
        emit(w, err)


def _existing(name: str) -> Path:
    path = Path(name)
    if not path.exists():
        raise InputFileError(f"no such file: {path}", hint="check the path", code="E001")
    return path


def _spec_and_model(path: Path, given_model: str | None) -> tuple[Spec, Model, Path]:
    """A spec file loaded against its model (given, or the one .nnm beside it)."""
    model_path = _model_for(path, given_model)
    model = load_model(model_path)
    return load_spec(path, model), model, model_path


def cmd_parse(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    from .limits import check_sizes

    path = _existing(args.file)
    if _is_spec(path):
        spec, model, model_path = _spec_and_model(path, args.model)
        check_sizes(model, spec)  # the documented caps (E601-E603): a file no run could take is refused
        # and how the regions meet the grid (W303-W305): what a run would warn about
        _print_warnings(model.warnings + spec.warnings + label_cells(UniformGrid.of(model), spec).warnings, err)
        out.write(render_spec(spec, model, path, model_path))
    else:
        if args.model is not None:
            raise InputFileError(f"{path} is a model; --model is for specifications",
                                 hint="drop --model, or give a .ltl file", code="E003")
        model = load_model(path)
        check_sizes(model)
        _print_warnings(model.warnings, err)
        out.write(render_model(model, path))
    return EXIT_OK


def cmd_automaton(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    path = _existing(args.spec)
    spec, model, _ = _spec_and_model(path, args.model)
    from .limits import check_sizes, default_memory_budget, plan_automaton

    # the caps and the automaton's (E601-E604); the labels of every cell must fit in memory (E605)
    check_sizes(model, spec)
    planned = None if args.dot else plan_automaton(model, spec, default_memory_budget()).automaton
    automaton = planned if planned is not None else to_automaton(spec)
    if args.dot:
        out.write(automaton.to_dot(name=f"{path.stem}"))
        return EXIT_OK
    grid = UniformGrid.of(model)
    labelling = label_cells(grid, spec)
    _print_warnings(model.warnings + spec.warnings + labelling.warnings, err)
    product = Product.build(automaton, spec.horizon, labelling)
    out.write(render_automaton(spec, automaton, product, labelling, path, model))
    return EXIT_OK


def render_automaton(spec: Spec, automaton: Automaton, product: Product, labelling: Labelling,
                     path: Path, model: Model) -> str:
    live = sum(not automaton.is_sink(s) for s in range(len(automaton)))
    lines = [f"# {path}: automaton of  {format_formula(spec.formula)}",
             f"# {_plural(len(automaton), 'state')} ({live} live, accepting sink {_sink(automaton.accept_sink)}, "
             f"rejecting sink {_sink(automaton.reject_sink)}); letters are sets of regions "
             f"({', '.join(spec.region_names)})", "",
             "state  accepts-at-end  residual"]
    for s in range(len(automaton)):
        mark = "->" if s == automaton.initial else "  "
        lines.append(f"{mark}{s:>4}  {'yes' if automaton.accepting[s] else 'no':<14}  {automaton.text(s)}")
    lines += ["", "transitions"]
    for s, t in automaton.graph.edges:
        lines.append(f"  {s} -> {t}  on  {automaton.guard_text(s, t)}")
    counts = " ".join(str(c) for c in product.live_counts)
    lines += ["", f"# product with the grid of model '{model.name}' ({grid_summary(model)}):",
              f"# trace x_0 .. x_{spec.horizon}; live states per layer t = 0..{spec.horizon}: {counts}",
              f"# product states: {sum(product.live_counts)} live (state, t) pairs x {model.n_cells} cells",
              "# labels (inside / partial / outside cells):"]
    for r in spec.region_names:
        i, p, o = labelling.counts(r)
        lines.append(f"#   {r}: {i} / {p} / {o}")
    return "\n".join(lines) + "\n"


def _sink(s: int | None) -> str:
    return "none" if s is None else str(s)


def render_model(model: Model, path: Path) -> str:
    sigma = ", ".join(f"{s:.6g}" for s in model.std)
    cut = model.truncation
    match cut:
        case ProbabilityCutoff(probability=p):
            trunc = f"cutoff probability {p:.3g} per dimension"
        case RadiusCutoff(radii=radii):
            trunc = "cutoff radius " + ", ".join(f"{v:.6g}" for v in radii)
    default = " (the default)" if model.cutoff is None else ""
    head = [printable(f"# {path}: valid model '{model.name}'"),
            f"# grid: {grid_summary(model)}",
            f"# noise: Gaussian, std per state [{sigma}]; {trunc}{default}", ""]
    return "\n".join(head) + format_model(model, annotate=True)


def render_spec(spec: Spec, model: Model, path: Path, model_path: Path) -> str:
    depth = spec.depth
    depth_text = "unbounded" if depth is None else str(depth)
    where = "from every init cell" if spec.threshold.everywhere else "on the average over init"
    init = "all cells" if spec.init is None else "the cells satisfying init"
    head = [printable(f"# {path}: valid specification for model '{model.name}' ({model_path})"),
            f"# model grid: {grid_summary(model)}",
            f"# horizon {spec.horizon}{'' if spec.horizon_declared else ' (the formula depth)'}: "
            f"the trace is x_0 .. x_{spec.horizon}; bounded depth of the formula: {depth_text}",
            f"# threshold: probability >= {spec.threshold.p:g} {where}; init: {init}", ""]
    return "\n".join(head) + format_spec(spec)


SUBCOMMANDS = ("parse", "automaton", "verify", "report", "export", "examples")
MODE_CHOICES = ("auto", "guided", "exhaustive")
OBJECTIVE_CHOICES = ("centre", "robust")  # engine.OBJECTIVES, without importing the engine at start-up
DEFAULT_OBJECTIVE = "centre"
COST_CHOICES = ("lexicographic", "constrained", "off")
AUTO_MAX_CELLS = DEFAULT_MAX_CELLS  # limits', without importing the engine at start-up


def _run_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="nnsynth-check", usage=USAGE, epilog=EXIT_CODES,
        description="Synthesize a controller for MODEL (.nnm) that maximises the probability of SPEC "
                    "(.ltl), certify it and write certificate.json, controller.npz and report.html. "
                    "Subcommands: parse (validate a file), automaton (show the spec's automaton and "
                    "product), verify (re-check a certificate), report (lay one out), export (to Storm "
                    "or PRISM).",
    )
    p.add_argument("model", metavar="MODEL", help="the model (.nnm)")
    p.add_argument("spec", metavar="SPEC", help="the specification (.ltl)")
    p.add_argument("--mode", choices=MODE_CHOICES, default=None,
                   help="auto (the default): whichever of the two is estimated cheaper, saying which and why "
                        "(docs/engine.md); guided: the paper's NN-guided synthesis; exhaustive: every input "
                        "grid point (the AMYTISS-equivalent baseline)")
    p.add_argument("-e", "--exhaustive", action="store_true", help="the same as --mode exhaustive")
    p.add_argument("--objective", choices=OBJECTIVE_CHOICES, default=DEFAULT_OBJECTIVE,
                   help="what the synthesis maximises: centre, the abstraction's value V (the paper's "
                        "method), or robust, the sound bound V_lo the certificate rests on "
                        f"(default {DEFAULT_OBJECTIVE}; docs/objectives.md)")
    p.add_argument("--cost", choices=COST_CHOICES, default=None,
                   help="how a model's `cost` is weighed: lexicographic (the default with a cost: the best V, then "
                        "the least expected cost J among the actions within the tolerance), constrained (the "
                        "least J subject to V_avg >= p, by a sweep over a Lagrangian weight), off (V alone; J "
                        "still reported); docs/objectives.md")
    p.add_argument("--cost-tolerance", type=_fraction, metavar="T",
                   help="how much of V the cost may take, in [0, 1) (default: the model's `cost ... tolerance`, "
                        "else H x 1e-9, the engine's tie tolerance)")
    g = p.add_argument_group("guided synthesis (defaults: the model's guide block)")
    g.add_argument("--local-actions", type=_guide("local_actions"), metavar="I",
                   help="grid points per input dimension around the network's action")
    g.add_argument("--iterations", type=_guide("iterations"), metavar="K", help="the most lift/update/project rounds")
    g.add_argument("--epochs", type=_guide("epochs"), help="expert epochs per Update")
    g.add_argument("--hidden", type=_widths, metavar="W,W", help="hidden layer widths, e.g. 128,128")
    g.add_argument("--batch-size", type=_guide("batch_size"), metavar="B", help="training batch size")
    g.add_argument("--learning-rate", type=_positive_float, metavar="LR")
    g.add_argument("--seed", type=_seed, help="seed of the network's initialisation and training")
    g.add_argument("--expert", metavar="CSV", help="expert trajectories (traj,t,<states>,<inputs>)")
    g.add_argument("--lift-epochs", type=_guide("lift_epochs", least=0), metavar="E", help="the most epochs of a "
                   "Lift (it ends earlier once the network reproduces 99%% of the controller; default 100)")
    g.add_argument("--update", choices=("imitation", "rl"), help="how Update trains the network: imitation of "
                   "the expert data (default), or rl: policy-gradient steps on simulated trajectories, the cost "
                   "in their return (no expert file needed; docs/guide.md)")
    g.add_argument("--rl-steps", type=_guide("rl_steps"), metavar="N",
                   help="policy-gradient steps per Update (default 40)")
    g.add_argument("--rl-samples", type=_guide("rl_samples"), metavar="M",
                   help="simulated trajectories per policy-gradient step (default 1000)")
    c = p.add_argument_group("certificate (docs/certificate.md)")
    c.add_argument("-o", "--out", metavar="DIR", help="where certificate.json and controller.npz go "
                   "(default: nnsynth-out/<model>-<spec>/)")
    c.add_argument("-r", "--refine", type=_refine, default="auto", metavar="K",
                   help="synthesise and certify on the grid with each cell split K ways per dimension "
                        "(default auto: K = 1, 2, 4, ... until the threshold is certified or the grid "
                        "would pass --max-cells; adaptive: split only the cells where the bound falls "
                        "short; docs/objectives.md)")
    c.add_argument("--max-cells", type=_positive, default=AUTO_MAX_CELLS, metavar="N",
                   help=f"the most cells --refine auto refines to (default {AUTO_MAX_CELLS})")
    c.add_argument("--mc", type=_count, default=10_000, metavar="N",
                   help="Monte Carlo trajectories (default 10000; 0: none)")
    c.add_argument("--mc-seed", type=_seed, default=0, metavar="S", help="seed of the Monte Carlo run")
    c.add_argument("--lipschitz", type=_positive_float, metavar="L",
                   help="declare L_f > 0 for the margin: a claim, checked against the sound bound nnsynth "
                        "derives (used for ς only when at least that bound; docs/certificate.md)")
    c.add_argument("--no-report", action="store_true", help="do not write report.html beside the certificate")
    p.add_argument("--json", action="store_true", help="print one JSON summary on stdout (docs/cli.md)")
    p.add_argument("--junit", metavar="FILE", type=_file_name, help="write the verdicts as JUnit XML (docs/ci.md)")
    p.add_argument("--device", default="cpu", help="torch device of the synthesis, the interval bound and the "
                   "Monte Carlo's dynamics, e.g. cpu or cuda (default: cpu); with --workers, one GPU per worker")
    p.add_argument("--workers", type=_positive, metavar="N", help="shard the synthesis, the interval bound and the "
                   "Monte Carlo run over N worker processes of a local Ray cluster started for the run "
                   "(nnsynth[ray]; docs/cluster.md)")
    p.add_argument("--ray", metavar="ADDRESS", help="shard them over the Ray cluster at ADDRESS "
                   "(auto: the one `ray start` started on this machine), --workers actors (default: its CPUs)")
    p.add_argument("--max-memory", metavar="SIZE", type=parse_size,
                   help="memory budget, e.g. 8G or 512M (default: half of the available memory)")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="print only the verdict line (no progress, no summary; warnings stay on stderr)")
    p.add_argument("--version", action="version", version=f"nnsynth {__version__}")
    p.add_argument("--debug", action="store_true", help="show a traceback on internal errors")
    return p


def _widths(text: str) -> tuple[int, ...]:
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of widths: {text!r} (write e.g. 10,10)") from None
    if not widths or any(w < 1 for w in widths):
        raise argparse.ArgumentTypeError(f"widths must be positive: {text!r}")
    if max(widths) > GUIDE_CAPS["hidden"]:  # as the guide block's hidden (limits.GUIDE_CAPS)
        raise argparse.ArgumentTypeError(f"a width is at most {GUIDE_CAPS['hidden']:,}, not {max(widths):,}")
    return widths


def _guide(key: str, least: int = 1) -> Callable[[str], int]:
    """The option of the guide key ``key``: a whole number >= ``least``, at most the guide block's cap."""
    def parse(text: str) -> int:
        n = _count(text)
        if n < least or n > GUIDE_CAPS[key]:
            raise argparse.ArgumentTypeError(f"a whole number from {least} to {GUIDE_CAPS[key]:,} (the guide "
                                             f"block's {key} too), not {text}")
        return n
    return parse


def _positive(text: str) -> int:
    n = _count(text)
    if n < 1:
        raise argparse.ArgumentTypeError("a whole number >= 1")
    return n


def _seed(text: str) -> int:
    n = _count(text)
    if n > MAX_SEED:  # as a guide block's seed and a certificate's (docs/language.md, "Limits")
        raise argparse.ArgumentTypeError(f"a seed is at most 2^32 - 1, not {text}")
    return n


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"a finite number > 0, not {text}")
    return value


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 <= value < 1:
        raise argparse.ArgumentTypeError(f"{text} is not in [0, 1)")
    return value


def cost_request(args: argparse.Namespace, model: Model, horizon: int) -> Any:
    """What the synthesis does with the model's cost (docs/objectives.md, "Cost"): a CostRule, the
    constrained sweep's request, or None (no cost, or --cost off)."""
    from .bellman import CostRule
    from .constrained import Constrained
    from .engine import TIE_TOLERANCE

    if model.cost is None:
        if args.cost in ("lexicographic", "constrained") or args.cost_tolerance is not None:
            given = f"--cost {args.cost}" if args.cost in ("lexicographic", "constrained") else "--cost-tolerance"
            raise UsageError(f"{given}: the model declares no cost to weigh",
                             hint="add `cost EXPR` to the model, e.g. `cost u1^2` (docs/language.md)")
        return None
    if args.cost == "off":
        return None
    tolerance = (args.cost_tolerance if args.cost_tolerance is not None else
                 model.cost_tolerance if model.cost_tolerance is not None else horizon * TIE_TOLERANCE)
    if args.objective != "centre":
        raise UsageError("the cost is weighed by the centre objective's synthesis only",
                         hint="use --objective centre, or --cost off to maximise V_lo alone (J is still reported)")
    if args.workers is not None or args.ray is not None:
        raise UsageError("the cost is not weighed on a cluster yet",
                         hint="drop --workers/--ray, or give --cost off")
    return Constrained(tolerance) if args.cost == "constrained" else CostRule(tolerance)


def _file_name(text: str) -> str:
    """An output file's name; not "-": standard output carries the command's own output."""
    if text == "-":
        raise argparse.ArgumentTypeError("'-' (standard output) carries the command's own output: give a file "
                                         "name (/dev/stdout writes it there, before that output)")
    return text


def _count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError("a count is 0 or more")
    return n


def _refine(text: str) -> int | str:
    if text in ("auto", "adaptive"):
        return text
    try:
        k = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number, auto or adaptive: {text!r}") from None
    if k < 1:
        raise argparse.ArgumentTypeError("the refinement is a whole number >= 1")
    return k


def default_out(model_path: str, spec_path: str) -> Path:
    return Path("nnsynth-out") / f"{Path(model_path).stem}-{Path(spec_path).stem}"


def parse_size(text: str) -> int:
    """'8G', '512M', '1.5GiB', '1000000' -> bytes."""
    units = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}
    t = text.strip().lower().removesuffix("ib").removesuffix("b")
    unit = t[-1] if t and t[-1] in units else ""
    try:
        value = float(t[:-1] if unit else t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a size: {text!r} (write e.g. 8G or 512M)") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"a size is a finite number > 0, not {text!r}")
    size = value * units[unit]
    if size > 1 << 60:
        raise argparse.ArgumentTypeError(f"{text!r} is more memory than any machine has")
    return max(1, int(size))


def check_output_folder(folder: Path, option: str) -> None:
    """Refuse, before any work, an output folder that is a file or cannot be written (E010)."""
    hint = f"give {option} a folder you can write to"
    for p in (folder, *folder.parents):
        if p.exists():
            if not p.is_dir():
                raise InputFileError(f"{option} {folder}: {p} is a file, not a folder", code="E010", hint=hint)
            break
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=folder, prefix=".nnsynth-probe-", delete=True)
        probe.close()
    except OSError as exc:
        raise InputFileError(f"{option} {folder} cannot be written: {exc.strerror or exc}", code="E010",
                             hint=hint) from None


def check_output_file(path: Path, option: str) -> None:
    """Refuse, before any work, an output file that is a folder, a device, pipe or descriptor that
    cannot be written, or a file whose folder cannot be written (a link: what it leads to; files.py)."""
    from .files import Target, output_target, unwritable

    try:
        target = output_target(path)
    except OSError:  # a part of the path is a file, or a loop of links: the folder's check says which
        target = Target("new", path)
    if target.kind == "folder":
        raise InputFileError(f"{option} {path} is a folder, not a file", code="E010",
                             hint=f"give {option} a file name")
    problem = unwritable(target)
    if problem is not None:
        raise InputFileError(f"{option} {path} cannot be written: {problem}", code="E010",
                             hint=f"give {option} a file, device or pipe you can write to")
    if target.kind in ("new", "file"):
        check_output_folder(target.path.parent if str(target.path.parent) else Path("."), option)


def cmd_run(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    from . import reads
    from .console import Reporter

    reporter = Reporter.for_stream(err, args.quiet or args.json)
    try:
        # the digests of the bytes read (the certificate names those), and the --out folder held
        with reads.recording(), contextlib.ExitStack() as held:
            return _run(args, out, err, reporter, held)
    except Diagnostic as d:  # the engine's refusals too: E605 (memory), E403 (non-finite dynamics)
        _junit_error(args, d.render())
        raise
    except Exception as exc:
        _junit_error(args, f"internal error: {type(exc).__name__}: {exc}")
        raise
    finally:
        reporter.close()


def _junit_error(args: argparse.Namespace, message: str) -> None:
    if getattr(args, "junit", None):
        from .files import atomic_write_text
        from .junit import error_junit

        try:
            atomic_write_text(Path(args.junit), error_junit(args.model, args.spec, message))
        except OSError:  # the --junit path itself is what was wrong (E010): the error says so
            pass


def _synthesise(args: argparse.Namespace, model: Model, spec: Spec, mode: str, levels: list[int], budget: int,
                options: dict, reporter, warn_labels):
    """The synthesis on the grid the certificate needs: --refine adaptive or the uniform levels."""
    from .abstraction import refined
    from .limits import plan_run
    from .refinement import adaptive_refine, refine_until_certified

    progress = reporter.progress
    if args.refine == "adaptive":
        # the finest lattice must fit the budget as a uniform grid would (its labels, tables, bound)
        fine_model, fine_spec = refined(model, spec, levels[-1])
        plan_run(fine_model, fine_spec, budget, exhaustive=mode == "exhaustive", local_actions=args.local_actions,
                 hidden=args.hidden, samples=args.mc, update=args.update, rl_samples=args.rl_samples)
        return adaptive_refine(model, spec, max_cells=args.max_cells, mode=mode, objective=args.objective,
                               device=args.device, max_memory=args.max_memory, progress=progress,
                               phase=reporter.phase, on_problem=warn_labels, **options)
    return refine_until_certified(
        model, spec, levels, mode=mode, objective=args.objective, device=args.device,
        max_memory=args.max_memory, budget=budget,
        plan={"exhaustive": mode == "exhaustive", "local_actions": args.local_actions, "hidden": args.hidden,
              "samples": args.mc, "update": args.update, "rl_samples": args.rl_samples},
        progress=progress, phase=reporter.phase, on_problem=warn_labels, **options)


def _run(args: argparse.Namespace, out: TextIO, err: TextIO, reporter, held: contextlib.ExitStack) -> int:
    from .files import atomic_write_text, discard, exclusive
    from .limits import auto_levels, check_workers, default_memory_budget, plan_run, usable_cpus

    t_start = time.perf_counter()
    progress = reporter.progress
    if args.exhaustive and args.mode not in (None, "exhaustive"):
        raise UsageError(f"--exhaustive contradicts --mode {args.mode}",
                         hint="give one of them: --exhaustive is --mode exhaustive")
    mode = "exhaustive" if args.exhaustive else (args.mode or "auto")
    with reporter.phase("parse"):
        model = load_model(args.model)
        spec = load_spec(args.spec, model)
        levels = (auto_levels(model, args.max_cells) if args.refine in ("auto", "adaptive")
                  else [int(args.refine)])
        budget = args.max_memory if args.max_memory is not None else default_memory_budget()
        # every size against its cap and the memory budget, before anything large exists (E601-E607);
        # auto plans the exhaustive DP first and falls back to the guided loop where it does not fit
        exhaustive_fits = None
        if mode == "auto":
            try:
                plan_run(model, spec, budget, exhaustive=True, refine=levels[0], samples=args.mc)
                exhaustive_fits = True
            except ResourceError:
                exhaustive_fits = False
        if not exhaustive_fits:
            plan_run(model, spec, budget, exhaustive=mode == "exhaustive", local_actions=args.local_actions,
                     hidden=args.hidden, refine=levels[0], samples=args.mc, update=args.update,
                     rl_samples=args.rl_samples)
        if args.workers is not None and args.ray is None:  # E609 before Ray starts a process per worker
            check_workers(args.workers, usable_cpus())
        _print_warnings(model.warnings + spec.warnings, err)
        expert = Path(args.expert) if args.expert else None
        if expert is not None and not expert.is_file():
            raise InputFileError(f"no such file: {expert}", hint="check the path", code="E001")
        # where the results go, before any work (but after the inputs, so that a mistake in them
        # leaves no empty output folder behind)
        folder = Path(args.out) if args.out else default_out(args.model, args.spec)
        check_output_folder(folder, "--out")
        held.enter_context(exclusive(folder))  # until the run ends: no other run writes here meanwhile
        if args.junit:
            check_output_file(Path(args.junit), "--junit")
    # the inputs are good: now the heavy modules (torch, the engine, matplotlib), not before, so that
    # a mistake in them is reported at once
    _preload(args, False)
    _check_device(args.device)
    from .certificate import certify, write
    from .console import render_run, render_summary, verdict_line
    from .document import to_json
    from .verdicts import monte_carlo_alarms

    if model.error is not None:
        from .gp import fitted

        with reporter.phase("GP error fit"):
            model = fitted(model)  # once: every grid of the run below carries it
    p = spec.threshold.p
    cost = cost_request(args, model, spec.horizon)
    if mode == "exhaustive":
        options: dict = {}
    else:
        options = dict(local_actions=args.local_actions, iterations=args.iterations,
                       epochs=args.epochs, hidden=args.hidden, batch_size=args.batch_size,
                       lift_epochs=args.lift_epochs, learning_rate=args.learning_rate, update=args.update,
                       rl_steps=args.rl_steps, rl_samples=args.rl_samples,
                       seed=args.seed, expert=expert, lipschitz_f=args.lipschitz)
        # auto: whether the exhaustive DP fits is asked again on each grid --refine tries (synthesis.py)
    if cost is not None:
        options["cost"] = cost
    first = [True]

    def warn_labels(problem) -> None:
        if first[0]:
            _print_warnings(problem.labelling.warnings, err)  # unaligned regions, once
            first[0] = False

    cluster = None
    if args.workers is not None or args.ray is not None:
        if args.objective != "centre":
            raise UsageError("the robust objective does not run on a cluster yet",
                             hint="drop --workers/--ray, or use --objective centre")
        from .cluster import Cluster

        with reporter.phase("Ray cluster"):
            cluster = Cluster(args.workers, args.ray, args.device).__enter__()
        options["cluster"] = cluster
    try:
        chosen = _synthesise(args, model, spec, mode, levels, budget, options, reporter, warn_labels)
        result, K, model_k = chosen.result, chosen.refine, chosen.model
        with reporter.phase("certificate (margin, Monte Carlo)"):
            cert = certify(chosen, samples=args.mc, seed=args.mc_seed, lipschitz_f=args.lipschitz, progress=progress,
                           device=args.device, cluster=cluster)
    except BaseException as exc:
        if cluster is not None:  # the cluster goes down with the run; on Ctrl-C at once (Cluster.__exit__)
            cluster.__exit__(type(exc), exc, exc.__traceback__)
        raise
    if cluster is not None:
        cluster.close()
    report_path = folder / "report.html"
    with reporter.phase("writing"):
        # what an earlier run left here no longer matches: a report must not outlive its certificate
        discard(report_path)  # a regular file: a device or pipe there is no report to outlive anything
        cert_path = write(cert, folder, Path(args.model), Path(args.spec))
    if not args.no_report:
        from .report import build, to_html

        with reporter.phase("report"):
            inputs = [Path(args.model), Path(args.spec), *cert.inputs.values()]
            roots = [Path(os.path.realpath(f)).parent for f in inputs]  # the run's own files
            html = to_html(build(cert_path, trajectories=30, seed=args.mc_seed, roots=roots))
            with writing(report_path):  # a full disk, a read-only folder: E010 naming the file
                atomic_write_text(report_path, html)
    d = cert.document
    summary = {"schema": RUN_SCHEMA, "schema_version": JSON_SCHEMA_VERSION,
               "model": str(args.model), "spec": str(args.spec), **result.summary(),
               "refinement": to_json(d.synthesis.refinement), "refine": K, "cells": int(model_k.n_cells),
               # V of the abstraction, also where the robust objective maximised V_lo instead
               "v_avg": d.v_avg, "v_min": d.v_min, "v_max": d.v_max,
               "threshold": p, "everywhere": spec.threshold.everywhere, "meets_threshold": bool(d.measured >= p),
               "verdict": d.verdict, "certified": d.certified, "reason": d.reason,
               "certificate": str(cert_path), "controller": str(cert_path.parent / "controller.npz"),
               "report": None if args.no_report else str(report_path), "junit": args.junit,
               "v_lo_avg": d.interval.v_lo_avg, "v_lo_min": d.interval.v_lo_min,
               "interval": to_json(d.interval), "margin": to_json(d.margin), "monte_carlo": to_json(d.monte_carlo),
               "expected_cost": None if d.expected_cost is None else to_json(d.expected_cost),
               "alarms": [{"kind": k, "message": m} for k, m in monte_carlo_alarms(d)],
               "phase_seconds": dict(reporter.seconds_by_key), "total_seconds": time.perf_counter() - t_start}
    if args.junit:
        from .junit import run_junit

        text = run_junit(d, args.model, args.spec, summary["total_seconds"])
        with writing(args.junit):
            atomic_write_text(Path(args.junit), text)
    reporter.close()
    if args.json:
        write_json(summary, out)
    elif args.quiet:
        out.write(verdict_line(summary) + "\n")
    else:
        out.write(render_run(summary))
        render_summary(summary, out)
    return EXIT_OK if cert.certified else EXIT_NOT_CERTIFIED


def _verify_junit_error(args: argparse.Namespace, d: Diagnostic) -> None:
    """``verify --junit`` of a certificate verify cannot read: one error case."""
    if args.junit:
        from .files import atomic_write_text
        from .junit import error_junit

        try:
            atomic_write_text(Path(args.junit), error_junit(str(args.certificate), "verify", d.render()))
        except OSError:  # the --junit path itself is wrong: the run's error says what went wrong first
            pass


def cmd_verify(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    from .bundle import default_roots
    from .verify import verify

    if args.junit:
        check_output_file(Path(args.junit), "--junit")
    roots = (*default_roots(Path(args.certificate)), *(Path(r) for r in args.root))
    t0 = time.perf_counter()
    try:
        result = verify(args.certificate, roots=roots)
    except Diagnostic as d:
        _verify_junit_error(args, d)
        raise
    if args.junit:
        from .files import atomic_write_text
        from .junit import verify_junit

        text = verify_junit(result, time.perf_counter() - t0)
        with writing(args.junit):
            atomic_write_text(Path(args.junit), text)
    if args.json:
        write_json({"schema": VERIFY_SCHEMA, "schema_version": JSON_SCHEMA_VERSION, "certificate": str(result.path),
                    "ok": result.ok, "certified": result.certified,
                    "checks": [{"name": c.name, "ok": c.ok, "detail": c.detail} for c in result.checks]}, out)
    else:
        out.write(printable(f"{result.path}: {len(result.checks)} checks") + "\n")
        for c in result.checks:
            out.write(printable(f"  {'ok  ' if c.ok else 'FAIL'}  {c.name:<16} {c.detail}") + "\n")
        if not result.ok:
            out.write(f"verification FAILED: {len(result.failures)} of {len(result.checks)} checks\n")
        else:
            out.write("verified: " + ("certified" if result.certified else "not certified") + "\n")
    return EXIT_OK if result.ok and result.certified else EXIT_NOT_CERTIFIED


def _held(text: str | None) -> dict[str, float] | None:
    if not text:
        return None
    out = {}
    for part in text.split(","):
        name, _, value = part.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise InputFileError(f"--at {text!r}: {part!r} is not NAME=VALUE", code="E006",
                                 hint="for example --at T3=20,T4=20") from None
    return out


def cmd_report(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    from .files import STDOUT, atomic_write_text
    from .report import build, to_html, to_markdown

    to_stdout = args.output == STDOUT or args.markdown and not args.output
    if args.output and not to_stdout:
        check_output_file(Path(args.output), "--output")
    dims = [d.strip() for d in args.slice.split(",")] if args.slice else None
    report = build(args.certificate, slice_dims=dims, at=_held(args.at), trajectories=args.trajectories,
                   seed=args.seed, figures=not args.markdown)
    for w in report.warnings:
        print(printable(f"warning: {w}"), file=err)
    text = to_markdown(report) if args.markdown else to_html(report)
    if to_stdout:  # the document alone, its control characters visible (docs/language.md, "Diagnostics")
        out.write(printable(text, keep="\t\n"))
        return EXIT_OK
    target = Path(args.output) if args.output else Path(args.certificate).parent / "report.html"
    with writing(target):
        atomic_write_text(target, text)
    if not args.markdown:
        out.write(printable(f"{target}: {len(report.figures)} plots, verdict {report.verdict}") + "\n")
    return EXIT_OK


def cmd_export(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    from .bundle import open_bundle
    from .export import build
    from .files import STDOUT, sha256
    from .limits import default_memory_budget, plan_export

    output = None if args.output == STDOUT else Path(args.output)
    if output is None and args.format == "prism":
        raise UsageError("export --format prism writes two files (.tra and .lab): -o - (standard output) "
                         "takes one", hint="give -o the files' stem, or use --format drn")
    if output is not None:
        check_output_file(output, "--output")
    model = load_model(args.model)
    spec = load_spec(args.spec, model)
    actions = args.actions or ("controller" if args.controller else "all")
    # the caps, the automaton, the transitions, memory and disk (E601-E605, E608) before anything is built
    budget = args.max_memory if args.max_memory is not None else default_memory_budget()
    plan_export(model, spec, budget, actions_per_cell=None if actions == "all" else 1, output=output)
    controller, layers = None, None
    candidates: str | np.ndarray = "all"
    if actions != "all":
        if not args.controller:
            raise InputFileError(f"--actions {actions} needs --controller CERT", code="E004",
                                 hint="give the certificate whose run it was")
        cert = Path(args.controller)
        bundle = open_bundle(cert, names=("controller",))
        for name, given in (("model", Path(args.model)), ("spec", Path(args.spec))):
            entry = bundle.document.files.get(name)
            if entry is None or entry.sha256 != sha256(_existing(str(given))):
                raise InputFileError(f"{given} is not the {name} the certificate {cert} was written for "
                                     "(its sha256 differs)", code="E004", hint="export the files it names")
        if "controller" not in bundle.document.files:
            raise InputFileError(f"{cert} names no controller file", code="E004",
                                 hint="export with the certificate of a run")
        # the controller lives on the grid the run synthesised on: the model file's, refined
        model, spec = bundle.synthesis_grid(model, spec)
        arrays = bundle.arrays(model, spec)
        if actions == "controller":
            controller, layers = arrays.unpacked()
        elif arrays.candidates is None:
            raise InputFileError(f"{cert} is of an exhaustive run: it has no guided windows", code="E004",
                                 hint="use --actions all or --actions controller")
        else:
            candidates = arrays.candidates
            plan_export(model, spec, budget, actions_per_cell=int(candidates.shape[-1]), output=output)
    t0 = time.perf_counter()
    ex = build(model, spec, candidates, controller, layers)
    _write_export(ex, args, output, f"nnsynth {__version__}: {args.model} x {args.spec}, {actions} actions",
                  out, err, t0)
    return EXIT_OK


def _write_export(ex: Any, args: argparse.Namespace, output: Path | None, comment: str, out: TextIO, err: TextIO,
                  t0: float) -> None:
    """The export to its files, or (``output`` None: -o -) as DRN to standard output; then what was
    written, on standard output, or on standard error where the export itself went to standard output."""
    from .export import write, write_drn

    comment = printable(comment)  # one line of the file, whatever the paths hold
    if output is None:
        write_drn(ex, out, comment)
        where, info = "standard output", err
    else:
        where, info = ", ".join(str(p) for p in write(ex, output, args.format, comment=comment)), out
    info.write(printable(f"{where}: {ex.kind.upper()} with {_plural(ex.n_states, 'state')}, {ex.n_choices} "
                         f"choices, {ex.n_transitions} transitions ({time.perf_counter() - t0:.2f} s)") + "\n")
    info.write(printable(f"check: {ex.property}   (from each state labelled init: the value of its cell)") + "\n")


def _check_device(device: str) -> None:
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise InputFileError(f"not a torch device: {device!r}", hint="use cpu, cuda or cuda:N", code="E005") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputFileError("no CUDA device is available to torch here", hint="use --device cpu", code="E005")
    if dev.type not in ("cpu", "cuda"):
        raise InputFileError(f"device {device!r} is not supported", hint="use cpu or cuda", code="E005")


def _preload(args: argparse.Namespace, use_subcommand: bool) -> None:
    """Load what the command needs (torch, matplotlib) up front, with Ctrl-C held back until it is
    loaded (:func:`entry.deferred_interrupts`), so that an interrupt never lands inside an import."""
    from .entry import deferred_interrupts

    with deferred_interrupts():
        if not use_subcommand or args.command in ("verify", "report", "export"):
            import torch  # noqa: F401

            from . import certificate, verify  # noqa: F401
        if not use_subcommand and not args.no_report or use_subcommand and args.command == "report":
            import matplotlib

            matplotlib.use("Agg")  # the report's backend: files, no display
            import matplotlib.pyplot  # noqa: F401

            from . import report  # noqa: F401
        if not use_subcommand:
            from . import engine, synthesis  # noqa: F401


def shipped_models() -> Path:
    """The shipped model folders: inside the installed package (nnsynth_spec/models, a folder of
    package data), or models/ of a source tree."""
    package = Path(__file__).resolve().parent
    here = package / "models"
    return here if (here / "robot2d" / "robot2d.nnm").is_file() else package.parent / "models"


def cmd_examples(args: argparse.Namespace, out: TextIO, err: TextIO) -> int:
    import shutil

    source = shipped_models()
    folders = sorted(d for d in source.iterdir() if d.is_dir() and any(d.glob("*.nnm")))
    target = Path(args.folder)
    clash = [target / d.name for d in folders if (target / d.name).exists()]
    if clash:
        raise InputFileError(f"{clash[0]} already exists: examples never overwrite files", code="E012",
                             hint="give another folder: nnsynth-check examples DIR")
    check_output_folder(target, "examples DIR")
    for d in folders:
        (target / d.name).mkdir()
        kept = sorted(f for f in d.iterdir() if f.suffix in (".nnm", ".ltl", ".csv"))
        for f in kept:
            with writing(target / d.name / f.name):
                shutil.copyfile(f, target / d.name / f.name)
        out.write(printable(f"{target / d.name}: {', '.join(f.name for f in kept)}") + "\n")
    first = target / "robot2d"
    out.write(printable(f"{len(folders)} models copied; try: nnsynth-check {first / 'robot2d.nnm'} "
                        f"{first / 'reach-avoid.ltl'}") + "\n")
    return EXIT_OK


def _read_first(args: argparse.Namespace) -> None:
    """The cheap checks of a command's input files, before the heavy modules load: the certificate's
    JSON (verify, report), the model's and spec's files (export). The command reads them again."""
    from .diagnostics import Source

    if args.command in ("verify", "report"):
        from .bundle import read_document

        try:
            read_document(args.certificate)
        except Diagnostic as d:
            if args.command == "verify":
                _verify_junit_error(args, d)
            raise
    elif args.command == "export":
        Source.read(args.model)
        Source.read(args.spec)


def _dispatch(args: argparse.Namespace, use_subcommand: bool, out: TextIO, err: TextIO) -> int:
    if not use_subcommand:
        return cmd_run(args, out, err)
    commands = {"parse": cmd_parse, "automaton": cmd_automaton, "verify": cmd_verify, "report": cmd_report,
                "export": cmd_export, "examples": cmd_examples}
    return commands[args.command](args, out, err)


def main(argv: Sequence[str] | None = None, out: TextIO | None = None, err: TextIO | None = None) -> int:
    # a closed or full standard output (| head, > /dev/full) is the environment's fault, not ours
    out = cast(TextIO, Guarded(out or sys.stdout, "standard output"))
    err = cast(TextIO, Guarded(err or sys.stderr, "standard error", quiet=True))
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    first = next((a for a in argv if not a.startswith("-")), None)
    use_subcommand = first in SUBCOMMANDS or first is None
    try:
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):  # argparse prints to sys.*
                args = (_parser() if use_subcommand else _run_parser()).parse_args(argv)
        except SystemExit as exc:  # --help and --version
            out.flush()
            return EXIT_OK if exc.code in (0, None) else EXIT_BAD_INPUT
        # numpy's and torch's warnings (overflow in a user's dynamics, ...) are not for users: every
        # result they could concern is checked (finite dynamics, probabilities in [0, 1]) and reported
        # in our words; --debug shows them
        with warnings.catch_warnings():
            if not debug:
                warnings.simplefilter("ignore")
            if use_subcommand:
                _read_first(args)  # a missing or broken input is reported before torch loads
                _preload(args, use_subcommand)  # the run loads its modules once its inputs are read
            code = _dispatch(args, use_subcommand, out, err)
        out.flush()  # what is still buffered: a standard output that cannot take it fails the command
        return code
    except BaseException as exc:  # noqa: BLE001 - the one place that maps what went wrong to an exit code
        if isinstance(exc, SystemExit):
            raise
        exc = environment_error(exc) or exc  # a full disk, a read-only folder: exit 2, not 3
        code = _report_failure(exc, err, debug)
        if "--json" in argv and not isinstance(exc, OutputClosed):  # the failure as JSON on stdout too
            try:
                write_json(diagnostic_json(exc), out)
            except Exception:  # noqa: BLE001 - stderr already says what went wrong
                pass
        return code


def _report_failure(exc: BaseException, err: TextIO, debug: bool) -> int:
    """Say what went wrong, in the user's terms, and return its exit code (diagnostics.exit_code).
    A closed standard output or error (OutputClosed) is said nowhere: the reader went away."""
    if isinstance(exc, RecursionError):
        exc = too_deep()
    try:
        if isinstance(exc, OutputClosed):
            pass
        elif isinstance(exc, UsageError):
            print(exc.usage.rstrip(), file=err)
            emit(exc, err)
        elif isinstance(exc, Diagnostic):
            emit(exc, err)
        elif isinstance(exc, KeyboardInterrupt):
            from .entry import MESSAGE

            print(MESSAGE, file=err)
        elif debug:
            traceback.print_exc(file=err)
        else:
            print(InternalError(exc).render(), file=err)
    except OutputClosed as closed:  # standard error went away while we said it
        silence(closed.stream)
    silence(getattr(exc, "stream", None))  # the stream that failed: its last flush goes nowhere
    return exit_code(exc)


if __name__ == "__main__":
    raise SystemExit(main())
