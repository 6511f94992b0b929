"""`drrreg rig`: fluoroscope views from SID, SOD, pixel spacing, image size and inter-beam angle.

The written views are checked with plain numpy geometry, not with the
fluoroscope's own methods: the source-to-isocentre distance, the central ray
through the isocentre, the magnification of a small segment there, and the
angle between the beams.
"""

import json
import itertools

import numpy as np
import pytest

from drrreg.cli import main
from drrreg.io.scene import load_scene, parse_views, scene_dict
from drrreg.io.files import write_json
from drrreg.phantoms import phantom_path


def _rig(tmp_path, *options):
    out = tmp_path / "rig.json"
    assert main(["rig", *options, "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    return doc, parse_views(doc["views"], tmp_path, str(out))


def _source_and_beam(view):
    """Source position and unit central ray, from the raw 4x4 of the file."""
    T = np.asarray(view["fluoroscope"]["world_from_source"])
    return T[:3, 3], T[:3, 2]


@pytest.mark.parametrize("count, angle", [(1, 90.0), (2, 90.0), (2, 60.0), (3, 50.0), (4, 35.0)])
def test_views_cross_at_the_isocentre_with_the_requested_angle(tmp_path, count, angle):
    sid, sod, spacing, size = 1150.0, 800.0, 0.3, (640, 480)
    doc, views = _rig(tmp_path, "--sid", str(sid), "--sod", str(sod), "--pixel-spacing", str(spacing),
                      "--image-size", *map(str, size), "--angle", str(angle), "--views", str(count))
    assert list(views) == ["A", "B", "C", "D"][:count]
    beams = []
    for raw, (name, view) in zip(doc["views"], views.items()):
        source, beam = _source_and_beam(raw)
        beams.append(beam)
        # the source is SOD from the isocentre (the world origin), and its central ray passes through it
        assert np.linalg.norm(source) == pytest.approx(sod, rel=1e-12)
        np.testing.assert_allclose(np.cross(beam, -source), 0.0, atol=1e-9)
        assert beam @ -source > 0  # the isocentre is in front of the source
        # the beams turn about the vertical: horizontal rays, world +Z up in the image (rows run down)
        assert beam[2] == pytest.approx(0.0, abs=1e-12)
        assert np.asarray(raw["fluoroscope"]["world_from_source"])[2, 1] == pytest.approx(-1.0)
        # the isocentre lands on the image centre, and a 10 mm segment across the beam there is 10 SID/SOD mm
        # on the detector
        f = view.fluoroscope
        centre = ((size[0] - 1) / 2, (size[1] - 1) / 2)
        np.testing.assert_allclose(f.project([[0.0, 0.0, 0.0]])[0], centre, atol=1e-9)
        across = np.cross(beam, [0.0, 0.0, 1.0])
        uv = f.project(np.array([-5.0 * across, 5.0 * across]))
        assert np.linalg.norm(uv[1] - uv[0]) * spacing == pytest.approx(10.0 * sid / sod, rel=1e-9)
    for (i, a), (j, b) in itertools.combinations(enumerate(beams), 2):
        # the angle from beam i to beam j about +Z, right-handed, is (j - i) x angle
        turned = np.degrees(np.arctan2(np.cross(a, b)[2], a @ b))
        assert np.remainder(turned - (j - i) * angle + 180.0, 360.0) - 180.0 == pytest.approx(0.0, abs=1e-9)
    assert doc["rig"]["magnification_at_isocentre"] == pytest.approx(sid / sod)
    assert "isocentre" in doc["rig"]["frame"]


def test_views_paste_into_a_scene_and_names_and_spacings_are_kept(tmp_path):
    doc, views = _rig(tmp_path, "--sid", "1000", "--sod", "700", "--pixel-spacing", "0.4", "0.5",
                      "--image-size", "64", "48", "--names", "lateral", "frontal", "oblique", "--angle", "45")
    assert list(views) == ["lateral", "frontal", "oblique"]
    assert all(v.fluoroscope.pixel_spacing_mm == (0.4, 0.5) for v in views.values())
    scene = scene_dict(phantom_path("humerus"), {n: v.fluoroscope for n, v in views.items()}, np.eye(4))
    loaded = load_scene(write_json(tmp_path / "scene.json", scene))
    for name, view in views.items():
        np.testing.assert_array_equal(loaded.views[name].fluoroscope.projection_matrix,
                                      view.fluoroscope.projection_matrix)


@pytest.mark.parametrize("change, option", [
    (["--sod", "1000"], "--sod"),
    (["--sod", "1200"], "--sod"),
    (["--sod", "-5"], "--sod"),
    (["--sid", "0"], "--sid"),
    (["--pixel-spacing", "0"], "--pixel-spacing"),
    (["--pixel-spacing", "0.3", "0.3", "0.3"], "--pixel-spacing"),
    (["--image-size", "0", "64"], "--image-size"),
    (["--angle", "0"], "--angle"),
    (["--angle", "180"], "--angle"),
    (["--angle", "90", "--views", "3"], "--angle"),  # views A and C opposite
    (["--angle", "nan"], "--angle"),
    (["--views", "0"], "--views"),
    (["--views", "3", "--names", "A", "B"], "--names"),
    (["--names", "A", "A"], "--names"),
])
def test_nonsense_is_refused_naming_the_option(tmp_path, capsys, change, option):
    options = {"--sid": ["1000"], "--sod": ["700"], "--pixel-spacing": ["0.3"], "--image-size": ["64", "64"]}
    i = 0
    while i < len(change):  # the change's options replace the defaults
        key = change[i]
        values = list(itertools.takewhile(lambda v: not v.startswith("--"), change[i + 1:]))
        options[key] = values
        i += 1 + len(values)
    out = tmp_path / "rig.json"
    argv = ["rig", *[x for k, v in options.items() for x in (k, *v)], "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("drrreg: error:") and option in err, err
    assert not out.exists()


def test_single_view_ignores_the_angle(tmp_path):
    doc, views = _rig(tmp_path, "--sid", "1000", "--sod", "700", "--pixel-spacing", "0.5", "--image-size", "32",
                      "32", "--views", "1", "--angle", "0")
    assert list(views) == ["A"]
    np.testing.assert_allclose(_source_and_beam(doc["views"][0])[1], [0.0, 1.0, 0.0], atol=1e-12)


def test_help_says_the_frame(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["rig", "--help"])
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "origin at the isocentre" in text and "+Z vertical" in text and "looks along +Y" in text
