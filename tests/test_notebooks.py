"""Execute every notebook under notebooks/ and check what the examples show.

Each notebook runs top to bottom with nbclient in a fresh kernel of *this*
interpreter (the venv's Python: a kernel spec written to a temporary folder,
so a user-wide ``python3`` kernel of another Python cannot shadow it), with
the working directory set to the notebook's folder and ``PYOPENGL_PLATFORM``
set from ``DRRREG_TEST_PLATFORM`` (EGL by default) before the kernel starts,
since PyOpenGL binds its platform when it is first imported, and with the
checkout's root first on ``PYTHONPATH``, so that the notebooks (and the
``drrreg`` commands they run) import this checkout's package.  Notebooks are
executed in memory: nothing is written back to notebooks/.

``DRRREG_NOTEBOOK_CELL_TIMEOUT`` sets the per-cell timeout in seconds (600).
"""

import functools
import json
import math
import os
import re
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # each notebook runs for minutes

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import KernelManager
from nbclient.exceptions import CellControlSignal, DeadKernelError


REPO = Path(__file__).resolve().parent.parent
NOTEBOOK_DIR = REPO / "notebooks"
NOTEBOOKS = sorted(p for p in NOTEBOOK_DIR.rglob("*.ipynb") if ".ipynb_checkpoints" not in p.parts)
PLATFORM = os.environ.get("DRRREG_TEST_PLATFORM", "egl")
CELL_TIMEOUT_S = int(os.environ.get("DRRREG_NOTEBOOK_CELL_TIMEOUT", "600"))
KERNEL_NAME = "drrreg-test-python"
# the repository's ../shared, or where $DRRREG_SHARED points (a worktree elsewhere)
SHARED = Path(os.environ.get("DRRREG_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
WRIST_DATA = SHARED / "data" / "autoscoper_wrist"
OPENSIM_HUMERUS = SHARED / "data" / "opensim" / "humerus_rv_10k.stl"
# Per notebook, environment variables of its kernel: smaller runs than the stored outputs'.
NOTEBOOK_ENV = {"real_wrist_biplane.ipynb": {"DRRREG_SHARED": str(SHARED), "WRIST_STARTS": "3", "WRIST_FACTOR": "8",
                                             "WRIST_FINE": "4"},
                "bring_your_own_mesh.ipynb": {"DRRREG_SHARED": str(SHARED)},  # the OpenSim humerus, else the phantom
                "perspective_vs_orthographic.ipynb": {"PVO_RUNS": "3"}, "calibrated_in_vivo_fitting.ipynb": {"CVF_RUNS": "2"}}
# Notebooks that need data outside the repository, and why they skip without it.
NEEDS = {"real_wrist_biplane.ipynb": (WRIST_DATA, "the shared Autoscoper wrist data is absent")}
ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _kernel_manager(folder: Path) -> KernelManager:
    """A kernel manager whose only kernel runs ipykernel in this interpreter."""
    spec_dir = folder / "kernels" / KERNEL_NAME
    spec_dir.mkdir(parents=True, exist_ok=True)
    (spec_dir / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": f"Python ({sys.executable})",
        "language": "python",
    }))
    specs = KernelSpecManager(kernel_dirs=[str(folder / "kernels")], ensure_native_kernel=False)
    # The connection file goes there too: no need for a writable ~/.local/share/jupyter/runtime.
    return KernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=specs,
                         connection_file=str(folder / "kernel-connection.json"))


