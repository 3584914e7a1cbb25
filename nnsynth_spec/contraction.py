"""The centre expectation of every (cell, action) pair as a tensor contraction (issue 17, in part).

For a separable kernel the expectation of the landing values W over the next cell is

    E[s, q, a] = Σ_{j_1 .. j_n} W[s, j_1, ..., j_n] · Π_i P_i[key_i(q, a), j_i]

where ``P_i`` is dimension i's kernel over the states and inputs its dynamics read (the engine's
:class:`~nnsynth_spec.bellman.DimensionTable`: exact truncated normal-CDF windows), written out as
a dense matrix over the next coordinate. The whole product is one einsum, contracted along the path
opt_einsum finds cheapest — the inputs and states that several dimensions read stay batch indices —
and gives all N x A values with a few batched matrix products instead of one gather per pair.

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


def _equation(problem: Problem, tables: list[DimensionTable], first: tuple[int, int] | None,
              shapes_only: bool = False
              ) -> tuple[str, list[torch.Tensor | tuple[int, ...]], dict[str, int], list[str], list[str], str]:
    """The whole contraction as one einsum equation: W's labels, then each kernel's; the operands'
    shapes (W's) and kernels (sliced to ``first`` of the first input; with ``shapes_only`` their
    shapes, nothing built); the index sizes; the cell and action labels; the output's labels."""
    n, m = len(problem.model.states), len(problem.model.inputs)
    letters = iter(string.ascii_letters)
    batch = next(letters)
    cell = [next(letters) for _ in range(n)]
    action = [next(letters) for _ in range(m)]
    nxt = [next(letters) for _ in range(n)]
    counts = [int(c) for c in problem.window.counts]
    sizes = {batch: 1, **dict(zip(cell, counts)), **dict(zip(action, problem.input_counts)), **dict(zip(nxt, counts))}
    lo, hi = first if first is not None else (0, problem.input_counts[0] if m else 1)
    if m:
        sizes[action[0]] = hi - lo
    terms = ["".join([batch, *nxt])]
    operands: list[torch.Tensor | tuple[int, ...]] = [tuple([1] + counts)]
    read: list[str] = []
    for table in tables:
        labels = [cell[j] for j in table.state_dims] + [action[k] for k in table.input_dims]
        terms.append("".join(labels + [nxt[table.dim]]))
        if shapes_only:
            operands.append(tuple(sizes[x] for x in labels + [nxt[table.dim]]))
        else:
            kernel = dense_kernel(table, problem)
            if 0 in table.input_dims and (lo, hi) != (0, problem.input_counts[0]):
                kernel = kernel.narrow(len(table.state_dims) + table.input_dims.index(0), lo, hi - lo)
            operands.append(kernel)
        read += [x for x in labels if x not in read]
    out = "".join([batch] + [x for x in [*cell, *action] if x in read])
    return ",".join(terms) + "->" + out, operands, sizes, cell, action, out


def _path(problem: Problem, first: int | None = None) -> tuple[int, int] | None:
    """(multiply-adds, largest intermediate in elements) of the contraction of one automaton state
    along opt_einsum's path, ``first`` points of the first input at once; None where it does not apply."""
    import opt_einsum

    tables = dimension_tables(problem)
    if tables is None:
        return None
    m = len(problem.model.inputs)
    chunk = None if first is None or not m else (0, first)
    equation, operands, _, _, _, _ = _equation(problem, tables, chunk, shapes_only=True)
    shapes = [tuple(op.shape) if isinstance(op, torch.Tensor) else op for op in operands]
    _, info = opt_einsum.contract_path(equation, *shapes, shapes=True, optimize="auto")
    return int(info.opt_cost) // 2, int(info.largest_intermediate)


def contraction_cost(problem: Problem) -> tuple[int, int] | None:
    """(multiply-adds of the contraction along opt_einsum's path, elements the pair gathers read)
    for one automaton state of one time step; None where the contraction does not apply."""
    path = _path(problem)
    if path is None:
        return None
    window = math.prod(int(problem.window.width[i]) for i in range(len(problem.model.states)))
    return path[0], problem.n_cells * problem.n_actions * window


def kernel_elements(problem: Problem) -> int:
    """Elements of the dense kernels the contraction holds (0 where it does not apply)."""
    tables = dimension_tables(problem)
    if tables is None:
        return 0
    return sum(int(t.prob.shape[0]) * int(problem.window.counts[t.dim]) for t in tables)


