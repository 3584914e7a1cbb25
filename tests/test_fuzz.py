"""Fuzzing the input languages: no file, however mangled, makes ``nnsynth-check`` fail badly.

For every generated model or specification — built from the grammar's pieces, or a seed file with
tokens or bytes mutated — ``parse`` (and, for a file that passes and is small, a full exhaustive run):

- never exits 3, never prints a traceback or "internal error", and never hangs;
- on exit 2 prints an ``error[E...]`` code, with a ``PATH:LINE:COL`` position unless the problem is
  the file as a whole (unreadable, not UTF-8, too large);
- quotes, after ``LINE | ``, exactly line LINE of the file split at "\\n" (a trailing "\\r" dropped).

Bounded: fixed example counts, derandomized, no database and no shrinking, so CI runs the same
examples every time and the file stays well under a minute. The campaign of 20 000 files is
``benchmarks/fuzz.py``.
"""

from __future__ import annotations

import io
import re
import resource
import signal
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st

from nnsynth_spec import load_model, load_spec
from nnsynth_spec.cli import main
from nnsynth_spec.diagnostics import printable
from nnsynth_spec.expr import to_source as expr_source
from nnsynth_spec.formula import to_source as formula_source

from .strategies import expressions, formulas

# A hang guard, not a speed check: a run that spends this much CPU time (the process's, which another
# job on the machine does not inflate) has hung; the campaign of benchmarks/fuzz.py measures the
# contract of 10 wall-clock seconds per run
HANG_CPU_S = 60
MEMORY_HEADROOM = 4 << 30  # address space a run may add: a runaway allocation fails (exit 3) instead of
# taking the machine's memory (the campaign kills a worker at 4 GiB resident instead)
FULL_RUN_SIZE = 2_000  # cells x inputs x (horizon + 1) up to which a passing file gets a full run

FUZZ = settings(deadline=None, derandomize=True, database=None, phases=(Phase.explicit, Phase.generate),
                report_multiple_bugs=False, suppress_health_check=list(HealthCheck), print_blob=False)

SEED_MODEL = """\
# tiny 2-d model: 16 cells, 6 inputs
model fz
const gain = 0.5
state x1 in [0, 4] step 1
state x2 in [0, 4] cells 4
input u1 in [-1, 1] step 1
input u2 in [-1, 1] points 2
dynamics {
  x1' = x1 + gain * u1 * cos(u2)
  x2' = clip(x2 + 0.5 * u2, -1, 5) + 0.1 * sin(x1) + 0 * sqrt(abs(x2))
}
noise gaussian std [0.5, 0.5]
cutoff probability 1e-3
cost u1^2 + u2^2
"""

GUIDE_MODEL = """\
model guided
state x1 in [0, 4] step 1
state x2 in [0, 4] step 1
input u1 in [-1, 1] step 1
input u2 in [-1, 1] step 2
dynamics {
  x1' = x1 + u1
  x2' = x2 + u2 - 0.2 * x1 ^ 2 / 16
}
noise gaussian variance 0.36
cutoff radius [1, 1.5]
guide {
  expert "expert.csv"
  hidden [4, 4]
  epochs 2
  local_actions 2
  iterations 1
  learning_rate 1e-3
  seed 0
}
"""

EXPERT_CSV = "traj,t,x1,x2,u1,u2\n" + "".join(f"0,{t},{0.5 + 0.8 * t:.1f},{0.5 + 0.6 * t:.1f},1,1\n"
                                              for t in range(5))

SEED_SPECS = [
    "region goal = x1 in [3, 4] & x2 in [3, 4]\nregion obst = x1 in [1, 2] & x2 in [1, 2]\nhorizon 6\n"
    "init !goal & !obst\nrequire !obst U[0,6] goal\nprobability >= 0.5\n",
    "region safe = x1 in [0, 4] & x2 in [1, 4]\nrequire G[0,5] safe\nprobability >= 0.8\n",
    "region a = x1 in [0, 1]\nregion b = x1 in [3, 4]\nhorizon 8\nrequire F[0,4] (a & F[0,4] b)\n"
    "probability >= 0.3\n",
    "region goal = x1 in [2, 4] & x2 in [2, 4]\nhorizon 4\nrequire X[1] F[0:3] goal | true\n"
    "probability >= 0.0 everywhere\n",
    "region wall = 2*x1 + x2 <= 3 & x1 - 0.5 * x2 >= -1  # affine\nregion far = x1 > 3\nhorizon 10\n"
    "init !wall\nrequire (wall R[0,5] !far) -> (far W[0,10] wall) <-> X X !wall\nprobability >= 0.25\n",
]
SEED_MODELS = [SEED_MODEL, GUIDE_MODEL]

