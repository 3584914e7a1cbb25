"""A fuzzing campaign against the input languages: mutated model and spec files, each run through
``nnsynth-check parse`` and a full exhaustive run, with a wall-clock limit per run.

    python benchmarks/fuzz.py                          # 20 000 mutated files, seed 0, 2 workers
    python benchmarks/fuzz.py --count 3000 --seed 1    # fewer, another seed
    python benchmarks/fuzz.py --max-minutes 20         # stop starting runs after 20 minutes, report
    python benchmarks/fuzz.py --only 1234              # re-run one case (same seed): prints its runs
    python benchmarks/fuzz.py --reduce /tmp/fuzz-failures/01234-internal  # shrink a failing case
    python benchmarks/fuzz.py --valid --count 1000 --seed 34 --workers 1  # valid pairs, end to end
    python benchmarks/fuzz.py --valid --seed 34 --only 17                 # re-run one valid pair

The seed files are a tiny valid model (16 cells, 6 inputs), a model with constants and functions, one
with a guide block, and specifications of every kind (reach-avoid, safety, sequencing, init,
everywhere, affine regions). Half of the mutants come from grammar-aware edits (tokens of the
language swapped, inserted, deleted; huge, tiny and unicode numbers; deep nesting; enormous bounds and
grids; odd white space and line breaks), the rest from byte-level edits (flips, inserts, deletes,
duplicated chunks). Generation is deterministic: case i depends only on --seed and i.

Every file is checked twice in a worker process (nnsynth imported once per worker): ``parse`` (for a
spec: with its seed model) and a full run ``MODEL SPEC --exhaustive --mc 200 --refine 1 --no-report
--quiet --out TMP --max-memory 512M`` (a small CI job's budget). A run fails when it exits 3 or
prints a traceback or "internal error", runs over the time limit (10 s; the worker is killed), grows
past the memory limit (killed), exits 2 without an ``error[E...]`` code or without a position where
the error concerns the file's text, or quotes a line that is not line LINE of the file split at
"\\n" (a trailing "\\r" dropped). Each failing case goes to --failures DIR (the files, each run's
standard error, and meta.json) so that it can be reproduced.

``--valid`` runs another campaign: valid tiny pairs instead of mutants (make_valid_case: 1-3 states,
some periodic, both grid forms, 1-2 inputs, constants, dynamics over every function of the language
with constant and varying arguments, std or variance noise, both cutoffs, optional cost with or without
a tolerance, GP error data, a guide block and expert data; regions of boxes and affine constraints,
init, horizon, formulas of every operator, bounded and unbounded, depth 0 too, everywhere or not;
at most 64 cells, 9 inputs, horizon 6), each run as ``MODEL SPEC --mc 200 --refine 1 --out TMP
--max-memory 512M`` with a varied --mode, --objective, --cost, report or --no-report, then ``verify
TMP/certificate.json --json``. A pair fails when the run exits other than 0, 1, 2, prints a traceback
or "internal error", exits 2 without a coded, located diagnostic or on a file it wrote itself, exits 0
or 1 without a certificate, or when verify does not pass the certificate with the run's verdict (its
checks all ok, certified iff the run exited 0, verify's exit the run's). The limit is per pair (run and
verify, 20 s by default). Failures go to --failures DIR as above, with the run's and verify's output.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import platform
import random
import re
import shutil
import signal
import sys
import tempfile
import time
from collections import Counter, defaultdict, deque
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from pathlib import Path
from typing import Sequence

# ---------------------------------------------------------------------------------------------
# Seed files: tiny grids, so that a file that passes the checks synthesises in well under a second.

MODEL_SEEDS = {
    "tiny": """\
# tiny 2-d model for fuzzing: 16 cells, 6 inputs
model fz
state x1 in [0, 4] step 1
state x2 in [0, 4] cells 4
input u1 in [-1, 1] step 1
input u2 in [-1, 1] points 2
dynamics {
  x1' = x1 + u1
  x2' = x2 + 0.5 * u2
}
noise gaussian std [0.5, 0.5]
cutoff probability 1e-3
""",
    "funcs": """\
model funcs
const gain = 0.5
const c = sqrt(2) * clip(3, 0, 1) / 2   # constants may use functions of numbers
state x1 in [0, 4] cells 4
state x2 in [0, 4] step 0.5
input u1 in [-1, 1] points 3
input u2 in [-1, 1] step 1
dynamics {
  x1' = x1 + gain * u1 * cos(u2) + 0.1 * sin(x1)
  x2' = clip(x2 + c * u2 - 0.1 * tanh(x1), -1, 5) + 0 * sqrt(abs(x2)) + 0.01 * log(x1 + 1)
}
noise gaussian variance 0.25
cutoff radius [1, 1.5]
cost u1^2 + max(u2, -u2) + exp(-x1) * min(1, x2)
""",
    "guide": """\
model guided
state x1 in [0, 4] step 1
state x2 in [0, 4] step 1
input u1 in [-1, 1] step 1
input u2 in [-1, 1] step 2
dynamics {
  x1' = x1 + u1
  x2' = x2 + u2 - 0.2 * x1 ^ 2 / 16
}
noise gaussian std 0.6
guide {
  expert "expert.csv"
  hidden [4, 4]
  epochs 2
  batch_size 8
  local_actions 2
  iterations 1
  learning_rate 1e-3
  seed 0
}
""",
}

EXPERT_CSV = "traj,t,x1,x2,u1,u2\n" + "".join(
    f"0,{t},{0.5 + t * 0.8:.2f},{0.5 + t * 0.6:.2f},1,1\n" for t in range(5))

SPEC_SEEDS = {
    "reach-avoid": """\
# reach the goal within 6 steps, never touching the obstacle before
region goal = x1 in [3, 4] & x2 in [3, 4]
region obst = x1 in [1, 2] & x2 in [1, 2]
horizon 6
init !goal & !obst
require !obst U[0,6] goal
probability >= 0.5
""",
    "safety": """\
region safe = x1 in [0, 4] & x2 in [1, 4]
require G[0,5] safe
probability >= 0.8
""",
    "sequencing": """\
region a = x1 in [0, 1] & x2 in [0, 4]
region b = x1 in [3, 4] & x2 in [0, 4]
horizon 8
require F[0,4] (a & F[0,4] b)
probability >= 0.3
""",
    "init": """\
region start = x1 in [0, 2] & x2 in [0, 2]
region goal = x1 in [2, 4] & x2 in [3, 4]
init start
require F[0:5] goal
probability >= 0.1
""",
    "everywhere": """\
region goal = x1 in [2, 4] & x2 in [2, 4]
horizon 4
require X[1] F[0,3] goal | true
probability >= 0.0 everywhere
""",
    "affine": """\
region wall = 2*x1 + x2 <= 3 & x1 - 0.5 * x2 >= -1
region far = x1 > 3 & -x2 < -1
horizon 10
init !wall
require (wall R[0,5] !far) -> (far W[0,10] wall) <-> X X !wall
probability >= 0.25 # threshold
""",
}

# ---------------------------------------------------------------------------------------------
# Vocabulary of the languages (docs/language.md; grammars/*.lark)

KEYWORDS = ["model", "const", "state", "input", "in", "step", "cells", "points", "dynamics", "noise",
            "gaussian", "std", "variance", "cutoff", "probability", "radius", "error", "gp", "cost",
            "guide", "expert", "hidden", "epochs", "batch_size", "local_actions", "iterations",
            "learning_rate", "seed", "region", "horizon", "init", "require", "everywhere",
            "true", "false", "F", "G", "X", "U", "R", "W"]
FUNCTIONS = ["sin", "cos", "tan", "exp", "log", "sqrt", "abs", "tanh", "min", "max", "clip"]
OPERATORS = ["+", "-", "*", "/", "^", "(", ")", ",", "[", "]", "{", "}", "=", "'", "<", ">", "<=", ">=",
             "!", "&", "|", "->", "<->", ":", '"', "#", ";", "**", "&&", "==", "'='", "\"expert.csv\""]
NAMES = ["x1", "x2", "u1", "u2", "gain", "c", "goal", "obst", "a", "b", "safe", "zz", "x1'", "_", "x3"]
NUMBERS = ["0", "-0", "0.0", "1", "2", "3", "0.5", ".5", "5.", "1e400", "-1e400", "1e-320", "1e-400",
           "1e308", "1.8e308", "2.5E+2", "1e-9", "99999999999999999999999999", "10000000000",
           "1000000000000000000000000000000", "4294967296", "18446744073709551617", "1e", "1e+",
           "nan", "inf", "-inf", "0x10", "1_000", "10^30", "1e30", "1e9", "-1", "-1e-320", "00007",
           "0.30000000000000004", "1" + "0" * 400]
UNICODE_NUMBERS = ["٠.٥", "١", "１", "２.５", "۳", "߀", "¹", "½", "𝟙", "一", "Ⅻ", "−1", "１e５", "٣٣"]
UNICODE_TOKENS = ["≤", "≥", "·", "×", "−", "∧", "∨", "¬", "→", "↔", "′", "’", "“", "”", "□", "◇", "ⅹ1",
                  "x₁", "é", "ß", "ǅ", "🙂", "\u200b", "\u00a0", "\ufeff", "\u202e", "\x00"]
BREAKS = ["\f", "\v", "\x1c", "\x1d", "\x1e", "\x85", "\u2028", "\u2029", "\r", "\r\n", "\t", "\x00",
          "\x7f", "\x1b[31m"]

TOKEN = re.compile(r"""\#[^\n]*|"[^"\n]*"|\s+|(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?|[A-Za-z_][A-Za-z0-9_]*'?"""
                   r"""|<->|->|<=|>=|.""", re.S)
NUMBER = re.compile(r"(?<![A-Za-z0-9_.])(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*'?")


def tokens(text: str) -> list[str]:
    return TOKEN.findall(text)


def _solid(toks: list[str]) -> list[int]:
    return [i for i, t in enumerate(toks) if not t.isspace() and not t.startswith("#")]


# ---------------------------------------------------------------------------------------------
# Grammar-aware mutations: each takes (rng, text, kind) and returns the new text.


def _pool_token(rng: random.Random) -> str:
    pool = rng.choice([KEYWORDS, FUNCTIONS, OPERATORS, NAMES, NUMBERS, UNICODE_NUMBERS, UNICODE_TOKENS])
    return rng.choice(pool)


def m_delete_token(rng, text, kind):
    toks = tokens(text)
    solid = _solid(toks)
    if solid:
        del toks[rng.choice(solid)]
    return "".join(toks)


def m_insert_token(rng, text, kind):
    toks = tokens(text)
    toks.insert(rng.randrange(len(toks) + 1), rng.choice(["", " "]) + _pool_token(rng) + rng.choice(["", " "]))
    return "".join(toks)


def m_replace_token(rng, text, kind):
    toks = tokens(text)
    solid = _solid(toks)
    if solid:
        toks[rng.choice(solid)] = _pool_token(rng)
    return "".join(toks)


def m_swap_tokens(rng, text, kind):
    toks = tokens(text)
    solid = _solid(toks)
    if len(solid) >= 2:
        i, j = rng.sample(solid, 2)
        toks[i], toks[j] = toks[j], toks[i]
    return "".join(toks)


def m_lines(rng, text, kind):
    lines = text.split("\n")
    i = rng.randrange(len(lines))
    op = rng.choice(["dup", "del", "swap", "move"])
    if op == "dup":
        lines.insert(i, lines[i])
    elif op == "del" and len(lines) > 1:
        del lines[i]
    elif op == "swap":
        j = rng.randrange(len(lines))
        lines[i], lines[j] = lines[j], lines[i]
    else:
        lines.insert(rng.randrange(len(lines) + 1), lines.pop(i))
    return "\n".join(lines)


def m_number(rng, text, kind):
    """A number replaced by a special literal: huge, tiny, overflowing, -0, unicode digits."""
    spans = [m.span() for m in NUMBER.finditer(text)]
    if not spans:
        return text
    a, b = rng.choice(spans)
    new = rng.choice(NUMBERS + UNICODE_NUMBERS if rng.random() < 0.4 else NUMBERS)
    return text[:a] + new + text[b:]


