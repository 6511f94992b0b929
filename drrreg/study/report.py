"""The study's ``report.md``: the thesis's tables with its numbers beside drrreg's, checked against `AIMS`."""

from __future__ import annotations

import math
import os
from dataclasses import asdict
from datetime import datetime
from pathlib import Path

import numpy as np

from ..io.files import write_text
from ..registration import RegistrationSettings
from .figures import write_figures
from .protocol import (AIM_DOFS, AMBIGUOUS_DEG, DOFS, IN_PLANE, OBJECTIVES, OUT_OF_PLANE, PLANES, PROJECTIONS,
                       RANGES, RUN_TOLERANCE_DEG_MM, SYMBOLS, THESIS_TABLES, UNITS, StudySettings, aim_of,
                       read_thesis_errors, read_thesis_poses, study_mesh, weights_text)
from .store import far_attempts, parse_attempts, summary_column

__all__ = ["write_report", "comparison_lines", "minima_lines", "uniform_check"]


def comparison_lines(summary: list[dict], thesis: dict) -> list[str]:
    """Text lines: drrreg's mean |error| per DOF beside the thesis's, per case (all runs)."""
    head = f"{'table':5} {'objective':10} {'range':>5} {'planes':6} {'projection':12} {'pose':5} {'source':7} " \
           + " ".join(f"{'d' + d:>7}" for d in DOFS) + f" {'geodesic':>8}"
    lines = [head]
    for row in summary:
        if not row["runs"].startswith("all"):
            continue
        ours = [row[f"d_{d}_{u}"] for d, u in zip(DOFS, UNITS)]
        prefix = (f"{row['table'] or '-':5} {row['objective']:10} {row['range_deg_mm']:>5} {row['planes']:6} "
                  f"{row['projection']:12} {row['pose']:5}")
        lines.append(f"{prefix} {'drrreg':7} " + " ".join(f"{v:7.3f}" for v in ours) + f" {row['geodesic_deg']:8.3f}")
        ref = _thesis_row(thesis, row)
        if ref is not None:
            lines.append(f"{prefix} {'thesis':7} " + " ".join(
                f"{'':>7}" if ref[f'd_{d}_{u}'] is None else f"{ref[f'd_{d}_{u}']:7.2f}" for d, u in zip(DOFS, UNITS)))
    return lines


def _thesis_row(thesis: dict, row: dict):
    runs = "all20" if row["runs"].startswith("all") else row["runs"]
    return thesis.get((row["objective"], float(row["range_deg_mm"]), row["planes"], runs, row["pose"]))


def _fmt(mean, sd=None, digits: int = 3) -> str:
    if mean is None:
        return "—"
    return f"{mean:.{digits}f}" if sd is None else f"{mean:.{digits}f} ± {sd:.{digits}f}"


def _ratio(ours, theirs) -> str:
    if ours is None or theirs is None:
        return "—"
    return "n/a" if theirs <= 0 else f"{ours / theirs:.2g}"


def _index(summary) -> dict:
    return {(r["projection"], r["planes"], r["study_objective"], float(r["range_deg_mm"]),
             "all" if r["runs"].startswith("all") else "best3", r["pose"]): r for r in summary}


def _thesis_cell(ref, d):
    if ref is None or ref[summary_column(d)] is None:
        return None, None
    return ref[summary_column(d)], ref[f"sd_{d}"]