# Tokens of the languages, with the literals and characters that break naive lexers and converters.
KEYWORDS = ["model", "const", "state", "input", "in", "step", "cells", "points", "dynamics", "noise",
            "gaussian", "std", "variance", "cutoff", "probability", "radius", "error", "gp", "cost", "guide",
            "expert", "hidden", "epochs", "seed", "region", "horizon", "init", "require", "everywhere",
            "true", "false", "F", "G", "X", "U", "R", "W", "sin", "sqrt", "clip", "min", "log", "tan"]
OPERATORS = ["+", "-", "*", "/", "^", "(", ")", ",", "[", "]", "{", "}", "=", "'", "<", ">", "<=", ">=", "!",
             "&", "|", "->", "<->", ":", '"', "#", "**", "&&", "[0,3]", "[2:1]", '"expert.csv"']
NUMBERS = ["0", "-0", "1", "0.5", ".5", "5.", "1e400", "-1e400", "1e-320", "1e308", "1e30", "1e9",
           "99999999999999999999999999", "1000000000000000000000000000000", "4294967296", "1e", "nan", "inf",
           "10^30", "00", "1" + "0" * 400]
ODD = ["٠.٥", "１", "²", "½", "≤", "·", "−", "∧", "′", "x₁", "é", "\ufeff", "\u200b", "\u00a0", "\x00",
       "\f", "\v", "\x1c", "\x1d", "\x1e", "\x85", "\u2028", "\u2029", "\r", "\r\n", "\t", "\x7f"]
NAMES = ["x1", "x2", "u1", "u2", "gain", "goal", "obst", "a", "b", "zz", "x1'", "a" * 300]
VOCABULARY = KEYWORDS + OPERATORS + NUMBERS + ODD + NAMES

