"""Source positions and user-facing diagnostics.

Every mistake in a user's file becomes a :class:`Diagnostic`: ``file:line:col: error: message``,
the source line, a caret under the offending text and, where we can guess, a hint. The CLI prints
them and exits 2; nothing a user wrote ever produces a traceback.
"""

from __future__ import annotations

import difflib
import functools
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

MAX_FILE_BYTES = 1 << 20  # a model or specification file larger than 1 MiB is refused (E008)
MAX_REPORTED = 50  # the most problems one pass reports; the rest are counted ("... and N more")
BOM = "\ufeff"


# What a terminal acts on instead of showing (docs/language.md, "Diagnostics"): the C0 controls, DEL
# and the C1 controls (ESC, CR, BS, CSI ... move the cursor, recolour, rewrite what was printed), the
# line and paragraph separators, and the bidirectional controls (they reorder what is shown: "Trojan
# Source"). Every one is shown as its escape, \xNN or \uNNNN, never sent raw.
ESCAPED = (*range(0x20), *range(0x7F, 0xA0), 0x061C, 0x200E, 0x200F, 0x2028, 0x2029, *range(0x202A, 0x202F),
           *range(0x2066, 0x206A))
_UNSAFE = re.compile("[" + "".join(re.escape(chr(c)) for c in ESCAPED) + "]")
_NOT_TAB = re.compile(r"[^\t]")


def escape(char: str) -> str:
    r"""The visible escape of one character: ``\x1b`` for ESC (4 characters), ``\u2028`` above U+00FF."""
    code = ord(char)
    return f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}"


@functools.lru_cache(maxsize=None)
def _table(keep: str) -> dict[int, str]:
    return {c: escape(chr(c)) for c in ESCAPED if chr(c) not in keep}


def printable(text: str, *, keep: str = "") -> str:
    r"""``text`` safe to show on a terminal: every character of :data:`ESCAPED` but those in ``keep``
    (e.g. "\t", or "\t\n" for a document) replaced by its :func:`escape`; a backslash stays as it is."""
    if _UNSAFE.search(text) is None:  # the usual case, at the speed of a regular expression
        return text
    return text.translate(_table(keep))


def split_lines(text: str) -> list[str]:
    r"""The lines of ``text`` as the parser counts them: split at "\n" only (never at \f, \v,
    \x1c-\x1e, \x85, \u2028 or \u2029, which str.splitlines also takes), a CR of CRLF dropped."""
    return [line[:-1] if line.endswith("\r") else line for line in text.split("\n")]


@dataclass(frozen=True)
class Source:
    """The text of one input file (or a string given in code), kept so messages can quote it.

    A leading UTF-8 byte order mark is dropped, so columns count from the first visible character."""

    path: str
    text: str = field(repr=False)

    def __post_init__(self) -> None:
        if self.text.startswith(BOM):
            object.__setattr__(self, "text", self.text[len(BOM):])

    @classmethod
    def read(cls, path: str | Path, *, max_bytes: int = MAX_FILE_BYTES) -> "Source":
        """The file's text; E001 when it cannot be read or is not UTF-8, E008 when it holds more than
        ``max_bytes`` (found after reading at most that many bytes and one)."""
        p = Path(path)
        try:
            with p.open("rb") as fh:
                data = fh.read(max_bytes + 1)  # never more: a huge file is refused unread
        except FileNotFoundError:
            raise InputFileError(f"no such file: {p}", hint="check the path", code="E001") from None
        except IsADirectoryError:
            raise InputFileError(f"{p} is a folder, not a file", code="E001") from None
        except OSError as exc:
            raise InputFileError(f"cannot read {p}: {exc.strerror}", code="E001") from None
        except ValueError as exc:  # a path with a NUL byte
            raise InputFileError(f"cannot read {p}: {exc}", code="E001") from None
        if len(data) > max_bytes:
            size = f"{max_bytes >> 20} MiB" if max_bytes % (1 << 20) == 0 else f"{max_bytes} bytes"
            raise InputFileError(f"{p} is larger than {size}, the most nnsynth reads from one input file",
                                 code="E008",
                                 hint="a model or specification is a few lines of text; is this the right file?")
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise InputFileError(f"{p} is not UTF-8 text (byte {exc.start})", code="E001") from None
        from . import reads  # below this module: it imports nothing of ours

        reads.note(p, data)  # the run's certificate names the digest of exactly these bytes
        return cls(str(path), text)

    @functools.cached_property
    def lines(self) -> tuple[str, ...]:
        """The lines as the parser counts them (see :func:`split_lines`)."""
        return tuple(split_lines(self.text))

    def line(self, number: int) -> str:
        lines = self.lines
        return lines[number - 1] if 1 <= number <= len(lines) else ""

    @property
    def directory(self) -> Path:
        return Path(self.path).parent