def largest_intermediate(problem: Problem, first: int | None = None) -> int:
    """Elements of the largest tensor of the contraction (its output included), for one automaton
    state and ``first`` points of the first input at once (0 where it does not apply)."""
    path = _path(problem, first)
    return 0 if path is None else max(path[1], _output_elements(problem, first))


def _output_elements(problem: Problem, first: int | None) -> int:
    """Elements of the output for one automaton state, ``first`` points of the first input at once."""
    m = len(problem.model.inputs)
    points = first if first is not None and m else (problem.input_counts[0] if m else 1)
    return problem.n_cells * (problem.n_actions // (problem.input_counts[0] if m else 1)) * points


def pair_masses(problem: Problem, first: tuple[int, int] | None = None) -> tuple[float, float]:
    """(largest dropped mass, largest mass outside the box) over every (cell, action) pair whose
    first input lies in ``first`` = (lo, hi): what the gathers' ``_note_mass`` reports, from the
    per-dimension masses broadcast over the grid in one pass instead of one gather per pair. The
    products are taken in the gathers' order (the input dimensions', then the cell's), so the
    figures are theirs bit for bit."""
    assert problem.dim_tables is not None, "pair_masses needs the per-dimension tables"
    n, m = len(problem.model.states), len(problem.model.inputs)
    counts = [int(c) for c in problem.window.counts]
    lo, hi = first if first is not None else (0, problem.input_counts[0] if m else 1)
    inside_u: torch.Tensor | None = None
    kept_u: torch.Tensor | None = None
    for table in problem.dim_tables:
        shape = [counts[j] if j in table.state_dims else 1 for j in range(n)] + \
            [problem.input_counts[k] if k in table.input_dims else 1 for k in range(m)]
        a, b = table.inside.reshape(shape), table.kept.reshape(shape)
        if 0 in table.input_dims:
            a, b = a.narrow(n, lo, hi - lo), b.narrow(n, lo, hi - lo)
        inside_u = a if inside_u is None else inside_u * a
        kept_u = b if kept_u is None else kept_u * b
    _, in_x, kept_x = problem.x_kernel()
    grid = counts + [1] * m
    inside = in_x.reshape(grid) if inside_u is None else in_x.reshape(grid) * inside_u
    kept = kept_x.reshape(grid) if kept_u is None else kept_x.reshape(grid) * kept_u
    return float((inside - kept).max()), float((1 - inside).max())


def expected_values(problem: Problem, values: torch.Tensor, max_elements: int = MAX_ELEMENTS,
                    first: tuple[int, int] | None = None) -> torch.Tensor | None:
    """(S, N, A') the centre expectation of the landing values ``values`` (S, N) for every pair, or
    None where the contraction does not apply (see the module docstring). ``first`` = (lo, hi):
    only the actions whose first input lies in lo .. hi - 1 (A' of them, in C order). One einsum
    along opt_einsum's path (the order that costs least), one automaton state at a time."""
    import opt_einsum

    tables = dimension_tables(problem)
    if tables is None:
        return None
    equation, operands, sizes, cell, action, out = _equation(problem, tables, first)
    points = (first[1] - first[0]) if first is not None else None
    shapes = [tuple(op.shape) if isinstance(op, torch.Tensor) else op for op in operands]
    path, info = opt_einsum.contract_path(equation, *shapes, shapes=True, optimize="auto")  # once per call
    if max(int(info.largest_intermediate), _output_elements(problem, points)) > max_elements:
        return None
    counts = [int(c) for c in problem.window.counts]
    rows = []
    for s in range(values.shape[0]):
        grid = values[s:s + 1].reshape([1] + counts)
        rows.append(opt_einsum.contract(equation, grid, *operands[1:], optimize=path, backend="torch"))
    tensor = torch.cat(rows, dim=0)
    labels = list(out)
    # a state or input no dynamics read: every value is the same along it
    for x in [*cell, *action]:
        if x not in labels:
            tensor = tensor.unsqueeze(-1)
            labels.append(x)
    order = [labels[0], *cell, *action]
    tensor = tensor.permute([labels.index(x) for x in order])
    shape = [values.shape[0]] + [sizes[x] for x in order[1:]]
    return tensor.expand(shape).reshape(values.shape[0], math.prod(counts), math.prod(shape[1 + len(cell):]))
