"""What every benchmark does with its rows: one CSV, and a line saying where."""

from __future__ import annotations

import csv
from pathlib import Path


def write_csv(path, rows: list[dict], fields=None) -> Path:
    """Write `rows` to CSV (columns: `fields`, or every key in order of first appearance) and say so."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fields = list(fields) if fields is not None else list(dict.fromkeys(k for row in rows for k in row))
    with out.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {out}")
    return out
