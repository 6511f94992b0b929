"""The study's run store: ``runs.csv`` (every registration, appended durably), resuming, and ``errors.csv``.

``runs.csv``
    One line per registration, appended durably (one write, flush and fsync
    per line) as each finishes; runs already there are not redone.  The
    ``setup`` column identifies the mesh and settings that made a run, so a
    folder of other runs is refused rather than mixed.
``errors.csv``
    Per case and selection (all runs, the 3 with the lowest objective), the
    columns of ``data/thesis_errors.csv`` plus projection, evaluations,
    seconds and the geodesic error; rewritten atomically from ``runs.csv``.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.files import append_text, read_text, write_atomic
from .protocol import (AMBIGUOUS_DEG, DOFS, ERR, FOUND, OBJECTIVES, PLANES, PROJECTIONS, THESIS_TABLES, UNITS, Case,
                       StudySettings, read_thesis_poses)

__all__ = ["RUN_COLUMNS", "ERROR_COLUMNS", "read_runs", "append_run", "resume", "summarise", "write_errors",
           "setup_id", "case_of", "parse_attempts", "far_attempts", "summary_column"]

# --------------------------------------------------------------------------
# runs.csv
# --------------------------------------------------------------------------
RUN_COLUMNS = (["setup", "projection", "planes", "objective", "range_deg_mm", "pose", "seed", "search_objective",
                "refine_objective", "start_x"] + FOUND + ERR
               + ["geodesic_deg", "objective_value", "evaluations", "restarts", "attempts", "seconds", "cpu_seconds",
                  "stage_evals", "history", "finished_utc"])
_NUMERIC = set(FOUND + ERR + ["range_deg_mm", "geodesic_deg", "objective_value", "seconds", "cpu_seconds"])
_INTEGER = {"seed", "evaluations", "restarts"}


def case_of(row: dict) -> Case:
    """The `Case` of a run."""
    return Case(row["projection"], row["planes"], row["objective"], row["range_deg_mm"], row["pose"])


def append_run(path, row: dict) -> None:
    """Append one run's line to ``runs.csv`` durably (one write, flush and fsync)."""
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow([row[c] for c in RUN_COLUMNS])
    append_text(path, buf.getvalue())


def _corrupt(path, lineno, why) -> InputError:
    return InputError(f"{path}, line {lineno}: {why}; delete that line (or the file) and run again to recompute it")


def _parse_run(path, lineno: int, fields: list, pose_names) -> dict:
    if len(fields) != len(RUN_COLUMNS):
        raise _corrupt(path, lineno, f"{len(fields)} fields instead of {len(RUN_COLUMNS)} (an interrupted write?)")
    row = dict(zip(RUN_COLUMNS, fields))
    try:
        for c in _NUMERIC:
            row[c] = float(row[c])
            if not math.isfinite(row[c]):
                raise ValueError(f"{c} is not finite")
        for c in _INTEGER:
            row[c] = int(row[c])
    except ValueError as exc:
        raise _corrupt(path, lineno, f"bad number ({exc})") from None
    checks = (("projection", PROJECTIONS), ("planes", PLANES), ("objective", OBJECTIVES), ("pose", pose_names))
    for column, known in checks:
        if row[column] not in known:
            raise _corrupt(path, lineno, f"unknown {column} {row[column]!r}")
    return row


