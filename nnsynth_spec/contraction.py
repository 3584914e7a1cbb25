"""The centre expectation of every (cell, action) pair as a tensor contraction (issue 17).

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
DP takes it where :func:`pays` says so (docs/engine.md, "Exhaustive steps as a contraction"), through
:func:`maximise`: the same contraction with its last product fused with the maximum over the actions,
piece by piece, so that the N x A values are never written whole; and :func:`pair_masses` gives the
masses the run reports without a gather per pair.
"""

from __future__ import annotations

import math
import string
import time
from dataclasses import dataclass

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
    wraps = problem.window.wraps(table.dim)
    for k in range(width):
        col = table.start + k
        if wraps:  # window cell j is cell j mod n (a window may go round more than once: accumulate)
            col = torch.remainder(col, n)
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


@dataclass(frozen=True)
class PathShape:
    """What opt_einsum's path for one automaton state costs, from the shapes alone (elements)."""

    macs: int  # multiply-adds
    largest: int  # the largest intermediate, the output included
    before_last: int  # the largest intermediate before the last product (the operands it reads)
    fused: bool  # the last product has a layout :func:`maximise` reduces piece by piece
    piece: int  # the largest piece of the fused last product


def _path(problem: Problem, first: int | None = None) -> PathShape | None:
    """The contraction of one automaton state along opt_einsum's path, ``first`` points of the
    first input at once; None where it does not apply."""
    import opt_einsum

    tables = dimension_tables(problem)
    if tables is None:
        return None
    m = len(problem.model.inputs)
    chunk = None if first is None or not m else (0, first)
    equation, operands, sizes, _, action, _ = _equation(problem, tables, chunk, shapes_only=True)
    shapes = [tuple(op.shape) if isinstance(op, torch.Tensor) else op for op in operands]
    path, info = opt_einsum.contract_path(equation, *shapes, shapes=True, optimize="auto")
    steps, (left, right), out = _plan(equation, [tuple(x) for x in path])
    def size(labels: str | list[str]) -> int:
        return math.prod(sizes.get(x, 1) for x in labels)

    layouts = [x for x in (_layout(left, right, out, action), _layout(right, left, out, action)) if x is not None]
    piece = FUSED_ELEMENTS
    if layouts and layouts[0][0] == "cells-first":  # at least one left cell's actions times a right row
        _, _, free_l, free_r = layouts[0]
        piece = max(piece, size([x for x in free_l if x in action]) * size(free_r))
    operands_read = max(size(t) for t in (left, right))
    before = max([int(x) for x in info.size_list[:-1]] + [operands_read])
    return PathShape(int(info.opt_cost) // 2, int(info.largest_intermediate), before, bool(layouts), piece)


def contraction_cost(problem: Problem) -> tuple[int, int] | None:
    """(multiply-adds of the contraction along opt_einsum's path, elements the pair gathers read)
    for one automaton state of one time step; None where the contraction does not apply."""
    path = _path(problem)
    if path is None:
        return None
    window = math.prod(int(problem.window.width[i]) for i in range(len(problem.model.states)))
    return path.macs, problem.n_cells * problem.n_actions * window


KERNEL_BYTES = 512 << 20  # the most the dense kernels may hold (a banded window on a long axis: far more)


def pays(problem: Problem) -> bool:
    """Whether the exhaustive DP takes the contraction: it applies, costs fewer multiply-adds along its
    path than the pair gathers read elements, and its dense kernels fit KERNEL_BYTES (the engine then
    sizes its chunks to the budget; choice.py estimates the same path)."""
    cost = contraction_cost(problem)
    return cost is not None and cost[0] <= cost[1] and 8 * kernel_elements(problem) <= KERNEL_BYTES


def kernel_elements(problem: Problem) -> int:
    """Elements of the dense kernels the contraction holds (0 where it does not apply)."""
    tables = dimension_tables(problem)
    if tables is None:
        return 0
    return sum(int(t.prob.shape[0]) * int(problem.window.counts[t.dim]) for t in tables)


def largest_intermediate(problem: Problem, first: int | None = None) -> int:
    """Elements of the largest tensor the engine's contraction holds, for one automaton state and
    ``first`` points of the first input at once (0 where it does not apply): with a fused last
    product (:func:`maximise`) the operands before it, its piece and its copies of the operands;
    otherwise every intermediate and the output."""
    path = _path(problem, first)
    if path is None:
        return 0
    if path.fused:
        return max(2 * path.before_last, path.piece)
    return max(path.largest, _output_elements(problem, first))


def mass_bytes(problem: Problem, points: int) -> int:
    """Bytes :func:`pair_masses` holds for ``points`` points of the first input: each dimension's
    inside and kept masses laid over (cells, the inputs it reads), and its pieces (four of them)."""
    assert problem.dim_tables is not None, "pair_masses needs the per-dimension tables"
    factors = 0
    for table in problem.dim_tables:
        factors += 2 * problem.n_cells * math.prod(points if k == 0 else problem.input_counts[k]
                                                   for k in table.input_dims)
    m = len(problem.model.inputs)
    per_cell = problem.n_actions // (problem.input_counts[0] if m else 1) * (points if m else 1)
    return 8 * (factors + 4 * max(FUSED_ELEMENTS, per_cell))


def mass_chunk(problem: Problem, max_bytes: int) -> int:
    """Points of the first input whose pairs :func:`pair_masses` takes at once: the most whose
    :func:`mass_bytes` fit ``max_bytes`` (at least one point)."""
    total = problem.input_counts[0] if problem.input_counts else 1
    lo, hi = 1, total  # the bytes grow with the points
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if mass_bytes(problem, mid) <= max_bytes:
            lo = mid
        else:
            hi = mid - 1
    return lo


def _output_elements(problem: Problem, first: int | None) -> int:
    """Elements of the output for one automaton state, ``first`` points of the first input at once."""
    m = len(problem.model.inputs)
    points = first if first is not None and m else (problem.input_counts[0] if m else 1)
    return problem.n_cells * (problem.n_actions // (problem.input_counts[0] if m else 1)) * points


def pair_masses(problem: Problem, first: tuple[int, int] | None = None) -> tuple[float, float]:
    """(largest dropped mass, largest mass outside the box) over every (cell, action) pair whose
    first input lies in ``first`` = (lo, hi): what the gathers' ``_note_mass`` reports, from the
    per-dimension masses instead of one gather per pair. Each dimension's masses are first laid
    over (cells, the inputs it reads), then multiplied out over the actions a few cells at a time
    (a piece that stays in cache). The products are taken in the gathers' order (the input
    dimensions' in turn, then the cell's), so the figures are theirs bit for bit."""
    assert problem.dim_tables is not None, "pair_masses needs the per-dimension tables"
    m = len(problem.model.inputs)
    N = problem.n_cells
    lo, hi = first if first is not None else (0, problem.input_counts[0] if m else 1)
    points = [problem.input_counts[k] if k else hi - lo for k in range(m)]
    factors = []
    for table in problem.dim_tables:
        state_sizes = [int(problem.window.counts[j]) for j in table.state_dims]
        input_sizes = [problem.input_counts[k] for k in table.input_dims]
        key = torch.zeros(N, dtype=torch.int64, device=problem.device)
        for j, n in zip(table.state_dims, state_sizes):  # the cell's key among the read states (C order)
            key = key * n + problem.cell_index[:, j]
        shape = [N] + [points[k] if k in table.input_dims else 1 for k in range(m)]
        pair = []
        for masses in (table.inside, table.kept):
            grid = masses.reshape([math.prod(state_sizes)] + input_sizes)
            if 0 in table.input_dims:
                grid = grid.narrow(1, lo, hi - lo)
            pair.append(grid[key].reshape(shape))
        factors.append(pair)
    _, in_x, kept_x = problem.x_kernel()
    per_cell = math.prod(points)
    step = max(1, FUSED_ELEMENTS // max(1, per_cell))
    pieces = -(-N // step)
    dropped = torch.empty(pieces, dtype=torch.float64, device=problem.device)
    lowest = torch.empty_like(dropped)
    ones = [1] * m
    for i, c in enumerate(range(0, N, step)):
        d = min(N, c + step)
        inside_u = kept_u = None
        for a, b in factors:
            inside_u = a[c:d] if inside_u is None else inside_u * a[c:d]
            kept_u = b[c:d] if kept_u is None else kept_u * b[c:d]
        x_in, x_kept = in_x[c:d].reshape([d - c] + ones), kept_x[c:d].reshape([d - c] + ones)
        inside = x_in if inside_u is None else x_in * inside_u
        kept = x_kept if kept_u is None else x_kept * kept_u
        lowest[i] = inside.min()
        dropped[i] = (inside.sub_(kept) if inside_u is not None else inside - kept).max()
    # 1 - v falls as v rises, rounding included: the largest 1 - inside is 1 - the least inside
    return float(dropped.max()), float(1 - lowest.min())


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


# ---------------------------------------------------------------------------------------------
# The contraction fused with the maximum over the actions

FUSED_ELEMENTS = 1 << 18  # one piece of the last product (2 MiB of float64: it stays in a core's L2)


def _buffer(problem: Problem, name: str, shape: list[int] | tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
    """A scratch tensor kept on the problem and reused by every later call with the same name and
    shape: a fresh one of tens of MiB costs more in page faults than the product that fills it
    (measured on traffic5d)."""
    space = getattr(problem, "_contraction_space", None)
    if space is None:
        space = problem._contraction_space = {}  # type: ignore[attr-defined]
    key = (name, tuple(shape))
    if key not in space:
        for old in [k for k in space if k[0] == name]:
            del space[old]  # one per name: a chunk of another size replaces it
        space[key] = torch.empty(tuple(shape), dtype=like.dtype, device=like.device)
    return space[key]


class Clock:
    """Seconds since the last lap, added to ``timings[name]`` (nothing kept without a dict)."""

    def __init__(self, timings: dict[str, float] | None) -> None:
        self.timings = timings
        self.last = time.perf_counter()

    def lap(self, name: str) -> None:
        if self.timings is None:
            return
        now = time.perf_counter()
        self.timings[name] = self.timings.get(name, 0.0) + now - self.last
        self.last = now


def _remaining_labels(terms: list[str], out: str) -> set[str]:
    return set(out).union(*[set(t) for t in terms])


def _plan(equation: str, path: list[tuple[int, ...]]) -> tuple[list[tuple[list[str], str]], tuple[str, str], str]:
    """Every pairwise step of opt_einsum's ``path`` but the last, as (the terms it takes, the labels
    it makes), and the two terms left and the output's labels. Each step keeps the labels some other
    operand or the output still reads (the rest are summed in it)."""
    inputs, out = equation.split("->")
    terms = inputs.split(",")
    steps = []
    for step in path[:-1]:
        taken = [terms.pop(i) for i in sorted(step, reverse=True)]
        rest = _remaining_labels(terms, out)
        labels = "".join(dict.fromkeys(x for t in taken for x in t if x in rest))
        steps.append((taken, labels))
        terms.append(labels)
    if len(terms) == 1:  # one operand in all (not reached: W and at least one kernel)
        terms.append("")
    return steps, (terms[0], terms[1]), out


def _layout(left: str, right: str, out: str, actions: list[str]) -> tuple[str, str, str, str] | None:
    """The last product as a batched matrix product (batch, left free, right free) that keeps each
    cell's actions findable: "cells-first", cell labels only in the batch, each side's cells before
    its actions, the left side's actions before the right side's in C order (a piece of output is
    then cells_l x actions_l x cells_r x actions_r); or "actions-first", the actions then the cells
    in the batch, no action free. None where neither exists."""
    order = {x: i for i, x in enumerate(actions)}
    batch = [x for x in left if x in right and x in out]
    free_l = [x for x in left if x not in right]
    free_r = [x for x in right if x not in left]

    def arrange(group: list[str], actions_first: bool) -> list[str]:
        cs = [x for x in group if x not in order]
        acts = sorted((x for x in group if x in order), key=order.__getitem__)
        return acts + cs if actions_first else cs + acts

    b_cf, l_cf, r_cf = arrange(batch, False), arrange(free_l, False), arrange(free_r, False)
    acts = [x for x in l_cf + r_cf if x in order]
    if all(x not in order for x in b_cf) and acts == sorted(acts, key=order.__getitem__):
        return "cells-first", "".join(b_cf), "".join(l_cf), "".join(r_cf)
    b_af = arrange(batch, True)
    acts = [x for x in b_af if x in order]
    if acts and all(x not in order for x in free_l + free_r) and b_af[:len(acts)] == acts:
        return "actions-first", "".join(b_af), "".join(free_l), "".join(free_r)
    return None


def maximise(problem: Problem, values: torch.Tensor, first: tuple[int, int] | None = None,
             timings: dict[str, float] | None = None) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(best, arg) over the actions whose first input lies in ``first`` = (lo, hi), per cell, of the
    centre expectation of the landing values ``values`` (N,) of one automaton state: the same
    contraction as :func:`expected_values`, with its last product (the one that makes the N x A'
    values) done piece by piece, each piece small enough to stay in cache and reduced to its
    maximum at once, so that the values are never written out whole. ``arg`` is the index among
    the A' actions in C order, the lowest among ties (torch.max's first maximum, and a strict
    comparison across pieces). None where the contraction does not apply or where the last product
    has no layout that keeps each cell's actions together (:func:`_layout`): the caller then takes
    :func:`expected_values`. ``timings`` (seconds, added to): "contraction", the products;
    "maximum", the reductions between them (on a CPU, where each call returns when it is done).

    Long: the layout search, the last product's operands and the way back to the cells' C order
    are one piece of bookkeeping over the same labels."""
    import opt_einsum

    tables = dimension_tables(problem)
    if tables is None:
        return None
    clock = Clock(timings)
    equation, operands, sizes, cell, action, _ = _equation(problem, tables, first)
    counts = [int(c) for c in problem.window.counts]
    operands[0] = values.reshape([1] + counts)
    shapes = [tuple(op.shape) for op in operands]  # type: ignore[union-attr]
    found, _ = opt_einsum.contract_path(equation, *shapes, shapes=True, optimize="auto")
    path = [tuple(x) for x in found]
    steps, last, out = _plan(equation, path)
    layout = None
    for a, b in ((0, 1), (1, 0)):
        layout = _layout(last[a], last[b], out, action)
        if layout is not None:
            order = (a, b)
            break
    if layout is None or last[0] == last[1]:
        return None
    kind, batch, free_l, free_r = layout
    lt, rt = last[order[0]], last[order[1]]
    summed = "".join(x for x in lt if x in rt and x not in out)
    targets = {lt: batch + summed + free_l, rt: batch + summed + free_r}  # the layouts the product reads
    # every step but the last as it comes; the last writes its output in the layout the product
    # reads where it can (one pass over it instead of a product and a permuting copy)
    ops = [op for op in operands if isinstance(op, torch.Tensor)]  # all are: built, not shapes
    made: dict[str, torch.Tensor] = {}
    for i, (step, (taken, produced)) in enumerate(zip(path, steps)):
        picked = [ops.pop(j) for j in sorted(step, reverse=True)]
        result = None
        if i == len(steps) - 1 and produced in targets:
            result = _direct(problem, taken, picked, targets[produced], sizes)
        if result is not None:
            made[produced] = result
            ops.append(result)
        else:
            ops.append(torch.einsum(",".join(taken) + "->" + produced, *picked))
    if len(ops) == 1:  # one operand in all (not reached: W and at least one kernel)
        ops.append(torch.ones((), dtype=ops[0].dtype, device=ops[0].device))
    left, right = (ops[-2], ops[-1]) if order == (0, 1) else (ops[-1], ops[-2])
    clock.lap("contraction")

    def size(labels: str) -> int:
        return math.prod(sizes.get(x, 1) for x in labels)

    nb, nl, nr, nk = size(batch), size(free_l), size(free_r), size(summed)
    # the summed labels before the free ones: the copy keeps the free labels' long contiguous runs,
    # and the product reads each piece transposed (a BLAS operand in column-major order, no copy);
    # an einsum also sums the labels one operand alone reads and the output does not
    lhs = (made[lt] if lt in made else torch.einsum(f"{lt}->{targets[lt]}", left)).reshape(nb, nk, nl)
    rhs = (made[rt] if rt in made else torch.einsum(f"{rt}->{targets[rt]}", right)).reshape(nb, nk, nr)
    read_actions = [x for x in action if x in batch + free_l + free_r]
    flat_cells = [x for x in batch + free_l + free_r if x not in read_actions]
    clock.lap("contraction")
    if kind == "cells-first":
        n_al = size("".join(x for x in free_l if x in read_actions))
        n_ar = size("".join(x for x in free_r if x in read_actions))
        best, arg = _cells_first(problem, lhs, rhs, n_al, n_ar, clock)
    else:
        best, arg = _actions_first(lhs, rhs, size("".join(x for x in batch if x in read_actions)), clock)
    # back to the cells' C order, broadcast over the cells no dynamics read
    labels = ["a", *cell]
    grid_best = best.reshape([sizes[x] for x in flat_cells])
    grid_arg = arg.reshape([sizes[x] for x in flat_cells])
    for x in labels:
        if x not in flat_cells:
            flat_cells.append(x)
            grid_best, grid_arg = grid_best.unsqueeze(-1), grid_arg.unsqueeze(-1)
    perm = [flat_cells.index(x) for x in labels]
    shape = [sizes[x] for x in labels]
    grid_best = grid_best.permute(perm).expand(shape).reshape(-1)
    grid_arg = grid_arg.permute(perm).expand(shape).reshape(-1)
    # an action index among the read inputs -> among all A' (an unread input's coordinate is 0)
    strides, acc = {}, 1
    for x in reversed(action):
        strides[x] = acc
        acc *= sizes[x]
    flat_arg = torch.zeros_like(grid_arg)
    rest = grid_arg
    for x in reversed(read_actions):
        flat_arg += (rest % sizes[x]) * strides[x]
        rest = rest // sizes[x]
    return grid_best, flat_arg


def _collapsed(group: list[str], stride: dict[str, int], sizes: dict[str, int]) -> int | None:
    """The stride of a group of labels taken as one index (1 for an empty group); None where they
    are not evenly strided."""
    real = [c for c in group if sizes.get(c, 1) > 1]
    if not real:
        return 1
    for a, b in zip(real, real[1:]):
        if stride[a] != stride[b] * sizes[b]:
            return None
    return stride[real[-1]]


def _direct(problem: Problem, taken: list[str], operands: list[torch.Tensor], target: str, sizes: dict[str, int]
            ) -> torch.Tensor | None:
    """One pairwise product written straight into a contiguous tensor of the labels ``target``, in
    that order: one matrix product per combination of its batch labels, each into a strided view
    of the result. None where that view is not a BLAS matrix (a free group of labels not evenly
    strided in ``target``, or neither group contiguous), or where the batch is too long to loop."""
    (tx, ty), (x, y) = taken, operands
    if len(target) != len(set(target)) or any(c not in tx and c not in ty for c in target):
        return None
    beta = [c for c in target if c in tx and c in ty]
    summed = [c for c in tx if c in ty and c not in target]
    mx = [c for c in target if c in tx and c not in ty]
    my = [c for c in target if c in ty and c not in tx]
    stride, acc = {}, 1
    for c in reversed(target):
        stride[c] = acc
        acc *= sizes.get(c, 1)

    def collapsed(group: list[str]) -> int | None:
        return _collapsed(group, stride, sizes)

    def size(group: list[str]) -> int:
        return math.prod(sizes.get(c, 1) for c in group)

    s_x, s_y = collapsed(mx), collapsed(my)
    n_beta = size(beta)
    if s_x is None or s_y is None or n_beta > 1024 or 1 not in (s_x, s_y):
        return None
    nk = size(summed)
    a = torch.einsum(f"{tx}->{''.join(beta + mx + summed)}", x).reshape(n_beta, size(mx), nk)
    b = torch.einsum(f"{ty}->{''.join(beta + summed + my)}", y).reshape(n_beta, nk, size(my))
    out = _buffer(problem, "direct", [sizes.get(c, 1) for c in target], x)
    flat = out.view(-1)
    s_b = collapsed(beta)
    if s_b is not None:  # the batch evenly strided too: one batched product into one strided view
        if s_y == 1:
            view = flat.as_strided((n_beta, size(mx), size(my)), (s_b, s_x if size(mx) > 1 else size(my), 1))
            torch.bmm(a, b, out=view)
        else:
            view = flat.as_strided((n_beta, size(my), size(mx)), (s_b, s_y if size(my) > 1 else size(mx), 1))
            torch.bmm(b.transpose(1, 2), a.transpose(1, 2), out=view)
        return out
    dims = [sizes.get(c, 1) for c in beta]
    for k in range(n_beta):
        offset, rest = 0, k
        for c, n in zip(reversed(beta), reversed(dims)):
            offset += (rest % n) * stride[c]
            rest //= n
        if s_y == 1:  # row-major: rows the left operand's free labels
            view = flat.as_strided((size(mx), size(my)), (s_x if size(mx) > 1 else size(my), 1), offset)
            torch.mm(a[k], b[k], out=view)
        else:  # the transposed product, row-major over the right operand's free labels
            view = flat.as_strided((size(my), size(mx)), (s_y if size(my) > 1 else size(mx), 1), offset)
            torch.mm(b[k].T, a[k].T, out=view)
    return out


def _cells_first(problem: Problem, lhs: torch.Tensor, rhs: torch.Tensor, n_al: int, n_ar: int, clock: Clock
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The last product for a "cells-first" layout: each piece is whole rows of cells_l x actions_l
    (``n_al`` actions per left cell) of one batch element, or several whole batch elements, written
    into one buffer that stays in cache and reduced at once by :func:`_first_maximum`. Returns
    (best, arg) over (batch, cells_l, cells_r), flattened."""
    nb, _, nl = lhs.shape
    nr = rhs.shape[2]
    n_cr = nr // n_ar
    best = torch.empty(nb * (nl // n_al) * n_cr, dtype=torch.float64, device=lhs.device)
    arg = torch.empty_like(best, dtype=torch.int64)
    cols = _split(n_al, n_ar)
    at = 0
    if nl * nr <= FUSED_ELEMENTS:  # whole batch elements at once
        step = max(1, FUSED_ELEMENTS // max(1, nl * nr))
        buffer = _buffer(problem, "piece", (min(step, nb), nl, nr), lhs)
        for b in range(0, nb, step):
            piece = buffer[:min(step, nb - b)]
            torch.matmul(lhs[b:b + step].transpose(1, 2), rhs[b:b + step], out=piece)
            clock.lap("contraction")
            at = _first_maximum(piece.view(-1, n_al, n_cr, n_ar), cols, best, arg, at)
            clock.lap("maximum")
        return best, arg
    rows = _rows(nl, n_al, FUSED_ELEMENTS // nr)
    buffer = _buffer(problem, "piece", (rows, nr), lhs)
    for b in range(nb):
        for r in range(0, nl, rows):
            piece = buffer[:min(rows, nl - r)]
            torch.mm(lhs[b, :, r:r + rows].T, rhs[b], out=piece)
            clock.lap("contraction")
            at = _first_maximum(piece.view(-1, n_al, n_cr, n_ar), cols, best, arg, at)
            clock.lap("maximum")
    return best, arg


def _split(n_al: int, n_ar: int) -> int:
    """The columns of the two-stage maximum: the divisor of ``n_ar`` closest to the square root of
    all n_al x n_ar actions from below (1 at least)."""
    c = max(1, min(n_ar, math.isqrt(n_al * n_ar)))
    while n_ar % c:
        c -= 1
    return c


def _rows(nl: int, n_al: int, target: int) -> int:
    """Rows of one piece: a multiple of ``n_al`` (a left cell's actions), at most ``target`` (at least
    ``n_al``), dividing ``nl`` where one at least half the target does: even pieces, no remainder
    (MKL runs them 15-20 % faster, measured on traffic5d)."""
    groups, most = nl // n_al, max(1, target // n_al)
    for g in range(min(most, groups), 0, -1):
        if groups % g == 0:
            return g * n_al if 2 * g >= most else most * n_al
    return n_al


def _first_maximum(piece: torch.Tensor, cols: int, best: torch.Tensor, arg: torch.Tensor, at: int) -> int:
    """Per cell of ``piece`` (cells_l, actions_l, cells_r, actions_r) its maximum over the actions
    and the lowest action index reaching it, into ``best`` / ``arg`` from ``at``; returns the next
    free position. In two stages, because a maximum without indices is three times faster than one
    with them (measured): an action index is r·cols + c (the right side's actions split into
    high x ``cols``), the maxima over c (amax), the first r reaching the cell's maximum, then the
    first c in that row. Exact: a maximum is one of the values, so the lowest (r, c) reaching it is
    the lowest index. Few calls: each costs microseconds, and a step makes hundreds of pieces."""
    g, n_al, n_cr, n_ar = piece.shape
    high = n_ar // cols
    n = g * n_cr
    grid = piece.view(g, n_al, n_cr, high, cols)
    m, r = best[at:at + n].view(g, n_cr), arg[at:at + n].view(g, n_cr)
    if n_al * high == 1:  # one row per cell: its first maximum
        torch.max(grid.view(g, n_cr, cols), dim=2, out=(m, r))
    else:
        rows = grid.amax(dim=4)  # (g, actions_l, cells_r, high)
        if n_cr > 1:
            rows = rows.permute(0, 2, 1, 3)
        torch.max(rows.reshape(g, n_cr, n_al * high), dim=2, out=(m, r))  # the first row reaching the maximum
        if n_cr == 1 and high == 1:
            chosen = grid.view(g, n_al, cols)[torch.arange(g, device=piece.device), r[:, 0]][:, None, :]
        else:
            gi = torch.arange(g, device=piece.device)[:, None]
            ci = torch.arange(n_cr, device=piece.device)[None, :]
            chosen = grid[gi, r // high, ci, r % high]  # (g, cells_r, cols), read while in cache
        c = chosen.argmax(dim=2)  # the first maximum
        torch.add(c, r, alpha=cols, out=r)
    return at + n


def _actions_first(lhs: torch.Tensor, rhs: torch.Tensor, n_actions: int, clock: Clock
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The last product for a layout whose batch is (actions, cells): a few actions at a time, a
    running maximum over them that keeps the earlier (lower) index among ties."""
    nb, _, nl = lhs.shape
    nr = rhs.shape[2]
    per_action = nb // n_actions  # batch elements of one action: its cells among the batch labels
    cells = per_action * nl * nr
    best = torch.full((cells,), -math.inf, dtype=torch.float64, device=lhs.device)
    arg = torch.zeros(cells, dtype=torch.int64, device=lhs.device)
    step = max(1, FUSED_ELEMENTS // max(1, cells))
    for a in range(0, n_actions, step):
        hi = min(n_actions, a + step)
        piece = torch.matmul(lhs[a * per_action:hi * per_action].transpose(1, 2), rhs[a * per_action:hi * per_action])
        clock.lap("contraction")
        m, i = piece.reshape(hi - a, cells).max(dim=0)
        better = m > best
        best = torch.where(better, m, best)
        arg = torch.where(better, i + a, arg)
        clock.lap("maximum")
    return best, arg
