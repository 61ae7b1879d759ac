"""The export manifest: one row per exported output (frame) and per tracklet.

``manifest.csv`` always (the results tables' CSV, :mod:`kittishape.formats.table`), and
``manifest.parquet`` beside it where pyarrow is installed (it is not a dependency: without
it the CSV alone is written and :func:`write_manifest` says so).
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path

from kittishape.formats.atomic import atomic_write_bytes, atomic_write_text
from kittishape.formats.table import to_csv

COLUMNS = ["kind", "sequence", "track_id", "tracklet", "frame", "status", "n_points", "score",
           "h", "w", "l", "x", "y", "z", "ry", "ref_x", "ref_y", "ref_z", "ref_ry", "ref_l",
           "quality", "expected_cd_x1e4", "path", "box_path", "mesh_path"]


def write_manifest(folder: Path, rows: Sequence[Mapping]) -> list[Path]:
    """Write ``manifest.csv`` (and ``manifest.parquet`` with pyarrow) in ``folder``; returns
    the paths written."""
    folder = Path(folder)
    text = to_csv(rows, COLUMNS, "%.9g")
    atomic_write_text(folder / "manifest.csv", text)
    out = [folder / "manifest.csv"]
    try:
        import pyarrow  # noqa: F401  (optional)
    except ImportError:
        return out
    import pandas as pd

    df = pd.read_csv(io.StringIO(text), dtype={"tracklet": str, "sequence": str})
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    atomic_write_bytes(folder / "manifest.parquet", buf.getvalue())
    return [*out, folder / "manifest.parquet"]
