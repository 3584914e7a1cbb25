"""A fuzzing campaign against the input languages: mutated model and spec files, each run through
``nnsynth-check parse`` and a full exhaustive run, with a wall-clock limit per run.

    python benchmarks/fuzz.py                          # 20 000 mutated files, seed 0, 2 workers
    python benchmarks/fuzz.py --count 3000 --seed 1    # fewer, another seed
    python benchmarks/fuzz.py --max-minutes 20         # stop starting runs after 20 minutes, report
    python benchmarks/fuzz.py --only 1234              # re-run one case (same seed): prints its runs
    python benchmarks/fuzz.py --reduce /tmp/fuzz-failures/01234-internal  # shrink a failing case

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
"""

from __future__ import annotations

import argparse
import json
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


def _worker(conn, home: str) -> None:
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
    import nnsynth_spec

    conn.send(("ready", str(Path(nnsynth_spec.__file__).parent)))
    while True:
        job = conn.recv()
        if job is None:
            return
        files, argv, out_dir = job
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
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        shutil.rmtree(out_dir, ignore_errors=True)
        conn.send(("done", rc, seconds, cpu, err.getvalue()[:8_000_000], stray.getvalue()[-20_000:]))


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
    def __init__(self, number: int, root: Path) -> None:
        self.home = root / f"w{number}"
        self.home.mkdir(parents=True, exist_ok=True)
        self.jobs_done = 0
        self.failed_starts = 0
        self.start()

    def start(self) -> None:
        ctx = mp.get_context("fork")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker, args=(child, str(self.home)), daemon=True)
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
            want = src[n - 1]
            q = QUOTE.fullmatch(lines[k + 1]) if k + 1 < len(lines) else None
            if q is None:
                problem = None if want == "" else "no quoted line"
            elif int(q[1]) != n:
                problem = f"quotes line {q[1]} for line {n}"
            elif q[2] == want or (n == 1 and q[2] == want.removeprefix("\ufeff")):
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

    def __init__(self, workers: int, root: Path, limit: float, max_rss: int) -> None:
        self.slots = [Slot(i, root) for i in range(workers)]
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
                    _, rc, seconds, cpu, err, stray = msg
                    key, stage, _, retried = s.job
                    s.job = None
                    s.jobs_done += 1
                    on_result(key, Run(key, stage, rc, seconds, cpu, retried, err, stray))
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


def campaign(args) -> int:
    stopping = []  # SIGINT / SIGTERM / --max-minutes: finish the runs under way, then print the table

    def stop_signal(*_):
        if stopping:  # a second signal: give up at once (the workers are still stopped)
            raise SystemExit(143)
        stopping.append("signal")

    signal.signal(signal.SIGTERM, stop_signal)
    signal.signal(signal.SIGINT, stop_signal)
    root = Path(tempfile.mkdtemp(prefix="nnsynth-fuzz-"))
    failures_dir = Path(args.failures)
    if failures_dir.exists() and not args.only:
        shutil.rmtree(failures_dir)
    failures_dir.mkdir(parents=True, exist_ok=True)
    indices = [int(i) for i in args.only.split(",")] if args.only else range(args.count)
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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--count", type=int, default=20_000, help="mutated files (default 20000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the generation (default 0)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--limit", type=float, default=10.0, help="wall-clock seconds per run (default 10)")
    p.add_argument("--max-rss", type=float, default=4.0, help="GiB a worker may use before it is killed (default 4)")
    p.add_argument("--failures", default="/tmp/fuzz-failures",
                   help="where failing cases go (default /tmp/fuzz-failures)")
    p.add_argument("--max-minutes", type=float, default=0,
                   help="stop starting runs after this many minutes and report what was done (default: no limit)")
    p.add_argument("--only", metavar="I,J", help="run only these case numbers and print their runs")
    p.add_argument("--reduce", metavar="DIR", help="shrink the failing case in DIR (writes reduced-case.*)")
    p.add_argument("--reduce-seconds", type=float, default=120, help="time budget of --reduce")
    args = p.parse_args()
    args.max_rss = int(args.max_rss * (1 << 30))
    if args.reduce:
        return reduce_case(args)
    return campaign(args)


if __name__ == "__main__":
    sys.exit(main())