@dataclass(frozen=True)
class Span:
    """A region of a source file; lines and columns are 1-based, the end column exclusive."""

    source: Source = field(compare=False, repr=False)
    line: int
    column: int
    end_line: int
    end_column: int

    @classmethod
    def at_end(cls, source: Source) -> "Span":
        lines = list(source.lines)
        if len(lines) > 1 and lines[-1] == "":  # a final line break ends the last line
            lines.pop()
        last = len(lines)
        col = len(lines[-1]) + 1
        return cls(source, last, col, last, col + 1)

    def to(self, other: "Span") -> "Span":
        return Span(self.source, self.line, self.column, other.end_line, other.end_column)

    def __str__(self) -> str:
        return f"{self.source.path}:{self.line}:{self.column}"


def at_line(span: "Span | None") -> str:
    """'line N' of a declaration's span, for messages that point back at an earlier one."""
    return f"line {span.line}" if span is not None else "another declaration"


class Diagnostic(Exception):
    """A problem in a user's input, with its position. Subclasses say which stage found it.

    ``code`` is stable (documented in docs/language.md), ``message`` is one line, ``hint`` says what
    to do. ``also`` carries further problems found in the same pass, so a user sees them all at once.
    """

    severity = "error"

    def __init__(
        self,
        message: str,
        span: Span | None = None,
        *,
        hint: str | None = None,
        code: str,
        also: Sequence["Diagnostic"] = (),
        omitted: int = 0,
    ) -> None:
        super().__init__(message)
        self.message = message
        self.span = span
        self.hint = hint
        self.code = code
        self.also = tuple(also)
        self.omitted = omitted  # further problems of the same pass, counted but not reported

    def __reduce__(self) -> tuple[Any, ...]:
        # its keyword-only code cannot go through Exception's default (positional) pickling; a Ray
        # worker's warning or refusal travels to the driver this way
        return (_restore_diagnostic, (type(self), self.args, dict(self.__dict__)))

    @property
    def path(self) -> str | None:
        return self.span.source.path if self.span else None

    @property
    def line(self) -> int | None:
        return self.span.line if self.span else None

    @property
    def column(self) -> int | None:
        return self.span.column if self.span else None

    def render_one(self) -> str:
        """This diagnostic alone: location line, quoted source with a caret, hint."""
        head = f"{self.severity}[{self.code}]: {self.message}"
        # the message, the path and the hint echo what a user wrote: control characters as escapes
        out = [printable(head if self.span is None else f"{self.span}: {head}")]
        if self.span is not None:
            out += self._quote()
        if self.hint:
            out.append(printable(f"  hint: {self.hint}"))
        return "\n".join(out)

    def _quote(self) -> list[str]:
        """The source line, its control characters escaped (tabs kept), and the caret under the span,
        counted in the escaped line: an escaped character is as wide as its escape."""
        assert self.span is not None
        text = self.span.source.line(self.span.line)
        if not text:
            return []
        gutter = f"{self.span.line:>5} | "
        start = self.span.column - 1
        end = self.span.end_column - 1 if self.span.end_line == self.span.line else len(text)
        width = max(1, len(printable(text[start:end], keep="\t"))) if start < len(text) else 1
        # Reproduce tabs so the caret lines up however the terminal expands them.
        pad = _NOT_TAB.sub(" ", printable(text[:start], keep="\t"))
        return [gutter + printable(text, keep="\t"), " " * (len(gutter) - 2) + "| " + pad + "^" * width]

    def render(self) -> str:
        text = "\n".join(d.render_one() for d in (self, *self.also))
        if self.omitted and self.severity == "warning":
            text += f"\n... and {self.omitted} more warnings, not shown"
        elif self.omitted:
            text += f"\n... and {self.omitted} more problems, not shown: fix these first"
        return text

    def __str__(self) -> str:
        return self.render()


class InputFileError(Diagnostic):
    """A file that cannot be read, or a data file a model refers to that is missing or malformed."""


class SyntaxDiagnostic(Diagnostic):
    """The text does not follow the grammar."""


class ModelError(Diagnostic):
    """A model file that parses but breaks a rule of the model language."""


class SpecError(Diagnostic):
    """A specification file that parses but breaks a rule of the specification language."""


class DomainError(Diagnostic):
    """An expression leaves the domain of a function (log, sqrt, division, tan) over a box."""


def _restore_diagnostic(cls: type[Diagnostic], args: tuple[Any, ...], state: dict[str, Any]) -> Diagnostic:
    d = cls.__new__(cls)
    Exception.__init__(d, *args)
    d.__dict__.update(state)
    return d


class DiagnosticWarning(Diagnostic):
    """Not an error: something the user probably wants to know (never raised, only collected)."""

    severity = "warning"