def _expression_slot(rng, text):
    """A number or a variable inside an expression (model: constants, dynamics, cost; spec: the affine
    constraints of regions, outside box brackets)."""
    lines = text.split("\n")
    pool = []
    for i, line in enumerate(lines):
        head = line.lstrip()
        if not (head.startswith(("const", "cost", "region")) or "' =" in line):
            continue
        start = line.index("=") + 1 if "=" in line else 0
        depth = 0
        for m in re.finditer(r"\[|\]|#|" + NUMBER.pattern + "|" + NAME.pattern, line[start:]):
            t = m.group()
            if t == "#":
                break
            depth += (t == "[") - (t == "]")
            box = line[start + m.end():].lstrip().startswith("in ")  # 'x1 in [..]' takes a name
            if depth == 0 and not box and (NUMBER.fullmatch(t) or t in ("x1", "x2", "u1", "u2", "gain", "c")):
                pool.append((i, (start + m.start(), start + m.end())))
    if not pool:
        return None
    i, (a, b) = rng.choice(pool)
    return lines, i, a, b


def m_deep_expression(rng, text, kind):
    """400-term sums, 10000 prefix '-', 5000 nested parentheses, 1000-deep function calls."""
    slot = _expression_slot(rng, text)
    if slot is None:
        return text
    lines, i, a, b = slot
    atom = lines[i][a:b]
    n = rng.choice([40, 400, 1000, 5000, 10000])
    shape = rng.choice(["sum", "neg", "parens", "calls", "pow", "product"])
    if shape == "sum":
        new = "(" + " + ".join([atom] * n) + ")"
    elif shape == "neg":
        new = "-" * n + atom
    elif shape == "parens":
        new = "(" * n + atom + ")" * n
    elif shape == "calls":
        new = "abs(" * n + atom + ")" * n
    elif shape == "pow":
        new = "^".join([atom] * min(n, 2000))
    else:
        new = "*".join([atom] * n)
    lines[i] = lines[i][:a] + new + lines[i][b:]
    return "\n".join(lines)


def m_deep_formula(rng, text, kind):
    """10000 prefix '!', long chains of X / F[0,3] / G, 400-term conjunctions, deep parentheses."""
    if kind != "spec":
        return m_deep_expression(rng, text, kind)
    lines = text.split("\n")
    idx = [i for i, line in enumerate(lines) if line.startswith(("require", "init"))]
    if not idx:
        return text
    i = rng.choice(idx)
    head, _, formula = lines[i].partition(" ")
    n = rng.choice([50, 400, 1000, 5000, 10000])
    shape = rng.choice(["not", "next", "finally", "globally", "and", "until", "parens", "implies"])
    if shape == "not":
        formula = "!" * n + "(" + formula + ")"
    elif shape == "next":
        formula = "X " * n + "(" + formula + ")"
    elif shape == "finally":
        formula = "F[0,1] " * min(n, 2000) + "(" + formula + ")"
    elif shape == "globally":
        formula = "G " * n + "(" + formula + ")"
    elif shape == "and":
        formula = " & ".join(["(" + formula + ")"] * min(n, 400))
    elif shape == "until":
        formula = " U[0,1] ".join(["(" + formula + ")"] * min(n, 400))
    elif shape == "implies":
        formula = " -> ".join(["(" + formula + ")"] * min(n, 1000))
    else:
        formula = "(" * n + formula + ")" * n
    lines[i] = head + " " + formula
    return "\n".join(lines)


def m_huge_bounds(rng, text, kind):
    """X[10^30], F[0,10^9], horizon 10^9, an interval bound with a fraction or an overflow."""
    if kind != "spec":
        return m_grid_blowup(rng, text, kind)
    big = rng.choice(["1000000000", "1000000000000000000000000000000", "1e30", "1e400", "4294967296",
                      "10^30", "2147483648", "99", "100000", "1.5", "-1"])
    op = rng.choice(["interval", "next", "horizon", "insert-next"])
    if op == "interval" and re.search(r"\[\d+[,:]\d+\]", text):
        spans = [m.span() for m in re.finditer(r"\[\d+[,:]\d+\]", text)]
        a, b = rng.choice(spans)
        return text[:a] + rng.choice([f"[0,{big}]", f"[{big},{big}]", f"[{big}:0]"]) + text[b:]
    if op == "horizon":
        if "horizon" in text:
            return re.sub(r"horizon \S+", f"horizon {big}", text, count=1)
        return f"horizon {big}\n" + text
    if op == "next":
        return re.sub(r"(require )", rf"\1X[{big}] ", text, count=1)
    return re.sub(r"(require )", r"\1" + rng.choice(["X[1000000000000000000000000000000] ",
                                                     "F[0,1000000000] ", "G[0,100000] ", "X[10^30] "]), text,
                  count=1)


def m_grid_blowup(rng, text, kind):
    """Grids that are legitimately huge: tiny steps, 10^12 cells, 10^9 points, many states or inputs,
    tiny or enormous noise. The resource limits must refuse these quickly."""
    if kind != "model":
        return m_huge_bounds(rng, text, kind)
    op = rng.choice(["step", "cells", "points", "states", "inputs", "noise", "range"])
    if op == "step":
        return re.sub(r"step [\d.]+", "step " + rng.choice(["1e-9", "1e-6", "0.0001", "1e-320", "0.001"]), text,
                      count=1)
    if op == "cells":
        return re.sub(r"(state \w+ in \[[^\]]*\]) \w+ [\d.]+", r"\1 cells " + rng.choice(
            ["1000000000000", "100000", "1e400", "4294967297", "10000000"]), text, count=1)
    if op == "points":
        return re.sub(r"(input \w+ in \[[^\]]*\]) \w+ [\d.]+", r"\1 points " + rng.choice(
            ["1000000000", "100000", "1e400", "65537", "3000"]), text, count=1)
    if op == "range":
        return re.sub(r"in \[0, 4\]", "in [" + rng.choice(["-1e300, 1e300", "0, 1e308", "-1e400, 1e400",
                                                           "0, 4e9", "1e-320, 2e-320"]) + "]", text, count=1)
    if op == "noise":
        return re.sub(r"(std|variance) \S+(, \S+)?", rng.choice(
            ["std 1e-320", "std 1e300", "variance 1e-320", "std [1e-300, 1e-300]", "std 1e400",
             "variance [1e308, 1e308]"]), text, count=1)
    n = rng.choice([3, 8, 20, 40, 200])
    names = [f"y{k}" for k in range(n)]
    if op == "states":
        decl = "".join(f"state {v} in [0, 1] cells 2\n" for v in names)
        eqs = "".join(f"  {v}' = {v}\n" for v in names)
        text = text.replace("dynamics {\n", "dynamics {\n" + eqs, 1)
        text = re.sub(r"(noise gaussian \w+) \[[^\]]*\]", r"\1 0.5", text)
        return text.replace("dynamics {", decl + "dynamics {", 1)
    decl = "".join(f"input {v} in [-1, 1] points 3\n" for v in names)
    return text.replace("dynamics {", decl + "dynamics {", 1)


def m_long_name(rng, text, kind):
    """A name made very long, consistently (declaration and uses) or in one place only."""
    names = sorted({m.group().rstrip("'") for m in NAME.finditer(text)} - set(KEYWORDS) - set(FUNCTIONS))
    if not names:
        return text
    old = rng.choice(names)
    new = rng.choice(["a", "x", "_", "Z9"]) * rng.choice([256, 5000, 100000])
    if rng.random() < 0.7:
        return re.sub(rf"\b{re.escape(old)}\b", new, text)
    return re.sub(rf"\b{re.escape(old)}\b", new, text, count=1)


def m_unicode(rng, text, kind):
    """A unicode digit, operator or letter where an ASCII one is expected."""
    toks = tokens(text)
    solid = _solid(toks)
    if not solid:  # an earlier mutation left no token to replace
        return text + rng.choice(UNICODE_TOKENS)
    i = rng.choice(solid)
    toks[i] = rng.choice(UNICODE_NUMBERS if NUMBER.fullmatch(toks[i]) else UNICODE_TOKENS)
    return "".join(toks)


def m_whitespace(rng, text, kind):
    """BOM at the start, \\f \\v \\x1c \\x85 \\u2028 ... in the middle of a line, CRLF, tabs,
    lone CR, very long lines."""
    op = rng.choice(["bom", "break", "break", "break", "crlf", "tabs", "long-line", "long-comment",
                     "one-line", "indent", "break-in-comment", "trailing"])
    if op == "bom":
        return "\ufeff" + text
    if op == "crlf":
        return text.replace("\n", "\r\n")
    if op == "tabs":
        return text.replace(" ", "\t") if rng.random() < 0.5 else text.replace("  ", "\t")
    if op == "long-line":
        lines = text.split("\n")
        i = rng.randrange(len(lines))
        lines[i] = " " * rng.choice([1000, 100000, 1000000]) + lines[i]
        return "\n".join(lines)
    if op == "long-comment":
        return "# " + "x" * rng.choice([10000, 1000000]) + "\n" + text
    if op == "one-line":
        return text.replace("\n", " ")
    if op == "indent":
        return "\n".join(" " * rng.choice([0, 4, 200]) + line for line in text.split("\n"))
    if op == "trailing":
        return text.rstrip("\n") + rng.choice(["", "\n\n\n", " ", "\x85", "\u2028", "\r", "\f"])
    ch = rng.choice(BREAKS)
    lines = text.split("\n")
    i = rng.randrange(len(lines))
    line = lines[i]
    if op == "break-in-comment":
        line += " # note" + ch + "more"
    else:  # at a token boundary (so the rest of the file stays valid) or anywhere
        cuts = [m.start() for m in re.finditer(r" ", line)] or [len(line)]
        j = rng.choice(cuts) if rng.random() < 0.7 else rng.randrange(len(line) + 1)
        line = line[:j] + ch + line[j:]
    lines[i] = line
    return "\n".join(lines)


GRAMMAR_MUTATIONS = [
    (m_delete_token, 3), (m_insert_token, 3), (m_replace_token, 3), (m_swap_tokens, 2), (m_lines, 2),
    (m_number, 5), (m_deep_expression, 3), (m_deep_formula, 3), (m_huge_bounds, 3), (m_grid_blowup, 3),
    (m_long_name, 2), (m_unicode, 2), (m_whitespace, 5),
]

# ---------------------------------------------------------------------------------------------
# Byte-level mutations

INTERESTING_BYTES = [0x00, 0x09, 0x0A, 0x0B, 0x0C, 0x0D, 0x1C, 0x1F, 0x20, 0x22, 0x23, 0x27, 0x7F, 0x80,
                     0x85, 0xA0, 0xC0, 0xC2, 0xE2, 0xEF, 0xF0, 0xFE, 0xFF]


def mutate_bytes(rng: random.Random, data: bytes, ascii_only: bool) -> tuple[bytes, list[str]]:
    buf = bytearray(data)
    applied = []
    for _ in range(rng.choice([1, 1, 2, 3, 5, 8])):
        op = rng.choice(["flip", "set", "insert", "delete", "delete-chunk", "dup-chunk", "repeat-chunk",
                         "swap-chunks", "truncate"])
        if not buf:
            buf = bytearray(b"\n")
        n = len(buf)
        pos = rng.randrange(n)
        if op == "flip":
            buf[pos] ^= 1 << rng.randrange(7 if ascii_only else 8)
        elif op == "set":
            buf[pos] = rng.randrange(128) if ascii_only else rng.choice([rng.randrange(256)] + INTERESTING_BYTES)
        elif op == "insert":
            k = rng.choice([1, 1, 2, 4])
            pool = [b for b in INTERESTING_BYTES if b < 128] if ascii_only else INTERESTING_BYTES
            buf[pos:pos] = bytes(rng.choice(pool) if rng.random() < 0.5 else rng.randrange(128 if ascii_only else 256)
                                 for _ in range(k))
        elif op == "delete":
            del buf[pos]
        elif op == "delete-chunk":
            del buf[pos:pos + rng.randint(1, 64)]
        elif op == "dup-chunk":
            chunk = buf[pos:pos + rng.randint(1, 256)]
            at = rng.randrange(n + 1)
            buf[at:at] = chunk
        elif op == "repeat-chunk":
            chunk = buf[pos:pos + rng.randint(1, 16)]
            buf[pos:pos] = chunk * rng.choice([10, 100, 1000, 10000])
        elif op == "swap-chunks":
            k = rng.randint(1, 32)
            q = rng.randrange(n)
            a, b = sorted((pos, q))
            if b >= a + k:
                buf[a:a + k], buf[b:b + k] = buf[b:b + k], buf[a:a + k]
        else:
            del buf[rng.randrange(n):]
        applied.append(op)
    return bytes(buf), applied


