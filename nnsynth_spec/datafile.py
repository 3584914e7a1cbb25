"""CSV data files named by a model (a guide's expert trajectories, a GP error's observations):
the named columns as a float array, or an input error that names the file, the line and the fix."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Sequence

import numpy as np

from . import reads
from .diagnostics import InputFileError


def read_columns(path: Path, need: Sequence[str], what: str, *, unreadable_code: str = "E240",
                 max_abs: float | None = None, too_large_code: str = "E246") -> np.ndarray:
    """The columns ``need`` of the CSV file ``path`` (a header row, then one row per line; blank lines
    are skipped) as an array (rows, len(need)). ``what`` names the file in messages. With ``max_abs``,
    a value of larger magnitude is refused (``too_large_code``, naming the line)."""
    rows: list[tuple[int, list[str]]] = []
    reader = None
    try:
        data = Path(path).read_bytes()
        reads.note(path, data)  # the run's certificate names the digest of exactly these bytes
        # utf-8-sig: a byte order mark (which spreadsheet programs write) is no part of the header
        reader = csv.reader(io.StringIO(data.decode("utf-8-sig"), newline=""))
        for r in reader:
            rows.append((reader.line_num, r))
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else "not UTF-8"
        raise InputFileError(f"cannot read the {what} file {path}: {reason}", code=unreadable_code) from None
    except csv.Error as exc:  # a field over csv's size limit (128 KiB), a NUL byte, a stray quote
        line = reader.line_num if reader is not None else 1
        raise InputFileError(f"the {what} file {path}, line {line}: {exc}", code="E242",
                             hint="every cell of the named columns holds a decimal number") from None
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
    if max_abs is not None:
        big = np.any(np.abs(values) > max_abs, axis=1)
        if big.any():
            line = body[int(np.flatnonzero(big)[0])][0]
            raise InputFileError(f"the {what} file {path}, line {line}: a value of magnitude above {max_abs:g}",
                                 code=too_large_code,
                                 hint=f"values up to {max_abs:g} in magnitude; rescale the data (and the model)")
    if values.shape[0] == 0:
        raise InputFileError(f"the {what} file {path} has a header but no rows", code="E242")
    return values