@functools.cache
def _execute(path: Path):
    """The executed notebook (once per session), or the exception its execution raised."""
    import tempfile

    nb = nbformat.read(path, as_version=4)
    # The checkout's package first on the kernel's path (and its subprocesses'): the notebook runs from notebooks/,
    # where `import drrreg` would find whichever checkout the venv's editable install points to.
    path_entries = [str(REPO), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    env = {**os.environ, "PYOPENGL_PLATFORM": PLATFORM, "PYDEVD_DISABLE_FILE_VALIDATION": "1",
           "PYTHONPATH": os.pathsep.join(path_entries), **NOTEBOOK_ENV.get(path.name, {})}
    env.pop("MPLBACKEND", None)  # let the kernel use matplotlib-inline
    with tempfile.TemporaryDirectory(prefix="drrreg-kernels-") as tmp:
        client = nbclient.NotebookClient(nb, km=_kernel_manager(Path(tmp)), timeout=CELL_TIMEOUT_S,
                                         resources={"metadata": {"path": str(path.parent)}})
        try:
            client.execute(env=env)
        except (CellControlSignal, DeadKernelError, RuntimeError, TimeoutError) as exc:  # a cell's error, timeouts
            return exc
    return nb


def _skip_without_data(path: Path) -> None:
    folder, why = NEEDS.get(path.name, (None, ""))
    if folder is not None and not folder.is_dir():
        pytest.skip(f"{why} ({folder}): {path.name} not executed")


def _outputs(nb, output_type=None):
    for cell in nb.cells:
        if cell.cell_type == "code":
            for out in cell.get("outputs", []):
                if output_type is None or out.get("output_type") == output_type:
                    yield cell, out


def _stdout(cell) -> str:
    return "".join(o.get("text", "") for o in cell.get("outputs", [])
                   if o.get("output_type") == "stream" and o.get("name") == "stdout")


def _figures(nb) -> int:
    return sum("image/png" in out.get("data", {}) for _, out in _outputs(nb, "display_data"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[str(p.relative_to(NOTEBOOK_DIR)) for p in NOTEBOOKS])
def test_notebook_executes_without_error(path):
    _skip_without_data(path)
    nb = _execute(path)
    if isinstance(nb, Exception):
        pytest.fail(f"{path.name} failed to execute:\n{ANSI.sub('', str(nb))}", pytrace=False)
    errors = [out for _, out in _outputs(nb, "error")]
    assert not errors, f"{path.name}: error outputs: {[e.get('ename') + ': ' + e.get('evalue', '') for e in errors]}"
    assert all(cell.get("execution_count") for cell in nb.cells if cell.cell_type == "code" and cell.source.strip()), \
        f"{path.name}: some code cells did not run"


def _executed_with_summary(path):
    """The executed notebook and the JSON its last code cell prints after 'SUMMARY '."""
    assert path in NOTEBOOKS, f"{path} is missing"
    _skip_without_data(path)
    nb = _execute(path)
    if isinstance(nb, Exception):
        pytest.fail(f"{path.name} failed to execute:\n{ANSI.sub('', str(nb))}", pytrace=False)
    last = next(c for c in reversed(nb.cells) if c.cell_type == "code")
    lines = [line for line in _stdout(last).splitlines() if line.startswith("SUMMARY ")]
    assert len(lines) == 1, f"the last cell of {path.name} must print one 'SUMMARY {{json}}' line:\n{_stdout(last)}"
    return nb, json.loads(lines[0][len("SUMMARY "):])


def _check_platform_and_figures(nb, figures: int) -> None:
    """The first code cell names the test's GL platform, and the notebook draws at least `figures` figures."""
    first = next(c for c in nb.cells if c.cell_type == "code")
    assert f"GL platform {PLATFORM}" in _stdout(first), _stdout(first)
    assert _figures(nb) >= figures, f"expected at least {figures} figures, got {_figures(nb)}"


# --- notebooks/perspective_vs_orthographic.ipynb --------------------------------------------------
PVO = NOTEBOOK_DIR / "perspective_vs_orthographic.ipynb"


@pytest.fixture(scope="module")
def pvo():
    return _executed_with_summary(PVO)


def test_perspective_vs_orthographic_draws_its_figures_on_the_test_platform(pvo):
    _check_platform_and_figures(pvo[0], 10)


def test_orthographic_single_plane_cannot_see_y(pvo):
    _, s = pvo
    assert s["ortho_changed_px"] == 0           # identical silhouettes at y and y + 10 mm
    assert s["ortho_y_profile_range"] < 1e-6    # a flat objective along y
    planes = s["planes_mae"]
    y = 4
    # Single-plane orthographic y error is the luck of the search (where the global stage left y: the
    # refinement cannot move it); perspective makes y observable and a second view pins it down.
    assert planes["orthographic, XZ"][y] > planes["perspective, single"][y]
    assert planes["orthographic, XZ"][y] > 10 * planes["orthographic, XZ + YZ"][y]


def test_perspective_scales_the_image_by_the_magnification(pvo):
    _, s = pvo
    assert s["persp_changed_px"] > 0
    assert s["area_ratio_measured"] == pytest.approx(s["area_ratio_predicted"], rel=5e-3)
    assert s["area_ratio_predicted"] < 1.0       # moving away from the source shrinks the image
    assert s["persp_y_profile_range"] > 1e-2


def test_perspective_y_error_grows_with_source_distance_and_pixel_size(pvo):
    _, s = pvo
    by_sod = s["y_error_vs_sod_mm"]
    by_pixel = s["y_error_vs_pixel_mm"]
    sods, pixels = sorted(by_sod, key=float), sorted(by_pixel, key=float)
    assert by_sod[sods[-1]] > 2 * by_sod[sods[0]]
    assert by_pixel[pixels[-1]] > 2 * by_pixel[pixels[0]]


def test_magnification_correction_reduces_the_orthographic_model_bias(pvo):
    _, s = pvo
    mae, objective = s["ortho_model_mae"], s["ortho_model_objective"]
    raw, corrected, persp = "orthographic, no correction", "orthographic, x SOD/SID", "perspective model"
    x, z = 3, 5
    in_plane = {label: mae[label][x] + mae[label][z] for label in (raw, corrected, persp)}
    assert in_plane[raw] > in_plane[corrected] > 5 * in_plane[persp]
    assert objective[raw] > 10 * objective[corrected]
    assert objective[corrected] > objective[persp]
    # What the correction leaves grows with the bone's tilt along the beam.
    z_bias = s["corrected_z_bias_vs_tilt_mm"]
    tilts = sorted(z_bias, key=float)
    assert abs(z_bias[tilts[-1]]) > 3 * abs(z_bias[tilts[0]])


def test_any_second_view_beats_the_single_plane_and_a_short_baseline_is_worst(pvo):
    _, s = pvo
    by_angle = {float(a): v for a, v in s["angle_mae"].items()}
    assert sorted(by_angle) == [15.0, 30.0, 60.0, 90.0, 120.0, 150.0]
    assert all(len(v) == 6 and all(math.isfinite(e) for e in v) for v in by_angle.values()), by_angle
    single = s["planes_mae"]["perspective, single"]
    x, y, z = 3, 4, 5
    # Printed (EGL, 3 runs): the largest mean translation error is 0.076 mm (15 deg) ... 0.019 mm (90 deg),
    # against 0.60 mm for the single perspective plane (its y): whatever the angle, the second view gains
    # about 8x; the bound leaves 2x. (The stored outputs, 6 runs: 0.055 mm at 15 deg, 0.59 mm single.)
    worst_translation = {a: max(v[x:z + 1]) for a, v in by_angle.items()}
    assert max(worst_translation.values()) < 0.25 * max(single[x:z + 1]), (worst_translation, single)
    assert max(v[y] for v in by_angle.values()) < 0.25 * single[y], (by_angle, single)
    # Nearly parallel views triangulate depth over a short baseline: 15 deg is the worst (next: 0.043 mm at 30).
    assert max(worst_translation, key=worst_translation.get) == 15.0, worst_translation


# --- notebooks/calibrated_in_vivo_fitting.ipynb ---------------------------------------------------
CVF = NOTEBOOK_DIR / "calibrated_in_vivo_fitting.ipynb"


@pytest.fixture(scope="module")
def cvf():
    return _executed_with_summary(CVF)


def test_calibrated_in_vivo_fitting_calibrates_and_segments(cvf):
    nb, s = cvf
    _check_platform_and_figures(nb, 7)
    for view, c in s["calibration"].items():
        assert c["undistortion_rms_px"] < 0.1, view          # the bead plate recovers the intensifier
        assert c["dlt_rms_px"] < 0.6, view                   # about the 0.2 px marker noise
        assert c["raw_dlt_rms_px"] > c["dlt_rms_px"], view   # a pinhole cannot absorb the distortion
        assert abs(c["sid_error_percent"]) < 1.0, view
    assert all(iou > 0.6 for run in s["segmentation_iou"] for iou in run.values()), s["segmentation_iou"]


def test_calibration_beats_a_wrong_magnification_and_estimation_recovers_the_sid(cvf):
    _, s = cvf
    mean = s["mean_errors"]
    calibrated, wrong, estimated = mean["calibrated"], mean["magnification 20% wrong"], mean["SID estimated"]
    for key in ("rotation_deg", "translation_mm"):
        assert wrong[key] > 3 * calibrated[key], (key, mean)
        assert wrong[key] > 2 * estimated[key], (key, mean)
    # Calibrated geometry, 2 cases at 512 px of 0.6 mm: 0.27 and 0.98 deg, 0.12 and 0.36 mm, mean 0.62 deg and
    # 0.24 mm on EGL (benchmarks/in_vivo.py, 3 cases at 1024 px of 0.3 mm: within 0.28 deg).  The Newton step at
    # the optimum takes the second case from 0.78 to 0.98 deg with a lower objective (0.336 against 0.337): the
    # mesh's uniform-density DRR puts the objective's minimum there.  The bounds leave ~40% above the worst case
    # of the 2 for Mesa versions.
    fits = s["fits"]["calibrated"]
    assert max(fits["rotation_deg"]) < 1.4 and max(fits["translation_mm"]) < 0.6, fits
    assert calibrated["rotation_deg"] < 0.9 and calibrated["translation_mm"] < 0.4, calibrated
    for view, fitted in s["sid_estimated_mm"].items():
        true, nominal = s["sid_true_mm"][view], s["sid_nominal_mm"][view]
        for sid in fitted:
            assert abs(sid / true - 1) < 0.02, (view, sid)                # within 2% (started 4-5% off)
            assert abs(sid - true) < 0.5 * abs(nominal - true), (view, sid, nominal)


# --- notebooks/bring_your_own_mesh.ipynb (the OpenSim humerus in ../shared, else the bundled phantom) ------
BYOM = NOTEBOOK_DIR / "bring_your_own_mesh.ipynb"


@pytest.fixture(scope="module")
def byom():
    return _executed_with_summary(BYOM)


def test_own_mesh_is_checked_and_its_abduction_tracked(byom):
    nb, s = byom
    _check_platform_and_figures(nb, 4)   # the mesh, the evaluate figure, the overlays, the contact sheet
    first = _stdout(next(c for c in nb.cells if c.cell_type == "code"))
    assert s["opensim"] == OPENSIM_HUMERUS.is_file() and s["mesh"] in first, first   # it says which mesh
    assert s["units_ok"] and 250 < max(s["extent_mm"]) < 350, s["extent_mm"]          # a humerus in mm
    assert s["faces"] == (10816 if s["opensim"] else 30000), s["faces"]
    assert s["frames"] == 10 and set(s["flags"]) <= {"ok", "global_fallback"}, s["flags"]
    # Measured (EGL, 256 px of 2 mm, 1.45 mm a pixel at the bone): at most 0.10-0.23 deg and 0.04 mm, OpenSim
    # humerus and phantom alike; the bounds leave 2x in rotation and 5x in translation.
    assert s["max_geodesic_deg"] < 0.5 and s["max_translation_mm"] < 0.2, s


def test_single_plane_depth_is_reported_weak_and_warned_of(byom):
    _, s = byom
    r = s["registration"]
    for model in ("exact", "coarse"):
        single, both = r[f"{model}_single"], r[f"{model}_biplane"]
        # Measured: the single plane's depth standard error 8-9x the biplane's, for both models.
        assert single["depth_se_mm"]["A"] > 5 * max(both["depth_se_mm"].values()), (model, single, both)
        # ... and its actual depth error several times larger than the biplane's (1.5 vs 0.01, 4.3 vs 0.7 mm).
        assert single["depth_error_A_mm"] > 2 * both["depth_error_A_mm"], (model, single, both)
        # register warns of the depth of every single-plane fit (a 0.47 mm standard error hid a 1.5 mm
        # error), and never biplane.
        assert single["warned_single_plane"], (model, single)
        assert not both["warned_single_plane"], (model, both)
    assert r["exact_biplane"]["flag"] == "good", r["exact_biplane"]
    assert r["coarse_biplane"]["flag"] in ("good", "poor"), r["coarse_biplane"]   # poor: the decimated phantom
    # A coarse model fits the outline worse, and the residual noise scales its standard errors up.
    assert r["coarse_single"]["depth_se_mm"]["A"] > r["exact_single"]["depth_se_mm"]["A"], r


# --- notebooks/real_wrist_biplane.ipynb (needs ../shared) -----------------------------------------
WRIST = NOTEBOOK_DIR / "real_wrist_biplane.ipynb"
# The radius's spread (std) over those of the test's 3 starts (searched at 1/8 resolution, 220 px, refined at
# 1/4, 440 px: 0.7 mm a pixel at the bone) that reach the lowest objective: measured 0.11-0.14 deg across its
# long axis, 0.48 deg about it, 0.03 mm at most; the full run (20 starts, 440 px) is in the stored notebook.
RADIUS_DEG, RADIUS_ROLL_DEG, RADIUS_MM = 0.5, 1.0, 0.1


@pytest.fixture(scope="module")
def wrist():
    return _executed_with_summary(WRIST)


def test_real_wrist_registers_radius_and_ulna_repeatably(wrist):
    nb, s = wrist
    _check_platform_and_figures(nb, 2)
    assert s["starts"] == 3 and s["factor"] == 8 and s["fine_factor"] == 4  # the test's small run (NOTEBOOK_ENV)
    radius, ulna = s["multistart"]["radius"], s["multistart"]["ulna"]
    # Gradient correlation of the two-bone DRR with the prepared radiograph: GC ~0.3-0.4 per view.
    for bone in (radius, ulna):
        assert bone["objective_registered"] < 1.5, bone
    # From +/-5 deg / 5 mm starts the radius comes back to one optimum, the lowest objective, from most
    # starts (all three here, and all 20 in the stored run, which searches until two searches agree):
    # translations to a fraction of a mm (1 px = 0.7 mm at the bone), rotations to a fraction of a degree.
    assert radius["at_optimum"] >= 2, radius["objective"]
    spread = radius["spread"]
    for key, value in spread.items():
        bound = RADIUS_ROLL_DEG if key == "rotation about own z (deg)" else RADIUS_DEG if "deg" in key else RADIUS_MM
        assert value < bound, (key, spread)
    # Reported standard errors (measured at 440 px: 0.25-0.28 deg across the axis, 0.89 deg about it, under
    # 0.12 mm): the roll about the long axis is the weakest rotation, as the starts' spread says.
    errors = radius["standard_errors"]
    for key, value in errors.items():
        assert 0 < value < (2.0 if "deg" in key else 0.5), (key, errors)
    assert errors["rotation about own z (deg)"] == max(v for k, v in errors.items() if "own" in k), errors


def test_real_wrist_distinct_minima_are_scored_as_the_searches_scored_them(wrist):
    _, s = wrist
    for name, minima in s["minima"].items():
        searches = s["multistart"][name]["search_objective"]
        assert len(searches) >= s["starts"] and sum(m["searches"] for m in minima) == len(searches), minima
        assert minima[0]["offset_own_deg_mm"] == [0.0] * 6, minima
        # Re-scored at the search's last scale, in its ROIs, each minimum's objective is the lowest of its
        # searches': the table's poses and targets are the searches' own.
        at_scale = [m["objectives"][f"gradient_correlation {1760 // s['factor']} px"] for m in minima]
        assert at_scale[0] == pytest.approx(min(searches), rel=1e-6), (at_scale, searches)
        assert at_scale == sorted(at_scale), at_scale
        for m in minima[1:]:
            rotation, translation = m["offset_own_deg_mm"][:3], m["offset_own_deg_mm"][3:]
            assert math.hypot(*rotation) > 1.0 or math.hypot(*translation) > 1.0, minima


def test_real_wrist_radius_turns_about_the_forearm_axis(wrist):
    _, s = wrist
    # Both volumes are crops of one CT: the radius-in-ulna rotation is forearm rotation, about an
    # axis near the ulna's long axis.
    assert s["relative_axis_off_long_axis_deg"] < 15.0, s
    assert 90.0 < abs(s["pronation_supination_deg"]) < 170.0, s
