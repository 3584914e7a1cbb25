"""What ``nnsynth-check`` shows while and after it runs: phase progress (rich on a terminal, plain
lines otherwise, nothing with --quiet) and the run's text summary. Part of the command line: the core
modules only call the ``progress(what, done, total)`` callbacks this module provides."""

from __future__ import annotations

import time
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Iterator, TextIO

from .diagnostics import printable

if TYPE_CHECKING:
    from rich.progress import TaskID


# The stable keys of the run's phases in the JSON summary (docs/cli.md): a phase's label may name its
# grid ("synthesis (grid refined 2x: 512 cells)"); its key does not, and repeated phases add up.
PHASE_KEYS = (("parse", "parse"), ("GP error fit", "gp_error_fit"), ("abstraction", "abstraction"),
              ("lattice", "abstraction"), ("synthesis", "synthesis"), ("interval bound", "interval_bound"),
              ("certificate", "certificate"), ("writing", "writing"), ("report", "report"))


def phase_key(name: str) -> str:
    """The JSON key of the phase labelled ``name``."""
    for prefix, key in PHASE_KEYS:
        if name.startswith(prefix):
            return key
    return "_".join("".join(c if c.isalnum() else " " for c in name.split(" (")[0].lower()).split())


class Reporter:
    """Phases of a run and their progress, on ``stream`` (standard error)."""

    def __init__(self, stream: TextIO, mode: str) -> None:
        if mode not in ("rich", "plain", "quiet"):
            raise ValueError(f"Reporter: mode is rich, plain or quiet, not {mode!r}")
        self.stream, self.mode = stream, mode
        self.times: dict[str, float] = {}
        self.seconds_by_key: dict[str, float] = {}  # per phase_key, for the JSON summary
        self.started = time.perf_counter()
        self._phase: str | None = None
        self._tasks: dict[str, TaskID] = {}
        self._last: dict[str, tuple[int, int]] = {}
        self._progress = None
        if mode == "rich":
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                SpinnerColumn,
                TextColumn,
                TimeElapsedColumn,
            )

            self._console = Console(file=stream)
            self._progress = Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                                      MofNCompleteColumn(), TimeElapsedColumn(), console=self._console,
                                      transient=True)

    @classmethod
    def for_stream(cls, stream: TextIO, quiet: bool) -> "Reporter":
        if quiet:
            return cls(stream, "quiet")
        tty = hasattr(stream, "isatty") and stream.isatty()
        return cls(stream, "rich" if tty else "plain")

    def _line(self, text: str) -> None:
        if self.mode == "rich":
            self._console.print(text, highlight=False)
        elif self.mode == "plain":
            print(text, file=self.stream, flush=True)

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Time a phase; say when it ends (and that it was interrupted, if it was)."""
        self._phase = name
        self._tasks.clear()
        self._last.clear()
        t0 = time.perf_counter()
        if self._progress is not None and not self._progress.live.is_started:
            self._progress.start()
        if self.mode == "plain":
            self._line(f"[{self._clock()}] {name} ...")
        try:
            yield
        except KeyboardInterrupt:
            self._stop()
            self._line(f"[{self._clock()}] {name}: interrupted")
            raise
        finally:
            took = time.perf_counter() - t0
            self.times[name] = self.times.get(name, 0.0) + took
            key = phase_key(name)
            self.seconds_by_key[key] = self.seconds_by_key.get(key, 0.0) + took
            if self._progress is not None:
                for task in self._tasks.values():
                    self._progress.remove_task(task)
            self._tasks.clear()
        self._line(f"[{self._clock()}] {name}: done in {_seconds(self.times[name])}")

    def progress(self, what: str, done: int, total: int) -> None:
        """The core's callback: ``done`` of ``total`` units of ``what`` in the current phase."""
        if self.mode == "quiet":
            return
        label = f"{self._phase}: {what}" if self._phase else what
        if self._progress is not None:
            task = self._tasks.get(what)
            if task is None:
                task = self._tasks[what] = self._progress.add_task(label, total=total)
            self._progress.update(task, completed=done, total=total)
            return
        # plain (a CI log): a line per round, and one when an inner loop finishes
        if (what == "round" or done == total) and self._last.get(what) != (done, total):
            self._last[what] = (done, total)
            self._line(f"[{self._clock()}]   {label} {done}/{total}")

    def _clock(self) -> str:
        return f"{time.perf_counter() - self.started:6.1f} s"

    def _stop(self) -> None:
        if self._progress is not None and self._progress.live.is_started:
            self._progress.stop()

    def close(self) -> None:
        self._stop()