# ---------------------------------------------------------------------------------------------
# Cases


@dataclass
class Case:
    index: int
    target: str  # "model" or "spec": which file is mutated
    model_seed: str
    spec_seed: str
    model: bytes
    spec: bytes
    mutations: list[str]

    @property
    def label(self) -> str:
        return f"{self.target}:{self.model_seed if self.target == 'model' else self.spec_seed} " + "+".join(
            self.mutations)


def make_case(seed: int, index: int) -> Case:
    rng = random.Random(f"nnsynth-fuzz:{seed}:{index}")
    target = rng.choice(["model", "spec"])
    model_seed = rng.choice(list(MODEL_SEEDS))
    spec_seed = rng.choice(list(SPEC_SEEDS))
    if target == "spec" and rng.random() < 0.5:
        model_seed = "tiny"
    text = MODEL_SEEDS[model_seed] if target == "model" else SPEC_SEEDS[spec_seed]
    mutations = []
    if rng.random() < 0.55:  # grammar-aware
        funcs, weights = zip(*GRAMMAR_MUTATIONS)
        for _ in range(rng.choice([1, 1, 1, 1, 2, 3])):
            f = rng.choices(funcs, weights)[0]
            text = f(rng, text, target)
            mutations.append(f.__name__[2:])
        data = text.encode("utf-8")
    else:
        ascii_only = rng.random() < 0.6
        data, ops = mutate_bytes(rng, text.encode("utf-8"), ascii_only)
        mutations = ["bytes" + ("-ascii" if ascii_only else "")] + ops
    model = data if target == "model" else MODEL_SEEDS[model_seed].encode()
    spec = data if target == "spec" else SPEC_SEEDS[spec_seed].encode()
    return Case(index, target, model_seed, spec_seed, model, spec, mutations)


# ---------------------------------------------------------------------------------------------
# Workers: one process each, nnsynth imported once; the parent kills a run over the limit.


def _worker(conn, home: str, valid: bool = False) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the campaign stops its workers itself
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ["NO_COLOR"] = "1"
    os.chdir(home)
    parent = os.getppid()

    def orphaned() -> None:  # end with the campaign, even when it was killed
        while os.getppid() == parent:
            time.sleep(1)
        os._exit(0)

    import threading

    threading.Thread(target=orphaned, daemon=True).start()
    import contextlib
    import io
    import traceback
    import warnings

    import torch

    torch.set_num_threads(1)
    from nnsynth_spec.cli import main

    warnings.simplefilter("ignore")
    # Warm up: a parse and a full run of seed files, so that no run pays for lazy imports and caches.
    warm = Path(home) / "warm-up"
    warm.mkdir(exist_ok=True)
    (warm / "m.nnm").write_text(MODEL_SEEDS["tiny"])
    (warm / "s.ltl").write_text(SPEC_SEEDS["reach-avoid"])
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        main(["parse", str(warm / "s.ltl"), "--model", str(warm / "m.nnm")], out=io.StringIO(), err=io.StringIO())
        main([str(warm / "m.nnm"), str(warm / "s.ltl"), "--exhaustive", "--mc", "200", "--refine", "1",
              "--no-report", "--quiet", "--out", str(warm / "out")], out=io.StringIO(), err=io.StringIO())
        if valid:  # and what a valid pair does besides: the guided loop, the report, verify
            (warm / "g.nnm").write_text(MODEL_SEEDS["guide"])
            (warm / "expert.csv").write_text(EXPERT_CSV)
            main([str(warm / "g.nnm"), str(warm / "s.ltl"), "--mode", "guided", "--mc", "200", "--refine", "1",
                  "--quiet", "--out", str(warm / "out")], out=io.StringIO(), err=io.StringIO())
            main(["verify", str(warm / "out" / "certificate.json")], out=io.StringIO(), err=io.StringIO())
    import nnsynth_spec

    conn.send(("ready", str(Path(nnsynth_spec.__file__).parent)))
    while True:
        job = conn.recv()
        if job is None:
            return
        files, argv, out_dir, *after = job  # after: verify's argv, for a valid pair (--valid)
        for name, data in files.items():
            Path(name).write_bytes(data)
        shutil.rmtree(out_dir, ignore_errors=True)
        out, err, stray = io.StringIO(), io.StringIO(), io.StringIO()
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            with contextlib.redirect_stdout(stray), contextlib.redirect_stderr(stray):
                rc = main(argv, out=out, err=err)
        except BaseException:  # noqa: BLE001 - an exception escaping main is a finding
            rc = None
            err.write("escaped main(): " + traceback.format_exc())
        extra = ()
        if after:  # a valid pair: what the run wrote, then verify on its certificate
            run_seconds = time.perf_counter() - t0
            extra = (dict(run_verify_after(main, rc, out_dir, after[0], out.getvalue()), run_seconds=run_seconds),)
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        shutil.rmtree(out_dir, ignore_errors=True)
        conn.send(("done", rc, seconds, cpu, err.getvalue()[:8_000_000], stray.getvalue()[-20_000:], *extra))