def read_runs(path, pose_names=None) -> list[dict]:
    """The runs of a study's ``runs.csv`` (numbers converted); [] if there is no file.

    Raises
    ------
    drrreg.errors.InputError
        A wrong header or a malformed line (the message names the line).
    """
    path = Path(path)
    if not path.exists():
        return []
    pose_names = list(read_thesis_poses()) if pose_names is None else pose_names
    with io.StringIO(read_text(path, "study's runs.csv"), newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            return []
        if header != RUN_COLUMNS:
            raise InputError(f"{path}: the header is not that of a drrreg study's runs.csv "
                             f"(expected {','.join(RUN_COLUMNS[:4])},...); use another --out folder")
        rows = []
        try:
            for fields in reader:
                rows.append(_parse_run(path, reader.line_num, fields, pose_names))
        except csv.Error as exc:
            raise _corrupt(path, reader.line_num, f"unreadable CSV ({exc})") from None
    return rows


def resume(path, cases, runs: int, setup: str, pose_names) -> tuple[list[dict], list[tuple[Case, int]]]:
    """The runs already in ``runs.csv`` and the ``(case, seed)`` jobs still to run.

    Starts the file with its header if there is none.

    Raises
    ------
    drrreg.errors.InputError
        A malformed ``runs.csv``, or one with runs of another `setup_id`.
    """
    path = Path(path)
    done = read_runs(path, pose_names)
    other = sorted({r["setup"] for r in done} - {setup})
    if other:
        raise InputError(f"{path} holds runs made with other settings or another mesh (setup {other[0]}, "
                         f"now {setup}): use another --out folder, or delete it to start again")
    finished = {(case_of(r), r["seed"]) for r in done}
    pending = [(case, seed) for case in cases for seed in range(int(runs)) if (case, seed) not in finished]
    if not path.exists() or path.stat().st_size == 0:
        append_text(path, ",".join(RUN_COLUMNS) + "\n")
    return done, pending


def setup_id(mesh, settings: StudySettings) -> str:
    """A short hash of the study's mesh, settings and objectives: the ``setup`` column of its runs."""
    digest = hashlib.sha1()
    digest.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    digest.update(json.dumps(asdict(settings), sort_keys=True).encode())
    digest.update(json.dumps({k: asdict(v) for k, v in OBJECTIVES.items()}, sort_keys=True).encode())
    return digest.hexdigest()[:12]



def parse_attempts(text: str) -> list[tuple[float, np.ndarray]]:
    """(final objective, search coordinates about the truth) per attempt of a run, from its ``attempts`` field."""
    pairs = [a.split(":") for a in text.split()]
    return [(float(v), np.array([float(c) for c in x.split(",")])) for v, x in pairs]


def far_attempts(runs) -> list[tuple[dict, float, np.ndarray]]:
    """(run, objective, search coordinates) of every attempt that ended more than `AMBIGUOUS_DEG` from the truth."""
    return [(r, value, x) for r in runs for value, x in parse_attempts(r["attempts"])
            if np.linalg.norm(x[:3]) > AMBIGUOUS_DEG]


# --------------------------------------------------------------------------
# errors.csv
# --------------------------------------------------------------------------
def summary_column(dof: str) -> str:
    """The errors.csv column of a DOF's mean |error| (``d_alpha_deg``, ``d_x_mm``, ...)."""
    return f"d_{dof}_{UNITS[DOFS.index(dof)]}"


def _mean_sd(values) -> tuple[float, float]:
    v = np.asarray(values, dtype=float)
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


ERROR_COLUMNS = (["table", "objective", "range_deg_mm", "planes", "runs", "pose"]
                 + [c for d, u in zip(DOFS, UNITS) for c in (f"d_{d}_{u}", f"sd_{d}")]
                 + ["projection", "evaluations", "seconds", "geodesic_deg", "sd_geodesic", "n_runs",
                    "search_objective", "refine_objective", "study_objective"])


def summarise(runs: list[dict]) -> list[dict]:
    """errors.csv rows: per case, all runs and the 3 with the lowest objective value.

    Means and sample standard deviations of ``|error|`` per DOF (thesis eq. 12),
    of the geodesic rotation error, evaluations and seconds.
    """
    groups: dict[Case, list] = {}
    for row in runs:
        groups.setdefault(case_of(row), []).append(row)
    out = []
    for case in sorted(groups, key=_case_order):
        rows = sorted(groups[case], key=lambda r: r["seed"])
        best = sorted(rows, key=lambda r: r["objective_value"])[:3]
        for selection, part in (("all", rows), ("best3", best)):
            if selection == "best3" and len(rows) <= 3:
                continue
            entry = {"table": THESIS_TABLES.get((case.planes, case.range_deg_mm, selection), ""),
                     "objective": OBJECTIVES[case.objective].thesis_name, "range_deg_mm": f"{case.range_deg_mm:g}",
                     "planes": case.planes, "runs": f"all{len(rows)}" if selection == "all" else "best3",
                     "pose": case.pose, "projection": case.projection, "n_runs": len(part),
                     "search_objective": part[0]["search_objective"], "refine_objective": part[0]["refine_objective"],
                     "study_objective": case.objective}
            for d, u in zip(DOFS, UNITS):
                entry[f"d_{d}_{u}"], entry[f"sd_{d}"] = _mean_sd([abs(r[f"e_{d}_{u}"]) for r in part])
            entry["geodesic_deg"], entry["sd_geodesic"] = _mean_sd([r["geodesic_deg"] for r in part])
            entry["evaluations"] = float(np.mean([r["evaluations"] for r in part]))
            entry["seconds"] = float(np.mean([r["seconds"] for r in part]))
            out.append(entry)
    return out


def _case_order(case: Case) -> tuple:
    return (list(PLANES).index(case.planes), case.range_deg_mm, list(OBJECTIVES).index(case.objective),
            case.pose, PROJECTIONS.index(case.projection))


def write_errors(path, summary: list[dict]) -> None:
    """Write `summarise`'s rows as ``errors.csv``, atomically."""
    with write_atomic(path, newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(ERROR_COLUMNS), lineterminator="\n")
        writer.writeheader()
        for row in summary:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
