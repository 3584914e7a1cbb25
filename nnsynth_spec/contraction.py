"""The centre expectation of every (cell, action) pair as a tensor contraction (issue 17, in part).

For a separable kernel the expectation of the landing values W over the next cell is

    E[s, q, a] = Σ_{j_1 .. j_n} W[s, j_1, ..., j_n] · Π_i P_i[key_i(q, a), j_i]

where ``P_i`` is dimension i's kernel over the states and inputs its dynamics read (the engine's
:class:`~nnsynth_spec.bellman.DimensionTable`: exact truncated normal-CDF windows), written out as
a dense matrix over the next coordinate. Contracting W with one ``P_i`` after another — the inputs
and states that several dimensions read stay batch indices — gives all N x A values with a few
batched matrix products instead of one gather per pair (the robot: two 40 x 40 products per input).

:func:`expected_values` is that contraction; it returns None where it does not apply (a GP error's
per-pair variance, non-uniform leaves, or an intermediate larger than the budget), and is checked
against the pair-gather path of :class:`~nnsynth_spec.bellman.CentreStage` to 1e-12. The exhaustive
DP takes it where :func:`contraction_cost` says it is cheaper (docs/engine.md, "Exhaustive steps as
a contraction"); fusing it with the maximum, chunk by chunk, for grids whose pairs do not fit at
once (traffic5d) is still to come.
"""

from __future__ import annotations

import math
import string

import torch

from .bellman import DimensionTable, Problem

MAX_ELEMENTS = 1 << 27  # the largest intermediate tensor (float64: 1 GiB)


def dimension_tables(problem: Problem) -> list[DimensionTable] | None:
    """Every dimension's kernel over what its dynamics read (state-only dimensions too); None for
    a GP error (per-pair σ) or leaves spanning several cells. Built once per problem."""
    if problem.dim_tables is None:
        return None
    cached = getattr(problem, "_contraction_tables", None)
    if cached is not None:
        return list(cached)
    from . import expr as E

    by_dim = {t.dim: t for t in problem.dim_tables}
    states, inputs = list(problem.model.state_names), list(problem.model.input_names)
    out = []
    for i, eq in enumerate(problem.model.dynamics):
        if i in by_dim:
            out.append(by_dim[i])
            continue
        read = E.names(eq.expr)
        sdims = tuple(j for j, n in enumerate(states) if n in read)
        idims = tuple(k for k, n in enumerate(inputs) if n in read)
        shape = [int(problem.window.counts[j]) for j in sdims] + [problem.input_counts[k] for k in idims]
        out.append(DimensionTable.build(problem, problem.model, i, sdims, idims, shape))
    problem._contraction_tables = tuple(out)  # type: ignore[attr-defined]
    return out


def dense_kernel(table: DimensionTable, problem: Problem) -> torch.Tensor:
    """P_i as a dense tensor: (the read states' cells..., the read inputs' points..., next cell);
    built once per problem and dimension."""
    cache = getattr(problem, "_dense_kernels", None)
    if cache is None:
        cache = problem._dense_kernels = {}  # type: ignore[attr-defined]
    if table.dim not in cache:
        cache[table.dim] = _dense(table, problem)
    return cache[table.dim]


def _dense(table: DimensionTable, problem: Problem) -> torch.Tensor:
    n = int(problem.window.counts[table.dim])
    keys, width = table.prob.shape
    dense = torch.zeros((keys, n), dtype=torch.float64, device=problem.device)
    rows = torch.arange(keys, device=problem.device)
    for k in range(width):
        col = table.start + k
        ok = (col >= 0) & (col < n)  # a window cell outside the box lands on value 0: left out
        dense.index_put_((rows[ok], col[ok]), table.prob[ok, k], accumulate=True)
    shape = [int(problem.window.counts[j]) for j in table.state_dims] + \
        [problem.input_counts[k] for k in table.input_dims]
    return dense.reshape(shape + [n])


