"""Property tests of scene and sequence files: every malformed file ends in a drrreg error with a message.

Hypothesis writes broken JSON text, and valid files with one value replaced
(wrong types and shapes, NaN, infinities, huge and zero numbers, missing
paths) or deleted.  Loading must either succeed or raise a `DrrregError`
(`InputError`) naming the file: never another exception, never a hang (each
example has a deadline).  A scene or sequence value holding a NaN, an infinity
or a number beyond float range is never accepted, and its refusal names the key
at fault.  Each "tracking" key of a sequence file, given huge integers, NaN,
strings, lists or min / max objects, is accepted only in its documented range
(and then read unchanged), and refused naming ``tracking.KEY`` otherwise.
"""

import json
import math
from datetime import timedelta

import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drrreg.errors import DrrregError
from drrreg.fluoroscope import biplane
from drrreg.pose import world_from_mesh
from drrreg.io.scene import load_scene, scene_dict
from drrreg.registration import settings_from_options
from drrreg.track import load_sequence

FUZZ = settings(max_examples=60, deadline=timedelta(seconds=5),
                suppress_health_check=[HealthCheck.function_scoped_fixture])
DELETE = object()

EDGE_NUMBERS = st.sampled_from([0, -1, 0.0, -0.0, 1e-320, 1e308, -1e308, 10 ** 400, float("nan"), float("inf"),
                                float("-inf"), 16385, 2 ** 31])  # 10 ** 400: valid JSON, beyond float range
SCALARS = st.none() | st.booleans() | st.integers(-10 ** 6, 10 ** 6) | st.floats() | st.text(max_size=8) | EDGE_NUMBERS
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=5) | st.dictionaries(
    st.text(max_size=6), inner, max_size=3), max_leaves=12) | st.just(DELETE)

