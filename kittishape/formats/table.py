"""The results tables (CSV) without pandas: written as pandas writes them, read back as rows.

``to_csv(rows, columns, fmt)`` gives the bytes of ``pandas.DataFrame(rows, columns=columns)
.to_csv(index=False, float_format=fmt)`` (``tests/test_formats.py`` checks it against pandas),
so a table is the same whichever path wrote it. ``complete`` writes its tables this way, so a
light method's run never pays pandas' import (docs/history.md, speed part 6).
Reading for analysis (``consistency``, ``fidelity``, reports) stays with pandas.

How pandas types a column from Python values, and so how each is written: all integers (no
missing value) → as ``str``; numbers with missing values (None, NaN), or any float → ``fmt %
float(v)``, missing → empty; everything else (strings, mixed) → ``str``, missing → empty.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from numbers import Integral, Real
from pathlib import Path


def _missing(v: object) -> bool:
    return v is None or (isinstance(v, Real) and not isinstance(v, Integral)
                         and math.isnan(v))


def _is_int(v: object) -> bool:
    return isinstance(v, Integral) and not isinstance(v, bool)


def _is_number(v: object) -> bool:
    return isinstance(v, Real) and not isinstance(v, bool)


def _formatter(values: list, fmt: str):
    present = [v for v in values if not _missing(v)]
    if present and len(present) == len(values) and all(map(_is_int, present)):
        return str
    if all(map(_is_number, present)):  # a float column (all missing included)
        return lambda v: "" if _missing(v) else fmt % float(v)
    return lambda v: "" if _missing(v) else str(v)


def to_csv(rows: Sequence[Mapping], columns: Sequence[str], float_format: str) -> str:
    """The CSV text of ``rows`` (a key absent from a row: a missing value), one line per row,
    header first, ``\\n`` line ends, minimal quoting."""
    cols = [[r.get(c) for r in rows] for c in columns]
    fmts = [_formatter(v, float_format) for v in cols]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    w.writerows([f(v) for f, v in zip(fmts, vals)] for vals in zip(*cols))
    return buf.getvalue()


def read_rows(path: Path) -> tuple[list[str], list[dict[str, str]]] | None:
    """A CSV table's header and rows of strings; None if it is missing or unreadable (not
    UTF-8, no header, or a row with more fields than the header, which pandas refuses too)."""
    try:
        with open(path, encoding="utf-8", newline="") as f:
            reader = csv.reader(f)
            head = next(reader, None)
            if not head:
                return None
            rows = []
            for vals in reader:
                if not vals:
                    continue
                if len(vals) > len(head):
                    return None
                rows.append(dict(zip(head, vals + [""] * (len(head) - len(vals)))))
    except (OSError, UnicodeDecodeError, csv.Error):
        return None
    return head, rows
