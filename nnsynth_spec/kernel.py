"""The transition kernel: exact Gaussian cell-to-cell probabilities, per dimension, for batches of
(cell, action) pairs.

From cell q under action u the next state is Gaussian with mean ``m = f(ct(q), u)`` and diagonal
standard deviations σ. Along dimension i the probability of cell j is the exact normal-CDF difference
``Φ((e_{j+1} - m_i)/σ_i) - Φ((e_j - m_i)/σ_i)`` over its edges; the probability of a cell of the grid
is the product over dimensions. Nothing is ever a dense |X| x |X| matrix: a pair carries, per
dimension, the start of its window and the probabilities of the window's cells.

Windows (docs/semantics.md, "Truncation"): per dimension the cells whose interior meets ``(m_i - r_i, m_i + r_i)``
(a cell that only touches the interval at an edge is out),
``r_i`` from the model's cutoff, and never wider than ``TRIM_SIGMAS`` standard deviations, beyond
which a tail holds less than 1e-16. Mass outside the state box goes to the failing sink; mass inside
the box but outside the window is *dropped*: also failure, and reported (the largest per pair).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from scipy.special import ndtri

from .model import TRIM_SIGMAS, Model, ProbabilityCutoff  # noqa: F401 - TRIM_SIGMAS re-exported


@dataclass(frozen=True)
class Window:
    """Per-dimension window geometry of a model: cell counts, edges, noise, radius, width."""

    lo: np.ndarray
    step: np.ndarray
    counts: np.ndarray
    sigma: np.ndarray
    radius: np.ndarray
    width: np.ndarray  # cells a window can span, per dimension
    cutoff_kind: str = "probability"
    cutoff_probability: float | None = None
    base_sigma: np.ndarray | None = None  # the declared noise σ (without a GP's variance)
    # per dimension: it wraps around (a window cell j is cell j mod n; no mass leaves the box along it)
    periodic: tuple[bool, ...] = ()

    def wraps(self, i: int) -> bool:
        return bool(self.periodic) and self.periodic[i]

    @property
    def declared_radius(self) -> np.ndarray:
        return self.radius

    @classmethod
    def of(cls, model: Model, extra_variance: np.ndarray | None = None) -> "Window":
        """The geometry of the model's kernel. ``extra_variance`` (per dimension) is the most that a
        pair's variance may exceed σ² by (a GP error's signal variance): the window is sized for the
        widest kernel, and ``sigma`` and ``radius`` are then the largest a pair can have."""
        lo = np.array([s.lo for s in model.states], dtype=np.float64)
        counts = np.array(model.cell_counts, dtype=np.int64)
        hi = np.array([s.hi for s in model.states], dtype=np.float64)
        step = (hi - lo) / counts
        sigma = np.array(model.std, dtype=np.float64)
        if extra_variance is not None:
            sigma = np.sqrt(sigma ** 2 + np.asarray(extra_variance, dtype=np.float64))
        cut = model.truncation
        kind = "probability" if isinstance(cut, ProbabilityCutoff) else "radius"
        if isinstance(cut, ProbabilityCutoff):
            radius = sigma * float(-ndtri(cut.probability / 2))
        else:
            radius = np.array(cut.radii, dtype=np.float64)
        radius = np.minimum(radius, TRIM_SIGMAS * sigma)
        # a closed interval of length 2r meets at most floor(2r / step) + 2 cells
        # (in floats first: noise far wider than the box gives a width beyond any integer)
        periodic = np.array(model.periodic, dtype=bool)
        # a periodic window may go round more than once (noise wider than the period): no cap there
        width = np.where(periodic, np.floor(2 * radius / step) + 2,
                         np.minimum(np.floor(2 * radius / step) + 2, counts)).astype(np.int64)
        return cls(lo, step, counts, sigma, radius, width, kind,
                   cut.probability if isinstance(cut, ProbabilityCutoff) else None,
                   np.array(model.std, dtype=np.float64), tuple(bool(x) for x in periodic))

    def radius_for(self, i: int, sigma: torch.Tensor) -> torch.Tensor:
        """The truncation radius along dimension i of pairs with standard deviations ``sigma``."""
        if self.cutoff_kind == "probability":
            assert self.cutoff_probability is not None  # set with the kind, in from_model
            r = sigma * float(-ndtri(self.cutoff_probability / 2))
        else:
            r = torch.full_like(sigma, float(self.declared_radius[i]))
        return torch.minimum(r, TRIM_SIGMAS * sigma)

    @property
    def dim(self) -> int:
        return int(self.counts.size)


@dataclass
class PairKernel:
    """Kernel data of a batch of B pairs, for the dimensions ``dims``.

    ``start[:, k]`` is the index of the first window cell along ``dims[k]``, in 0 .. n (the window's
    cells past the grid's end have value 0), ``prob[k]`` the (B, W) probabilities of the window's
    cells (zero beyond the radius)."""

    dims: tuple[int, ...]
    start: torch.Tensor
    prob: list[torch.Tensor]

    def index(self, i: torch.Tensor) -> "PairKernel":
        return PairKernel(self.dims, self.start[i], [p[i] for p in self.prob])


def _phi_diff(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Φ(b) - Φ(a) for a <= b, accurate in both tails."""
    upper = torch.special.ndtr(-a) - torch.special.ndtr(-b)
    lower = torch.special.ndtr(b) - torch.special.ndtr(a)
    return torch.where(a > 0, upper, lower)


def window_probabilities(mean: torch.Tensor, win: Window, dims: Sequence[int],
                         sigma: torch.Tensor | None = None) -> PairKernel:
    """Windows and probabilities along ``dims`` for means of shape (B, n); ``sigma`` (B, n) gives
    each pair its own standard deviations (a GP error's), within the window's largest."""
    starts, probs = [], []
    for i in dims:
        m = mean[:, i]
        lo, step, n, w = float(win.lo[i]), float(win.step[i]), int(win.counts[i]), int(win.width[i])
        if win.wraps(i):  # the mean in the canonical period: its window's cells j stand for j mod n
            m = lo + torch.remainder(m - lo, n * step)
        r: float | torch.Tensor
        sd: float | torch.Tensor
        if sigma is None:
            r, sd = float(win.radius[i]), float(win.sigma[i])
        else:
            r = win.radius_for(i, sigma[:, i])
            sd = sigma[:, i, None]  # broadcast over the window's cells below
        # the first cell whose interior meets (m - r, m + r), robust to the rounding of the floor
        first = torch.floor((m - r - lo) / step)
        first = torch.where(lo + first * step > m - r, first - 1, first)
        first = torch.where(lo + (first + 1) * step <= m - r, first + 1, first)
        # the w cells from there hold every such cell (w never exceeds the grid); n: none in the grid
        first = (first if win.wraps(i) else torch.clamp(first, 0, n)).to(torch.int64)
        j = first[:, None] + torch.arange(w, device=mean.device)[None, :]
        left = lo + j.to(mean.dtype) * step
        right = lo + (j + 1).to(mean.dtype) * step
        p = _phi_diff((left - m[:, None]) / sd, (right - m[:, None]) / sd)
        meets = (right > (m - r)[:, None]) & (left < (m + r)[:, None])
        probs.append(torch.where(meets, p, torch.zeros((), dtype=p.dtype, device=p.device)))
        starts.append(first)
    start = torch.stack(starts, dim=1) if starts else torch.zeros((mean.shape[0], 0), dtype=torch.int64,
                                                                   device=mean.device)
    return PairKernel(tuple(dims), start, probs)


def mass_accounting(mean: torch.Tensor, win: Window, kernel: PairKernel,
                    sigma: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(outside, dropped) per pair: mass leaving the state box, and mass inside the box but outside
    the window. ``kernel`` must cover every dimension."""
    inside = torch.ones(mean.shape[0], dtype=mean.dtype, device=mean.device)
    kept = torch.ones_like(inside)
    for k, i in enumerate(kernel.dims):
        lo, n = float(win.lo[i]), int(win.counts[i])
        sd = float(win.sigma[i]) if sigma is None else sigma[:, i]
        hi = lo + n * float(win.step[i])
        m = mean[:, i]
        if win.wraps(i):  # nothing leaves the box along a periodic dimension; every window cell is a cell
            kept = kept * kernel.prob[k].sum(1)
            continue
        inside = inside * _phi_diff((lo - m) / sd, (hi - m) / sd)
        j = kernel.start[:, k:k + 1] + torch.arange(kernel.prob[k].shape[1], device=mean.device)[None, :]
        in_grid = (j >= 0) & (j < n)
        kept = kept * torch.where(in_grid, kernel.prob[k], torch.zeros((), dtype=mean.dtype, device=mean.device)).sum(1)
    outside = torch.clamp(1 - inside, min=0.0)
    dropped = torch.clamp(inside - kept, min=0.0)
    return outside, dropped


def pair_bytes(win: Window, dims: Sequence[int]) -> int:
    """Bytes a cached pair costs for ``dims``: a start index and W probabilities per dimension."""
    return int(sum(8 + 8 * int(win.width[i]) for i in dims))


def window_size(win: Window, dims: Sequence[int]) -> int:
    return int(math.prod(int(win.width[i]) for i in dims)) if dims else 1


# ---------------------------------------------------------------------------------------------
# Bounds over an interval of means (the certificate's sound interval bound)

_WIDEN_REL = 1e-12  # outward widening of computed probabilities: several ulps of CDF error and more
_WIDEN_ABS = 1e-15
_WRAP_CAP = 64  # turns of the period a periodic dimension's interval window may span


@dataclass
class IntervalKernel:
    """Per dimension, over every mean m_i in [m_lo_i, m_hi_i] of a batch of B pairs: the window of
    cells any such mean's truncation window meets (``start``, ``valid``), the least and the greatest
    probability of each of its cells (``lo`` counts a cell as 0 unless every mean's window holds it,
    as the engine's truncation does), the least and greatest mass inside the box along the dimension,
    and ``tail``, an upper bound of the mass beyond the radius of the mean."""

    start: torch.Tensor  # (B, n)
    valid: list[torch.Tensor]  # (B, W_i) bool: the cell lies in the grid and meets some window
    lo: list[torch.Tensor]
    hi: list[torch.Tensor]
    inside_lo: torch.Tensor  # (B, n)
    inside_hi: torch.Tensor
    tail: torch.Tensor  # (n,)


def _upper_over_sigma(near: torch.Tensor, far: torch.Tensor, s_lo: torch.Tensor, s_hi: torch.Tensor) -> torch.Tensor:
    """max over σ in [s_lo, s_hi] of Φ(far/σ) - Φ(near/σ) for distances 0 <= near <= far (a cell seen
    from a mean outside it): unimodal in σ with its peak at σ*² = (far² - near²) / (2 ln(far/near))."""
    with torch.no_grad():
        ratio = torch.where(near > 0, far / near.clamp(min=1e-300), torch.full_like(far, math.inf))
        star = torch.sqrt(((far ** 2 - near ** 2) / (2 * torch.log(ratio))).clamp(min=0.0))
        star = torch.where(torch.isfinite(star), star, s_lo)
    best = _phi_diff(near / s_lo, far / s_lo)
    for sd in (s_hi, torch.minimum(torch.maximum(star, s_lo), s_hi)):
        best = torch.maximum(best, _phi_diff(near / sd, far / sd))
    return best


def _cell_upper(left: torch.Tensor, right: torch.Tensor, m_star: torch.Tensor, s_lo: torch.Tensor,
                s_hi: torch.Tensor) -> torch.Tensor:
    """The greatest probability of [left, right] for the mean m_star and σ in [s_lo, s_hi]."""
    inside = (m_star >= left) & (m_star <= right)
    near = torch.where(m_star < left, left - m_star, m_star - right).clamp(min=0.0)
    far = torch.where(m_star < left, right - m_star, m_star - left).clamp(min=0.0)
    outside_value = _upper_over_sigma(near, far, s_lo, s_hi)
    inside_value = _phi_diff((left - m_star) / s_lo, (right - m_star) / s_lo)  # decreasing in σ
    return torch.where(inside, inside_value, outside_value)


def _meeting_cells(a: torch.Tensor, b: torch.Tensor, L: float, step: float, n: int, wraps: bool
                   ) -> tuple[torch.Tensor, int, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The window of the cells whose interior meets [a, b] (per row): its first cell, its width w (the
    widest row's, at most the grid; a periodic dimension's up to _WRAP_CAP turns), each cell's edges,
    and whether the cell lies in the grid (always, periodic) and meets the row's interval."""
    first = torch.floor((a - L) / step)
    first = torch.where(L + first * step > a, first - 1, first)
    first = torch.where(L + (first + 1) * step <= a, first + 1, first)
    first = (first if wraps else torch.clamp(first, 0, n)).to(torch.int64)
    span = float((b - a).max()) if b.numel() else 0.0
    ratio = span / step
    cap = _WRAP_CAP * n if wraps else n
    w = int(min(cap, math.floor(ratio) + 2)) if math.isfinite(ratio) else cap
    j = first[:, None] + torch.arange(w, device=a.device)[None, :]
    left = L + j.to(a.dtype) * step
    right = L + (j + 1).to(a.dtype) * step
    valid = ((j < n) | wraps) & (right > a[:, None]) & (left < b[:, None])
    return first, w, left, right, valid


def _box_mass(lo_m: torch.Tensor, hi_m: torch.Tensor, sl: torch.Tensor, sh: torch.Tensor, L: float, H: float
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """The least and the greatest mass inside [L, H] along a dimension, for means in [lo_m, hi_m] and
    standard deviations in [sl, sh], widened outward."""
    corners = functools.reduce(torch.minimum, [_phi_diff((L - m) / sd, (H - m) / sd)
                                               for m in (lo_m, hi_m) for sd in (sl, sh)])
    centre = torch.minimum(torch.maximum(torch.full_like(lo_m, (L + H) / 2), lo_m), hi_m)
    upper = _cell_upper(torch.full_like(lo_m, L), torch.full_like(lo_m, H), centre, sl, sh)
    return ((corners * (1 - _WIDEN_REL) - _WIDEN_ABS).clamp(min=0.0),
            (upper * (1 + _WIDEN_REL) + _WIDEN_ABS).clamp(max=1.0))


def interval_window_probabilities(m_lo: torch.Tensor, m_hi: torch.Tensor, win: Window,
                                  s_lo: torch.Tensor | None = None, s_hi: torch.Tensor | None = None
                                  ) -> IntervalKernel:
    """Sound per-dimension probability bounds for means anywhere in the boxes [m_lo, m_hi] (B, n)
    and standard deviations in [s_lo, s_hi] (B, n; default the model's σ).

    Along a dimension the probability of cell [a, b] is, for a fixed σ, unimodal in the mean with its
    peak at (a + b) / 2, and for a fixed mean either decreasing in σ (a mean inside the cell) or
    unimodal in σ: its least value over the box lies at a corner, its greatest at the mean nearest the
    peak and the σ that maximises it there. The same holds for the mass inside the state box [L, H]."""
    B = m_lo.shape[0]
    starts, valids, los, his, in_lo, in_hi = [], [], [], [], [], []
    for i in range(win.dim):
        lo_m, hi_m = m_lo[:, i], m_hi[:, i]
        L, step, n = float(win.lo[i]), float(win.step[i]), int(win.counts[i])
        if s_lo is None or s_hi is None:
            sl = torch.full((B,), float(win.sigma[i]), dtype=m_lo.dtype)
            sh = sl
        else:
            sl, sh = s_lo[:, i], s_hi[:, i]
        r_min, r_max = win.radius_for(i, sl), win.radius_for(i, sh)
        wraps = win.wraps(i)
        if wraps:  # the means' box moved by whole periods so that it starts in the canonical one
            shift = torch.floor((lo_m - L) / (n * step)) * (n * step)
            lo_m, hi_m = lo_m - shift, hi_m - shift
        a, b = lo_m - r_max, hi_m + r_max
        first, w, left, right, valid = _meeting_cells(a, b, L, step, n, wraps)
        corners = functools.reduce(torch.minimum, [
            _phi_diff((left - m[:, None]) / sd[:, None], (right - m[:, None]) / sd[:, None])
            for m in (lo_m, hi_m) for sd in (sl, sh)])
        # every (mean, σ) keeps the cell in its truncation window: the narrowest window, at both ends
        held = (lo_m[:, None] > left - r_min[:, None]) & (hi_m[:, None] < right + r_min[:, None])
        peak = torch.minimum(torch.maximum((left + right) / 2, lo_m[:, None]), hi_m[:, None])
        upper = _cell_upper(left, right, peak, sl[:, None].expand_as(left), sh[:, None].expand_as(left))
        zero = torch.zeros((), dtype=m_lo.dtype, device=m_lo.device)
        lo_p = torch.where(valid & held, corners * (1 - _WIDEN_REL) - _WIDEN_ABS, zero).clamp_(min=0.0)
        hi_p = torch.where(valid, upper * (1 + _WIDEN_REL) + _WIDEN_ABS, zero).clamp_(max=1.0)
        if wraps:
            # no mass leaves the box along a periodic dimension, unless the window was capped: then
            # what lies beyond it is unaccounted for, and may all be failure (sound, and never seen)
            covered = torch.floor((b - a) / step) + 2 <= w  # the w cells from ``first`` hold [a, b]
            in_lo.append(torch.where(covered, 1.0, 0.0).to(lo_m.dtype))
            in_hi.append(torch.ones_like(lo_m))
        else:
            box_lo, box_hi = _box_mass(lo_m, hi_m, sl, sh, L, L + n * step)
            in_lo.append(box_lo)
            in_hi.append(box_hi)
        starts.append(first)
        valids.append(valid)
        los.append(lo_p)
        his.append(hi_p)
    # the mass beyond the radius, 2 Φ(-r/σ): largest at the widest σ (a fixed radius) or constant
    tail = torch.tensor([min(1.0, 2 * float(torch.special.ndtr(torch.tensor(-float(win.radius[i]) / float(win.sigma[i]),
                                                                              dtype=torch.float64)))
                             * (1 + _WIDEN_REL) + _WIDEN_ABS) for i in range(win.dim)], dtype=m_lo.dtype)
    return IntervalKernel(torch.stack(starts, dim=1), valids, los, his, torch.stack(in_lo, dim=1),
                          torch.stack(in_hi, dim=1), tail)