def _cpu(pid: int) -> float:
    """CPU seconds (user + system) a process has used so far."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def _rss(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


class Slot:
    def __init__(self, number: int, root: Path, valid: bool = False) -> None:
        self.home = root / f"w{number}"
        self.home.mkdir(parents=True, exist_ok=True)
        self.valid = valid
        self.jobs_done = 0
        self.failed_starts = 0
        self.start()

    def start(self) -> None:
        ctx = mp.get_context("fork")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker, args=(child, str(self.home), self.valid), daemon=True)
        self.proc.start()
        child.close()
        self.ready = False
        self.job = None
        self.started = self.cpu0 = 0.0
        self.jobs_done = 0

    def kill(self) -> None:
        try:
            os.kill(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.join()
        self.conn.close()

    def restart(self) -> None:
        self.kill()
        self.start()


@dataclass
class Run:
    case: int
    stage: str  # "parse" or "full"
    rc: int | None = None
    seconds: float = 0.0
    cpu: float = 0.0  # CPU seconds of the run (a run over the limit on a busy machine may have had little)
    retried: bool = False  # killed over the time limit once and run again
    err: str = ""
    stray: str = ""
    killed: str | None = None  # "time" or "memory"
    problems: list[str] = field(default_factory=list)
    signature: str | None = None
    extra: dict = field(default_factory=dict)  # a valid pair's: its standard output, what it wrote, verify's run


MODEL_NAME, SPEC_NAME = "case.nnm", "case.ltl"
# The full runs get the memory budget of a small CI job: a mutant that asks for a large problem (a grid
# 1000 times finer than the noise, a million input points) is then refused by the plan (E605) within a
# second instead of being computed for minutes, which is what such a budget is for.
FULL_RUN_MEMORY = "512M"


def jobs_of(case: Case, home: Path) -> list[tuple[str, tuple]]:
    model, spec, out_dir = str(home / MODEL_NAME), str(home / SPEC_NAME), str(home / "out")
    files = {model: case.model, spec: case.spec, str(home / "expert.csv"): EXPERT_CSV.encode()}
    full = [model, spec, "--exhaustive", "--mc", "200", "--refine", "1", "--no-report", "--quiet", "--out", out_dir,
            "--max-memory", FULL_RUN_MEMORY]
    parse = ["parse", model] if case.target == "model" else ["parse", spec, "--model", model]
    return [("parse", (files, parse, out_dir)), ("full", (files, full, out_dir))]


# ---------------------------------------------------------------------------------------------
# Checking a run's standard error

HEADER = re.compile(r"(?P<path>.*?):(?P<line>\d+):(?P<col>\d+): "
                    r"(?P<sev>error|warning)\[(?P<code>[EW]\d+)\]: (?P<msg>.*)", re.S)
UNLOCATED = re.compile(r"(?P<sev>error|warning)\[(?P<code>[EW]\d+)\]: (?P<msg>.*)", re.S)
QUOTE = re.compile(r" *(\d+) \| (.*)", re.S)
# Errors that concern no position of a file's text: a file that cannot be read (missing, not UTF-8,
# larger than 1 MiB), a spec without its model, options (docs/language.md, "Files and syntax").
UNLOCATED_OK = {"E001", "E002", "E003", "E004", "E005", "E006", "E008", "E010"}
SPLITLINES_ONLY = ["\r", "\v", "\f", "\x1c", "\x1d", "\x1e", "\x85", "\u2028", "\u2029"]


def file_lines(data: bytes) -> list[str] | None:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return None
    return [line[:-1] if line.endswith("\r") else line for line in text.split("\n")]


def _norm(text: str, width: int = 90) -> str:
    text = re.sub(r"'[^']*'", "'…'", text)
    text = re.sub(r"\d+(\.\d+)?(e[+-]?\d+)?", "N", text)
    return text[:width]


def check_run(run: Run, files: dict[str, bytes], limit: float) -> None:
    """Fill in run.problems and run.signature (None when the run is fine)."""
    err = run.err
    if run.killed == "time":
        run.problems.append(f"over {limit:g} s (twice; {run.cpu:.1f} CPU seconds in the second)")
        run.signature = f"over {limit:g} s ({run.stage})"
        return
    if run.killed == "memory":
        run.problems.append("over the memory limit")
        run.signature = f"over the memory limit ({run.stage})"
        return
    if run.rc == 3 or run.rc is None or "Traceback" in err or "internal error" in err:
        run.problems.append("internal error")
        m = re.search(r"internal error: (.*)", err)
        last = m.group(1) if m else (err.strip().splitlines() or ["?"])[-1]
        run.signature = f"internal error: {_norm(last)}"
    if run.rc not in (0, 1, 2, 3):
        run.problems.append(f"exit {run.rc}")
        run.signature = run.signature or f"exit {run.rc}"
    from nnsynth_spec.diagnostics import printable  # what a quote shows of a line: controls escaped

    lines = err.split("\n")
    found_error = None
    for k, line in enumerate(lines):
        m = HEADER.fullmatch(line)
        if m is None:
            u = UNLOCATED.fullmatch(line)
            if u and found_error is None and u["sev"] == "error":
                found_error = (u["code"], None, u["msg"])
            continue
        if m["sev"] == "error" and found_error is None:
            found_error = (m["code"], (m["path"], int(m["line"])), m["msg"])
        data = files.get(m["path"])
        if data is None:
            continue
        src = file_lines(data)
        n = int(m["line"])
        if src is None:
            problem = "position in a file that is not UTF-8"
        elif not 1 <= n <= len(src):
            problem = f"line {n} is past the end of the file ({len(src)} lines)"
        else:
            want = printable(src[n - 1], keep="\t")  # quoted as a terminal may show it: controls escaped
            q = QUOTE.fullmatch(lines[k + 1]) if k + 1 < len(lines) else None
            if q is None:
                problem = None if want == "" else "no quoted line"
            elif int(q[1]) != n:
                problem = f"quotes line {q[1]} for line {n}"
            elif q[2] == want or (n == 1 and q[2] == printable(src[0].removeprefix("\ufeff"), keep="\t")):
                problem = None
            else:
                problem = "quoted line differs"
        if problem:
            text = data.decode("utf-8", "replace")
            culprits = [repr(c) for c in SPLITLINES_ONLY if c in text.replace("\r\n", "\n")]
            run.problems.append(f"wrong quoted line: {problem} ({m['code']} at {n}:{m['col']}; file has "
                                f"{', '.join(culprits) or 'no odd line break'})")
            kind = re.sub(r"\d+", "N", problem.split(" (")[0])
            odd = "the file has a line break of str.splitlines other than \\n" if culprits else "no odd line break"
            run.signature = run.signature or f"wrong quoted line: {kind} ({odd})"
    if run.rc == 2:
        if found_error is None:
            first = next((line for line in lines if line.startswith("error")),
                         next((line for line in lines if line.strip()), ""))
            run.problems.append("exit 2 without an error[E...] code")
            run.signature = run.signature or f"exit 2 without a code: {_norm(first)}"
        elif found_error[1] is None and found_error[0] not in UNLOCATED_OK:
            run.problems.append(f"exit 2 without a position ({found_error[0]})")
            run.signature = run.signature or f"exit 2 without a position: {found_error[0]} {_norm(found_error[2], 60)}"


# ---------------------------------------------------------------------------------------------
# The campaign


def write_failure(folder: Path, case: Case, runs: list[Run]) -> Path:
    kind = "-".join(sorted({p.split(":")[0].split(" (")[0].replace(" ", "_") for r in runs for p in r.problems}))
    d = folder / f"{case.index:05d}-{kind[:60]}"
    d.mkdir(parents=True, exist_ok=True)
    (d / MODEL_NAME).write_bytes(case.model)
    (d / SPEC_NAME).write_bytes(case.spec)
    (d / "expert.csv").write_text(EXPERT_CSV)
    for r in runs:
        (d / f"{r.stage}.err.txt").write_text(r.err + ("\n--- stray output ---\n" + r.stray if r.stray else ""),
                                              encoding="utf-8", errors="backslashreplace")
    meta = {"case": case.index, "mutated": case.target, "model_seed": case.model_seed, "spec_seed": case.spec_seed,
            "mutations": case.mutations,
            "runs": [{"stage": r.stage, "exit": r.rc, "seconds": round(r.seconds, 3), "cpu": round(r.cpu, 3),
                      "retried": r.retried, "killed": r.killed,
                      "problems": r.problems, "signature": r.signature} for r in runs],
            "reproduce": [f"nnsynth-check parse {MODEL_NAME}" if case.target == "model"
                          else f"nnsynth-check parse {SPEC_NAME} --model {MODEL_NAME}",
                          f"nnsynth-check {MODEL_NAME} {SPEC_NAME} --exhaustive --mc 200 --refine 1 --no-report "
                          "--quiet --out out"]}
    (d / "meta.json").write_text(json.dumps(meta, indent=2))
    return d


class Pool:
    """Worker processes that run one job each at a time, under a time and a memory limit."""

    def __init__(self, workers: int, root: Path, limit: float, max_rss: int, valid: bool = False) -> None:
        self.slots = [Slot(i, root, valid) for i in range(workers)]
        self.limit, self.max_rss = limit, max_rss
        self.package = "?"

    def run_all(self, jobs, on_result, stop=lambda: False) -> None:
        """jobs: iterable of (key, stage, builder(home) -> job); on_result(key, Run). Once stop() is
        true no further job starts; those under way finish. A run killed over the time limit is run
        once more (the machine may have been busy); only a second kill counts."""
        jobs = iter(jobs)
        retries: deque = deque()

        def next_job():
            if retries:
                return retries.popleft()
            item = next(jobs, None)
            return None if item is None else (*item, False)

        pending = next_job()
        while (pending is not None and not stop()) or any(s.job for s in self.slots):
            for s in self.slots:
                if s.ready and s.job is None and pending is not None and not stop():
                    key, stage, build, retried = pending
                    s.job = (key, stage, build, retried)
                    s.conn.send(build(s.home))
                    s.started, s.cpu0 = time.perf_counter(), _cpu(s.proc.pid)
                    pending = next_job()
            ready = wait([s.conn for s in self.slots], timeout=0.05)
            now = time.perf_counter()
            for s in self.slots:
                if s.conn in ready:
                    try:
                        msg = s.conn.recv()
                    except (EOFError, OSError):  # the worker died (e.g. killed by the OS)
                        if not s.ready:
                            s.failed_starts += 1
                            if s.failed_starts >= 3:
                                raise SystemExit("the workers cannot start: importing nnsynth fails "
                                                 "(see the traceback above)")
                        if s.job:
                            key, stage, _, retried = s.job
                            on_result(key, Run(key, stage, rc=None, seconds=now - s.started, retried=retried,
                                               err="worker died", killed=None))
                        s.restart()
                        continue
                    if msg[0] == "ready":
                        s.ready, s.failed_starts = True, 0
                        self.package = msg[1]
                        continue
                    _, rc, seconds, cpu, err, stray, *extra = msg
                    key, stage, _, retried = s.job
                    s.job = None
                    s.jobs_done += 1
                    on_result(key, Run(key, stage, rc, seconds, cpu, retried, err, stray,
                                       extra=extra[0] if extra else {}))
                    if _rss(s.proc.pid) > self.max_rss // 2 or s.jobs_done >= 400:
                        s.restart()  # recycle a worker that grew
                elif s.job is not None:
                    killed = None
                    if now - s.started > self.limit:
                        killed = "time"
                    elif _rss(s.proc.pid) > self.max_rss:
                        killed = "memory"
                    if killed:
                        key, stage, build, retried = s.job
                        cpu = _cpu(s.proc.pid) - s.cpu0
                        if killed == "time" and not retried:
                            retries.append((key, stage, build, True))
                            if pending is None:
                                pending = next_job()
                        else:
                            on_result(key, Run(key, stage, None, now - s.started, cpu, retried, "", killed=killed))
                        s.restart()

    def close(self) -> None:
        for s in self.slots:
            try:
                s.conn.send(None)
            except OSError:
                pass
            s.kill()


def _start(args, prefix: str) -> tuple[list[str], Path, Path, Sequence[int]]:
    """What both campaigns set up: a stop flag that SIGINT / SIGTERM set (finish the runs under way,
    then print the table; a second signal gives up at once), the scratch folder, the failures folder
    (emptied, unless --only re-runs cases into it) and the case indices."""
    stopping: list[str] = []

    def stop_signal(*_):
        if stopping:  # a second signal: give up at once (the workers are still stopped)
            raise SystemExit(143)
        stopping.append("signal")

    signal.signal(signal.SIGTERM, stop_signal)
    signal.signal(signal.SIGINT, stop_signal)
    root = Path(tempfile.mkdtemp(prefix=prefix))
    failures_dir = Path(args.failures)
    if failures_dir.exists() and not args.only:
        shutil.rmtree(failures_dir)
    failures_dir.mkdir(parents=True, exist_ok=True)
    indices = [int(i) for i in args.only.split(",")] if args.only else range(args.count)
    return stopping, root, failures_dir, indices


def campaign(args) -> int:
    # --max-minutes also stops it (stopping), like a signal
    stopping, root, failures_dir, indices = _start(args, "nnsynth-fuzz-")
    cases = {}
    results: dict[int, list[Run]] = defaultdict(list)
    all_runs: list[Run] = []
    signatures: Counter = Counter()
    examples: dict[str, tuple[int, Path]] = {}
    failing = 0
    t_start = time.perf_counter()
    progress_every = max(1, len(indices) // 20)

    def job_list():
        for i in indices:
            case = make_case(args.seed, i)
            cases[i] = case
            for stage in ("parse", "full"):
                yield i, stage, (lambda home, case=case, stage=stage: dict(jobs_of(case, home))[stage])

    def on_result(i: int, run: Run) -> None:
        nonlocal failing
        case = cases[i]
        # the files as the run saw them, under the paths the worker used
        home_files = {}
        for s in pool.slots:
            home_files[str(s.home / MODEL_NAME)] = case.model
            home_files[str(s.home / SPEC_NAME)] = case.spec
        check_run(run, home_files, args.limit)
        results[i].append(run)
        all_runs.append(run)
        if args.only:
            print(f"--- case {i} ({case.label}) {run.stage}: exit {run.rc}, {run.seconds:.2f} s, "
                  f"killed {run.killed}, problems {run.problems}\n{run.err}")
        if len(results[i]) == 2:
            runs = results.pop(i)
            bad = [r for r in runs if r.problems]
            if bad:
                failing += 1
                d = write_failure(failures_dir, case, runs)
                for sig in dict.fromkeys(r.signature for r in bad):
                    signatures[sig] += 1
                    size = len(case.model if case.target == "model" else case.spec)
                    if sig not in examples or size < examples[sig][0]:
                        examples[sig] = (size, d)
            del cases[i]
            done = len(all_runs) // 2
            if not args.only and done % progress_every == 0:
                print(f"# {done} cases, {failing} failing, {time.perf_counter() - t_start:.0f} s", file=sys.stderr,
                      flush=True)

    def stop() -> bool:
        if args.max_minutes and time.perf_counter() - t_start > 60 * args.max_minutes and not stopping:
            stopping.append(f"--max-minutes {args.max_minutes:g}")
        return bool(stopping)

    pool = Pool(args.workers, root, args.limit, args.max_rss)
    try:
        pool.run_all(job_list(), on_result, stop)
    finally:
        pool.close()
        shutil.rmtree(root, ignore_errors=True)
    wall = time.perf_counter() - t_start
    args.package = pool.package
    complete = [r for r in all_runs if r.case not in results]  # cases with both runs done
    if stopping:
        print(f"# stopped early ({stopping[0]}): {len(complete) // 2} of {len(indices)} cases done\n")
    print_table(args, complete, failing, signatures, examples, wall)
    return 1 if failing else 0


def print_table(args, runs: list[Run], failing: int, signatures: Counter, examples, wall: float) -> None:
    n_cases = len(runs) // 2
    print(f"# fuzz campaign on {platform.node()}: {platform.machine()}, {args.workers} workers, seed {args.seed}, "
          f"{n_cases} mutated files, limit {args.limit:g} s per run, {wall:.0f} s wall; nnsynth_spec from "
          f"{args.package}\n")
    stages = {"parse": [r for r in runs if r.stage == "parse"], "full": [r for r in runs if r.stage == "full"],
              "all": runs}

    def count(pred):
        return " | ".join(str(sum(1 for r in rs if pred(r))) for rs in stages.values())

    rows = [("runs", lambda r: True)]
    for code in (0, 1, 2, 3):
        rows.append((f"exit {code}", lambda r, code=code: r.rc == code and not r.killed))
    rows += [
        ("other exit / escaped", lambda r: r.rc not in (0, 1, 2, 3) and not r.killed),
        ("internal errors (exit 3, traceback)", lambda r: any(p == "internal error" for p in r.problems)),
        (f"over {args.limit:g} s (killed)", lambda r: r.killed == "time"),
        ("over the memory limit (killed)", lambda r: r.killed == "memory"),
        ("wrong quoted lines", lambda r: any(p.startswith("wrong quoted line") for p in r.problems)),
        ("exit 2 without a position", lambda r: any(p.startswith("exit 2 without a position") for p in r.problems)),
        ("exit 2 without a code", lambda r: any(p.startswith("exit 2 without an error") for p in r.problems)),
        (f"killed over {args.limit:g} s once, then finished", lambda r: r.retried and not r.killed),
        ("exit 2 E001 not UTF-8 (no position)", lambda r: r.rc == 2 and "error[E001]" in r.err and "UTF-8" in r.err),
    ]
    print("| | parse | full run | all |")
    print("|---|---|---|---|")
    for name, pred in rows:
        print(f"| {name} | {count(pred)} |")
    secs = " | ".join(f"{max((r.seconds for r in rs), default=0):.2f}" for rs in stages.values())
    mean = " | ".join(f"{sum(r.seconds for r in rs) / max(1, len(rs)):.3f}" for rs in stages.values())
    print(f"| max seconds | {secs} |")
    cpus = " | ".join(f"{max((r.cpu for r in rs), default=0):.2f}" for rs in stages.values())
    print(f"| max CPU seconds | {cpus} |")
    print(f"| mean seconds | {mean} |")
    print(f"\nfailing cases: {failing} of {n_cases} (written to {args.failures})\n")
    if signatures:
        print("| failure class | cases | smallest example |")
        print("|---|---|---|")
        for sig, k in signatures.most_common():
            print(f"| {sig.replace('|', '/')} | {k} | {examples[sig][1]} |")


# ---------------------------------------------------------------------------------------------
# Shrinking a failing case: delete chunks of the mutated file while the failure class stays.


def reduce_case(args) -> int:
    d = Path(args.reduce)
    meta = json.loads((d / "meta.json").read_text())
    target = meta["mutated"]
    want = {r["signature"] for r in meta["runs"] if r["signature"]}
    root = Path(tempfile.mkdtemp(prefix="nnsynth-reduce-"))
    pool = Pool(1, root, args.limit, args.max_rss)
    files = {"model": (d / MODEL_NAME).read_bytes(), "spec": (d / SPEC_NAME).read_bytes()}

    def fails(data: bytes) -> bool:
        case = Case(0, target, "", "", data if target == "model" else files["model"],
                    data if target == "spec" else files["spec"], [])
        got = []

        def on_result(_, run):
            home = pool.slots[0].home
            check_run(run, {str(home / MODEL_NAME): case.model, str(home / SPEC_NAME): case.spec}, args.limit)
            got.append(run.signature)

        pool.run_all([(0, stage, lambda home, stage=stage: dict(jobs_of(case, home))[stage])
                      for stage in ("parse", "full")], on_result)
        return bool(want & set(got))

    data = files[target]
    try:
        if not fails(data):
            print("the case does not fail the same way any more")
            return 1
        deadline = time.perf_counter() + args.reduce_seconds
        chunk = max(1, len(data) // 2)
        while chunk >= 1 and time.perf_counter() < deadline:
            i, changed = 0, False
            while i < len(data) and time.perf_counter() < deadline:
                candidate = data[:i] + data[i + chunk:]
                if candidate and fails(candidate):
                    data, changed = candidate, True
                else:
                    i += chunk
            if not changed:
                chunk //= 2
    finally:
        pool.close()
        shutil.rmtree(root, ignore_errors=True)
    name = MODEL_NAME if target == "model" else SPEC_NAME
    (d / f"reduced-{name}").write_bytes(data)
    print(f"{d / ('reduced-' + name)} ({len(data)} bytes; {', '.join(sorted(want))}):")
    print(repr(data.decode("utf-8", "backslashreplace")))
    return 0


# ---------------------------------------------------------------------------------------------
# Valid pairs (--valid): tiny models and specs that are correct by construction, run end to end
# (the synthesis, the certificate, then verify on it). Each generator takes the case's rng.

VALID_FUNCTIONS = ["sin", "cos", "tan", "exp", "log", "sqrt", "abs", "tanh", "min", "max", "clip", "atan2", "mod"]
STATE_NAMES = [["x1", "x2", "x3"], ["p", "v", "th"], ["x", "y", "z"], ["pos", "vel", "ang"], ["s_1", "s_2", "s_3"]]
INPUT_NAMES = [["u1", "u2"], ["a", "w"], ["f", "tq"], ["u", "v2"]]
REGION_NAMES = ["goal", "obst", "safe", "zone", "home", "w1", "mid", "b2"]
GP_NAME, VALID_EXPERT_NAME = "error.csv", "expert.csv"


def _fmt(v: float) -> str:
    """A float as a short decimal literal (never '-0', never an exponent a region bound cannot take)."""
    s = f"{v:.10g}"
    if "e" in s:
        s = f"{v:.12f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


@dataclass
class Axis:
    name: str
    lo: float
    hi: float
    n: int  # cells of a state, points of an input
    periodic: bool = False

    @property
    def width(self) -> float:  # a state's cell width
        return (self.hi - self.lo) / self.n

    def edge(self, k: int) -> float:
        return self.lo + k * self.width


class _Gen:
    """The random pieces of one valid pair; every draw goes through self.rng (case i: --seed and i)."""

    def __init__(self, rng: random.Random) -> None:
        self.rng = rng
        self.states: list[Axis] = []
        self.inputs: list[Axis] = []
        self.consts: dict[str, float] = {}  # name -> value (all positive: usable as divisors)
        self.functions: set[str] = set()

    # --- expressions (dynamics, cost) ------------------------------------------------------
    def atom(self) -> str:
        r = self.rng.random()
        names = [a.name for a in self.states + self.inputs]
        if r < 0.55:
            return self.rng.choice(names)
        if r < 0.7 and self.consts:
            return self.rng.choice(list(self.consts))
        return self.rng.choice(["0.5", "2", "1.5", "0.25", "3", ".5", "1e-1", "0.75", "1"])

    def constant(self) -> str:
        """A constant argument: a number, a declared constant, or a function of numbers."""
        r = self.rng.random()
        if r < 0.5:
            return self.rng.choice(["0.5", "2", "1", "0.3", "1.5", "10", "0.25"])
        if r < 0.75 and self.consts:
            return self.rng.choice(list(self.consts))
        return self.rng.choice(["pi / 4", "sqrt(2)", "log(3)", "exp(-1)", "mod(7, 3)", "atan2(1, 2)", "tanh(1)",
                                "abs(-0.5)", "min(1, 2)", "max(0.2, 0.1)", "clip(3, 0, 1)", "cos(0)", "tan(0.5)",
                                "sin(1)", "2 ^ -1"])

    def arg(self, depth: int) -> str:
        """A function argument: varying (an expression of states and inputs) or constant."""
        return self.constant() if self.rng.random() < 0.3 else self.expr(depth)

    def bounded(self, depth: int) -> str:
        """An expression of magnitude at most about 1.6."""
        a = self.arg(depth)
        return self.use(self.rng.choice([f"tanh({a})", f"sin({a})", f"cos({a})", f"0.5 * tanh({a})",
                                         f"atan2({a}, {self.arg(depth)}) / 2", f"clip({a}, -1, 1)",
                                         "0.5", "-0.25"]))

    def positive(self, depth: int) -> str:
        """An expression bounded away from 0 from above (a divisor, the argument of log)."""
        c = self.rng.random()
        if c < 0.25:
            return self.rng.choice(["2", "3", "0.5", "1.5", "4"] + [k for k, v in self.consts.items() if v > 0.1])
        if c < 0.45:  # an input shifted above 0: mod(10, u1 + 3) and the like
            u = self.rng.choice(self.inputs)
            return f"{u.name} + {_fmt(abs(u.lo) + abs(u.hi) + 1)}"
        a = self.arg(depth)
        return self.use(self.rng.choice([f"abs({a}) + 1", f"2 + cos({a})", f"3 + tanh({a})", f"1 + ({a}) ^ 2",
                                         f"exp(tanh({a}))", f"2 + sin({a})", f"sqrt(1 + ({a}) ^ 2)"]))

    def use(self, text: str) -> str:
        self.functions.update(f for f in VALID_FUNCTIONS if f + "(" in text)
        return text

    def expr(self, depth: int) -> str:
        rng = self.rng
        if depth <= 0 or rng.random() < 0.25:
            return self.atom()
        d = depth - 1
        kind = rng.choice(VALID_FUNCTIONS * 2 + ["+", "-", "*", "/", "^", "neg", "+", "*"])
        if kind in ("sin", "cos", "tanh", "abs"):
            out = f"{kind}({self.arg(d)})"
        elif kind == "tan":
            out = "tan(" + rng.choice([f"0.5 * {self.bounded(d)}", "0.3", "-1.2", f"0.9 * tanh({self.arg(d)})"]) + ")"
        elif kind == "exp":
            out = "exp(" + rng.choice([f"-abs({self.arg(d)})", f"0.5 * {self.bounded(d)}", f"-({self.arg(d)}) ^ 2",
                                       "-0.5", "1"]) + ")"
        elif kind == "log":
            out = f"log({self.positive(d)})"
        elif kind == "sqrt":
            out = "sqrt(" + rng.choice([f"abs({self.arg(d)})", self.positive(d), f"({self.arg(d)}) ^ 2", "2"]) + ")"
        elif kind == "atan2":
            out = f"atan2({self.arg(d)}, {self.arg(d)})"
        elif kind == "mod":
            first = rng.choice(["10", "7.5", self.constant(), self.arg(d), self.arg(d)])
            out = f"mod({first}, {self.positive(d)})"
        elif kind in ("min", "max"):
            out = f"{kind}({self.arg(d)}, {self.arg(d)})"
        elif kind == "clip":
            lo, hi = rng.choice([("-1", "1"), ("0", "2"), ("-0.5", "0.5")]) if rng.random() < 0.6 else (
                self.arg(d), self.arg(d))
            out = f"clip({self.arg(d)}, {lo}, {hi})"
        elif kind == "/":
            out = f"({self.expr(d)}) / ({self.positive(d)})"
        elif kind == "^":
            out = rng.choice([f"({self.expr(d)}) ^ 2", f"({self.atom()}) ^ 3", f"2 ^ {self.bounded(d)}",
                              f"(abs({self.arg(d)}) + 1) ^ 0.5", f"({self.positive(d)}) ^ ({self.bounded(d)})",
                              "1.5 ^ 2"])
        elif kind == "neg":
            out = f"-{self.atom()}" if rng.random() < 0.5 else f"-({self.expr(d)})"
        else:
            out = f"{self.expr(d)} {kind} {self.expr(d)}"
        return self.use(out)

    # --- the model ----------------------------------------------------------------------
    def state_axes(self) -> list[str]:
        rng = self.rng
        n = rng.choice([1, 1, 2, 2, 2, 3])
        names = rng.choice(STATE_NAMES)[:n]
        if n == 1:
            cells = [rng.choice([2, 3, 4, 5, 6, 8, 10, 12, 16])]
        elif n == 2:
            c1 = rng.choice([2, 3, 4, 5, 6, 8])
            cells = [c1, rng.choice([c for c in (2, 3, 4, 5, 6, 8) if c1 * c <= 64])]
        else:
            cells = [rng.choice([2, 3, 4]) for _ in range(3)]
        lines = []
        for name, k in zip(names, cells):
            if rng.random() < 0.2:  # an angle, or another wrapping dimension
                form = rng.choice(["pi", "2pi", "deg", "unit"])
                if form == "deg" and 360 % k == 0:
                    axis = Axis(name, 0.0, 360.0, k, True)
                    lines.append(f"state {name} in [0, 360] step {360 // k} periodic")
                elif form == "2pi":
                    axis = Axis(name, 0.0, 2 * math.pi, k, True)
                    lines.append(f"state {name} in [0, 2 * pi] cells {k} periodic")
                elif form == "unit":
                    axis = Axis(name, -1.0, 1.0, k, True)
                    lines.append(f"state {name} in [-1, 1] cells {k} periodic")
                else:
                    axis = Axis(name, -math.pi, math.pi, k, True)
                    lines.append(f"state {name} in [-pi, pi] cells {k} periodic")
            elif rng.random() < 0.5:
                step = rng.choice([0.25, 0.5, 1, 2])
                lo = rng.choice([-2, -1, 0, 0, 0.5, 1, -0.5])
                hi = lo + k * step
                axis = Axis(name, lo, hi, k)
                grid = f"step {_fmt(step)}" if rng.random() < 0.8 else f"step {_fmt(hi - lo)} / {k}"
                lines.append(f"state {name} in [{_fmt(lo)}, {_fmt(hi)}] {grid}")
            else:
                lo = rng.choice([-3, -1, 0, 0, 0.5, -2.5])
                hi = lo + rng.choice([1, 2, 3, 4, 2.5, 5])
                axis = Axis(name, lo, hi, k)
                count = str(k) if rng.random() < 0.85 else f"2 * {k // 2}" if k % 2 == 0 else f"{k} + 0"
                lines.append(f"state {name} in [{_fmt(lo)}, {_fmt(hi)}] cells {count}")
            self.states.append(axis)
        return lines

    def input_axes(self) -> list[str]:
        rng = self.rng
        n = rng.choice([1, 1, 2])
        names = rng.choice(INPUT_NAMES)[:n]
        points = [rng.choice([2, 3, 4, 5, 6, 7, 9])] if n == 1 else rng.choice([[2, 2], [2, 3], [3, 3], [3, 2],
                                                                               [2, 4], [4, 2]])
        lines = []
        for name, k in zip(names, points):
            lo, hi = rng.choice([(-1, 1), (-2, 2), (0, 1), (-0.5, 0.5), (0, 2), (-1, 0)])
            self.inputs.append(Axis(name, lo, hi, k))
            step = (hi - lo) / (k - 1)
            if rng.random() < 0.5:
                grid = f"points {k}"
            elif _fmt(step) == f"{step:.3g}":
                grid = f"step {_fmt(step)}"
            else:
                grid = f"step {_fmt(hi - lo)} / {k - 1}"
            lines.append(f"input {name} in [{_fmt(lo)}, {_fmt(hi)}] {grid}")
        return lines

    def constants(self) -> list[str]:
        lines = []
        for k in range(self.rng.choice([0, 0, 1, 2, 3])):
            name = ["gain", "k", "dt", "c0"][k]
            if k and self.rng.random() < 0.5:  # a constant of an earlier constant and functions of numbers
                prev = list(self.consts)[-1]
                text, value = self.rng.choice([
                    (f"sqrt(2) * {prev} / 2", math.sqrt(2) * self.consts[prev] / 2),
                    (f"{prev} + mod(7, 3) * 0.1", self.consts[prev] + 0.1),
                    (f"clip({prev}, 0.1, 1) + pi / 10", min(max(self.consts[prev], 0.1), 1) + math.pi / 10),
                    (f"abs(-{prev}) * exp(0)", self.consts[prev]),
                    (f"max({prev}, 0.2) ^ 2", max(self.consts[prev], 0.2) ** 2)])
            else:
                text, value = self.rng.choice([("0.5", 0.5), ("2", 2.0), ("1e-1", 0.1), ("pi / 8", math.pi / 8),
                                               ("log(2)", math.log(2)), ("atan2(1, 1)", math.pi / 4),
                                               ("tanh(1) + tan(0.2)", math.tanh(1) + math.tan(0.2))])
            self.consts[name] = value
            lines.append(f"const {name} = {text}" + self.rng.choice(["", "", "   # a constant"]))
        return lines

    def dynamics(self) -> list[str]:
        rng = self.rng
        eqs = []
        unused = [u.name for u in self.inputs]
        for i, s in enumerate(self.states):
            scale = _fmt(rng.choice([0.25, 0.5, 1]) * s.width)
            parts = [s.name] if rng.random() < 0.85 else []
            last = i == len(self.states) - 1
            mine = [u for u in unused if last or rng.random() < 0.6]  # every input used (W201 otherwise)
            for u in mine:
                unused.remove(u)
                coef = rng.choice([scale, scale, self.rng.choice(list(self.consts)) if self.consts else scale])
                parts.append(f"{coef} * {u}")
            if not mine and rng.random() < 0.5:
                parts.append(f"{scale} * {rng.choice(self.inputs).name}")
            if rng.random() < 0.85 or not parts:
                parts.append(f"{_fmt(rng.choice([0.1, 0.2, 0.5]) * s.width)} * ({self.expr(rng.choice([1, 2, 3]))})")
            eqs.append(f"  {s.name}' = " + " + ".join(parts))
        return ["dynamics {", *eqs, "}"]

    def noise(self) -> list[str]:
        rng = self.rng
        stds = [rng.choice([0.3, 0.5, 0.8, 1.0]) * s.width for s in self.states]
        if rng.random() < 0.5:
            stds = [stds[0]] * len(stds)
        kind = rng.choice(["std", "variance"])
        values = [v if kind == "std" else v * v for v in stds]
        if len(set(values)) == 1 and rng.random() < 0.6:
            text = _fmt(values[0]) if rng.random() < 0.8 else f"sqrt({_fmt(values[0] ** 2)})"
        else:
            text = "[" + ", ".join(_fmt(v) for v in values) + "]"
        lines = [f"noise gaussian {kind} {text}"]
        c = rng.random()
        if c < 0.35:
            lines.append(f"cutoff probability {rng.choice(['1e-3', '1e-2', '0.05', '1e-6', '0.001'])}")
        elif c < 0.7:
            radii = [rng.choice([2, 3, 4]) * v for v in stds]
            lines.append("cutoff radius " + (_fmt(max(radii)) if rng.random() < 0.5 else
                                             "[" + ", ".join(_fmt(r) for r in radii) + "]"))
        return lines

    def cost(self) -> list[str]:
        rng = self.rng
        terms = []
        for _ in range(rng.choice([1, 1, 2, 3])):
            c = rng.random()
            if c < 0.35:
                terms.append(f"{rng.choice(self.inputs).name}^2")
            elif c < 0.55:
                s = rng.choice(self.states)
                terms.append(f"abs({s.name} - {_fmt((s.lo + s.hi) / 2)})")
            elif c < 0.65:
                terms.append(rng.choice(["1", "0.5"]))  # a constant cost (the same from every cell)
            else:
                terms.append(f"0.1 * {self.expr(2)}")
        line = "cost " + " + ".join(terms)
        if rng.random() < 0.4:
            line += f" tolerance {rng.choice(['0', '0.01', '0.1', '0.5', '1e-6'])}"
        return [line]

    def gp_csv(self) -> bytes:
        rng = self.rng
        cols = [a.name for a in self.states + self.inputs] + [f"g_{s.name}" for s in self.states]
        rows = [",".join(cols)]
        for _ in range(rng.choice([6, 8, 12, 16])):
            z = [rng.uniform(a.lo, a.hi) for a in self.states + self.inputs]
            g = [0.1 * s.width * math.sin(z[i] * 3 / (s.hi - s.lo)) + rng.gauss(0, 0.01 * s.width)
                 for i, s in enumerate(self.states)]
            rows.append(",".join(f"{v:.5f}" for v in z + g))
        return ("\n".join(rows) + "\n").encode()

    def expert_csv(self) -> bytes:
        rng = self.rng
        rows = ["traj,t," + ",".join(a.name for a in self.states + self.inputs)]
        for traj in range(rng.choice([1, 2, 3])):
            x = [rng.uniform(s.lo, s.hi) for s in self.states]
            for t in range(rng.choice([3, 4, 5])):
                u = [a.lo + rng.randrange(a.n) * (a.hi - a.lo) / (a.n - 1) for a in self.inputs]
                rows.append(f"{traj},{t}," + ",".join(f"{v:.4f}" for v in x + u))
                x = [min(max(v + rng.uniform(-0.5, 0.5) * s.width, s.lo), s.hi) for v, s in zip(x, self.states)]
        return ("\n".join(rows) + "\n").encode()

    def guide(self, with_expert: bool) -> tuple[list[str], set[str]]:
        rng = self.rng
        entries = {}
        if with_expert:
            entries["expert"] = f'"{VALID_EXPERT_NAME}"'
        for key, values in [("hidden", ["[4, 4]", "[8]", "[4]", "[6, 3]"]), ("epochs", ["1", "2", "3"]),
                            ("batch_size", ["4", "8", "16"]), ("local_actions", ["1", "2", "3"]),
                            ("iterations", ["1", "2"]), ("learning_rate", ["1e-3", "3e-3", "0.01"]),
                            ("seed", ["0", "1", "7"]), ("lift_epochs", ["2", "5"]),
                            ("update", ["imitation", "rl"]), ("rl_steps", ["2", "3"]), ("rl_samples", ["16", "32"])]:
            if rng.random() < 0.7:
                entries[key] = rng.choice(values)
        return ["guide {", *(f"  {k} {v}" for k, v in entries.items()), "}"], set(entries)

    # --- the spec -----------------------------------------------------------------------
    def region(self, name: str) -> str:
        rng = self.rng
        constraints = []
        c = rng.random()
        if c < 0.65 or len(self.states) == 1 and c < 0.8:  # a box over some states
            for s in rng.sample(self.states, rng.randint(1, len(self.states))):
                span = rng.randint(1, max(1, s.n // 2))
                i = rng.randrange(s.n - span + 1)
                lo, hi = s.edge(i), s.edge(i + span)
                if rng.random() < 0.2:  # not aligned with the cells (W303)
                    lo, hi = lo + s.width / 3, hi - s.width / 4
                digits = 4 if s.periodic else 10
                lo_t, hi_t = _fmt(round(lo, digits)), _fmt(round(hi, digits))
                if float(lo_t) < float(hi_t):
                    constraints.append(f"{s.name} in [{lo_t}, {hi_t}]")
        if not constraints or rng.random() < 0.35:  # an affine constraint through an interior point
            dims = rng.sample(self.states, rng.randint(1, min(2, len(self.states))))
            coefs = [rng.choice([1, -1, 2, 0.5, -0.5]) for _ in dims]
            point = [rng.uniform(s.lo + 0.3 * (s.hi - s.lo), s.hi - 0.3 * (s.hi - s.lo)) for s in dims]
            bound = sum(a * p for a, p in zip(coefs, point))
            op = rng.choice(["<=", ">=", "<", ">"])
            lhs = " + ".join(f"{_fmt(a)} * {s.name}" if rng.random() < 0.7 else f"{s.name} * {_fmt(a)}"
                             for a, s in zip(coefs, dims)).replace("+ -", "- ")
            form = rng.random()
            if form < 0.15:
                text = f"{lhs} - {_fmt(round(bound, 4))} {op} 0"
            elif form < 0.25:  # the bound on the left (a function of numbers, folded), the comparison flipped
                flipped = {"<=": ">=", ">=": "<=", "<": ">", ">": "<"}[op]
                text = f"{_fmt(round(bound / math.sqrt(2), 4))} * sqrt(2) {flipped} {lhs}"
            else:
                text = f"{lhs} {op} {_fmt(round(bound, 4))}"
            constraints.append(text)
        return f"region {name} = " + rng.choice([" & ", " && "]).join(constraints)

    def formula(self, atoms: list[str], budget: int, unbounded: bool, size: int) -> tuple[str, int, bool]:
        """(text, bounded depth, uses an unbounded operator); the depth at most budget."""
        rng = self.rng
        if size <= 1 or rng.random() < 0.2:
            leaf = rng.choice(atoms * 4 + ["true", "false"])
            return leaf, 0, False
        ops = ["!", "&", "|", "->", "<->"] + ["X", "F", "G", "U", "R", "W"] * 2
        op = rng.choice(ops)
        if op == "X" and budget == 0:  # F[0,0], U[0,0] ... still fit
            op = rng.choice(["!", "&", "|", "->", "<->"])
        if op == "!":
            f, d, u = self.formula(atoms, budget, unbounded, size - 1)
            return rng.choice(["!", "~"]) + self._wrap(f), d, u
        if op in ("&", "|", "->", "<->"):
            f, d1, u1 = self.formula(atoms, budget, unbounded, size // 2)
            g, d2, u2 = self.formula(atoms, budget, unbounded, size - size // 2)
            spelled = {"&": ["&", "&&"], "|": ["|", "||"], "->": ["->", "=>"], "<->": ["<->", "<=>"]}[op]
            return f"{self._wrap(f)} {rng.choice(spelled)} {self._wrap(g)}", max(d1, d2), u1 or u2
        free = unbounded and rng.random() < 0.4 and op != "X"
        if op == "X":
            k = rng.randint(1, min(budget, 3))
            f, d, u = self.formula(atoms, budget - k, unbounded, size - 1)
            head = "X " * k if rng.random() < 0.5 else (f"X[{k}] " if k > 1 or rng.random() < 0.5 else "X[!] ")
            return head + self._wrap(f), d + k, u
        if free:
            bounds, b = "", 0
        else:
            b = rng.randint(0, budget)
            a = rng.randint(0, b)
            bounds = rng.choice([f"[{a},{b}]", f"[{a}:{b}]", f"[{a}, {b}]"]) if a or rng.random() < 0.7 else f"<={b}"
        if op in ("F", "G"):
            f, d, u = self.formula(atoms, budget - b, unbounded, size - 1)
            return f"{op}{bounds} {self._wrap(f)}", d + b, u or free
        f, d1, u1 = self.formula(atoms, budget - b, unbounded, size // 2)
        g, d2, u2 = self.formula(atoms, budget - b, unbounded, size - size // 2)
        return f"{self._wrap(f)} {op}{bounds} {self._wrap(g)}", max(d1, d2) + b, u1 or u2 or free

    @staticmethod
    def _wrap(f: str) -> str:
        return f if re.fullmatch(r"[A-Za-z_0-9]+", f) else f"({f})"


@dataclass
class ValidCase:
    index: int
    model: bytes
    spec: bytes
    data: dict[str, bytes]  # files beside the model: the GP error data, the expert trajectories
    options: list[str]  # the run's options besides --mc 200 --refine 1 --out DIR --max-memory 512M
    features: list[str]  # what the pair covers (counted in the summary)

    @property
    def label(self) -> str:
        return " ".join(self.features)


def make_valid_case(seed: int, index: int) -> ValidCase:
    """A valid tiny model and spec (at most 64 cells, 9 inputs, horizon 6) and how to run them;
    deterministic in (seed, index)."""
    rng = random.Random(f"nnsynth-fuzz-valid:{seed}:{index}")
    g = _Gen(rng)
    features = []
    consts = g.constants()
    states = g.state_axes()
    inputs = g.input_axes()
    blocks = [states, inputs, g.dynamics(), g.noise()]
    features.append(f"{len(g.states)}d")
    features += ["periodic"] * any(s.periodic for s in g.states)
    features.append("step" if any(" step " in line and line.startswith("state") for line in states) else "cells")
    features += ["cells"] * (features[-1] == "step" and any(" cells " in line for line in states))
    features.append(f"{len(g.inputs)}u")
    features += ["consts"] * bool(consts)
    noise = blocks[-1]
    features.append("variance" if "variance" in noise[0] else "std")
    features += ["cutoff-probability"] * any("cutoff probability" in line for line in noise)
    features += ["cutoff-radius"] * any("cutoff radius" in line for line in noise)
    data: dict[str, bytes] = {}
    cost = rng.random() < 0.4
    if cost:
        blocks.append(g.cost())
        features.append("cost" + ("-tolerance" if "tolerance" in blocks[-1][0] else ""))
    if rng.random() < 0.2:
        blocks.append([f'error gp "{GP_NAME}"'])
        data[GP_NAME] = g.gp_csv()
        features.append("gp")
    expert = rng.random() < 0.35
    if expert:
        data[VALID_EXPERT_NAME] = g.expert_csv()
    guide_keys: set[str] = set()
    if rng.random() < 0.4:
        block, guide_keys = g.guide(expert and rng.random() < 0.8)
        blocks.append(block)
        features.append("guide")
    if rng.random() < 0.25:
        rng.shuffle(blocks)
    header = rng.choice(["", "# a generated valid model\n"]) + f"model m{index}\n"
    model = header + "\n".join(consts + [line for b in blocks for line in b]) + "\n"
    features += sorted(g.functions)

    # the spec
    names = rng.sample(REGION_NAMES, rng.choice([1, 1, 2, 2, 3]))
    items = [[g.region(r) for r in names]]
    horizon = 0 if rng.random() < 0.05 else rng.randint(1, 6)
    depth0 = rng.random() < 0.12
    if depth0:
        text = rng.choice([names[0], "true", "false", f"!{names[0]}", " & ".join(names), f"{names[0]} -> {names[-1]}",
                           " | ".join(names)])
        depth, unbounded = 0, False
        features.append("depth-0")
    else:
        text, depth, unbounded = g.formula(names, horizon, rng.random() < 0.5, rng.choice([2, 3, 4, 5, 6]))
    features += [f"op:{op}" for op in ("F", "G", "X", "U", "R", "W") if re.search(rf"\b{op}\b|\b{op}[\[<]", text)]
    features += ["unbounded"] * unbounded
    if unbounded or rng.random() < 0.6:  # else the horizon is the formula's depth
        items.append([f"horizon {horizon}"])
        features.append("horizon")
    if rng.random() < 0.5:
        r = names
        items.append(["init " + rng.choice([f"!{r[0]}", r[0], " | ".join(r), " & ".join(f"!{x}" for x in r), "true",
                                            f"!({' & '.join(r)})"])])
        features.append("init")
    items.append([f"require {text}"])
    p = rng.choice(["0", "0.05", "0.2", "0.5", ".5", "0.7", "0.9", "0.99", "1", "5e-1"])
    everywhere = rng.random() < 0.3
    items.append([f"probability >= {p}" + " everywhere" * everywhere])
    features += ["everywhere"] * everywhere
    if rng.random() < 0.25:
        rng.shuffle(items)
    spec = "\n".join(line for item in items for line in item) + "\n"

    # how to run it
    options = []
    mode = rng.choice(["exhaustive", "exhaustive", "auto", "auto", "guided", "guided", "-e"])
    options += ["-e"] if mode == "-e" else ["--mode", mode]
    features.append("mode:" + ("exhaustive" if mode == "-e" else mode))
    if mode in ("guided", "auto"):  # small networks and few rounds, whatever the guide block leaves out
        small = {"hidden": ["--hidden", "4,4"], "epochs": ["--epochs", "2"], "iterations": ["--iterations", "1"],
                 "lift_epochs": ["--lift-epochs", "5"], "local_actions": ["--local-actions", "2"],
                 "batch_size": ["--batch-size", "16"], "rl_steps": ["--rl-steps", "2"],
                 "rl_samples": ["--rl-samples", "16"]}
        for key, opt in small.items():
            if key not in guide_keys:
                options += opt
        if expert and "expert" not in guide_keys and rng.random() < 0.7:
            options += ["--expert", VALID_EXPERT_NAME]
        if rng.random() < 0.2:
            options += ["--update", rng.choice(["imitation", "rl"])]
    if rng.random() < 0.25:
        options += ["--objective", "robust"]
        features.append("robust")
        if cost:
            options += ["--cost", "off"]  # the robust objective weighs no cost (E011 otherwise)
    elif cost:
        c = rng.random()
        if c < 0.35:
            options += ["--cost", "constrained"]
            features.append("cost-constrained")
        elif c < 0.45:
            options += ["--cost", "off"]
        elif c < 0.55:
            options += ["--cost-tolerance", "0.05"]
    if rng.random() < 0.5:
        options.append("--no-report")
    else:
        features.append("report")
    options += rng.choice([[], [], ["--quiet"], ["--json"], ["-q"]])
    if rng.random() < 0.2:
        options += ["--mc-seed", str(rng.randrange(100))]
    return ValidCase(index, model.encode(), spec.encode(), data, options, features)


VALID_FIXED = ["--mc", "200", "--refine", "1", "--max-memory", FULL_RUN_MEMORY]


def valid_job(case: ValidCase, home: Path) -> tuple:
    """The worker's job for a valid pair: the files, the run's argv, its --out, verify's argv."""
    model, spec, out_dir = str(home / MODEL_NAME), str(home / SPEC_NAME), str(home / "out")
    files = {model: case.model, spec: case.spec, **{str(home / k): v for k, v in case.data.items()}}
    for stale in (GP_NAME, VALID_EXPERT_NAME):  # a file of an earlier case must not stand in for a missing one
        if stale not in case.data and (home / stale).exists():
            (home / stale).unlink()
    run = [model, spec, *VALID_FIXED, "--out", out_dir, *case.options]
    return files, run, out_dir, ["verify", str(Path(out_dir) / "certificate.json"), "--json"]


