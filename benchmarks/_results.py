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


def capture_lines(rows: list[dict], start_key: str, edges, unit: str) -> list[str]:
    """The capture range: per bin of a start's distance from the truth (``row[start_key]``), the success rate.

    Also the flag's calibration per bin: how many runs the fit flagged "good" ended wrong (``row["wrong"]``).
    """
    lines = [f"{'start ' + unit:>14} {'runs':>5} {'success':>8} {'good & wrong':>13}"]
    for low, high in zip(edges[:-1], edges[1:]):
        inside = [r for r in rows if low <= r[start_key] < high]
        if inside:
            success = sum(r["success"] for r in inside) / len(inside)
            wrong = sum(r["flag"] == "good" and r["wrong"] for r in inside)
            lines.append(f"{f'{low:g}-{high:g}':>14} {len(inside):5d} {100 * success:7.0f}% {wrong:13d}")
    return lines


def profile_lines(stages: list[dict], longest_px: int) -> list[str]:
    """Where the time goes, per pyramid level (all runs' `RegistrationResult.stages` together).

    Per level: evaluations, and ms per evaluation in all, in GL rendering (with read-back), in comparing
    (ROIs, preparation, objectives), and the rest (the optimiser and Python).
    """
    lines = [f"{'level px':>8} {'evals':>7} {'ms/eval':>8} {'render':>7} {'compare':>8} {'other':>7}"]
    for level in sorted({s["level"] for s in stages if "render_seconds" in s}, reverse=True):
        at = [s for s in stages if s["level"] == level and "render_seconds" in s]
        evaluations = sum(s["evaluations"] for s in at)
        if not evaluations:
            continue
        total, render, compare = (1000 * sum(s[k] for s in at) / evaluations
                                  for k in ("seconds", "render_seconds", "objective_seconds"))
        lines.append(f"{longest_px // level:8d} {evaluations:7d} {total:8.2f} {render:7.2f} {compare:8.2f} "
                     f"{total - render - compare:7.2f}")
    return lines
