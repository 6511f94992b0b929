"""DICOM XA images: pixel data, geometry tags, missing tags, orientation."""

import numpy as np
import pytest

pydicom = pytest.importorskip("pydicom")

from pydicom.dataset import FileDataset, FileMetaDataset  # noqa: E402
from pydicom.uid import ExplicitVRLittleEndian, generate_uid  # noqa: E402

from drrreg.errors import InputError  # noqa: E402
from drrreg.io.dicom import read_dicom_fluoroscopy, read_dicom_geometry  # noqa: E402


def _write(path, pixels, header_only=False, **tags):
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.12.1"  # X-Ray Angiographic Image Storage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.Modality = "XA"
    ds.SOPClassUID, ds.SOPInstanceUID = meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID
    pixels = np.asarray(pixels, dtype=np.uint16)
    if pixels.ndim == 3:
        ds.NumberOfFrames = pixels.shape[0]
    ds.Rows, ds.Columns = pixels.shape[-2:]
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 12, 11, 0
    if not header_only:
        ds.PixelData = pixels.tobytes()
    for key, value in tags.items():
        setattr(ds, key, value)
    ds.save_as(path, enforce_file_format=True)
    return path


GEOMETRY = dict(DistanceSourceToDetector=1100.0, DistanceSourceToPatient=760.0, ImagerPixelSpacing=[0.3, 0.25],
                PositionerPrimaryAngle=0.0, PositionerSecondaryAngle=0.0)


def test_geometry_from_tags(tmp_path):
    pixels = np.arange(60 * 80).reshape(60, 80) % 4096
    d = read_dicom_fluoroscopy(_write(tmp_path / "a.dcm", pixels, **GEOMETRY, PatientOrientation=["R", "F"]))
    np.testing.assert_array_equal(d.image, pixels)
    f = d.fluoroscope
    assert f.source_to_image_mm == 1100.0 and f.pixel_spacing_mm == (0.25, 0.3) and f.image_size_px == (80, 60)
    np.testing.assert_allclose(f.source_position_mm, [0, 760.0, 0], atol=1e-9)  # posterior of the isocentre
    np.testing.assert_allclose(f.project([[0, 0, 0]]), [f.principal_point_px], atol=1e-9)
    # The head (+z in LPS) is up in the image, the patient's right (-x) to the right.
    uv0, up, right = f.project([[0, 0, 0], [0, 0, 10], [-10, 0, 0]])
    assert up[1] < uv0[1] and right[0] > uv0[0]
    assert d.missing == ["EstimatedRadiographicMagnificationFactor"] and not d.flipped_columns


def test_orientation_that_mirrors_the_image_is_undone(tmp_path):
    pixels = np.tile(np.arange(80), (60, 1))
    d = read_dicom_fluoroscopy(_write(tmp_path / "m.dcm", pixels, **GEOMETRY, PatientOrientation=["L", "F"]))
    assert d.flipped_columns
    np.testing.assert_array_equal(d.image, pixels[:, ::-1])
    # The stored columns ran toward the patient's left; the camera (right-handed, head up)
    # puts the left at small u, and so does the flipped image: the last stored column is first.
    uv0, left = d.fluoroscope.project([[0, 0, 0], [10, 0, 0]])
    assert left[0] < uv0[0] and d.image[0, 0] == pixels[0, -1]


@pytest.mark.parametrize("primary, secondary, beam", [(90.0, 0.0, [1, 0, 0]), (-90.0, 0.0, [-1, 0, 0]),
                                                      (0.0, 30.0, [0, -np.cos(np.pi / 6), 0.5])])
def test_positioner_angles_turn_the_beam(tmp_path, primary, secondary, beam):
    tags = {**GEOMETRY, "PositionerPrimaryAngle": primary, "PositionerSecondaryAngle": secondary}
    f = read_dicom_fluoroscopy(_write(tmp_path / "p.dcm", np.zeros((32, 32)), **tags)).fluoroscope
    np.testing.assert_allclose(f.world_from_source[:3, 2], beam, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(f.source_position_mm), 760.0)


def test_missing_tags_are_reported(tmp_path):
    d = read_dicom_fluoroscopy(_write(tmp_path / "n.dcm", np.zeros((16, 16)), DistanceSourceToDetector=1000.0))
    assert d.fluoroscope is None
    assert set(d.missing) == {"DistanceSourceToPatient", "ImagerPixelSpacing", "PositionerPrimaryAngle",
                              "PositionerSecondaryAngle", "PatientOrientation",
                              "EstimatedRadiographicMagnificationFactor"}