def run_verify_after(main, run_rc: int | None, out_dir: str, verify_argv: list[str] | None, stdout: str) -> dict:
    """In the worker, after a valid pair's run: what it wrote, and verify on its certificate."""
    import contextlib
    import io
    import traceback

    cert = Path(out_dir) / "certificate.json"
    extra = {"out": stdout[-200_000:], "written": sorted(p.name for p in Path(out_dir).glob("*"))
             if Path(out_dir).is_dir() else []}
    if verify_argv is None or run_rc not in (0, 1) or not cert.is_file():
        return extra
    out, err, stray = io.StringIO(), io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    try:
        with contextlib.redirect_stdout(stray), contextlib.redirect_stderr(stray):
            rc = main(verify_argv, out=out, err=err)
    except BaseException:  # noqa: BLE001 - an exception escaping main is a finding
        rc = None
        err.write("escaped main(): " + traceback.format_exc())
    extra.update(verify_rc=rc, verify_out=out.getvalue()[-200_000:], verify_err=err.getvalue()[-200_000:],
                 verify_stray=stray.getvalue()[-20_000:], verify_seconds=time.perf_counter() - t0)
    return extra


def check_valid(run: Run, case: ValidCase, files: dict[str, bytes], limit: float) -> None:
    """The oracle of a valid pair: run.problems and run.signature (None when the pair is fine)."""
    extra = run.extra
    out = extra.get("out", "")
    if "Traceback" in out or "internal error" in out:  # check_run looks at standard error only
        run.err += "\n--- standard output ---\n" + out
    check_run(run, files, limit)
    if run.rc == 2 and not run.killed:  # an error located in what the run wrote itself is no input error
        m = next((m for m in map(HEADER.fullmatch, run.err.split("\n")) if m and m["sev"] == "error"), None)
        if m and Path(m["path"]).parent.name == "out":
            run.problems.append(f"exit 2 on a file the run wrote: {m['code']} {Path(m['path']).name}: {m['msg'][:200]}")
            run.signature = run.signature or f"exit 2 on the run's own {Path(m['path']).name}: {m['code']} " + _norm(
                m["msg"].split(": ", 1)[-1], 60)
    if run.killed or run.rc not in (0, 1):
        return
    if "certificate.json" not in extra.get("written", []):
        run.problems.append(f"exit {run.rc} without a certificate")
        run.signature = run.signature or f"exit {run.rc} without a certificate"
        return
    if "--json" in case.options:
        try:
            summary = json.loads(out)
            if summary.get("certified") != (run.rc == 0):
                run.problems.append(f"--json says certified {summary.get('certified')} on exit {run.rc}")
                run.signature = run.signature or "the run's JSON verdict differs from its exit code"
        except ValueError:
            run.problems.append("--json printed no JSON object")
            run.signature = run.signature or "--json printed no JSON object"
    v_rc, v_err = extra.get("verify_rc"), extra.get("verify_err", "")
    if v_rc is None or v_rc == 3 or "Traceback" in v_err or "internal error" in v_err:
        run.problems.append("verify: internal error")
        m = re.search(r"internal error: (.*)", v_err)
        last = m.group(1) if m else (v_err.strip().splitlines() or ["?"])[-1]
        run.signature = run.signature or f"verify: internal error: {_norm(last)}"
        return
    if v_rc == 2:
        first = next((line for line in v_err.split("\n") if "error[" in line), v_err.strip()[:200])
        run.problems.append(f"verify refused an honest certificate (exit 2): {first}")
        run.signature = run.signature or f"verify exit 2 on an honest certificate: {_norm(first, 70)}"
        return
    try:
        report = json.loads(extra.get("verify_out", ""))
    except ValueError:
        run.problems.append("verify --json printed no JSON object")
        run.signature = run.signature or "verify --json printed no JSON object"
        return
    failed = [c["name"] for c in report.get("checks", []) if not c.get("ok")]
    if not report.get("ok") or failed:
        details = "; ".join(f"{c['name']}: {c.get('detail', '')}" for c in report.get("checks", []) if not c.get("ok"))
        run.problems.append(f"verify refused an honest certificate: {details[:500]}")
        run.signature = run.signature or "verify refused an honest certificate: failed " + ", ".join(
            re.sub(r"\d+", "N", n) for n in dict.fromkeys(failed))
    elif report.get("certified") != (run.rc == 0) or v_rc != run.rc:
        run.problems.append(f"verify says certified {report.get('certified')} (exit {v_rc}); the run exited {run.rc}")
        run.signature = run.signature or "verify's verdict differs from the run's"