SCENE_PATHS = [
    ("mesh",), ("mesh_scale",), ("repair_mesh",), ("views",), ("views", 0), ("views", 0, "name"),
    ("views", 0, "mask"), ("views", 0, "roi"), ("views", 0, "fluoroscope"), ("views", 0, "fluoroscope", "projection"),
    ("views", 0, "fluoroscope", "source_to_image_mm"), ("views", 0, "fluoroscope", "pixel_spacing_mm"),
    ("views", 0, "fluoroscope", "image_size_px"), ("views", 0, "fluoroscope", "principal_point_px"),
    ("views", 0, "fluoroscope", "world_from_source"), ("views", 0, "fluoroscope", "world_from_source", 1),
    ("views", 1, "fluoroscope", "world_from_source", 2, 3), ("initial_pose",), ("initial_pose", "world_from_mesh"),
    ("initial_pose", "world_from_mesh", 0), ("initial_pose", "world_from_mesh", 3, 3), ("initial_pose", "pivot"),
    ("views", 0, "fluoroscope", "camera_file"), ("views", 0, "exclude"), ("search",),
    ("search", "rotation_deg"), ("search", "translation_mm"), ("search", "pivot"), ("objective",),
    ("objective", "distance"), ("optimizer",), ("optimizer", "max_evals"), ("optimizer", "local_max_evals"),
    ("optimizer", "coarse_size_px"), ("optimizer", "global"),
    ("optimizer", "restart_threshold"), ("optimizer", "second_stage_range"), ("optimizer", "population"),
]
SEQUENCE_PATHS = [
    ("bones",), ("bones", 0), ("bones", 0, "name"), ("bones", 0, "mesh"), ("bones", 0, "mesh_scale"),
    ("bones", 0, "initial_pose"), ("bones", 0, "initial_pose", "world_from_mesh", 1), ("views",), ("views", 0),
    ("views", 0, "frames"), ("views", 1, "frames"), ("views", 0, "fluoroscope", "image_size_px"),
    ("frame_type",), ("polarity",), ("tracking",), ("tracking", "rotation_deg"), ("tracking", "downsample"),
    ("tracking", "max_evals"), ("tracking", "fallback_threshold"), ("tracking", "mask_others"),
    ("tracking", "mask_margin_px"), ("optimizer", "local"), ("optimizer", "max_evals"), ("search", "translation_mm"),
]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A valid scene and a valid sequence around a small sphere mesh, and their documents."""
    folder = tmp_path_factory.mktemp("fuzz")
    trimesh.creation.icosphere(2, radius=30.0).export(folder / "ball.stl")
    (folder / "A").mkdir()
    (folder / "B").mkdir()
    for view in ("A", "B"):
        for k in range(2):
            (folder / view / f"m_{k}.png").write_bytes(b"")  # never read: loading checks names only
    (folder / "a_mask.png").write_bytes(b"")
    views = biplane(1000, 700, 2.0, (64, 64))
    pose = world_from_mesh([5, -10, 20], [1, 2, 3])
    scene = scene_dict("ball.stl", views, pose, {"A": {"mask": "a_mask.png"}},
                       search={"rotation_deg": 10, "translation_mm": 10}, objective={"distance": 1.0},
                       optimizer={"max_evals": 100})
    sequence = {"bones": [{"name": "ball", "mesh": "ball.stl", "initial_pose": {"world_from_mesh": pose.tolist()}}],
                "views": [{"name": n, "fluoroscope": f.to_dict(), "frames": f"{n}/m_*.png"} for n, f in views.items()],
                "tracking": {"rotation_deg": 5}, "search": {"translation_mm": 10}, "optimizer": {"local": "LN_BOBYQA"}}
    return folder, scene, sequence


def mutate(doc, path, value):
    """A copy of `doc` with the value at `path` replaced (or deleted); None if the path does not exist."""
    doc = json.loads(json.dumps(doc))
    node = doc
    for key in path[:-1]:
        try:
            node = node[key]
        except (KeyError, IndexError, TypeError):
            return None
    key = path[-1]
    if isinstance(node, dict) and (value is not DELETE or key in node) or (
            isinstance(node, list) and isinstance(key, int) and key < len(node)):
        if value is DELETE:
            del node[key]
        else:
            node[key] = value
        return doc
    return None


def expect_clean_failure(load, path):
    """`load(path)` succeeds, or raises a `DrrregError` naming the file (returned); anything else fails the test."""
    try:
        return load(path), None
    except DrrregError as exc:
        assert str(path) in str(exc), f"the error does not name the file: {exc}"
        return None, exc


def non_finite(value) -> bool:
    """Whether a JSON value holds a NaN, an infinity or an integer beyond float range."""
    if isinstance(value, dict):
        return any(non_finite(v) for v in value.values())
    if isinstance(value, list):
        return any(non_finite(v) for v in value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    return isinstance(value, int) and abs(value) > 1.7e308 or isinstance(value, float) and not math.isfinite(value)


@FUZZ
@given(text=st.text(max_size=200) | st.sampled_from(["", "{", "[]", "null", "1", '{"mesh": 1}', "NaN", "{}" * 3]))
def test_malformed_json_scene(files, text):
    folder = files[0]
    path = folder / "broken.json"
    path.write_text(text)
    expect_clean_failure(load_scene, path)


def mutated_file(doc, path, value, file):
    """`file` holding `doc` with one value replaced; None if `path` does not apply."""
    doc = mutate(doc, path, value)
    if doc is None:
        return None
    file.write_text(json.dumps(doc))
    return file


def load_scene_and_settings(file):
    scene = load_scene(file)
    settings_from_options(scene.registration_options, str(scene.path))
    return scene


@FUZZ
@given(path=st.sampled_from(SCENE_PATHS), value=VALUES)
def test_scene_with_one_bad_value(files, path, value):
    folder, scene, _ = files
    file = mutated_file(scene, path, value, folder / "mutated_scene.json")
    if file is None:
        return
    loaded, error = expect_clean_failure(load_scene_and_settings, file)
    if value is not DELETE and non_finite(value):
        assert loaded is None, f"{path} = {value!r} accepted"
        key = [k for k in path if isinstance(k, str)][-1]
        assert key in str(error), f"{path} = {value!r}: the error does not name {key!r}: {error}"


@pytest.mark.parametrize("path", [("views", 0, "name"), ("repair_mesh",), ("optimizer", "restart_threshold"),
                                  ("optimizer", "population"), ("search", "translation_mm")])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), 10 ** 400, [1.0, float("nan")]])
def test_scene_refuses_non_finite_values_by_key(files, path, value):
    # The values the loader once took silently (NaN names, a NaN restart threshold), and a range.
    folder, scene, _ = files
    file = mutated_file(scene, path, value, folder / "non_finite_scene.json")
    with pytest.raises(DrrregError, match=path[-1]):
        load_scene_and_settings(file)


@FUZZ
@given(path=st.sampled_from(SEQUENCE_PATHS), value=VALUES)
def test_sequence_with_one_bad_value(files, path, value):
    folder, _, sequence = files
    file = mutated_file(sequence, path, value, folder / "mutated_sequence.json")
    if file is None:
        return
    loaded, error = expect_clean_failure(load_sequence, file)
    if value is not DELETE and non_finite(value):
        assert loaded is None, f"{path} = {value!r} accepted"
        key = [k for k in path if isinstance(k, str)][-1]
        assert key in str(error), f"{path} = {value!r}: the error does not name {key!r}: {error}"


#: Each tracking key and whether an accepted value is in range (an independent statement of the documented forms).
TRACKING_RANGES = {
    "rotation_deg": lambda v: is_number(v) and 1e-6 <= v <= 180,
    "translation_mm": lambda v: is_number(v) and 1e-6 <= v <= 1000,  # a search range beyond a metre is a mistake
    "downsample": lambda v: is_whole(v) and 1 <= v <= 4,  # the 64 px views keep at least 16 px
    "max_evals": lambda v: is_whole(v) and 1 <= v < 2 ** 31,
    "xtol_deg": lambda v: is_number(v) and 1e-12 <= v <= 10,
    "xtol_mm": lambda v: is_number(v) and 1e-12 <= v <= 10,
    "fallback_threshold": lambda v: v is None or is_number(v) and 0 < v < math.inf,
    "mask_others": lambda v: isinstance(v, bool),
    "mask_margin_px": lambda v: is_whole(v) and 0 <= v < 2 ** 31,
}
TRACKING_FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
TRACKING_VALUES = (st.none() | st.booleans() | st.integers(-10, 10) | st.integers(2 ** 31 - 2, 2 ** 31 + 2)
                   | st.sampled_from([10 ** 400, -10 ** 400, 1e308, float("nan"), float("inf"), "5", "", [5], [5, -5],
                                      {"min": -5, "max": 5}, 0.5, 1e-9])
                   | st.floats(allow_nan=True) | st.text(max_size=4))


def is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and abs(value) <= 1.7e308


def is_whole(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@TRACKING_FUZZ
@given(key=st.sampled_from(sorted(TRACKING_RANGES)), value=TRACKING_VALUES)
def test_tracking_keys_refuse_by_name_and_accept_only_what_is_in_range(files, key, value):
    folder, _, sequence = files
    file = mutated_file(sequence, ("tracking", key), value, folder / "tracking_sequence.json")
    loaded, error = expect_clean_failure(load_sequence, file)
    in_range = TRACKING_RANGES[key](value)
    if loaded is not None:
        assert in_range, f"tracking.{key} = {value!r} accepted"
        field = {"rotation_deg": "rotation_range_deg", "translation_mm": "translation_range_mm"}.get(key, key)
        assert getattr(loaded.tracking, field) == value
    else:
        assert f"tracking.{key}" in str(error) or f"tracking: {key}" in str(error), error
        assert not in_range, f"tracking.{key} = {value!r} refused: {error}"