def test_frames_and_errors(tmp_path):
    run = np.stack([np.full((8, 8), i) for i in range(3)])
    path = _write(tmp_path / "run.dcm", run, **GEOMETRY)
    assert read_dicom_fluoroscopy(path, frame=2).image.max() == 2
    with pytest.raises(ValueError, match="frame 3 out of range"):
        read_dicom_fluoroscopy(path, frame=3)
    with pytest.raises(FileNotFoundError):
        read_dicom_fluoroscopy(tmp_path / "none.dcm")
    junk = tmp_path / "junk.dcm"
    junk.write_bytes(b"not dicom at all")
    with pytest.raises(ValueError, match="junk.dcm: not a readable DICOM"):
        read_dicom_fluoroscopy(junk)
    single = _write(tmp_path / "one.dcm", np.zeros((8, 8)), **GEOMETRY)
    assert read_dicom_fluoroscopy(single, frame=0).image.shape == (8, 8)
    with pytest.raises(ValueError, match="one.dcm: frame 1 out of range .*1 frame"):
        read_dicom_fluoroscopy(single, frame=1)


def test_scene_views_take_geometry_and_image_from_dicom(tmp_path):
    from drrreg.io.files import write_json
    from drrreg.io.images import read_image
    from drrreg.io.scene import SceneError, load_scene
    from drrreg.phantoms import phantom_path

    pixels = (np.arange(40 * 50).reshape(40, 50) % 4000).astype(np.uint16)
    _write(tmp_path / "a.dcm", pixels, **GEOMETRY, PatientOrientation=["R", "F"])
    _write(tmp_path / "b.dcm", pixels, DistanceSourceToDetector=1000.0)
    view = {"name": "A", "image": "a.dcm", "fluoroscope": {"dicom": "a.dcm"}}
    scene = {"mesh": str(phantom_path("humerus")), "views": [view],
             "initial_pose": {"world_from_mesh": np.eye(4).tolist()}}
    loaded = load_scene(write_json(tmp_path / "s.json", scene))
    assert loaded.views["A"].fluoroscope.source_to_image_mm == 1100.0
    np.testing.assert_array_equal(read_image(tmp_path / "a.dcm"), pixels)
    view["fluoroscope"] = {"dicom": "b.dcm"}
    with pytest.raises(SceneError, match="lacks the geometry tags.*ImagerPixelSpacing"):
        load_scene(write_json(tmp_path / "s.json", scene))


def test_header_only_file_gives_its_geometry(tmp_path):
    path = _write(tmp_path / "h.dcm", np.zeros((60, 80)), header_only=True, **GEOMETRY)
    d = read_dicom_geometry(path)
    assert d.image is None and d.fluoroscope.image_size_px == (80, 60) and d.fluoroscope.source_to_image_mm == 1100
    with pytest.raises(ValueError, match="h.dcm: the file has no pixel data"):
        read_dicom_fluoroscopy(path)


def test_jpeg2000_compressed_image_opens(tmp_path):
    pytest.importorskip("openjpeg")  # pylibjpeg-openjpeg: decodes JPEG 2000 (and pydicom encodes with it)
    from pydicom import dcmread
    from pydicom.uid import JPEG2000Lossless

    pixels = (np.arange(48 * 64).reshape(48, 64) * 7 % 4096).astype(np.uint16)
    path = _write(tmp_path / "j2k.dcm", pixels, **GEOMETRY)
    ds = dcmread(path)
    ds.compress(JPEG2000Lossless, pixels)
    ds.save_as(path)
    assert dcmread(path, stop_before_pixels=True).file_meta.TransferSyntaxUID == JPEG2000Lossless
    assert read_dicom_geometry(path).fluoroscope.image_size_px == (64, 48)
    np.testing.assert_array_equal(read_dicom_fluoroscopy(path).image, pixels)


def test_orientation_along_the_beam_is_a_warning_not_an_error(tmp_path, caplog):
    # A DX file: rows "toward posterior" while the angles (0, 0) put the beam posterior to anterior.
    path = _write(tmp_path / "dx.dcm", np.zeros((40, 50)), **GEOMETRY, PatientOrientation=["R", "P"])
    with caplog.at_level("WARNING", logger="drrreg.io.dicom"):
        f = read_dicom_geometry(path).fluoroscope
    assert "dx.dcm" in caplog.text and "contradicts the positioner angles" in caplog.text
    beam, up_in_image = f.world_from_source[:3, 2], -f.world_from_source[:3, 1]
    assert abs(beam @ up_in_image) < 1e-12
    uv0, head = f.project([[0, 0, 0], [0, 0, 10]])
    assert head[1] < uv0[1]  # the fallback keeps the head up