# Hostile constructs that must be refused (or run) quickly and cleanly, each as the mutated file.
HOSTILE_SPECS = {
    "not-10000": "region goal = x1 in [3, 4]\nrequire " + "!" * 10000 + "goal\nprobability >= 0.5\n",
    "next-1e30": "region goal = x1 in [3, 4]\nrequire X[1000000000000000000000000000000] goal\nprobability >= 0.5\n",
    "next-10^30": "region goal = x1 in [3, 4]\nrequire X[10^30] goal\nprobability >= 0.5\n",
    "finally-1e9": "region goal = x1 in [3, 4]\nrequire F[0,1000000000] goal\nprobability >= 0.5\n",
    "horizon-1e9": "region goal = x1 in [3, 4]\nhorizon 1000000000\nrequire F goal\nprobability >= 0.5\n",
    "parens-5000": "region goal = x1 in [3, 4]\nrequire " + "(" * 5000 + "goal" + ")" * 5000 + "\nprobability >= 0.5\n",
    "and-400": "region goal = x1 in [3, 4]\nrequire " + " & ".join(["X goal"] * 400) + "\nprobability >= 0.5\n",
    "region-sum-400": "region r = " + " + ".join(["x1"] * 400) + " <= 3\nrequire F[0,2] r\nprobability >= 0.5\n",
    "nel-in-line": "region goal = x1 in [3, 4]\x85\nrequire F[0,3] gaol\nprobability >= 0.5\n",
    "ls-in-line": "region goal = x1 in [3, 4] \u2028 & x2 in [0, 4]\nrequire F[0,3] gaol\nprobability >= 0.5\n",
    "ff-vt-fs": "region goal = x1 in [3, 4]\f\v\x1c\nrequire F[0,3] goal\nprobability >= 2\n",
    "bom-crlf": "\ufeffregion goal = x1 in [3, 4]\r\nrequire F[0,3] gaol\r\nprobability >= 0.5\r\n",
    "unicode-digits": "region goal = x1 in [٣, ４]\nrequire F[0,3] goal\nprobability >= ٠.٥\n",
    "long-line": "region goal = x1 in [3, 4]" + " " * 200_000 + "&\nrequire F[0,3] goal\nprobability >= 0.5\n",
    "probability-1e-320": "region goal = x1 in [3, 4]\nrequire F[0,3] goal\nprobability >= 1e-320\n",
}
HOSTILE_MODELS = {
    "neg-10000": SEED_MODEL.replace("x1' = x1", "x1' = " + "-" * 10000 + "x1"),
    "sum-400": SEED_MODEL.replace("x1' = x1", "x1' = " + " + ".join(["x1"] * 400)),
    "parens-5000": SEED_MODEL.replace("x1' = x1", "x1' = " + "(" * 5000 + "x1" + ")" * 5000),
    "calls-2000": SEED_MODEL.replace("x1' = x1", "x1' = " + "abs(" * 2000 + "x1" + ")" * 2000),
    "pow-chain": SEED_MODEL.replace("x1' = x1", "x1' = x1 + 0 * " + "^".join(["2"] * 300)),
    "const-1e400": SEED_MODEL.replace("gain = 0.5", "gain = 1e400"),
    "const-inf-product": SEED_MODEL.replace("gain = 0.5", "gain = 1e300 * 1e300"),
    "std-1e-320": SEED_MODEL.replace("std [0.5, 0.5]", "std 1e-320"),
    "std-1e300": SEED_MODEL.replace("std [0.5, 0.5]", "std 1e300"),
    "range-1e400": SEED_MODEL.replace("x1 in [0, 4] step 1", "x1 in [-1e400, 1e400] step 1"),
    "step-1e-320": SEED_MODEL.replace("x1 in [0, 4] step 1", "x1 in [0, 4] step 1e-320"),
    "cells-1e12": SEED_MODEL.replace("cells 4", "cells 1000000000000"),
    "cells-1e400": SEED_MODEL.replace("cells 4", "cells 1e400"),
    "points-1e9": SEED_MODEL.replace("points 2", "points 1000000000"),
    "unicode-number": SEED_MODEL.replace("gain = 0.5", "gain = ٠.٥").replace("step 1\n", "step １\n"),
    "bom-tabs-crlf": "\ufeff" + SEED_MODEL.replace("  ", "\t").replace("\n", "\r\n").replace("gain *", "gian *"),
    "nel-in-line": SEED_MODEL.replace("const gain = 0.5", "const gain = 0.5\x85").replace("gain *", "gian *"),
    "ls-ps-in-line": SEED_MODEL.replace("x1' = x1 +", "x1' = x1 \u2028+\u2029").replace("gain *", "gian *"),
    "ff-vt-in-line": SEED_MODEL.replace("model fz", "model\f\vfz\x1c").replace("gain *", "gian *"),
    "lone-cr": SEED_MODEL.replace("const gain = 0.5", "const gain = 0.5\rconst k = 1").replace("gain *", "gian *"),
    "long-name": SEED_MODEL.replace("gain", "g" * 100_000),
    "long-line": SEED_MODEL.replace("model fz", "model fz" + " " * 500_000 + "?"),
}


# ---------------------------------------------------------------------------------------------
# Running a file and checking what nnsynth-check printed

HEADER = re.compile(r"(?P<path>.*?):(?P<line>\d+):(?P<col>\d+): (?P<sev>error|warning)\[(?P<code>[EW]\d+)\]: .*", re.S)
UNLOCATED = re.compile(r"error\[(?P<code>E\d+)\]: .*", re.S)
QUOTE = re.compile(r" *(\d+) \| (.*)", re.S)
# Problems of a file as a whole, or of the command line, have no position (docs/language.md).
UNLOCATED_OK = {"E001", "E002", "E003", "E004", "E005", "E006", "E008", "E010"}


class RunTooLong(BaseException):
    """Raised by the alarm inside a run; a BaseException so that main() cannot report it as exit 3."""


