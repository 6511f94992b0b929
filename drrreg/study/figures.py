"""The study report's figures: errors, convergence, the objective between other minima and the truth, overlays.

Every figure is drawn from ``runs.csv`` rows (`drrreg.study.read_runs`) and
``errors.csv`` rows (`drrreg.study.summarise`) into ``OUT/figures/``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..features import outline_contours
from ..io.files import write_atomic
from ..overlay import write_overlay
from ..pose import world_from_mesh
from ..registration import Problem
from ..render.intensity import beer_lambert
from .protocol import (AMBIGUOUS_DEG, DOFS, FOUND, OBJECTIVES, PLANES, PROJECTIONS, SYMBOLS, StudyWorker,
                       read_thesis_poses, study_mesh, study_views, weights_text)
from .store import case_of, far_attempts

__all__ = ["write_figures", "ambiguity_figure", "convergence_figure", "error_figure"]


def _preferred_case(runs, pose: str, projection: str):
    """The case of a pose shown in the overlays: distance (else the first objective), dual, largest range."""
    cands = {case_of(r) for r in runs if r["pose"] == pose and r["projection"] == projection}
    if not cands:
        return None
    return min(cands, key=lambda c: (list(OBJECTIVES).index(c.objective), list(PLANES).index(c.planes),
                                     -c.range_deg_mm))


def write_figures(out: Path, runs, settings, mesh_path, renderer) -> list[str]:
    """Draw the figures into ``out/figures``; their paths relative to `out`."""
    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    written = [_save(error_figure(runs), figures / "errors.png"),
               _save(convergence_figure(runs), figures / "convergence.png"),
               ambiguity_figure(figures / "ambiguity.png", runs, settings, mesh_path, renderer)]
    written += _overlays(figures / "overlays", runs, settings, mesh_path, renderer)
    return [str(p.relative_to(out)) for p in written if p is not None]


#: Font sizes (pt) of the figures, saved at `DPI`: 10 pt or more, readable on the page as saved.
FONT = {"title": 11, "label": 11, "tick": 10, "legend": 10}
DPI = 100
#: |error| below this is drawn at it (log axes; errors of idealised fits reach 1e-6).
ERROR_FLOOR = 1e-5


def _save(fig, path: Path):
    """Write a figure (None: none to draw) as a PNG; its path or None."""
    if fig is None:
        return None
    with write_atomic(path, "wb") as f:
        fig.savefig(f, format="png")
    return path


def _style(ax, title: str | None = None, xlabel: str | None = None, ylabel: str | None = None) -> None:
    if title:
        ax.set_title(title, fontsize=FONT["title"])
    if xlabel:
        ax.set_xlabel(xlabel, fontsize=FONT["label"])
    if ylabel:
        ax.set_ylabel(ylabel, fontsize=FONT["label"])
    ax.tick_params(labelsize=FONT["tick"])
    ax.grid(True, which="major", axis="y", color="0.9", lw=0.6)
    ax.set_axisbelow(True)


def error_figure(runs):
    """|error| per DOF over every run, as boxes per objective: rotations (deg) and translations (mm) on own axes.

    One row of axes per (planes, range), two per projection (deg, then mm);
    a matplotlib Figure (None without runs).
    """
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    panels = sorted({(r["planes"], float(r["range_deg_mm"])) for r in runs},
                    key=lambda k: (list(PLANES).index(k[0]), k[1]))
    projections = [p for p in PROJECTIONS if any(r["projection"] == p for r in runs)]
    if not panels:
        return None
    names = [o for o in OBJECTIVES if any(r["objective"] == o for r in runs)]
    colours = {o: f"C{k}" for k, o in enumerate(names)}
    groups = {"deg": ([f"e_{d}_deg" for d in DOFS[:3]] + ["geodesic_deg"],
                      [SYMBOLS[d] for d in DOFS[:3]] + ["geodesic"]),
              "mm": ([f"e_{d}_mm" for d in DOFS[3:]], [SYMBOLS[d] for d in DOFS[3:]])}
    fig = Figure(figsize=(3.9 * 2 * len(projections), 3.3 * len(panels) + 0.9), dpi=DPI)
    axes = fig.subplots(len(panels), 2 * len(projections), squeeze=False)
    for i, (planes, rng) in enumerate(panels):
        for j, projection in enumerate(projections):
            part = [r for r in runs if (r["planes"], float(r["range_deg_mm"]), r["projection"]) == (planes, rng,
                                                                                                    projection)]
            for g, (unit, (columns, labels)) in enumerate(groups.items()):
                ax = axes[i, 2 * j + g]
                present = [o for o in names if any(r["objective"] == o for r in part)]
                width = 0.8 / max(1, len(present))
                for k, objective in enumerate(present):
                    rows = [r for r in part if r["objective"] == objective]
                    data = [np.maximum(np.abs([r[c] for r in rows]), ERROR_FLOOR) for c in columns]
                    x = np.arange(len(columns)) + (k - (len(present) - 1) / 2) * width
                    ax.boxplot(data, positions=x, widths=0.85 * width, patch_artist=True, manage_ticks=False,
                               boxprops={"facecolor": colours[objective], "alpha": 0.75, "lw": 0.8},
                               medianprops={"color": "black", "lw": 1.2}, whiskerprops={"lw": 0.8},
                               capprops={"lw": 0.8}, flierprops={"marker": ".", "markersize": 3,
                                                                  "markeredgecolor": colours[objective]})
                ax.set_yscale("log")
                ax.set_xticks(np.arange(len(columns)), labels)
                ax.set_xlim(-0.6, len(columns) - 0.4)
                n = len({(r["pose"], r["seed"]) for r in part})
                _style(ax, f"{planes}, {projection}, ±{rng:g}: {unit}\n{n} runs a box", ylabel=f"|error| ({unit})")
    handles = [Patch(facecolor=colours[o], alpha=0.75, label=f"{o} ({OBJECTIVES[o].thesis_name})") for o in names]
    height = fig.get_figheight()
    fig.suptitle("|found - true| over every run and pose\nboxes 25-75%, whiskers 1.5 IQR, black line the median; "
                 f"below {ERROR_FLOOR:g} drawn at it", fontsize=FONT["title"], y=1 - 0.08 / height, va="top")
    fig.legend(handles=handles, loc="center", bbox_to_anchor=(0.5, 1 - 0.68 / height),
               ncol=min(len(names), 2 * len(projections)), fontsize=FONT["legend"], frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.85 / height))
    return fig


def _history(text: str):
    pairs = [p.split(":") for p in text.split()]
    return np.array([int(i) for i, _ in pairs]), np.array([float(v) for _, v in pairs])


def convergence_figure(runs):
    """Best objective so far against evaluations, per objective: the median run of each pose and every run faint.

    A matplotlib Figure (None without histories).
    """
    from matplotlib.figure import Figure

    names = [o for o in OBJECTIVES if any(r["objective"] == o and r["history"] for r in runs)]
    if not names:
        return None
    fig = Figure(figsize=(4.6 * len(names), 3.8), dpi=DPI)
    axes = np.atleast_1d(fig.subplots(1, len(names), squeeze=False)[0])
    for ax, objective in zip(axes, names):
        part = [r for r in runs if r["objective"] == objective and r["history"]]
        case = min({case_of(r) for r in part},
                   key=lambda c: (list(PLANES).index(c.planes), c.projection != "orthographic", -c.range_deg_mm))
        for pose in sorted({r["pose"] for r in part}):
            rows = sorted((r for r in part if case_of(r) == replace(case, pose=pose)),
                          key=lambda r: r["objective_value"])
            if not rows:
                continue
            run = rows[len(rows) // 2]  # the median run by final objective
            x, y = _history(run["history"])
            (line,) = ax.plot(x, np.maximum(y, 1e-12), label=pose, lw=1.4)
            for other in rows:  # the spread: every run of the pose, faint in its colour
                ax.plot(*_history(other["history"]), color=line.get_color(), lw=0.6, alpha=0.2)
            for edge in np.cumsum([int(e) for e in run["stage_evals"].split()])[:-1]:
                ax.axvline(edge, color="0.85", lw=0.5)
        ax.set_xscale("log")
        ax.set_yscale("log")
        _style(ax, f"{objective}: {case.planes} {case.projection} ±{case.range_deg_mm:g}\n"
                   f"median run per pose (bold), every run (faint)", "evaluation")
        ax.legend(fontsize=FONT["legend"], ncol=2)
    axes[0].set_ylabel("best objective so far (per stage)", fontsize=FONT["label"])
    fig.tight_layout()
    return fig



def ambiguity_figure(path: Path, runs, settings, mesh_path, renderer, samples: int = 41):
    """The refinement objective along the straight path from the truth to the farthest attempts' poses.

    Per study objective and pose, the attempt (first search or restart) that
    ended farthest from the truth, if more than `AMBIGUOUS_DEG`: a second
    minimum at its end as deep as the truth's shows an objective that cannot
    tell the two poses apart (the pose is ambiguous for it); a higher one is
    a local minimum that a restart can leave (above the restart threshold);
    a slope towards the truth shows a search that stopped early.
    """
    from matplotlib.figure import Figure

    far = {}
    for run, value, x in far_attempts(runs):
        key = (run["objective"], run["pose"])
        if key not in far or np.linalg.norm(x[:3]) > np.linalg.norm(far[key][2][:3]):
            far[key] = (run, value, x)
    if not far:
        return None
    worker = StudyWorker(mesh_path, settings, "", renderer=renderer)
    names = [o for o in OBJECTIVES if any(k[0] == o for k in far)]
    fig = Figure(figsize=(5.6 * len(names), 6.4), dpi=DPI)
    axes = np.atleast_1d(fig.subplots(1, len(names), squeeze=False)[0])
    t = np.linspace(-0.5, 1.5, samples)
    for ax, objective in zip(axes, names):
        for (name, pose), (run, value, x) in sorted(far.items()):
            if name != objective:
                continue
            case = case_of(run)
            views, targets = worker.targets(case)
            reg = settings.registration(objective, case.range_deg_mm, 0)
            # search coordinates about the truth, rotating about the mesh centroid (the origin)
            problem = Problem(renderer, worker.mesh, views, targets, reg.refine_objective, worker.truth(pose),
                              np.zeros(3), reg.objective_options, reg.antialias)
            values = np.array([problem(k * x) for k in t])
            ended = "the run ended there" if run["geodesic_deg"] > AMBIGUOUS_DEG else "a restart left it"
            ax.plot(t, values, lw=1, label=f"{pose} {case.planes} {case.projection[:5]} ±{case.range_deg_mm:g} "
                                           f"({np.linalg.norm(x[:3]):.1f}°; {ended})")
        ax.axvline(0, color="0.6", lw=0.5)
        ax.axvline(1, color="0.6", lw=0.5)
        ax.set_yscale("log")
        _style(ax, f"{OBJECTIVES[objective].thesis_name}: {weights_text(OBJECTIVES[objective].refine)}\n"
                   "from the truth to the farthest attempt", "0: truth, 1: the attempt's result")
        ax.legend(fontsize=FONT["legend"], loc="upper center",
                  bbox_to_anchor=(0.5, -0.2), frameon=False)
    axes[0].set_ylabel("refinement objective", fontsize=FONT["label"])
    fig.tight_layout()
    return _save(fig, path)


def _overlays(folder: Path, runs, settings, mesh_path, renderer) -> list[Path]:
    mesh, poses = study_mesh(mesh_path, settings.model_faces), read_thesis_poses()
    written = []
    for pose in sorted({r["pose"] for r in runs}):
        for projection in PROJECTIONS:
            case = _preferred_case(runs, pose, projection)
            if case is None:
                continue
            best = min((r for r in runs if case_of(r) == case), key=lambda r: r["objective_value"])
            found = world_from_mesh([best[c] for c in FOUND[:3]], [best[c] for c in FOUND[3:]], "thesis")
            truth = world_from_mesh(*poses[pose], "thesis")
            error_mm = float(np.linalg.norm([best[f"e_{d}_mm"] for d in DOFS[3:]]))
            for name, view in study_views(projection, case.planes, settings).items():
                target = renderer.render(view, mesh, truth, "silhouette")
                projected = renderer.render(view, mesh, found, "silhouette")
                image = beer_lambert(renderer.render(view, mesh, truth, "path_length"), settings.mu_per_mm)
                written.append(write_overlay(
                    folder / f"{pose}_{projection}_{name}.png", target, projected, image,
                    outline_contours(target.astype(np.float32)), outline_contours(projected.astype(np.float32)),
                    title=f"{pose}, {projection}, view {name}: {case.objective}, {case.planes} ±{case.range_deg_mm:g}",
                    notes=[f"best run (seed {best['seed']}): error {best['geodesic_deg']:.3g}° (geodesic), "
                           f"{error_mm:.3g} mm (centroid)"]))
    return written