class ResourceError(Diagnostic):
    """A limit: a size over a documented cap, or a memory estimate over the budget (E601-E608,
    :mod:`nnsynth_spec.limits`), found before anything large is allocated. ``needed`` is the
    estimate and ``limit`` the cap or budget it exceeds, both in ``unit`` ("bytes", "cells", ...);
    ``knob`` names the setting that changes it (an option, or a line of the model or spec)."""

    def __init__(self, message: str, span: Span | None = None, *, code: str, hint: str | None = None,
                 needed: float | None = None, limit: float | None = None, unit: str = "", knob: str | None = None,
                 also: Sequence["Diagnostic"] = (), omitted: int = 0) -> None:
        super().__init__(message, span, hint=hint, code=code, also=also, omitted=omitted)
        self.needed, self.limit, self.unit, self.knob = needed, limit, unit, knob


class UsageError(Diagnostic):
    """A command-line option or argument that is wrong (E011): a value out of range, an unknown
    option, a missing argument. It has no span; ``usage`` is the command's usage line."""

    def __init__(self, message: str, *, code: str = "E011", hint: str | None = None, usage: str = "") -> None:
        super().__init__(message, None, hint=hint, code=code)
        self.usage = usage


class InternalError(Exception):
    """A bug in nnsynth, not in its input: any exception that is not a :class:`Diagnostic`. The CLI
    reports it with the request to file it (exit 3); ``--debug`` shows the traceback."""

    def __init__(self, cause: BaseException) -> None:
        super().__init__(f"{type(cause).__name__}: {cause}")
        self.cause = cause

    def render(self) -> str:
        return (f"internal error: {printable(str(self))}\n"
                "  this is a bug in nnsynth; run again with --debug for the traceback and report it")


# Exit codes (docs/cli.md): one mapping from what went wrong to the code a CI job sees.
EXIT_OK, EXIT_NOT_CERTIFIED, EXIT_BAD_INPUT, EXIT_INTERNAL = 0, 1, 2, 3
EXIT_INTERRUPTED = 130  # the shell's code for SIGINT


def exit_code(exc: BaseException) -> int:
    """The exit code of a run that ended with ``exc``: bad input, usage and limits are the user's to
    fix (2); an interruption is 130; anything else is a bug (3)."""
    if isinstance(exc, Diagnostic):
        return EXIT_BAD_INPUT
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED
    return EXIT_INTERNAL


def too_deep() -> Diagnostic:
    """An input nested beyond what the parser and the tree walkers follow (Python's recursion limit)."""
    return Diagnostic("an input is nested too deeply for nnsynth to follow", code="E106",
                      hint='split long sums and deeply nested expressions or formulas (docs/language.md, "Limits")')


def suggest(name: str, candidates: Iterable[str]) -> str | None:
    """The closest candidate to a misspelt name, or None when nothing is close."""
    matches = difflib.get_close_matches(name, list(candidates), n=1, cutoff=0.6)
    return matches[0] if matches else None


def did_you_mean(name: str, candidates: Iterable[str], *, otherwise: str | None = None) -> str | None:
    candidates = list(candidates)
    best = suggest(name, candidates)
    if best is not None:
        return f"did you mean '{best}'?"
    return otherwise


class Collector:
    """Gathers the problems of one pass; ``raise_if_any`` raises the first with the rest attached."""

    def __init__(self, kind: type[Diagnostic]) -> None:
        self.kind = kind
        self.errors: list[Diagnostic] = []
        self.warnings: list[DiagnosticWarning] = []

    def error(self, message: str, span: Span | None, *, code: str, hint: str | None = None) -> None:
        self.errors.append(self.kind(message, span, hint=hint, code=code))

    def add(self, diagnostic: Diagnostic) -> None:
        self.errors.append(diagnostic)

    def warn(self, message: str, span: Span | None, *, code: str, hint: str | None = None) -> None:
        if len(self.warnings) < MAX_REPORTED:
            self.warnings.append(DiagnosticWarning(message, span, hint=hint, code=code))
        else:  # counted on the last one kept, whose rendering says so
            self.warnings[-1].omitted += 1

    def raise_if_any(self) -> None:
        """Raise the first problem in file order with the next ones attached, MAX_REPORTED in all
        (each quotes its line: a thousand problems on one long line would print gigabytes)."""
        if self.errors:
            first, *rest = sorted(self.errors, key=_position)
            kept = rest[:MAX_REPORTED - 1]
            raise first.__class__(
                first.message, first.span, hint=first.hint, code=first.code, also=kept,
                omitted=len(rest) - len(kept),
            )


def _position(d: Diagnostic) -> tuple[int, int]:
    return (d.span.line, d.span.column) if d.span else (10**9, 0)
