"""CSV tables of results (atomic writes; floats with full precision)."""
from __future__ import annotations

import csv
import io

from ..runtime.checkpoint import atomic_write_text


def write_csv(path, rows: list[dict]) -> None:
    """Write ``rows`` (dicts with the same keys) as CSV; floats as ``repr`` (round-trip exact)."""
    buf = io.StringIO()
    if rows:
        wr = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        wr.writeheader()
        for r in rows:
            wr.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write_text(path, buf.getvalue())


__all__ = ["write_csv"]
