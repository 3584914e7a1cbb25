"""The constrained form of Problem 1 (docs/objectives.md, "Cost"): minimise the expected cost J subject
to V_avg >= p, by a Lagrangian sweep over a scalar weight w.

Each probe synthesises with the step rule "the largest V - w·J" (:class:`~nnsynth_spec.bellman.CostRule`
with weight w); w = 0 is the lexicographic controller (the best V, then the least J), the most V can
be. A larger weight trades V for cost, so the sweep looks for the largest weight whose controller
still meets V_avg >= p: the weight grows by factors of 4 from ``(V_avg - p) / J_avg`` of the
lexicographic controller until V_avg falls below p (or the cost no longer falls), then bisection on
log w between the last probe that meets p and the first that does not, until the weights are within
``rtol`` of each other or ``probes`` probes ran. Of every probe that meets p, the one of least J is
kept (V_avg need not fall monotonically in w on a grid, so the sweep never assumes it).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable

from .bellman import CostRule
from .engine import SynthesisResult

GROWTH = 4.0
PROBES = 16
RTOL = 0.05
LARGEST_WEIGHT = 1e12


@dataclass(frozen=True)
class Constrained:
    """The request for the constrained form (``--cost constrained``): the sweep, with the lexicographic
    tolerance of its first probe."""

    tolerance: float = 0.0


@dataclass(frozen=True)
class Probe:
    """One synthesis of the sweep: its weight and what its controller reached."""

    weight: float
    v_avg: float
    j_avg: float
    meets: bool
    seconds: float

    def summary(self) -> dict:
        return {"weight": self.weight, "v_avg": self.v_avg, "j_avg": self.j_avg, "meets": self.meets,
                "seconds": self.seconds}


@dataclass(frozen=True)
class Sweep:
    """The sweep's outcome: the kept synthesis (``result``: what ``run`` returned), its weight, every
    probe, whether any probe met p (else ``result`` is the lexicographic one, the most V there is)."""

    result: Any
    weight: float
    probes: tuple[Probe, ...]
    p: float
    met: bool

    def summary(self) -> dict:
        return {"weight": self.weight, "p": self.p, "met": self.met, "probes": [x.summary() for x in self.probes]}


def sweep(run: Callable[[CostRule], Any], p: float, tolerance: float = 0.0, *,
          probes: int = PROBES, rtol: float = RTOL, everywhere: bool = False,
          best: Callable[[Any], SynthesisResult] = lambda r: r) -> Sweep:
    """The constrained synthesis: ``run(rule)`` synthesises with a cost rule (the caller's mode,
    grid and settings; ``best`` finds its SynthesisResult, e.g. a guided loop's best round); ``p``
    the threshold on V_avg (V_min with ``everywhere``). Long: the growth phase and the bisection
    share the record of probes."""
    done: list[tuple[Probe, Any]] = []

    def probe(weight: float) -> Probe:
        t0 = time.perf_counter()
        outcome = run(CostRule(tolerance, weight))
        result = best(outcome)
        v = result.v_min if everywhere else result.v_avg
        j = result.j_avg
        assert j is not None, "sweep: the synthesis did not compute the cost"
        x = Probe(weight, float(v), float(j), bool(v >= p), time.perf_counter() - t0)
        done.append((x, outcome))
        return x

    first = probe(0.0)
    if first.meets and first.j_avg > 0 and len(done) < probes:
        low = 0.0
        high = None
        w = max((first.v_avg - p) / first.j_avg, 1e-12)
        last_j = first.j_avg
        while len(done) < probes and w <= LARGEST_WEIGHT:
            x = probe(w)
            if not x.meets:
                high = w
                break
            low = w
            if x.j_avg >= last_j * (1 - 1e-12):  # the cost no longer falls: no weight lowers it further
                break
            last_j = x.j_avg
            w *= GROWTH
        while high is not None and len(done) < probes and (low == 0.0 or high / low > 1 + rtol):
            mid = math.sqrt(low * high) if low > 0 else high / GROWTH
            x = probe(mid)
            if x.meets:
                low = mid
            else:
                high = mid
    meeting = [(x, r) for x, r in done if x.meets]
    if not meeting:
        return Sweep(done[0][1], 0.0, tuple(x for x, _ in done), p, False)
    kept, result = min(meeting, key=lambda xr: (xr[0].j_avg, -xr[0].v_avg, xr[0].weight))
    return Sweep(result, kept.weight, tuple(x for x, _ in done), p, True)