def _table_section(spec, index, thesis, poses) -> list[str]:
    """One thesis table: thesis, drrreg orthographic and perspective, and the ratio, per objective and pose."""
    planes, rng, selection = spec
    order = list(IN_PLANE + OUT_OF_PLANE) if planes == "single" else list(DOFS)
    head = "| objective (search → refine) | pose | source | " + " | ".join(SYMBOLS[d] for d in order)
    if planes == "single":
        head += f" | uniform ±{rng:g}: R/2"
    head += " | geodesic (deg) |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for objective in OBJECTIVES:
        for pose in poses:
            rows = {p: index.get((p, planes, objective, rng, selection, pose)) for p in PROJECTIONS}
            if not any(rows.values()):
                continue
            any_row = next(r for r in rows.values() if r)
            name = f"{any_row['objective']} ({any_row['search_objective']} → {any_row['refine_objective']})"
            ref = thesis.get((any_row["objective"], rng, planes, "all20" if selection == "all" else "best3", pose))
            lines.append(_table_line(name, pose, "thesis", [_thesis_cell(ref, d) for d in order], planes, rng,
                                     None, digits=2))
            for projection, row in rows.items():
                if row is not None:
                    cells = [(row[summary_column(d)], row[f"sd_{d}"]) for d in order]
                    lines.append(_table_line(name, pose, f"drrreg {projection} (n={row['n_runs']})", cells, planes,
                                             rng, (row["geodesic_deg"], row["sd_geodesic"])))
            ortho = rows["orthographic"]
            if ref is not None and ortho is not None:
                ratios = [_ratio(ortho[summary_column(d)], ref[summary_column(d)]) for d in order]
                lines.append(f"| {name} | {pose} | ratio orthographic / thesis | " + " | ".join(ratios)
                             + (" |" if planes == "single" else "") + " | |")
    return lines


def _table_line(name, pose, source, cells, planes, rng, geodesic, digits: int = 3) -> str:
    text = [_fmt(m, s, digits) for m, s in cells]
    extra = f" | {rng / 2:.2f} ± {rng / math.sqrt(12):.2f}" if planes == "single" else ""
    geo = "—" if geodesic is None else _fmt(*geodesic)
    return f"| {name} | {pose} | {source} | " + " | ".join(text) + extra + f" | {geo} |"


def _within(run, geodesic: bool = False) -> bool:
    """Whether every DOF's error (or the geodesic rotation error) is inside `RUN_TOLERANCE_DEG_MM`."""
    rot = run["geodesic_deg"] if geodesic else max(abs(run[f"e_{d}_deg"]) for d in DOFS[:3])
    tra = max(abs(run[f"e_{d}_mm"]) for d in DOFS[3:])
    return rot <= RUN_TOLERANCE_DEG_MM[0] and tra <= RUN_TOLERANCE_DEG_MM[1]


def _worst(rows, dofs):
    """Largest mean |error| over rows and DOFs, and which (pose, DOF)."""
    best = (None, "")
    for row in rows:
        for d in dofs:
            v = row.get(summary_column(d))
            if v is not None and (best[0] is None or v > best[0]):
                best = (v, f"{row['pose']} {SYMBOLS[d]}")
    return best


def _worst_text(value_where, digits=3) -> str:
    value, where = value_where
    return "—" if value is None else f"{value:.{digits}f} ({where})"


def _met(aim, rows, runs) -> str:
    """Whether the cases' worst mean |errors| (and their runs) meet an `Aim`: "yes", "no", or "—" without one."""
    if aim is None:
        return "—"
    limits = all((_worst(rows, AIM_DOFS[name])[0] or 0) <= limit for name, limit in aim.limits.items())
    return "yes" if limits and (not aim.all_runs_within or all(map(_within, runs))) else "no"


def _aim_text(aim) -> str:
    """A dual-plane aim: "≤ 0.05°, ≤ 0.02 mm, all runs within"."""
    if aim is None:
        return "—"
    parts = []
    if "rotation_deg" in aim.limits:
        parts.append(f"≤ {aim.limits['rotation_deg']:g}°")
    if "translation_mm" in aim.limits:
        parts.append(f"≤ {aim.limits['translation_mm']:g} mm")
    if aim.all_runs_within:
        parts.append("all runs within")
    return ", ".join(parts) or "—"