def _seconds(s: float) -> str:
    return f"{s * 1000:.0f} ms" if s < 1 else f"{s:.2f} s"


def share_range(shares: list[float]) -> str:
    lo, hi = f"{100 * min(shares):.1f}%", f"{100 * max(shares):.1f}%"
    return lo if lo == hi else f"{lo} to {hi}"


def _mark(ok: bool) -> str:
    return "holds" if ok else "fails"


# measured by benchmarks/objectives.py (docs/objectives.md); the hint quotes it, it decides nothing
ROBUST_COST = ("4 to 47 times the centre objective's synthesis time on robot2d and room5d, about 200 times "
               "on traffic5d")


def render_run(s: dict) -> str:
    """The run's text output (the JSON summary ``s`` of docs/cli.md, as lines; the paths and names
    it echoes with their control characters escaped)."""
    layers = " ".join(str(n) for n in s["live_states_per_layer"])
    which = "V_min (everywhere)" if s["everywhere"] else "V_avg"
    verdict = "meets" if s["meets_threshold"] else "does NOT meet"
    objective = s.get("objective", "centre")
    refine = s.get("refine", 1)
    lines = [
        f"{s['model']} / {s['spec']}: {s['mode']} synthesis, {objective} objective "
        + ("(maximises V, the abstraction's value)" if objective == "centre" else
           "(maximises V_lo, the sound bound)"),
        f"  grid        {s['cells']} cells x {s['actions']} inputs ({_searched(s)}), "
        f"horizon {s['horizon']}" + (f"; the model's grid refined {refine}x per dimension" if refine > 1 else ""),
        f"  product     live automaton states per layer: {layers}",
        f"  values      V_avg {s['v_avg']:.6f}   V_min {s['v_min']:.6f}   V_max {s['v_max']:.6f}   "
        f"over {s['init_cells']} init cells",
        f"  truncation  largest dropped mass {s['max_dropped_mass']:.3g} (counted as failure)",
        f"  threshold   probability >= {s['threshold']:g}: the abstraction's {which} {verdict} it "
        "(a value of the abstraction, not a certificate)",
        f"  time        {s['seconds']:.2f} s synthesis on {s['device']}"
        + (f" ({s['kernel_path']} path)" if s["mode"] == "exhaustive" else ""),
    ]
    if "mode_choice" in s:
        c = s["mode_choice"]
        lines.insert(1, f"  mode        --mode auto chose {c['chosen']}: {c['reason']}")
    if s["mode"] == "guided":
        history = ", ".join(f"{r['v_avg']:.4f}" for r in s["rounds"])
        per_round = "V_lo avg" if objective == "robust" else "V_avg"
        agreement = [r["lift_agreement"] for r in s["rounds"] if r["lift_agreement"] is not None]
        ph = s["guided_phases"]
        lines[-1] = (f"  time        {s['seconds']:.2f} s end to end on {s['device']} "
                     f"(imitation {ph['imitation']:.2f} s, lift {ph['lift']:.2f} s, projection "
                     f"{ph['projection']:.2f} s, local DP {ph['synthesis']:.2f} s, other {ph['other']:.2f} s)")
        lines += [f"  rounds      {per_round} per round {history}; best round {s['best_round']}; "
                  f"stopped by {s['stopped_by']}"]
        if agreement:
            coverage = [r["lift_coverage"] for r in s["rounds"] if r["lift_coverage"] is not None]
            lines.append(f"  lift        the network's proposals reproduced the previous controller on "
                         f"{share_range(agreement)} of (cell, t); the next windows held it on {share_range(coverage)}")
            if not s["lift_target_met"]:
                lines.append(f"              below the {100 * s['lift_target']:.0f}% the design asks of a lift "
                             "within --lift-epochs: the network did not memorise the whole controller")
        if s["bootstrap"]:
            lines.append(f"  note        {s['bootstrap']}")
    m, iv, mc = s["margin"], s["interval"], s["monte_carlo"]
    lines += [
        (f"  margin      ς = λ·H·A·L_τ = {m['lambda']:.4g}·{m['horizon']}·{m['measure']:.4g}·{m['l_tau']:.4g} = "
         f"{m['value']:.4g}" + (" (L_f declared)" if m["lipschitz_declared"] is not None else "")
         + f": {_mark(m['holds'])}" if m["value"] is not None else "  margin      ς unavailable: fails"),
        f"              {m['reason']}",
        f"  bound       sound interval bound: V_lo avg {iv['v_lo_avg']:.6f}, min {iv['v_lo_min']:.6f}"
        + f": {_mark(iv['holds'])}",
    ]
    ref = s.get("refinement")
    if ref and (len(ref["tried"]) > 1 or ref["stopped_by"] != "--refine"):
        steps = "; ".join(f"K={r['refine']} ({r['leaves']} leaves): {r['v_lo']:.4f}" if r.get("leaves") is not None else
                          f"K={r['refine']} ({r['cells']} cells): {r['v_lo']:.4f}" for r in ref["tried"])
        which = "V_lo min" if s["everywhere"] else "V_lo avg"
        lines.append(f"  refinement  {which} per grid {steps}; stopped: {ref['stopped_by']}")
    if objective == "centre" and not s["certified"]:
        lines.append("  hint        not certified: --objective robust maximises V_lo, the bound the certificate "
                     f"rests on, instead of V (docs/objectives.md: it took {ROBUST_COST})")
    if mc["samples"]:
        lines.append(f"  simulation  {mc['successes']} of {mc['samples']} closed-loop trajectories satisfy the spec: "
                     f"[{mc['ci_low']:.4f}, {mc['ci_high']:.4f}] ({100 * mc['confidence']:.0f}% Clopper-Pearson), "
                     "consistent with V_lo")
    cost = s.get("expected_cost")
    if cost is not None:
        lines += _cost_lines(cost)
    for alarm in s.get("alarms", []):
        lines.append(f"  ALARM       {alarm['message']}")
    return "".join(printable(line) + "\n" for line in lines)