@pytest.mark.parametrize("primary, secondary", [(0.0, 90.0), (0.0, -90.0), (90.0, 45.0), (30.0, 60.0)])
def test_fallback_up_is_never_along_the_beam(tmp_path, primary, secondary):
    tags = {**GEOMETRY, "PositionerPrimaryAngle": primary, "PositionerSecondaryAngle": secondary}
    f = read_dicom_geometry(_write(tmp_path / "p.dcm", np.zeros((16, 16)), header_only=True, **tags)).fluoroscope
    np.testing.assert_allclose(f.world_from_source[:3, 2], _beam_of(primary, secondary), atol=1e-12)


def _beam_of(primary, secondary):
    a, b = np.radians(primary), np.radians(secondary)
    return [np.sin(a) * np.cos(b), -np.cos(a) * np.cos(b), np.sin(b)]


def test_orientation_that_disagrees_with_the_columns_is_a_warning(tmp_path, caplog):
    # Columns "toward the head" with rows "toward the feet": the column axis contradicts the beam's image.
    path = _write(tmp_path / "c.dcm", np.zeros((16, 16)), header_only=True, **GEOMETRY, PatientOrientation=["H", "F"])
    with caplog.at_level("WARNING", logger="drrreg.io.dicom"):
        read_dicom_geometry(path)
    assert "c.dcm" in caplog.text and "contradicts" in caplog.text


@pytest.mark.parametrize("tags, message", [
    (dict(DistanceSourceToDetector=11.5), r"SID\) = 11.5 mm is outside the plausible 100-3000 mm"),
    (dict(DistanceSourceToDetector=4000.0), "outside the plausible"),
    (dict(DistanceSourceToPatient=1200.0), r"DistanceSourceToPatient \(SOD\) = 1200 mm must lie between 0 and"),
    (dict(EstimatedRadiographicMagnificationFactor=0.5), "EstimatedRadiographicMagnificationFactor = 0.5 is below 1"),
    (dict(PatientOrientation=["X", "F"]), "PatientOrientation value 'X'"),
])
def test_implausible_geometry_is_refused_naming_file_and_tag(tmp_path, tags, message):
    path = _write(tmp_path / "bad.dcm", np.zeros((16, 16)), header_only=True, **{**GEOMETRY, **tags})
    with pytest.raises(ValueError, match="bad.dcm: .*" + message):
        read_dicom_geometry(path)


def test_magnification_factor_gives_and_checks_the_source_distance(tmp_path, caplog):
    tags = {k: v for k, v in GEOMETRY.items() if k != "DistanceSourceToPatient"}
    f = read_dicom_geometry(_write(tmp_path / "m.dcm", np.zeros((16, 16)), header_only=True, **tags,
                                   EstimatedRadiographicMagnificationFactor=1.25)).fluoroscope
    np.testing.assert_allclose(np.linalg.norm(f.source_position_mm), 1100.0 / 1.25)
    with caplog.at_level("WARNING", logger="drrreg.io.dicom"):  # 1100 / 760 = 1.447: within 2 % of 1.45
        read_dicom_geometry(_write(tmp_path / "ok.dcm", np.zeros((16, 16)), header_only=True, **GEOMETRY,
                                   EstimatedRadiographicMagnificationFactor=1.45))
    assert caplog.text == ""
    with caplog.at_level("WARNING", logger="drrreg.io.dicom"):
        f = read_dicom_geometry(_write(tmp_path / "off.dcm", np.zeros((16, 16)), header_only=True, **GEOMETRY,
                                       EstimatedRadiographicMagnificationFactor=1.6)).fluoroscope
    assert "off.dcm" in caplog.text and "disagrees with SID / SOD" in caplog.text
    np.testing.assert_allclose(np.linalg.norm(f.source_position_mm), 760.0)  # the distances win


def test_an_image_too_large_is_refused_from_its_header_before_decoding(tmp_path):
    from drrreg.checks import MAX_IMAGE_PIXELS

    path = _write(tmp_path / "huge.dcm", np.zeros((4, 4)), **GEOMETRY, Rows=20000, Columns=20000)  # 8 pixel bytes
    with pytest.raises(InputError, match=r"huge.dcm.*20000"):
        read_dicom_fluoroscopy(path)
    assert 20000 * 20000 > MAX_IMAGE_PIXELS
