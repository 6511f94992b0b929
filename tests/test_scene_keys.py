"""Scene and sequence files: every key checked, at every level, and the keys that read files or images.

A misspelt key (``principle_point_px``) is refused with the closest known key
instead of leaving its default in silence; ``initial_pose.pivot`` is the
centre of the initial pose's rotation, and an initial pose given twice is
refused.  A view's fluoroscope may be a camera file (drrreg calibrate's
JSON, MayaCam 1 / 2, VTKCam, XMALab DLT) relative to the scene file, and
its exclusions the image's pixels below a grey level (a collimator's border).
"""

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from scipy import ndimage

from drrreg.fluoroscope import biplane
from drrreg.io.cameras import write_fluoroscope, write_mayacam, write_xmalab_dlt
from drrreg.io.images import read_image, read_view_targets
from drrreg.io.scene import SceneError, load_scene, scene_dict
from drrreg.io.sequence import read_sequence
from drrreg.pose import transform_points, world_from_mesh
from drrreg.preparation import DarkExclusion
from drrreg.targets import make_target

# the repository's ../shared, or where $DRRREG_SHARED points (a worktree elsewhere)
SHARED = Path(os.environ.get("DRRREG_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
WRIST = SHARED / "data" / "autoscoper_wrist"
CENTRE_MM = np.array([20.0, 0.0, 0.0])  # the ball's centroid: away from the mesh origin, so pivots differ


@pytest.fixture
def folder(tmp_path):
    trimesh.creation.icosphere(2, radius=30.0).apply_translation(CENTRE_MM).export(tmp_path / "ball.stl")
    for name in ("a_mask.png", "b.png", "A_0.png"):
        (tmp_path / name).write_bytes(b"")  # never read: loading checks that the files exist
    return tmp_path


def scene_doc():
    views = biplane(1000, 700, 2.0, (64, 64))
    doc = scene_dict("ball.stl", views, world_from_mesh([5, -10, 20], [1, 2, 3]),
                     {"A": {"mask": "a_mask.png"}, "B": {"image": "b.png", "preparation": {"log": True}}},
                     optimizer={"max_evals": 100})
    return doc


def sequence_doc():
    views = biplane(1000, 700, 2.0, (64, 64))
    return {"bones": [{"name": "ball", "mesh": "ball.stl", "initial_pose": {"world_from_mesh": np.eye(4).tolist()}}],
            "views": [{"name": n, "fluoroscope": f.to_dict(), "frames": "A_*.png"} for n, f in views.items()],
            "tracking": {"rotation_deg": 5}}


def write(folder, doc, name="scene.json"):
    path = folder / name
    path.write_text(json.dumps(doc))
    return path


def load_error(load, path) -> str:
    with pytest.raises(SceneError) as info:
        load(path)
    return str(info.value)


def _put(doc, keys, value):
    node = doc
    for key in keys[:-1]:
        node = node[key]
    node[keys[-1]] = value


def _as_bones(doc):
    doc["bones"] = [{"name": "ball", "mesh": doc.pop("mesh"), "initial_pose": doc.pop("initial_pose")}]


@pytest.mark.parametrize("keys, value, where, wrong, right", [
    (("views", 0, "fluoroscope", "principle_point_px"), [31.5, 31.5], "views[0].fluoroscope", "principle_point_px",
     "principal_point_px"),
    (("views", 1, "fluoroscope", "source_to_imag_mm"), 1000, "views[1].fluoroscope", "source_to_imag_mm",
     "source_to_image_mm"),
    (("views", 0, "fluoroscope"), {"projection_matrix": np.eye(3, 4).tolist(), "image_size_px": [64, 64],
                                   "pixel_spacing": 0.5}, "views[0].fluoroscope", "pixel_spacing", "pixel_spacing_mm"),
    (("views", 0, "exlude"), "a_mask.png", "views[0]", "exlude", "exclude"),
    (("views", 0, "roi"), {"margn_px": 5}, "views[0].roi", "margn_px", "margin_px"),
    (("views", 1, "preparation", "flaten_px"), 20, "views[1].preparation", "flaten_px", "flatten_px"),
    (("initial_pose", "world_from_mehs"), np.eye(4).tolist(), "initial_pose", "world_from_mehs", "world_from_mesh"),
    (("optimizer", "restart"), 2, "optimizer", "restart", "restarts"),
    (("serach",), {"rotation_deg": 5}, "", "serach", "search"),
])
def test_a_misspelt_scene_key_is_refused_with_the_closest_known_one(folder, keys, value, where, wrong, right):
    doc = scene_doc()
    _put(doc, keys, value)
    path = write(folder, doc)
    message = load_error(load_scene, path)
    assert f"{path}{': ' + where if where else ''}: unknown key(s) [{wrong!r}] (did you mean {right!r}?); known: " \
        in message, message


def test_a_dicom_fluoroscope_takes_its_geometry_from_the_file_alone(folder):
    doc = scene_doc()
    doc["views"][0]["fluoroscope"] = {"dicom": "a.dcm", "pixel_spacing_mm": 0.3}
    path = write(folder, doc)
    assert f"{path}: views[0].fluoroscope: unknown key(s) ['pixel_spacing_mm']; known: dicom" \
        in load_error(load_scene, path)


@pytest.mark.parametrize("keys, value, where, wrong, right", [
    (("bones", 0, "registr"), False, "bones[0]", "registr", "register"),
    (("bones", 0, "shell"), {"thicknes_mm": 2}, "bones[0]: shell", "thicknes_mm", "thickness_mm"),
    (("bones", 0, "initial_pose", "rotation"), [1, 2, 3], "bones[0]: initial_pose", "rotation", "rotation_deg"),
])
def test_a_misspelt_bone_key_is_refused_with_the_closest_known_one(folder, keys, value, where, wrong, right):
    doc = scene_doc()
    _as_bones(doc)
    _put(doc, keys, value)
    path = write(folder, doc)
    assert f"{path}: {where}: unknown key(s) [{wrong!r}] (did you mean {right!r}?)" in load_error(load_scene, path)


@pytest.mark.parametrize("keys, value, where, right", [
    (("views", 0, "fluoroscope", "principle_point_px"), [31.5, 31.5], "views[0].fluoroscope", "principal_point_px"),
    (("views", 1, "frame"), "A_*.png", "views[1]", "frames"),
    (("bones", 0, "mesh_scal"), 1.0, "bones[0]", "mesh_scale"),
    (("tracking", "rotation"), 5, "tracking", "rotation_deg"),
    (("trakcing",), {}, "", "tracking"),
])
def test_a_misspelt_sequence_key_is_refused_with_the_closest_known_one(folder, keys, value, where, right):
    doc = sequence_doc()
    _put(doc, keys, value)
    path = write(folder, doc, "sequence.json")
    message = load_error(read_sequence, path)
    assert f"{path}{': ' + where if where else ''}: unknown key(s) [{keys[-1]!r}] (did you mean {right!r}?)" \
        in message, message


def test_the_keys_as_written_load(folder):
    """The documents above load unchanged: the refusals come from the misspelt keys."""
    assert set(load_scene(write(folder, scene_doc())).views) == {"A", "B"}
    assert read_sequence(write(folder, sequence_doc(), "sequence.json")).frames == [0]


@pytest.mark.parametrize("pivot, pivot_mm", [([10.0, 5.0, -3.0], [10.0, 5.0, -3.0]), ("centroid", CENTRE_MM),
                                             ("origin", [0.0, 0.0, 0.0])])
def test_the_initial_pose_rotates_about_its_pivot(folder, pivot, pivot_mm):
    doc = scene_doc()
    rotation_deg, translation_mm = [10.0, -20.0, 90.0], [1.0, 2.0, 3.0]
    doc["initial_pose"] = {"rotation_deg": rotation_deg, "translation_mm": translation_mm, "pivot": pivot}
    doc["search"] = {"pivot": [0.0, 40.0, 0.0]}  # the search's pivot, not the pose's
    scene = load_scene(write(folder, doc))
    expected = world_from_mesh(rotation_deg, translation_mm, "thesis", pivot_mm)
    np.testing.assert_allclose(scene.initial_world_from_mesh, expected, atol=1e-4)
    # the pivot only moves by the translation
    np.testing.assert_allclose(transform_points(scene.initial_world_from_mesh, pivot_mm),
                               np.asarray(pivot_mm) + translation_mm, atol=1e-4)
    np.testing.assert_allclose(scene.pivot_mm, [0.0, 40.0, 0.0])


def test_without_a_pivot_the_initial_pose_rotates_about_the_search_pivot(folder):
    doc = scene_doc()
    doc["initial_pose"] = {"rotation_deg": [0, 0, 90], "translation_mm": [0, 0, 0]}
    doc["search"] = {"pivot": "origin"}
    np.testing.assert_allclose(load_scene(write(folder, doc)).initial_world_from_mesh,
                               world_from_mesh([0, 0, 90], [0, 0, 0], "thesis", [0, 0, 0]), atol=1e-12)


@pytest.mark.parametrize("extra", [{"rotation_deg": [0, 0, 5]}, {"translation_mm": [1, 0, 0]}, {"pivot": "origin"},
                                   {"convention": "xyz"}])
def test_an_initial_pose_given_as_a_matrix_and_as_parameters_is_refused(folder, extra):
    doc = scene_doc()
    doc["initial_pose"].update(extra)
    path = write(folder, doc)
    message = load_error(load_scene, path)
    assert f"{path}: initial_pose: give 'world_from_mesh' (4x4) or 6-DOF parameters {list(extra)}, not both" \
        in message, message


def test_a_bad_pivot_names_its_key(folder):
    doc = scene_doc()
    doc["initial_pose"] = {"rotation_deg": [0, 0, 5], "translation_mm": [0, 0, 0], "pivot": [1, 2]}
    path = write(folder, doc)
    assert f"{path}: initial_pose.pivot: pivot must be 'centroid', 'origin' or three numbers" \
        in load_error(load_scene, path)


# --- a view's fluoroscope from a camera file -----------------------------------------------------------------


def _with_camera(folder, spec, view=0):
    doc = scene_doc()
    doc["views"][view]["fluoroscope"] = spec
    return write(folder, doc)


def _same_projection(f, g):
    """Whether two fluoroscopes project alike: image size and pixel positions of points near the isocentre."""
    points = np.random.default_rng(0).uniform(-50, 50, (20, 3))
    assert tuple(f.image_size_px) == tuple(g.image_size_px)
    np.testing.assert_allclose(f.project(points), g.project(points), atol=1e-6)


@pytest.mark.parametrize("version", [1, 2])
def test_a_view_reads_its_fluoroscope_from_a_mayacam_file_relative_to_the_scene(folder, version):
    true = biplane(1000, 700, 2.0, (64, 64))["B"]
    (folder / "calibration").mkdir()
    write_mayacam(folder / "calibration" / "cam01.txt", true, version=version)
    path = _with_camera(folder, {"camera_file": "calibration/cam01.txt", "format": "mayacam", "pixel_spacing_mm": 2.0},
                        view=1)
    fluoro = load_scene(path).views["B"].fluoroscope
    _same_projection(fluoro, true)
    assert fluoro.source_to_image_mm == pytest.approx(1000)  # SID in mm from the pixel spacing


def test_a_camera_file_without_a_pixel_spacing_gives_sid_in_pixels_and_the_same_projection(folder):
    true = biplane(1000, 700, 2.0, (64, 64))["A"]
    write_mayacam(folder / "cam.txt", true)
    fluoro = load_scene(_with_camera(folder, {"camera_file": "cam.txt", "format": "mayacam"})).views["A"].fluoroscope
    _same_projection(fluoro, true)
    assert fluoro.source_to_image_mm == pytest.approx(500)  # 1000 mm / 2 mm a pixel


def test_a_view_reads_its_fluoroscope_from_drrreg_calibrates_json_and_xmalab_dlt(folder):
    views = biplane(1000, 700, 2.0, (64, 64))
    write_fluoroscope(folder / "a.json", views["A"], {"rms_reprojection_px": 0.1})
    write_xmalab_dlt(folder / "dlt.csv", [views["A"], views["B"]])
    doc = scene_doc()
    doc["views"][0]["fluoroscope"] = {"camera_file": "a.json", "format": "drrreg"}
    doc["views"][1]["fluoroscope"] = {"camera_file": "dlt.csv", "format": "xmalab", "image_size_px": [64, 64],
                                      "camera": 1, "pixel_spacing_mm": 2.0}
    scene = load_scene(write(folder, doc))
    _same_projection(scene.views["A"].fluoroscope, views["A"])
    _same_projection(scene.views["B"].fluoroscope, views["B"])
    assert scene.views["B"].fluoroscope.source_to_image_mm == pytest.approx(1000)


def test_a_sequence_view_reads_its_fluoroscope_from_a_camera_file_too(folder):
    true = biplane(1000, 700, 2.0, (64, 64))["A"]
    write_mayacam(folder / "cam.txt", true)
    doc = sequence_doc()
    doc["views"][0]["fluoroscope"] = {"camera_file": "cam.txt", "format": "mayacam", "pixel_spacing_mm": 2.0}
    _same_projection(read_sequence(write(folder, doc, "sequence.json")).views["A"].fluoroscope, true)


def test_a_view_reads_its_fluoroscope_from_a_vtkcam_file_in_its_length_unit(folder):
    (folder / "cam.yaml").write_text("version: 1.0\nfocal-point: [0.0, 0.0, 0.0]\ncamera-position: [0.0, -70.0, 0.0]\n"
                                     "view-up: [0.0, 0.0, 1.0]\nview-angle: 30.0\nimage-width: 64\nimage-height: 64\n")
    path = _with_camera(folder, {"camera_file": "cam.yaml", "format": "vtkcam", "length_unit": "cm"})
    fluoro = load_scene(path).views["A"].fluoroscope
    np.testing.assert_allclose(fluoro.source_position_mm, [0, -700, 0], atol=1e-9)
    np.testing.assert_allclose(fluoro.project([[0.0, 0.0, 0.0]]), [[32.0, 31.0]], atol=1e-9)  # Autoscoper's centre


@pytest.mark.parametrize("spec, fragment", [
    ({"camera_file": "calibration/missing.txt", "format": "mayacam"},
     "views[0].fluoroscope.camera_file: file not found: "),
    ({"camera_file": "cam.txt", "format": "maya"},
     "views[0].fluoroscope.format: give the camera file's format, one of drrreg, mayacam, vtkcam, xmalab, got 'maya'"),
    ({"camera_file": "cam.txt"}, "views[0].fluoroscope.format: give the camera file's format"),
    ({"camera_file": "cam.txt", "format": "mayacam", "pixel_spacing": 0.2},
     "views[0].fluoroscope: unknown key(s) ['pixel_spacing'] (did you mean 'pixel_spacing_mm'?)"),
    ({"camera_file": "cam.txt", "format": "mayacam", "pixel_spacing_mm": 0},
     "views[0].fluoroscope.pixel_spacing_mm: the detector's pixel spacing along u must be a positive number of mm"),
    ({"camera_file": "cam.txt", "format": "mayacam", "pixel_spacing_mm": "0.2"},
     "views[0].fluoroscope.pixel_spacing_mm: the detector's pixel spacing along u must be a positive number of mm"),
    ({"camera_file": "cam.txt", "format": "mayacam", "length_unit": "inch"},
     "views[0].fluoroscope.length_unit: the camera file's length unit must be one of mm, cm, m, got 'inch'"),
    ({"camera_file": "bad.txt", "format": "mayacam"}, "views[0].fluoroscope.camera_file: "),
    ({"camera_file": "cam.txt", "format": "drrreg"}, "views[0].fluoroscope.camera_file: "),
    ({"camera_file": "dlt.csv", "format": "xmalab"},
     "views[0].fluoroscope: XMALab DLT coefficients need 'image_size_px' [width, height]"),
    ({"camera_file": "dlt.csv", "format": "xmalab", "image_size_px": [64, 64]},
     "views[0].fluoroscope.camera: "),
    ({"camera_file": "dlt.csv", "format": "xmalab", "image_size_px": [64, 64], "camera": 2},
     "has 2 cameras (columns): give the view's, 0 to 1, got 2"),
])
def test_a_bad_camera_file_names_the_view_and_key(folder, spec, fragment):
    views = biplane(1000, 700, 2.0, (64, 64))
    write_mayacam(folder / "cam.txt", views["A"])
    (folder / "bad.txt").write_text("image size\n64,64\n")
    write_xmalab_dlt(folder / "dlt.csv", [views["A"], views["B"]])
    path = _with_camera(folder, spec)
    message = load_error(load_scene, path)
    assert message.startswith(f"{path}: ") and fragment in message, message
    if spec["camera_file"] in ("bad.txt", "cam.txt") and fragment.endswith("camera_file: "):
        assert str(folder / spec["camera_file"]) in message  # the camera file's own error names it too


# --- a collimator's border excluded by grey level ------------------------------------------------------------


def _dark_border_image(path, border_px=5):
    image = np.full((64, 64), 100, np.uint8)
    image[:border_px], image[-border_px:], image[:, :border_px], image[:, -border_px:] = 0, 0, 0, 0
    cv2.imwrite(str(path), image)


def test_an_image_views_dark_border_is_excluded_with_its_margin(folder):
    _dark_border_image(folder / "b.png")
    doc = scene_doc()
    doc["views"][1]["exclude"] = {"below": 8, "margin_px": 2}
    view = load_scene(write(folder, doc)).views["B"]
    data = read_view_targets(view)
    kept = np.zeros((64, 64), bool)
    kept[7:57, 7:57] = True  # the 5 px border and 2 px more
    np.testing.assert_array_equal(data["exclude"], ~kept)
    target = make_target((64, 64), **data)
    assert not target.roi[~kept].any() and target.roi[20:44, 20:44].all()


@pytest.mark.parametrize("exclude, fragment", [
    ({"below": 8, "margin": 2}, "views[1].exclude: unknown key(s) ['margin'] (did you mean 'margin_px'?)"),
    ({"margin_px": 2}, "views[1].exclude: give 'below': the grey level of the raw image"),
    ({"below": "8"}, "views[1].exclude.below must be a finite grey level of the raw image, got '8'"),
    ({"below": 10 ** 400}, "views[1].exclude.below must be a finite grey level of the raw image"),
    ({"below": 8, "margin_px": 2.5}, "views[1].exclude.margin_px must be a whole number of pixels from 0 to 16384"),
    ({"below": 8, "margin_px": -1}, "views[1].exclude.margin_px must be a whole number of pixels"),
])
def test_a_bad_grey_level_exclusion_names_its_key(folder, exclude, fragment):
    doc = scene_doc()
    doc["views"][1]["exclude"] = exclude
    path = write(folder, doc)
    assert f"{path}: {fragment}" in load_error(load_scene, path)


def test_a_grey_level_exclusion_needs_an_image_target(folder):
    doc = scene_doc()
    doc["views"][0]["exclude"] = {"below": 8}  # view A's target is a mask
    path = write(folder, doc)
    assert f"{path}: views[0].exclude: pixels below a grey level are excluded from an 'image' target" \
        in load_error(load_scene, path)


@pytest.mark.skipif(not WRIST.is_dir(), reason="needs ../shared/data/autoscoper_wrist")
def test_the_wrist_radiographs_collimator_is_excluded_by_grey_level():
    """cam01's round field: the corners and the rim are excluded, the field's inside is kept."""
    image = read_image(WRIST / "radiographs" / "cam01" / "xr_rad_uln_cam01_UND.0002.tif")
    excluded = DarkExclusion(below=8, margin_px=24).mask(image)
    h, w = image.shape
    assert excluded[[0, 0, -1, -1], [0, -1, 0, -1]].all()
    v, u = np.mgrid[:h, :w]
    inside = (u - w / 2) ** 2 + (v - h / 2) ** 2 < (0.4 * w) ** 2
    assert not excluded[inside].any()
    assert 0.15 < excluded.mean() < 0.35  # the border, not the bones (the dark ones in a raw radiograph)


# --- the wrist recipe as a scene file ------------------------------------------------------------------------


def wrist_scene(folder) -> dict:
    """The README's wrist recipe without Python: both views by camera file, the collimator excluded by grey level,
    the radius registered with the ulna fixed in the DRR, both at the reference poses of frame 2."""
    data = Path(os.path.relpath(WRIST, folder))  # paths relative to the scene file, as a user writes them
    reference = json.loads((WRIST / "reference_0002.json").read_text())["bones"]
    bones = [{"name": name, "volume": {"path": str(data / "volumes" / f"{stem}_dcm_cropped.tif"),
                                       "voxel_size_mm": [0.39625, 0.39625, 0.625]},
              "initial_pose": {"world_from_mesh": reference[name]["world_from_mesh"]}, "register": name == "radius"}
             for name, stem in (("radius", "rad"), ("ulna", "uln"))]
    views = [{"name": cam, "image": str(data / "radiographs" / cam / f"xr_rad_uln_{cam}_UND.0002.tif"),
              "fluoroscope": {"camera_file": str(data / "calibration" / f"xr_calib_wrist_{cam}.txt"),
                              "format": "mayacam"},
              "exclude": {"below": 8, "margin_px": 24}, "preparation": {"log": True, "flatten_px": 50},
              "roi": {"margin_mm": 5}} for cam in ("cam01", "cam02")]
    return {"bones": bones, "views": views, "objective": {"gradient_correlation": 1.0},
            "search": {"rotation_deg": 12, "translation_mm": 12},
            "optimizer": {"global": "GN_CRS2_LM", "max_evals": 600, "coarse_size_px": 220, "restarts": 2,
                          "restart_threshold": "agree"}}


@pytest.mark.skipif(not WRIST.is_dir(), reason="needs ../shared/data/autoscoper_wrist")
def test_the_wrist_scene_renders_as_the_python_recipe_does(tmp_path, renderer, gl_platform):
    """`drrreg render` of the scene gives the DRRs of the README's Python recipe, over the radiographs' bones."""
    from drrreg.cli import main
    from drrreg.io.cameras import read_mayacam
    from drrreg.io.volumes import read_volume
    from drrreg.model import BoneModel
    from drrreg.render import DRRRenderer

    path = write(tmp_path, wrist_scene(tmp_path), "wrist.json")
    scene = load_scene(path)
    assert [(b.name, b.register) for b in scene.bones] == [("radius", True), ("ulna", False)]
    out = tmp_path / "drr"
    assert main(["render", str(path), "--kind", "volume_drr", "--out", str(out), "--platform", gl_platform]) == 0
    reference = json.loads((WRIST / "reference_0002.json").read_text())["bones"]
    models = [BoneModel(volume=read_volume(WRIST / "volumes" / f"{stem}_dcm_cropped.tif", frame="autoscoper",
                                           voxel_size_mm=(0.39625, 0.39625, 0.625))) for stem in ("rad", "uln")]
    poses = [np.array(reference[name]["world_from_mesh"]) for name in ("radius", "ulna")]
    for cam, view in scene.views.items():
        camera = read_mayacam(WRIST / "calibration" / f"xr_calib_wrist_{cam}.txt")
        _same_projection(view.fluoroscope, camera)
        drr = np.load(out / f"{cam}_volume_drr.npy")
        python = DRRRenderer(renderer).render([camera], models, poses)[0]
        assert np.abs(drr - python).max() < 1e-3 * python.max()  # two GL contexts: float32 sums, 2e-4 apart
        data = read_view_targets(view)
        raw, excluded = data["image"], data["exclude"]
        np.testing.assert_array_equal(excluded, ~ndimage.binary_erosion(raw >= 8, iterations=24))  # the README's
        assert drr.shape == raw.shape == (1760, 1760)
        bone = drr > 0.2 * drr.max()
        assert bone.mean() > 0.01 and not excluded[bone].any()  # the bones lie in the collimator's field
        # and on the radiograph's bones: darker than the soft tissue around them
        around = ndimage.binary_dilation(drr > 0, iterations=40) & ~(drr > 0) & ~excluded
        assert np.median(raw[bone]) < np.median(raw[around]) - 15, (np.median(raw[bone]), np.median(raw[around]))