def _cost_lines(c: dict) -> list[str]:
    """The expected cost J (docs/objectives.md, "Cost"): how it was weighed and what the controller spends."""
    if c["method"] == "lexicographic":
        how = f"lexicographic: the best V within {c['tolerance']:.3g}, then the least J"
    elif c["method"] == "constrained":
        how = (f"constrained: the least J with V_avg >= p, Lagrangian weight {c['weight']:.4g} after "
               f"{len(c['probes'])} probes")
    else:  # off: no tolerance, no weight (each formatted only where it exists)
        how = "not weighed (--cost off)"
    out = [f"  cost        J = E Σ c(x_t, u_t), c = {c['expression']}; {how}",
           f"              J_avg {c['j_avg']:.6g} (abstraction), sound enclosure [{c['j_lo_avg']:.6g}, "
           f"{c['j_hi_avg']:.6g}] over the init cells"]
    if c["mc_mean"] is not None:
        out.append(f"              Monte Carlo {c['mc_mean']:.6g} [{c['mc_ci_low']:.6g}, {c['mc_ci_high']:.6g}] "
                   "(99% normal interval), within the enclosure")
    return out


def summary_rows(s: dict) -> list[tuple[str, str, str, str]]:
    """(quantity, value, verdict, time) rows of the closing table, each cell safe to print."""
    m, iv, mc = s["margin"], s["interval"], s["monte_carlo"]
    t = s.get("phase_seconds", {})
    alarms = {a["kind"] for a in s.get("alarms", [])}
    rows = [
        ("V_avg (abstraction)", f"{s['v_avg']:.6f}", ("meets p" if s["meets_threshold"] else "below p")
         + (" — OVERCLAIMS" if "overclaims" in alarms else ""),
         # every grid the refinement tried: each phase is named with its grid
         _seconds(sum(v for k, v in t.items() if k.startswith("synthesis")) if t else s["seconds"])),
        ("ς (Theorem 1)", "unavailable" if m["value"] is None else f"{m['value']:.4g}",
         _mark(m["holds"]) + (" (vacuous)" if m["vacuous"] else ""),
         _seconds(m["seconds"])),
        ("V_lo avg (sound bound)", f"{iv['v_lo_avg']:.6f}", _mark(iv["holds"]), _seconds(iv["seconds"])),
    ]
    if mc["samples"]:
        rows.append(("Monte Carlo 99%", f"[{mc['ci_low']:.4f}, {mc['ci_high']:.4f}]",
                     "BELOW V_lo" if "unsound" in alarms else "below V_avg" if "overclaims" in alarms
                     else "consistent", _seconds(mc["seconds"])))
    cost = s.get("expected_cost")
    if cost is not None:
        rows.append(("J_avg (expected cost)", f"{cost['j_avg']:.6g}",
                     f"enclosure [{cost['j_lo_avg']:.4g}, {cost['j_hi_avg']:.4g}]", _seconds(cost["seconds"])))
    rows.append(("verdict", s["verdict"].upper(), "", _seconds(s.get("total_seconds", 0.0))))
    rows.append(("certificate", s["certificate"], "", ""))
    if s.get("report"):
        rows.append(("report", s["report"], "", _seconds(t.get("report", 0.0))))
    if s.get("junit"):
        rows.append(("JUnit", s["junit"], "", ""))
    return [(printable(q), printable(v), printable(verdict), t) for q, v, verdict, t in rows]


