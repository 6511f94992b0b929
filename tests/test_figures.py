"""Study figures a person reads: degrees and millimetres on their own axes, spreads over runs, fonts >= 10 pt."""

import numpy as np
import pytest
from matplotlib.patches import PathPatch

from drrreg import study

OBJECTIVES = ("distance", "area")


def _runs(seeds=5):
    rng = np.random.default_rng(0)
    runs = []
    for planes in ("dual", "single"):
        for objective in OBJECTIVES if planes == "dual" else OBJECTIVES[:1]:
            for pose in ("SP1", "SP2"):
                for seed in range(seeds):
                    errors = {f"e_{d}_{u}": float(rng.lognormal(-6, 1)) * rng.choice([-1, 1])
                              for d, u in zip(study.protocol.DOFS, study.protocol.UNITS)}
                    if planes == "single":
                        errors["e_y_mm"] = float(rng.normal(0, 5))  # depth, weakly determined
                    final = float(rng.lognormal(-8, 1))
                    runs.append({"projection": "orthographic", "planes": planes, "objective": objective,
                                 "range_deg_mm": 5.0, "pose": pose, "seed": seed, **errors,
                                 "geodesic_deg": float(rng.lognormal(-6, 1)), "objective_value": final,
                                 "history": f"1:2.0 {5 + seed}:0.5 30:{final:.6g}", "stage_evals": "20 10"})
    return runs


def _texts(fig):
    out = [fig._suptitle] if fig._suptitle is not None else []
    for ax in fig.axes:
        out += [ax.title, ax.xaxis.label, ax.yaxis.label, *ax.get_xticklabels(), *ax.get_yticklabels()]
        legend = ax.get_legend()
        out += list(legend.get_texts()) if legend else []
    for legend in fig.legends:
        out += list(legend.get_texts())
    return [t for t in out if t.get_text()]


def test_error_figure_has_own_axes_for_degrees_and_millimetres_and_boxes_over_runs():
    runs = _runs()
    fig = study.error_figure(runs)
    assert len(fig.axes) == 2 * 2  # (dual, single) x (deg, mm) for one projection
    for k, ax in enumerate(fig.axes):
        unit = ("deg", "mm")[k % 2]
        assert ax.get_yscale() == "log"
        assert f"({unit})" in ax.get_ylabel() and ("mm" if unit == "deg" else "deg") not in ax.get_ylabel()
        ticks = [t.get_text() for t in ax.get_xticklabels()]
        assert ticks == (["Δα", "Δβ", "Δγ", "geodesic"] if unit == "deg" else ["Δx", "Δy", "Δz"])
        n_objectives = len(OBJECTIVES) if k < 2 else 1
        boxes = [p for p in ax.patches if isinstance(p, PathPatch)]
        assert len(boxes) == n_objectives * len(ticks)  # a box per objective and DOF
    # the single-plane depth spread is drawn: its box spans the runs' |e_y| quartiles
    single_mm = fig.axes[3]
    depth = np.abs([r["e_y_mm"] for r in runs if r["planes"] == "single"])
    (box_y,) = [p for p in single_mm.patches if isinstance(p, PathPatch)][1:2]
    y = box_y.get_path().vertices[:, 1]
    assert (y.min(), y.max()) == pytest.approx(tuple(np.percentile(depth, [25, 75])), rel=1e-6)
    assert min(t.get_fontsize() for t in _texts(fig)) >= 10


def test_convergence_figure_shows_every_run_and_readable_fonts():
    runs = _runs()
    fig = study.convergence_figure(runs)
    assert len(fig.axes) == len(OBJECTIVES)
    ax = fig.axes[0]
    # per pose: the median run bold and every run faint
    lines = [line for line in ax.get_lines() if len(line.get_xdata()) > 2]
    assert len(lines) == 2 * (1 + 5)
    assert min(t.get_fontsize() for t in _texts(fig)) >= 10
    assert study.convergence_figure([{**r, "history": ""} for r in runs]) is None
    assert study.error_figure([]) is None