def run_valid_pair(case: ValidCase, home: Path, limit: float = 60.0) -> Run:
    """One valid pair in this process, through the campaign's oracle: the run, verify on its certificate,
    check_valid (tests/test_fuzz.py runs a few this way; the campaign runs them in its workers)."""
    import io

    from nnsynth_spec.cli import main

    files, argv, out_dir, verify_argv = valid_job(case, home)
    for name, data in files.items():
        Path(name).write_bytes(data)
    shutil.rmtree(out_dir, ignore_errors=True)
    out, err = io.StringIO(), io.StringIO()
    t0, c0 = time.perf_counter(), time.process_time()
    rc = main(argv, out=out, err=err)
    extra = run_verify_after(main, rc, out_dir, verify_argv, out.getvalue())
    run = Run(case.index, "pair", rc, time.perf_counter() - t0, time.process_time() - c0, err=err.getvalue(),
              extra=extra)
    check_valid(run, case, {files_path: data for files_path, data in files.items() if files_path in argv}, limit)
    return run

def write_valid_failure(folder: Path, case: ValidCase, run: Run, seed: int) -> Path:
    kind = "-".join(sorted({p.split(":")[0].split(" (")[0].replace(" ", "_") for p in run.problems}))
    d = folder / f"{case.index:05d}-{kind[:60]}"
    d.mkdir(parents=True, exist_ok=True)
    (d / MODEL_NAME).write_bytes(case.model)
    (d / SPEC_NAME).write_bytes(case.spec)
    for name, data in case.data.items():
        (d / name).write_bytes(data)
    x = run.extra
    (d / "run.err.txt").write_text(run.err + ("\n--- stray output ---\n" + run.stray if run.stray else ""),
                                   encoding="utf-8", errors="backslashreplace")
    (d / "run.out.txt").write_text(x.get("out", ""), encoding="utf-8", errors="backslashreplace")
    if "verify_rc" in x:
        (d / "verify.out.txt").write_text(x.get("verify_out", ""), encoding="utf-8", errors="backslashreplace")
        (d / "verify.err.txt").write_text(x.get("verify_err", "") + x.get("verify_stray", ""), encoding="utf-8",
                                          errors="backslashreplace")
    meta = {"mode": "valid", "seed": seed, "case": case.index, "features": case.features,
            "exit": run.rc, "verify_exit": x.get("verify_rc"), "seconds": round(run.seconds, 3),
            "cpu": round(run.cpu, 3), "retried": run.retried, "killed": run.killed, "problems": run.problems,
            "signature": run.signature,
            "reproduce": [f"python benchmarks/fuzz.py --valid --seed {seed} --only {case.index}",
                          " ".join(["nnsynth-check", MODEL_NAME, SPEC_NAME, *VALID_FIXED, "--out", "out",
                                    *case.options]),
                          "nnsynth-check verify out/certificate.json --json"]}
    (d / "meta.json").write_text(json.dumps(meta, indent=2))
    return d