def _plan(problem: Problem, tables: list[DimensionTable], S: int, first: int | None = None
          ) -> tuple[list[tuple[str, str, str]], dict[str, int], list[str], list[str], int, int]:
    """The chain of pairwise contractions (einsum equations), the index sizes, the output's cell and
    action labels, the multiply-adds of the chain and its largest intermediate; ``first``: the
    points of the first input taken at once (all by default)."""
    n, m = len(problem.model.states), len(problem.model.inputs)
    letters = iter(string.ascii_letters)
    batch = next(letters)
    cell = [next(letters) for _ in range(n)]
    action = [next(letters) for _ in range(m)]
    nxt = [next(letters) for _ in range(n)]
    counts = [int(c) for c in problem.window.counts]
    sizes = {batch: S, **dict(zip(cell, counts)), **dict(zip(action, problem.input_counts)), **dict(zip(nxt, counts))}
    if first is not None and action:
        sizes[action[0]] = first
    labels = [batch, *nxt]
    chain, flops, largest = [], 0, 0
    for table in tables:
        p_labels = [cell[j] for j in table.state_dims] + [action[k] for k in table.input_dims] + [nxt[table.dim]]
        out = [x for x in labels if x != nxt[table.dim]] + [x for x in p_labels[:-1] if x not in labels]
        flops += math.prod(sizes[x] for x in dict.fromkeys(labels + p_labels))
        largest = max(largest, math.prod(sizes[x] for x in out))
        chain.append(("".join(labels), "".join(p_labels), "".join(out)))
        labels = out
    return chain, sizes, cell, action, flops, largest


def contraction_cost(problem: Problem) -> tuple[int, int] | None:
    """(multiply-adds of the contraction, elements the pair gathers read) for one automaton state
    of one time step; None where the contraction does not apply."""
    tables = dimension_tables(problem)
    if tables is None:
        return None
    flops = _plan(problem, tables, 1)[4]
    window = math.prod(int(problem.window.width[i]) for i in range(len(problem.model.states)))
    return flops, problem.n_cells * problem.n_actions * window


def largest_intermediate(problem: Problem, first: int | None = None) -> int:
    """Elements of the largest tensor of the chain, for one automaton state and ``first`` points of
    the first input at once (0 where it does not apply)."""
    tables = dimension_tables(problem)
    return 0 if tables is None else _plan(problem, tables, 1, first)[5]


def expected_values(problem: Problem, values: torch.Tensor, max_elements: int = MAX_ELEMENTS,
                    first: tuple[int, int] | None = None) -> torch.Tensor | None:
    """(S, N, A') the centre expectation of the landing values ``values`` (S, N) for every pair, or
    None where the contraction does not apply (see the module docstring). ``first`` = (lo, hi):
    only the actions whose first input lies in lo .. hi - 1 (A' of them, in C order)."""
    tables = dimension_tables(problem)
    if tables is None:
        return None
    lo, hi = first if first is not None else (0, problem.input_counts[0] if problem.input_counts else 1)
    chain, sizes, cell, action, _, largest = _plan(problem, tables, values.shape[0], hi - lo)
    if largest > max_elements:
        return None
    counts = [int(c) for c in problem.window.counts]
    tensor = values.reshape([values.shape[0]] + counts)
    for (left, right, out), table in zip(chain, tables):
        kernel = dense_kernel(table, problem)
        if 0 in table.input_dims and first is not None:  # the chunk of the first input
            axis = len(table.state_dims) + table.input_dims.index(0)
            kernel = kernel.narrow(axis, lo, hi - lo)
        tensor = torch.einsum(f"{left},{right}->{out}", tensor, kernel)
    labels = list(chain[-1][2]) if chain else []
    # a state or input no dynamics read: every value is the same along it
    for x in [*cell, *action]:
        if x not in labels:
            tensor = tensor.unsqueeze(-1)
            labels.append(x)
    order = [labels[0], *cell, *action]
    tensor = tensor.permute([labels.index(x) for x in order])
    shape = [sizes[x] for x in order]
    return tensor.expand(shape).reshape(values.shape[0], math.prod(counts), math.prod(shape[1 + len(cell):]))