def _searched(s: dict) -> str:
    """How many inputs a cell's search took: never more than there are (a guided window may repeat one)."""
    per_cell, actions = s["actions_per_cell"], s["actions"]
    if per_cell <= actions:
        return f"{per_cell} searched per cell"
    return f"all {actions} searched per cell: the windows' {per_cell} candidates repeat some"


def verdict_line(s: dict) -> str:
    """The run in one line (``--quiet``): the verdict, what it rests on, where the certificate is."""
    return printable(f"{'CERTIFIED' if s['certified'] else 'NOT CERTIFIED'} {Path(s['model']).name} / "
                     f"{Path(s['spec']).name}: {s['reason']} ({s['certificate']})")


def render_summary(s: dict, out: TextIO) -> None:
    """The closing table: rich on a terminal, aligned text otherwise; the names and paths in it with
    their control characters escaped (and, for rich, as text: a '[' in a path is no markup)."""
    rows = summary_rows(s)
    head = ("", "value", "verdict", "time")
    again = printable(f"check it again: nnsynth-check verify {s['certificate']}")
    if hasattr(out, "isatty") and out.isatty():
        from rich.console import Console
        from rich.table import Table
        from rich.text import Text

        title = Text(printable(f"nnsynth: {Path(s['model']).name} / {Path(s['spec']).name}"))
        table = Table(title=title, title_justify="left")
        for h in head:
            table.add_column(h, overflow="fold")
        for q, v, verdict, t in rows:
            style = None
            if q == "verdict":
                style = "bold green" if s["certified"] else "bold red"
            table.add_row(Text(q), Text(v), Text(verdict), Text(t), style=style)
        console = Console(file=out)
        console.print(table)
        console.print(Text(again), highlight=False)
        return
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(4)]
    out.write("  " + "  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip() + "\n")
    for r in rows:
        out.write("  " + "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() + "\n")
    out.write(f"  {again}\n")
