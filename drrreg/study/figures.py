"""The study report's figures: errors, convergence, the objective between other minima and the truth, overlays.

Every figure is drawn from ``runs.csv`` rows (`drrreg.study.read_runs`) and
``errors.csv`` rows (`drrreg.study.summarise`) into ``OUT/figures/``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..features import outline_contours
from ..overlay import write_overlay
from ..pose import world_from_mesh
from ..registration import Problem
from ..render.intensity import beer_lambert
from .protocol import (AMBIGUOUS_DEG, DOFS, FOUND, OBJECTIVES, PLANES, PROJECTIONS, SYMBOLS, UNITS, StudyWorker,
                       read_thesis_poses, study_mesh, study_views, weights_text)
from .store import case_of, far_attempts, summary_column

__all__ = ["write_figures", "ambiguity_figure"]


def _preferred_case(runs, pose: str, projection: str):
    """The case of a pose shown in the overlays: distance (else the first objective), dual, largest range."""
    cands = {case_of(r) for r in runs if r["pose"] == pose and r["projection"] == projection}
    if not cands:
        return None
    return min(cands, key=lambda c: (list(OBJECTIVES).index(c.objective), list(PLANES).index(c.planes),
                                     -c.range_deg_mm))


def write_figures(out: Path, runs, summary, settings, mesh_path, renderer) -> list[str]:
    """Draw the figures into ``out/figures``; their paths relative to `out`."""
    figures = out / "figures"
    figures.mkdir(exist_ok=True)
    written = [_error_figure(figures / "errors.png", summary), _convergence_figure(figures / "convergence.png", runs),
               ambiguity_figure(figures / "ambiguity.png", runs, settings, mesh_path, renderer)]
    written += _overlays(figures / "overlays", runs, settings, mesh_path, renderer)
    return [str(p.relative_to(out)) for p in written if p is not None]


def _error_figure(path: Path, summary):
    from matplotlib.figure import Figure

    panels = sorted({(r["planes"], float(r["range_deg_mm"])) for r in summary},
                    key=lambda k: (list(PLANES).index(k[0]), k[1]))
    projections = [p for p in PROJECTIONS if any(r["projection"] == p for r in summary)]
    if not panels:
        return None
    fig = Figure(figsize=(4.2 * len(projections), 2.6 * len(panels)), dpi=80)
    axes = np.atleast_2d(fig.subplots(len(panels), len(projections), squeeze=False))
    labels = [f"{SYMBOLS[d]} {u}" for d, u in zip(DOFS, UNITS)] + ["geo deg"]
    for i, (planes, rng) in enumerate(panels):
        for j, projection in enumerate(projections):
            ax = axes[i, j]
            names = [o for o in OBJECTIVES if any(r["study_objective"] == o for r in summary)]
            for k, objective in enumerate(names):
                rows = [r for r in summary if (r["planes"], float(r["range_deg_mm"]), r["projection"],
                                               r["study_objective"]) == (planes, rng, projection, objective)
                        and r["runs"].startswith("all")]
                if rows:
                    values = ([np.mean([r[summary_column(d)] for r in rows]) for d in DOFS]
                              + [np.mean([r["geodesic_deg"] for r in rows])])
                    x = np.arange(len(labels)) + (k - (len(names) - 1) / 2) * 0.8 / len(names)
                    ax.bar(x, np.maximum(values, 1e-5), width=0.8 / len(names), label=objective)
            ax.set_yscale("log")
            ax.set_xticks(np.arange(len(labels)), labels, fontsize=6)
            ax.tick_params(axis="y", labelsize=6)
            ax.set_title(f"{planes} {projection} ±{rng:g}: mean |error| over poses", fontsize=7)
            ax.legend(fontsize=5)
    fig.tight_layout()
    fig.savefig(path)
    return path


def _history(text: str):
    pairs = [p.split(":") for p in text.split()]
    return np.array([int(i) for i, _ in pairs]), np.array([float(v) for _, v in pairs])


def _convergence_figure(path: Path, runs):
    from matplotlib.figure import Figure

    names = [o for o in OBJECTIVES if any(r["objective"] == o and r["history"] for r in runs)]
    if not names:
        return None
    fig = Figure(figsize=(3.2 * len(names), 2.6), dpi=80)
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
            ax.plot(x, np.maximum(y, 1e-12), label=pose, lw=1)
            for edge in np.cumsum([int(e) for e in run["stage_evals"].split()])[:-1]:
                ax.axvline(edge, color="0.85", lw=0.5)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("evaluation", fontsize=7)
        ax.set_title(f"{objective}: {case.planes} {case.projection} ±{case.range_deg_mm:g}, median run", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=5)
    axes[0].set_ylabel("best objective so far (per stage)", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    return path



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
    fig = Figure(figsize=(3.4 * len(names), 2.6), dpi=80)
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
        ax.set_xlabel("0: truth, 1: the attempt's result", fontsize=7)
        ax.set_title(f"{OBJECTIVES[objective].thesis_name}: {weights_text(OBJECTIVES[objective].refine)} "
                     "from the truth to the farthest attempt", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=5)
    fig.tight_layout()
    fig.savefig(path)
    return path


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
            for name, view in study_views(projection, case.planes, settings).items():
                target = renderer.render(view, mesh, truth, "silhouette")
                projected = renderer.render(view, mesh, found, "silhouette")
                image = beer_lambert(renderer.render(view, mesh, truth, "path_length"), settings.mu_per_mm)
                written.append(write_overlay(
                    folder / f"{pose}_{projection}_{name}.png", target, projected, image,
                    outline_contours(target.astype(np.float32)), outline_contours(projected.astype(np.float32))))
    return written


