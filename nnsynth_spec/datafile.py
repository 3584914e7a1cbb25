"""CSV data files named by a model (a guide's expert trajectories, a GP error's observations):
the named columns as a float array, or an input error that names the file, the line and the fix."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Sequence

import numpy as np

from .diagnostics import InputFileError


def read_columns(path: Path, need: Sequence[str], what: str, *, unreadable_code: str = "E240") -> np.ndarray:
    """The columns ``need`` of the CSV file ``path`` (a header row, then one row per line; blank lines
    are skipped) as an array (rows, len(need)). ``what`` names the file in messages."""
    try:
        with Path(path).open(newline="", encoding="utf-8") as fh:
            rows = list(enumerate(csv.reader(fh), 1))
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else "not UTF-8"
        raise InputFileError(f"cannot read the {what} file {path}: {reason}", code=unreadable_code) from None
    if not rows:
        raise InputFileError(f"the {what} file {path} is empty", code="E242")
    header = [h.strip() for h in rows[0][1]]
    missing = [c for c in need if c not in header]
    if missing:
        raise InputFileError(f"the {what} file {path} lacks the columns {', '.join(missing)}", code="E241",
                             hint="the header must name: " + ",".join(need))
    cols = [header.index(c) for c in need]
    body = [(line, r) for line, r in rows[1:] if any(cell.strip() for cell in r)]
    values = np.empty((len(body), len(cols)))
    for k, (line, r) in enumerate(body):
        try:
            values[k] = [float(r[c]) for c in cols]
        except (ValueError, IndexError):
            raise InputFileError(f"the {what} file {path}, line {line}: a value that is not a number, or a "
                                 "missing column", code="E242",
                                 hint="every cell of the named columns holds a decimal number") from None
    bad = ~np.all(np.isfinite(values), axis=1)
    if bad.any():
        raise InputFileError(f"the {what} file {path}, line {body[int(np.flatnonzero(bad)[0])][0]}: NaN or inf",
                             code="E243", hint="remove or repair the row: nothing can be learned from a missing value")
    if values.shape[0] == 0:
        raise InputFileError(f"the {what} file {path} has a header but no rows", code="E242")
    return values