def _exit2_cause(err: str) -> str:
    """The first error of an exit 2, its code and message with numbers and quotes folded."""
    for line in err.split("\n"):
        m = HEADER.fullmatch(line) or UNLOCATED.fullmatch(line)
        if m and m["sev"] == "error":
            return f"{m['code']} {_norm(m['msg'], 70)}"
    return "?"


def valid_campaign(args) -> int:
    stopping, root, failures_dir, indices = _start(args, "nnsynth-fuzz-valid-")
    cases: dict[int, ValidCase] = {}
    runs: list[Run] = []
    signatures: Counter = Counter()
    examples: dict[str, tuple[int, Path]] = {}
    exit2: Counter = Counter()
    exit2_example: dict[str, int] = {}
    coverage: Counter = Counter()
    t_start = time.perf_counter()
    progress_every = max(1, len(indices) // 20)

    def job_list():
        for i in indices:
            case = make_valid_case(args.seed, i)
            cases[i] = case
            yield i, "pair", (lambda home, case=case: valid_job(case, home))

    def on_result(i: int, run: Run) -> None:
        case = cases.pop(i)
        home_files = {}
        for s in pool.slots:
            home_files[str(s.home / MODEL_NAME)] = case.model
            home_files[str(s.home / SPEC_NAME)] = case.spec
        check_valid(run, case, home_files, args.limit)
        run.extra["label"] = case.label
        runs.append(run)
        coverage.update(case.features)
        if run.rc == 2 and not run.killed:
            cause = _exit2_cause(run.err)
            exit2[cause] += 1
            exit2_example.setdefault(cause, i)
        if args.only:
            print(f"--- case {i} ({case.label})\n--- {MODEL_NAME} ---\n{case.model.decode()}--- {SPEC_NAME} ---\n"
                  f"{case.spec.decode()}--- nnsynth-check {MODEL_NAME} {SPEC_NAME} {' '.join(VALID_FIXED)} "
                  f"--out out {' '.join(case.options)}: exit {run.rc}, {run.seconds:.2f} s, killed {run.killed}, "
                  f"verify exit {run.extra.get('verify_rc')}, problems {run.problems}\n{run.err}"
                  f"{run.extra.get('verify_err', '')}")
        if run.problems:
            d = write_valid_failure(failures_dir, case, run, args.seed)
            signatures[run.signature] += 1
            size = len(case.model) + len(case.spec)
            if run.signature not in examples or size < examples[run.signature][0]:
                examples[run.signature] = (size, d)
        if not args.only and len(runs) % progress_every == 0:
            print(f"# {len(runs)} pairs, {sum(1 for r in runs if r.problems)} failing, "
                  f"{time.perf_counter() - t_start:.0f} s", file=sys.stderr, flush=True)

    def stop() -> bool:
        if args.max_minutes and time.perf_counter() - t_start > 60 * args.max_minutes and not stopping:
            stopping.append(f"--max-minutes {args.max_minutes:g}")
        return bool(stopping)

    pool = Pool(args.workers, root, args.limit, args.max_rss, valid=True)
    try:
        pool.run_all(job_list(), on_result, stop)
    finally:
        pool.close()
        shutil.rmtree(root, ignore_errors=True)
    wall = time.perf_counter() - t_start
    args.package = pool.package
    if stopping:
        print(f"# stopped early ({stopping[0]}): {len(runs)} of {len(indices)} pairs done\n")
    print_valid_table(args, runs, signatures, examples, exit2, exit2_example, coverage, wall)
    return 1 if signatures else 0


def print_valid_table(args, runs, signatures, examples, exit2, exit2_example, coverage, wall) -> None:
    n = len(runs)
    print(f"# fuzz campaign --valid on {platform.node()}: {platform.machine()}, {args.workers} workers, seed "
          f"{args.seed}, {n} valid pairs, limit {args.limit:g} s per pair (run + verify), {wall:.0f} s wall; "
          f"nnsynth_spec from {args.package}\n")
    verified = [r for r in runs if "verify_rc" in r.extra]

    def count(pred, rs=runs):
        k = sum(1 for r in rs if pred(r))
        return f"{k}" + (f" ({100 * k / len(rs):.1f} %)" if rs and k else "")

    rows = [("pairs", count(lambda r: True), count(lambda r: True, verified))]
    for code in (0, 1, 2, 3):
        rows.append((f"exit {code}", count(lambda r, c=code: r.rc == c and not r.killed),
                     count(lambda r, c=code: r.extra.get("verify_rc") == c, verified)))
    rows += [
        ("other exit / escaped", count(lambda r: r.rc not in (0, 1, 2, 3) and not r.killed),
         count(lambda r: r.extra.get("verify_rc") not in (0, 1, 2, 3), verified)),
        ("internal errors (exit 3, traceback, 'internal error')",
         count(lambda r: "internal error" in r.problems), count(lambda r: "verify: internal error" in r.problems,
                                                                verified)),
        (f"over {args.limit:g} s (killed)", count(lambda r: r.killed == "time"), ""),
        ("over the memory limit (killed)", count(lambda r: r.killed == "memory"), ""),
        ("exit 2 without a code or a position", count(lambda r: any(p.startswith("exit 2 without")
                                                                    for p in r.problems)), ""),
        ("exit 2 on a file the run wrote (its certificate)",
         count(lambda r: any(p.startswith("exit 2 on a file") for p in r.problems)), ""),
        ("wrong quoted lines", count(lambda r: any(p.startswith("wrong quoted") for p in r.problems)), ""),
        ("exit 0/1 without a certificate", count(lambda r: any("without a certificate" in p for p in r.problems)), ""),
        ("honest certificates refused (verify exit 2 or a failed check)", "",
         count(lambda r: any(p.startswith("verify refused") for p in r.problems), verified)),
        ("verdict differs from the exit code (run: its --json; verify: the run's)",
         count(lambda r: any(p.startswith("--json") for p in r.problems)),
         count(lambda r: any(p.startswith("verify says") for p in r.problems), verified)),
        ("certified (run exit 0, verify certified)", count(lambda r: r.rc == 0 and not r.problems), ""),
    ]
    print("| | run | verify |")
    print("|---|---|---|")
    for name, a, b in rows:
        print(f"| {name} | {a} | {b} |")
    pair = [r.seconds for r in runs if not r.killed]
    vsec = [r.extra["verify_seconds"] for r in verified if "verify_seconds" in r.extra]
    print(f"| mean seconds per pair (run + verify) | {sum(pair) / max(1, len(pair)):.2f} | "
          f"{sum(vsec) / max(1, len(vsec)):.2f} (verify alone) |")
    print(f"| max seconds per pair | {max(pair, default=0):.2f} | {max(vsec, default=0):.2f} |")
    print(f"| max CPU seconds per pair | {max((r.cpu for r in runs), default=0):.2f} | |")
    slow = max(runs, key=lambda r: r.seconds, default=None)
    if slow is not None:
        print(f"| slowest pair | case {slow.case}: {slow.seconds:.2f} s ({slow.extra.get('label', '')}) | |")
    failing = sum(1 for r in runs if r.problems)
    print(f"\nfailing pairs: {failing} of {n} (written to {args.failures}); exit 2 (refused as input): "
          f"{sum(exit2.values())} of {n} ({100 * sum(exit2.values()) / max(1, n):.1f} %)\n")
    if exit2:
        print("| exit 2: first error | pairs | first case |")
        print("|---|---|---|")
        for cause, k in exit2.most_common():
            print(f"| {cause.replace('|', '/')} | {k} | {exit2_example[cause]} |")
        print()
    if signatures:
        print("| failure class | pairs | smallest example |")
        print("|---|---|---|")
        for sig, k in signatures.most_common():
            print(f"| {sig.replace('|', '/')} | {k} | {examples[sig][1]} |")
        print()
    print("coverage (pairs per feature): " + ", ".join(f"{f} {k}" for f, k in sorted(coverage.items())))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--count", type=int, default=None, help="mutated files (default 20000; --valid: pairs, 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the generation (default 0)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--limit", type=float, default=None,
                   help="wall-clock seconds per run (default 10; --valid: per pair, run and verify, 20)")
    p.add_argument("--max-rss", type=float, default=4.0, help="GiB a worker may use before it is killed (default 4)")
    p.add_argument("--failures", default="/tmp/fuzz-failures",
                   help="where failing cases go (default /tmp/fuzz-failures)")
    p.add_argument("--max-minutes", type=float, default=0,
                   help="stop starting runs after this many minutes and report what was done (default: no limit)")
    p.add_argument("--only", metavar="I,J", help="run only these case numbers and print their runs")
    p.add_argument("--reduce", metavar="DIR", help="shrink the failing case in DIR (writes reduced-case.*)")
    p.add_argument("--reduce-seconds", type=float, default=120, help="time budget of --reduce")
    p.add_argument("--valid", action="store_true",
                   help="valid tiny model and spec pairs, each run end to end and its certificate verified, "
                        "instead of mutated files (default count 1000, limit 20 s per pair)")
    args = p.parse_args()
    if args.count is None:
        args.count = 1_000 if args.valid else 20_000
    if args.limit is None:
        args.limit = 20.0 if args.valid else 10.0
    args.max_rss = int(args.max_rss * (1 << 30))
    if args.reduce:
        if json.loads((Path(args.reduce) / "meta.json").read_text()).get("mode") == "valid":
            print("--reduce shrinks mutated files; a valid pair's reproducer is its meta.json 'reproduce'")
            return 2
        return reduce_case(args)
    return valid_campaign(args) if args.valid else campaign(args)


if __name__ == "__main__":
    sys.exit(main())