def _single_aim_text(aim) -> str:
    """A single-plane aim: "Δy ≤ 1 mm, in-plane ≤ 0.05° / 0.02 mm"."""
    if aim is None:
        return "—"
    limits = aim.limits
    in_plane = " / ".join(f"{limits[k]:g}{unit}" for k, unit in
                          (("in_plane_rotation_deg", "°"), ("in_plane_translation_mm", " mm")) if k in limits)
    parts = ([f"Δy ≤ {limits['out_of_plane_translation_mm']:g} mm"] if "out_of_plane_translation_mm" in limits
             else []) + ([f"in-plane ≤ {in_plane}"] if in_plane else [])
    return ", ".join(parts) or "—"


def _headline_dual(summary, runs, thesis) -> list[str]:
    lines = ["| objective | range | projection | worst mean Δrot (deg) | worst mean Δtrans (mm) | worst mean geodesic "
             f"(deg) | runs within {RUN_TOLERANCE_DEG_MM[0]:g}° / {RUN_TOLERANCE_DEG_MM[1]:g} mm: per DOF; geodesic | "
             "thesis worst Δrot | thesis worst Δtrans | aim | met |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for objective in OBJECTIVES:
        for rng in RANGES:
            for projection in PROJECTIONS:
                rows = [r for r in summary if r["study_objective"] == objective and r["planes"] == "dual"
                        and float(r["range_deg_mm"]) == rng and r["projection"] == projection
                        and r["runs"].startswith("all")]
                if not rows:
                    continue
                part = [r for r in runs if r["objective"] == objective and r["planes"] == "dual"
                        and r["range_deg_mm"] == rng and r["projection"] == projection]
                rot, tra = _worst(rows, DOFS[:3]), _worst(rows, DOFS[3:])
                geo = max(r["geodesic_deg"] for r in rows)
                refs = [thesis.get((rows[0]["objective"], rng, "dual", "all20", r["pose"])) for r in rows]
                refs = [r for r in refs if r is not None]
                t_rot = max((r[summary_column(d)] for r in refs for d in DOFS[:3]), default=None)
                t_tra = max((r[summary_column(d)] for r in refs for d in DOFS[3:] if r[summary_column(d)] is not None),
                            default=None)
                aim = aim_of(objective, "dual", projection, rng)
                lines.append(f"| {rows[0]['objective']} ({objective}) | ±{rng:g} | {projection} | {_worst_text(rot)} "
                             f"| {_worst_text(tra)} | {geo:.3f} | {sum(map(_within, part))}/{len(part)}; "
                             f"{sum(_within(r, geodesic=True) for r in part)}/{len(part)} "
                             f"| {_fmt(t_rot, digits=2)} | {_fmt(t_tra, digits=2)} | {_aim_text(aim)} "
                             f"| {_met(aim, rows, part)} |")
    return lines


def _headline_single(summary, runs, thesis) -> list[str]:
    lines = ["| objective | range | projection | in-plane worst Δβ (deg) | in-plane worst Δx, Δz (mm) | out-of-plane "
             "worst Δα, Δγ (deg) | out-of-plane worst Δy (mm) | uniform R/2 (mm) | thesis worst Δy | aim | met |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for objective in OBJECTIVES:
        for rng in RANGES:
            for projection in PROJECTIONS:
                rows = [r for r in summary if r["study_objective"] == objective and r["planes"] == "single"
                        and float(r["range_deg_mm"]) == rng and r["projection"] == projection
                        and r["runs"].startswith("all")]
                if not rows:
                    continue
                b, xz, ag, y = (_worst(rows, d) for d in (("beta",), ("x", "z"), ("alpha", "gamma"), ("y",)))
                refs = [thesis.get((rows[0]["objective"], rng, "single", "all20", r["pose"])) for r in rows]
                t_y = max((r[summary_column("y")] for r in refs if r is not None), default=None)
                aim = aim_of(objective, "single", projection, rng)
                part = [r for r in runs if r["objective"] == objective and r["planes"] == "single"
                        and r["range_deg_mm"] == rng and r["projection"] == projection]
                lines.append(f"| {rows[0]['objective']} ({objective}) | ±{rng:g} | {projection} | {_worst_text(b)} "
                             f"| {_worst_text(xz)} | {_worst_text(ag)} | {_worst_text(y)} | {rng / 2:.1f} "
                             f"| {_fmt(t_y, digits=2)} | {_single_aim_text(aim)} | {_met(aim, rows, part)} |")
    return lines


def uniform_check(runs) -> list[str]:
    """Pooled |Δy| of orthographic single-plane runs against a uniform draw over the bounds."""
    lines = []
    for rng in RANGES:
        for objective in OBJECTIVES:
            y = [abs(r["e_y_mm"]) for r in runs if r["planes"] == "single" and r["projection"] == "orthographic"
                 and r["range_deg_mm"] == rng and r["objective"] == objective]
            if not y:
                continue
            se = rng / math.sqrt(12 * len(y))
            on_bound = float(np.mean(np.isclose(y, rng, atol=1e-3)))
            lines.append(f"- {objective}, ±{rng:g}: mean |Δy| over {len(y)} runs = {np.mean(y):.2f} mm, sd "
                         f"{np.std(y, ddof=1) if len(y) > 1 else 0:.2f} mm; a uniform draw over ±{rng:g} mm gives "
                         f"R/2 = {rng / 2:.2f} ± {se:.2f} mm (standard error), "
                         f"sd R/√12 = {rng / math.sqrt(12):.2f} mm. {100 * on_bound:.0f}% of the runs end on a "
                         f"bound (|Δy| = R: the global search's reflections are clipped to the box); a uniform draw "
                         f"with that share on the bounds gives {on_bound * rng + (1 - on_bound) * rng / 2:.2f} mm.")
    return lines


def _objective_table(runs) -> list[str]:
    lines = ["| study objective | thesis name | target | search objective | refinement objective | refinement "
             "algorithm | coverage renders | options |", "|---|---|---|---|---|---|---|---|"]
    used = {r["objective"] for r in runs}
    for name, spec in OBJECTIVES.items():
        if name in used:
            target = ("supersampled silhouette (mask)" if spec.target == "mask"
                      else "DRR-like image (Beer-Lambert, log-converted)")
            options = asdict(RegistrationSettings(objective=dict(spec.search), refine_objective=dict(spec.refine),
                                                  **spec.options))
            renders = "multisampled" if options["antialias"] else "binary"
            lines.append(f"| {name} | {spec.thesis_name} | {target} | {weights_text(spec.search)} "
                         f"| {weights_text(spec.refine)} | {options['local_algorithm']} | {renders} "
                         f"| {', '.join(f'{k}={v}' for k, v in spec.options.items()) or '—'} |")
    return lines


def _timing_lines(runs, timing) -> list[str]:
    total, cpu = sum(r["seconds"] for r in runs), sum(r["cpu_seconds"] for r in runs)
    stamps = [datetime.fromisoformat(r["finished_utc"]).timestamp() for r in runs]
    first = min((s - r["seconds"] for s, r in zip(stamps, runs)), default=None)
    span = (max(stamps) - first) if stamps else 0.0
    lines = [f"- study time, first start to last finish recorded in runs.csv: {span:.0f} s ({span / 60:.1f} min; "
             "includes any pause between an interrupted invocation and its resumption).",
             f"- runs in runs.csv: {len(runs)}; sum of the registrations' times {total:.0f} s "
             f"({total / max(len(runs), 1):.2f} s per run, one process each); CPU time {cpu:.0f} s "
             f"({cpu / max(len(runs), 1):.2f} s per run): on 2 otherwise idle cores about {cpu / 2 / 60:.0f} min."]
    if timing["computed"]:
        lines.append(f"- this invocation computed {timing['computed']} runs in {timing['wall_seconds']:.0f} s wall "
                     f"({timing['wall_seconds'] / 60:.1f} min) with {timing['jobs']} process(es) on "
                     f"{os.cpu_count()} cores (other jobs may have shared them: compare the CPU time).")
    return lines


def minima_lines(runs) -> list[str]:
    """Per objective and case group: how often an attempt ended in another minimum, and how deep it was."""
    def group(run):
        return run["objective"], run["planes"], run["projection"], run["range_deg_mm"]

    far = far_attempts(runs)
    if not far:
        return []
    lines = ["| objective | planes | projection | range | runs | attempts | attempts in another minimum | "
             "their objective (median) | objective in the truth's basin (median) | runs that ended there |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    groups = sorted({group(r) for r, _, _ in far},
                    key=lambda g: (list(OBJECTIVES).index(g[0]), list(PLANES).index(g[1]), g[2], g[3]))
    for key in groups:
        part = [r for r in runs if group(r) == key]
        other = [v for r, v, _ in far if group(r) == key]
        attempts = sum(r["restarts"] + 1 for r in part)
        basin = [v for r in part for v, x in parse_attempts(r["attempts"]) if np.linalg.norm(x[:3]) <= AMBIGUOUS_DEG]
        stuck = sum(r["geodesic_deg"] > AMBIGUOUS_DEG for r in part)
        objective, planes, projection, rng = key
        lines.append(f"| {OBJECTIVES[objective].thesis_name} ({objective}) | {planes} | {projection} | ±{rng:g} | "
                     f"{len(part)} | {attempts} | {len(other)} | {np.median(other):.3g} | "
                     f"{np.median(basin) if basin else float('nan'):.3g} | {stuck} |")
    return lines


def write_report(out: Path, runs, summary, settings: StudySettings, mesh_path, timing: dict, renderer) -> Path:
    """Write ``report.md`` and its figures from the runs of a study."""
    thesis = read_thesis_errors()
    poses = list(read_thesis_poses())
    index = _index(summary)
    figures = write_figures(out, runs, settings, mesh_path, renderer)
    mesh = study_mesh(mesh_path, settings.model_faces)
    s = settings
    lines = [
        "# The thesis's idealised-environment study, with drrreg",
        "",
        "Generated by `drrreg study thesis` from `runs.csv` (every registration) into `errors.csv` and this report.",
        "",
        "## Setup",
        "",
        f"- Mesh: `{Path(mesh_path).name}`, {len(mesh.faces)} faces (decimated to about {s.model_faces} if it had "
        "more), centred at its centroid, otherwise as given; the same model makes the targets and is registered "
        "(idealised). Rotations about the centroid, translations of the centroid (thesis eq. 1-2, R = Rx(α) Rz(γ) "
        "Ry(β)).",
        "- Truth: the Table 3.1 values (`data/thesis_poses.csv`). The thesis's own errors are measured against its "
        "appendix angles (about 0.9948 × Table 3.1, a degree conversion by 57); drrreg's are against Table 3.1.",
        f"- Images: {s.image_size_px} × {s.image_size_px} px at {s.pixel_mm:.3f} mm at the isocentre "
        f"({s.field_of_view_mm:g} mm field). Orthographic: onto XZ (along +Y) and YZ (along −X), as the thesis. "
        f"Perspective twin: SID {s.source_to_image_mm:g} mm, source–isocentre {s.source_to_isocentre_mm:g} mm, "
        "central rays along the same directions, the same pixel size at the isocentre. Single plane: XZ only.",
        f"- Targets: silhouettes rendered {s.target_supersample}× finer and block-averaged (sub-pixel outline); "
        f"the intensity target is the Beer-Lambert image exp(−{s.mu_per_mm:g}/mm × path length) at the image "
        "resolution, log-converted back to line integrals before NCC (NCC is linear; without the log its minimum "
        "lies off the truth, by about 1-2° about the long axis at this attenuation).",
        "- Search: the box is ±range in a rotation vector (deg) about the centroid and ±range mm of its "
        "displacement, centred on the true pose as in the thesis (the thesis's box was in Euler angles); run i "
        "starts at a point drawn uniformly in the box with seed i, so no run starts at the truth.",
        "- Optimiser per run: GN_CRS2_LM, " + ", ".join(f"{n} evaluations at ±{r:g}" for r, n in
                                                      sorted(s.global_max_evals.items()))
        + f", on {s.coarse_size_px} px images with the mesh "
        f"decimated to {s.global_faces} faces, then the objective's local algorithm (≤ {s.local_max_evals} evaluations "
        "per level) down "
        f"the image pyramid to full resolution, the last level twice; {s.restarts} restarts; per objective as "
        "below. The thesis's GA used up to 400 × 200 = 80,000 evaluations.",
        "- Errors: mean ± sample sd of |found − true| per DOF in the thesis convention (eq. 12), the thesis triplet "
        "nearest the truth; the geodesic rotation error beside it, since per-DOF Euler errors are ill-conditioned "
        "near gimbal lock (RGP2 is 8.5° from γ = −90°, where Δα and Δβ trade off).",
        "",
        "Objectives:",
        "",
        *_objective_table(runs),
        "",
        "## Time",
        "",
        *_timing_lines(runs, timing),
        "",
        "## Headline",
        "",
        "Dual plane (all runs of each case; worst over poses and DOFs of the mean |error|):",
        "",
        *_headline_dual(summary, runs, thesis),
        "",
        "Single plane (XZ; in-plane β, x, z and out-of-plane α, γ, y as the thesis):",
        "",
        *_headline_single(summary, runs, thesis),
        "",
    ]
    check = uniform_check(runs)
    if check:
        lines += [("Under orthographic single-plane projection y does not change the image: its error is that of "
                   "a uniform draw over the bounds (the start and the global search's population are uniform), and "
                   "of the bounds themselves where the search pushed y onto them:"), "",
                  *check, ""]
    minima = minima_lines(runs)
    if minima:
        lines += ["## Other minima", "",
                  (f"Attempts (a global search and its refinement; a run restarts while its best is above the "
                   f"objective's restart threshold) that ended more than {AMBIGUOUS_DEG:g}° from the truth, with "
                   "the objective there and in the truth's basin (figures/ambiguity.png profiles the farthest per "
                   "pose):"), "", *minima, ""]
    for spec, table in THESIS_TABLES.items():
        section = _table_section(spec, index, thesis, poses)
        if len(section) > 2:
            planes, rng, selection = spec
            which = "all runs" if selection == "all" else "the 3 runs with the lowest objective"
            lines += [f"## Table {table}: {planes} plane, ±{rng:g} mm / ±{rng:g}°, {which}", "",
                      "Mean ± sd of |error| (deg, mm). Rows 'ratio' divide drrreg's orthographic mean by the "
                      "thesis's (n/a where the thesis printed 0.00).", "", *section, ""]
    if figures:
        lines += ["## Figures", ""] + [f"![{f}]({f})" for f in figures if not f.startswith("figures/overlays")]
        if "figures/ambiguity.png" in figures:
            lines += ["", (f"ambiguity.png: the refinement objective along the straight path (in rotation vector "
                           f"and translation) from the true pose (0) to the pose where an attempt (a global search "
                           f"and its refinement) ended farthest from it (1), for each objective and pose with an "
                           f"attempt more than {AMBIGUOUS_DEG:g}° off. A second minimum at 1 about as deep as the "
                           "truth's is an ambiguity of the objective (it cannot tell the poses apart); a higher one "
                           "is a local minimum that restarts leave; a slope down towards 0 is a search that stopped "
                           "early.")]
        overlays = [f for f in figures if f.startswith("figures/overlays")]
        if overlays:
            lines += ["", "Best run (lowest objective) per pose and projection, target blue, projection red, overlap "
                      "green, over the DRR-like image: " + ", ".join(f"[{Path(f).stem}]({f})" for f in overlays)]
    return write_text(out / "report.md", "\n".join(lines) + "\n")