def _alarm(signum, frame):
    signal.setitimer(signal.ITIMER_PROF, 0.5)  # again, should this one land in a finalizer and be lost
    raise RunTooLong


def _lines(data: bytes) -> list[str] | None:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return None
    return [line[:-1] if line.endswith("\r") else line for line in text.split("\n")]


def check(argv: list[str], files: dict[str, bytes]) -> int:
    """Run nnsynth-check in-process under the hang guard; assert the contract; return the exit code."""
    out, err = io.StringIO(), io.StringIO()
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    cap = _address_space() + MEMORY_HEADROOM
    resource.setrlimit(resource.RLIMIT_AS, (cap if hard == resource.RLIM_INFINITY else min(cap, hard), hard))
    previous = signal.signal(signal.SIGPROF, _alarm)
    signal.setitimer(signal.ITIMER_PROF, HANG_CPU_S)
    try:
        rc = main(argv, out=out, err=err)
    except RunTooLong:
        pytest.fail(f"hung (over {HANG_CPU_S} s of CPU time): nnsynth-check {' '.join(argv)}\n{_show(files)}")
    finally:
        signal.setitimer(signal.ITIMER_PROF, 0)
        signal.signal(signal.SIGPROF, previous)
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
    text = err.getvalue()
    context = f"nnsynth-check {' '.join(argv)} exited {rc}\n--- stderr ---\n{text[:3000]}\n{_show(files)}"
    if "MemoryError" in text or "alloc" in text:
        context += f"\n(the run may add {MEMORY_HEADROOM >> 30} GiB of address space here; it asked for more)"
    _require(rc != 3, context)
    _require("Traceback" not in text and "internal error" not in text, context)
    _require(rc in (0, 1, 2), context)
    lines = text.split("\n")
    first_error = None
    for k, line in enumerate(lines):
        m = HEADER.fullmatch(line)
        if m is None:
            u = UNLOCATED.fullmatch(line)
            if u and first_error is None:
                first_error = (u["code"], False)
            continue
        if m["sev"] == "error" and first_error is None:
            first_error = (m["code"], True)
        if m["path"] not in files:
            continue
        source = _lines(files[m["path"]])
        n = int(m["line"])
        _require(source is not None, f"a position in a file that is not UTF-8\n{context}")
        _require(1 <= n <= len(source), f"line {n} is past the end ({len(source)} lines)\n{context}")
        want = printable(source[n - 1], keep="\t")  # quoted as a terminal may show it: controls escaped
        quote = QUOTE.fullmatch(lines[k + 1]) if k + 1 < len(lines) else None
        if want == "":
            _require(quote is None or quote[2] == "",
                     f"quotes {quote and quote[2][:120]!r} for an empty line {n}\n{context}")
            continue
        _require(quote is not None, f"line {n} ({want[:80]!r}) is not quoted after {line[:200]!r}\n{context}")
        _require(int(quote[1]) == n, f"quotes line {quote[1]} for line {n}\n{context}")
        _require(quote[2] == want or (n == 1 and quote[2] == printable(source[0].removeprefix("\ufeff"), keep="\t")),
                 f"quotes {quote[2][:120]!r} as line {n}, which is {want[:120]!r}\n{context}")
    if rc == 2:
        _require(first_error is not None, f"exit 2 without an error[E...] code\n{context}")
        code, located = first_error
        _require(located or code in UNLOCATED_OK, f"exit 2 without a position ({code})\n{context}")
    return rc


def _require(condition: bool, message: str) -> None:
    """assert, without pytest's comparison of the operands (quadratic on a 500 KB line)."""
    if not condition:
        raise AssertionError(message)


def _address_space() -> int:
    """This process's virtual memory size now, in bytes."""
    with open("/proc/self/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


def _show(files: dict[str, bytes]) -> str:
    return "\n".join(f"--- {Path(p).name} ---\n{d[:1500]!r}{' ...' if len(d) > 1500 else ''}"
                     for p, d in files.items() if not p.endswith(".csv"))


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("fuzz")
    (d / "expert.csv").write_text(EXPERT_CSV)
    return d


def run_pair(workdir: Path, model: bytes, spec: bytes, mutated: str) -> None:
    """parse the mutated file (a spec against the model), then, if it passes and the pair is small, the
    other file and a full run. Sizes are looked at before anything works on the grid, so that a huge
    grid is only ever parsed here (the campaign, benchmarks/fuzz.py, runs those under a memory limit)."""
    m, s = workdir / "case.nnm", workdir / "case.ltl"
    m.write_bytes(model)
    s.write_bytes(spec)
    files = {str(m): model, str(s): spec, str(workdir / "expert.csv"): EXPERT_CSV.encode()}
    argv = ["parse", str(m)] if mutated == "model" else ["parse", str(s), "--model", str(m)]
    if check(argv, files) != 0:
        return
    parsed = load_model(m)
    if parsed.n_cells * parsed.n_inputs > FULL_RUN_SIZE:
        return
    if mutated == "model" and check(["parse", str(s), "--model", str(m)], files) != 0:
        return
    if parsed.n_cells * parsed.n_inputs * (load_spec(s, parsed).horizon + 1) <= FULL_RUN_SIZE:
        check([str(m), str(s), "--exhaustive", "--mc", "50", "--refine", "1", "--no-report", "--quiet",
               "--out", str(workdir / "out")], files)


# ---------------------------------------------------------------------------------------------
# Hostile constructs, one by one


@pytest.mark.parametrize("name", sorted(HOSTILE_SPECS))
def test_hostile_spec(workdir, name):
    run_pair(workdir, SEED_MODEL.encode(), HOSTILE_SPECS[name].encode(), "spec")


@pytest.mark.parametrize("name", sorted(HOSTILE_MODELS))
def test_hostile_model(workdir, name):
    run_pair(workdir, HOSTILE_MODELS[name].encode(), SEED_SPECS[0].encode(), "model")


# ---------------------------------------------------------------------------------------------
# Grammar-aware: files built from the grammar's pieces, with odd separators and literals

plain_separators = st.sampled_from([" ", " ", " ", "\n", "\t", "\r\n", "  ", "\n\n"])
# Characters that str.splitlines (but not the grammar) takes for line breaks, and other odd white space.
ODD_SEPARATORS = ["\f", "\v", "\x1c", "\x1d", "\x1e", "\x85", "\u2028", "\u2029", "\r", " # c\x85 \n", "\ufeff",
                  "\u00a0", "\f\n"]


def literal(normal):
    """Mostly the normal literal; one time in eight a huge, tiny, overflowing or unicode one."""
    return st.integers(0, 7).flatmap(
        lambda k: st.sampled_from(NUMBERS + ["٠.٥", "１", "-0", "0"]) if k == 0 else normal)


def _join(draw, parts: list[str]) -> str:
    """Tokens joined by white space (the grammar treats line breaks as white space); one file in six
    has one odd separator somewhere, so that positions after it are checked."""
    seps = [draw(plain_separators) for _ in parts[1:]]
    if seps and draw(st.integers(0, 5)) == 0:
        seps[draw(st.integers(0, len(seps) - 1))] = draw(st.sampled_from(ODD_SEPARATORS))
    text = parts[0] + "".join(sep + p for sep, p in zip(seps, parts[1:]))
    return text + draw(st.sampled_from(["\n"] * 6 + ["", "\r\n", "\n\n", "\x85"]))


@st.composite
def model_texts(draw) -> str:
    states = ["x1", "x2"][:draw(st.integers(1, 2))]
    inputs = ["u1", "u2"][:draw(st.integers(1, 2))]
    decls = []
    if draw(st.booleans()):
        decls.append(["const", "gain", "=", draw(literal(st.sampled_from(["0.5", "1", "2"])))])
    if decls and draw(st.booleans()):  # a constant of a constant; if shuffled, it may come too early
        decls.append(["const", "k", "=", expr_source(draw(expressions(variables=("gain",), max_leaves=4)))])
    for s in states:
        lo = draw(st.integers(-2, 2))
        width = draw(st.integers(1, 4))
        grid = draw(st.integers(0, 5).flatmap(lambda k: (
            st.tuples(st.just("cells"), st.integers(1, 4).map(str)) if k < 3 else
            st.tuples(st.just("step"), st.sampled_from([str(width), f"{width / 2:g}", f"{width / 4:g}"])) if k < 5 else
            st.tuples(st.sampled_from(["step", "cells", "points"]),
                      st.sampled_from(["0", "-1", "2.5", "1e-9", "1e-320", "1e400", "1000000000000", "100000"])))))
        decls.append(["state", s, "in", "[", draw(literal(st.just(str(lo)))), ",",
                      draw(literal(st.just(str(lo + width)))), "]", *grid])
    for u in inputs:
        grid = draw(st.integers(0, 5).flatmap(lambda k: (
            st.tuples(st.just("points"), st.integers(2, 3).map(str)) if k < 3 else
            st.tuples(st.just("step"), st.sampled_from(["1", "2", "0.5"])) if k < 5 else
            st.tuples(st.sampled_from(["points", "cells", "step"]),
                      st.sampled_from(["1", "1e9", "1e400", "0", "-0", "3.5"])))))
        decls.append(["input", u, "in", "[", "-1", ",", "1", "]", *grid])
    variables = tuple(states + inputs + [d[1] for d in decls if d[0] == "const"])
    equations = []
    for s in states:
        rhs = expr_source(draw(expressions(variables=variables, max_leaves=6)))
        equations += [f"{s}'", "=", s, "+", "0.1", "*", "(", rhs, ")"]
    decls.append(["dynamics", "{", *equations, "}"])
    decls.append(["noise", "gaussian", draw(st.sampled_from(["std", "variance"])),
                  draw(st.one_of(literal(st.just("0.5")),
                                 st.just("[" + ", ".join(["0.5"] * len(states)) + "]")))])
    if draw(st.booleans()):
        decls.append(["cutoff", "probability", draw(literal(st.just("1e-3")))])
    if draw(st.booleans()):
        decls.append(["cost", expr_source(draw(expressions(variables=variables, max_leaves=4)))])
    if draw(st.integers(0, 3)) == 0:
        decls.append(["guide", "{", "expert", '"expert.csv"', "hidden", "[", "4", ",", "4", "]", "epochs",
                      draw(literal(st.just("2"))), "}"])
    order = draw(st.permutations(range(len(decls)))) if draw(st.integers(0, 3)) == 0 else range(len(decls))
    parts = ["model", "m"] + [tok for i in order for tok in decls[i]]
    return _join(draw, parts)


@st.composite
def spec_texts(draw) -> str:
    names = ["a", "b", "c"][:draw(st.integers(1, 3))]
    parts = []
    for r in names:
        lo1, lo2 = draw(st.integers(0, 3)), draw(st.integers(0, 3))
        box = ["x1", "in", "[", draw(literal(st.just(str(lo1)))), ",", str(lo1 + draw(st.integers(1, 2))), "]"]
        constraint = draw(st.one_of(
            st.just(box),
            st.just(box + ["&", "x2", "in", "[", str(lo2), ",", str(lo2 + 1), "]"]),
            st.builds(lambda k, op, c: [k, "*", "x1", "+", "x2", op, c], st.sampled_from(["1", "2", "-1", "0.5"]),
                      st.sampled_from(["<=", ">=", "<", ">"]), literal(st.sampled_from(["1", "3", "5"])))))
        parts += ["region", r, "="] + constraint
    formula = formula_source(draw(formulas(atoms=tuple(names), max_leaves=6)))
    if draw(st.integers(0, 7)) == 0:
        formula = draw(st.sampled_from(["X[1000000000000000000000000000000] ", "F[0,1000000000] ", "!" * 2000,
                                        "X " * 3000, "G[0,2] " * 300, "X[1e30] "])) + "(" + formula + ")"
    if draw(st.integers(0, 3)):
        parts += ["horizon", draw(literal(st.sampled_from(["6", "8", "10"])))]
    if draw(st.booleans()):
        parts += ["init", "!" + names[0]]
    parts += ["require", formula, "probability", ">=", draw(literal(st.sampled_from(["0.5", "0.9", "0"])))]
    if draw(st.booleans()):
        parts.append("everywhere")
    return _join(draw, parts)


@settings(FUZZ, max_examples=100)
@given(text=model_texts(), spec=st.sampled_from(SEED_SPECS))
def test_grammar_models(workdir, text, spec):
    run_pair(workdir, text.encode("utf-8"), spec.encode(), "model")


@settings(FUZZ, max_examples=100)
@given(text=spec_texts())
def test_grammar_specs(workdir, text):
    run_pair(workdir, SEED_MODEL.encode(), text.encode("utf-8"), "spec")


# ---------------------------------------------------------------------------------------------
# Mutations of the seed files: tokens of the language (grammar-aware) and raw bytes

TOKEN = re.compile(r"""#[^\n]*|"[^"\n]*"|\s+|(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?|[A-Za-z_][A-Za-z0-9_]*'?"""
                   r"""|<->|->|<=|>=|.""", re.S)

token_edits = st.lists(st.tuples(st.sampled_from(["delete", "insert", "replace", "swap", "repeat"]),
                                 st.integers(0, 10_000), st.integers(0, 10_000), st.sampled_from(VOCABULARY)),
                       min_size=1, max_size=3)


def apply_token_edits(text: str, edits) -> str:
    toks = TOKEN.findall(text)
    for op, i, j, tok in edits:
        solid = [k for k, t in enumerate(toks) if not t.isspace()] or [0]
        a, b = solid[i % len(solid)], solid[j % len(solid)]
        if op == "delete" and toks:
            del toks[a]
        elif op == "insert":
            toks.insert(a, " " + tok + " " if j % 2 else tok)
        elif op == "replace" and toks:
            toks[a] = tok
        elif op == "swap" and toks:
            toks[a], toks[b] = toks[b], toks[a]
        elif op == "repeat" and toks and len(toks[a]) <= 16:  # up to ~50 KB: long lines, long names
            toks[a] = toks[a] * (1 + j % 3000)
    return "".join(toks)


@settings(FUZZ, max_examples=250)
@given(which=st.integers(0, len(SEED_MODELS) + len(SEED_SPECS) - 1), edits=token_edits,
       spec=st.sampled_from(SEED_SPECS))
@example(which=0, edits=[("insert", 5, 1, "\x85"), ("replace", 40, 0, "gian")], spec=SEED_SPECS[0])
@example(which=len(SEED_MODELS), edits=[("insert", 3, 1, "\u2028"), ("replace", 9, 0, "gaol")], spec="")
def test_token_mutations(workdir, which, edits, spec):
    if which < len(SEED_MODELS):
        run_pair(workdir, apply_token_edits(SEED_MODELS[which], edits).encode("utf-8"), spec.encode(), "model")
    else:
        mutated = apply_token_edits(SEED_SPECS[which - len(SEED_MODELS)], edits)
        run_pair(workdir, SEED_MODEL.encode(), mutated.encode("utf-8"), "spec")


INTERESTING_BYTES = [0x00, 0x09, 0x0A, 0x0B, 0x0C, 0x0D, 0x1C, 0x22, 0x23, 0x27, 0x7F, 0x80, 0x85, 0xC2, 0xE2,
                     0xEF, 0xFF]
byte_edits = st.lists(st.tuples(st.sampled_from(["flip", "set", "insert", "delete", "delete-chunk", "dup-chunk",
                                                 "repeat-chunk", "truncate"]),
                                st.integers(0, 1 << 16), st.integers(1, 1 << 16),
                                st.one_of(st.integers(0, 255), st.sampled_from(INTERESTING_BYTES))),
                      min_size=1, max_size=6)


def apply_byte_edits(data: bytes, edits) -> bytes:
    buf = bytearray(data)
    for op, pos, n, byte in edits:
        if not buf:
            buf = bytearray(b"\n")
        p = pos % len(buf)
        if op == "flip":
            buf[p] ^= 1 << (n % 8)
        elif op == "set":
            buf[p] = byte
        elif op == "insert":
            buf[p:p] = bytes([byte])
        elif op == "delete":
            del buf[p]
        elif op == "delete-chunk":
            del buf[p:p + 1 + n % 64]
        elif op == "dup-chunk":
            chunk = buf[p:p + 1 + n % 128]
            q = n % (len(buf) + 1)
            buf[q:q] = chunk
        elif op == "repeat-chunk":
            buf[p:p] = buf[p:p + 1 + n % 8] * (1 + n % 2000)
        else:
            del buf[p:]
    return bytes(buf)


@settings(FUZZ, max_examples=250)
@given(which=st.integers(0, len(SEED_MODELS) + len(SEED_SPECS) - 1), edits=byte_edits,
       spec=st.sampled_from(SEED_SPECS))
def test_byte_mutations(workdir, which, edits, spec):
    if which < len(SEED_MODELS):
        run_pair(workdir, apply_byte_edits(SEED_MODELS[which].encode(), edits), spec.encode(), "model")
    else:
        mutated = apply_byte_edits(SEED_SPECS[which - len(SEED_MODELS)].encode(), edits)
        run_pair(workdir, SEED_MODEL.encode(), mutated, "spec")


def test_the_checker_catches_a_wrong_quote(tmp_path):
    """The checks above can fail: a diagnostic that quotes the wrong line is caught."""
    path = tmp_path / "m.nnm"
    path.write_text("a\nb\n")
    with pytest.raises(AssertionError, match="quotes"):
        _check_text(f"{path}:2:1: error[E101]: unexpected 'b'\n    2 | a\n      | ^\n", {str(path): b"a\nb\n"})
    with pytest.raises(AssertionError, match="without a position"):
        _check_text("error[E101]: unexpected 'b'\n", {str(path): b"a\nb\n"})
    _check_text(f"{path}:2:1: error[E101]: unexpected 'b'\n    2 | b\n      | ^\n", {str(path): b"a\nb\n"})


def _check_text(printed: str, files: dict[str, bytes]) -> None:
    """check() on a made-up standard error (main() replaced by one that prints it and exits 2)."""
    import nnsynth_spec.cli as cli

    def fake(argv, out=None, err=None):
        err.write(printed)
        return 2

    original = globals()["main"]
    globals()["main"] = fake
    try:
        check(["parse", "x"], files)
    finally:
        globals()["main"] = original
    assert cli.main is not fake


# ---------------------------------------------------------------------------------------------
# Valid pairs: benchmarks/fuzz.py --valid generates tiny valid models and specs and runs each end to
# end (the run, then verify on its certificate). Three of them here, through the campaign's own
# oracle, so that the generator stays importable and its pairs valid.

VALID_PAIRS = [(3, 2), (3, 3), (3, 11)]  # (seed, case): guided; exhaustive, a constrained cost, mod; auto, robust


def _campaign():
    import importlib.util
    import sys

    name = "nnsynth_fuzz_campaign"
    if name not in sys.modules:
        path = Path(__file__).resolve().parent.parent / "benchmarks" / "fuzz.py"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # before it runs: its dataclasses look their module up
        spec.loader.exec_module(module)
    return sys.modules[name]


@pytest.mark.parametrize(("seed", "index"), VALID_PAIRS)
def test_valid_pair_end_to_end(tmp_path, seed, index):
    fuzz = _campaign()
    case = fuzz.make_valid_case(seed, index)
    assert case == fuzz.make_valid_case(seed, index)  # deterministic in (seed, index)
    files = {"case.nnm": case.model, "case.ltl": case.spec}
    previous = signal.signal(signal.SIGPROF, _alarm)
    signal.setitimer(signal.ITIMER_PROF, HANG_CPU_S)
    try:
        run = fuzz.run_valid_pair(case, tmp_path)
    except RunTooLong:
        pytest.fail(f"hung (over {HANG_CPU_S} s of CPU time): valid case {index} of seed {seed}\n{_show(files)}")
    finally:
        signal.setitimer(signal.ITIMER_PROF, 0)
        signal.signal(signal.SIGPROF, previous)
    shown = (f"valid case {index} of seed {seed} ({case.label}), options {case.options}: exit {run.rc}, verify exit "
             f"{run.extra.get('verify_rc')}\n--- stderr ---\n{run.err[-3000:]}\n{_show(files)}")
    _require(not run.problems, f"{run.problems}\n{shown}")
    _require(run.rc in (0, 1) and run.extra.get("verify_rc") == run.rc, f"the pair did not run end to end\n{shown}")
