"""CT volumes: the Volume model, attenuation, readers of every format, the scene key, meshes from volumes."""

import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from drrreg.cli import main
from drrreg.errors import InputError
from drrreg.io.volumes import (autoscoper_mesh_from_voxel, read_volume, read_volume_values,
                               volume_from_dict)
from drrreg.mesh import load_mesh
from drrreg.volume import (MU_WATER_PER_MM, Volume, hu_to_attenuation, mesh_from_volume,
                           mesh_from_voxel_affine)

# the repository's ../shared, or where $DRRREG_SHARED points (a worktree elsewhere)
SHARED = Path(os.environ.get("DRRREG_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
WRIST = SHARED / "data" / "autoscoper_wrist" / "volumes"
WRIST_VOXEL_MM = (0.39625, 0.39625, 0.625)


def rotation(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(deg)
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def oblique_matrix(size=(0.4, 0.55, 0.8), origin=(12.0, -30.0, 5.0)):
    return mesh_from_voxel_affine(size, origin, rotation([1, 2, 0.5], 37))


# --------------------------------------------------------------------------
# the model


def test_volume_stores_read_only_float32_and_geometry():
    v = Volume(np.arange(24, dtype=np.int64).reshape(2, 3, 4), oblique_matrix())
    assert v.attenuation_per_mm.dtype == np.float32 and not v.attenuation_per_mm.flags.writeable
    assert v.shape == (2, 3, 4)
    np.testing.assert_allclose(v.voxel_size_mm, [0.4, 0.55, 0.8])
    corners = v.corners_mm
    m = oblique_matrix()
    expected = [m[:3, :3] @ [a, b, c] + m[:3, 3] for c in (-0.5, 1.5) for b in (-0.5, 2.5) for a in (-0.5, 3.5)]
    np.testing.assert_allclose(np.sort(corners, axis=0), np.sort(expected, axis=0))
    np.testing.assert_allclose(v.bounds_mm, [np.min(expected, 0), np.max(expected, 0)])
    np.testing.assert_allclose(v.voxel_from_mesh @ m, np.eye(4), atol=1e-12)


def test_content_hash_follows_content():
    a = Volume(np.ones((2, 2, 2)), np.eye(4))
    assert a.content_hash == Volume(np.ones((2, 2, 2)), np.eye(4)).content_hash
    values = np.ones((2, 2, 2))
    values[1, 1, 1] = 2
    assert a.content_hash != Volume(values, np.eye(4)).content_hash
    assert a.content_hash != Volume(np.ones((2, 2, 2)), mesh_from_voxel_affine([1, 1, 2])).content_hash


def test_centroid_of_one_voxel_is_its_centre_and_sample_follows_the_convention():
    values = np.zeros((3, 4, 5))
    values[2, 1, 3] = 1.0
    m = oblique_matrix()
    v = Volume(values, m)
    np.testing.assert_allclose(v.centroid_mm, (m @ [3, 1, 2, 1])[:3])
    # trilinear halfway between two centres, clamped half a voxel beyond the edge, 0 further out
    w = Volume(np.array([[[1.0, 3.0]]]), np.eye(4))
    np.testing.assert_allclose(w.sample([[0.5, 0, 0], [1.4, 0, 0], [-0.4, 0.3, 0], [1.6, 0, 0], [0, 0, 0.6]]),
                               [2.0, 3.0, 1.0, 0.0, 0.0])


@pytest.mark.parametrize("values, matrix, message", [
    (np.ones((3, 3)), np.eye(4), "3 dimensions"),
    (np.full((2, 2, 2), np.nan), np.eye(4), "NaN"),
    (-np.ones((2, 2, 2)), np.eye(4), ">= 0"),
    (np.ones((2, 2, 2)), np.diag([1.0, 0.0, 1.0, 1.0]), "singular"),
    (np.ones((2, 2, 2)), [[1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "singular"),
    (np.ones((2, 2, 2)), [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], "affine"),
    (np.ones((2, 2, 2)), np.eye(3), "4x4"),
])
def test_volume_refuses_bad_input(values, matrix, message):
    with pytest.raises(InputError, match=message) as err:
        Volume(values, matrix, name="bone.nii")
    assert "bone.nii" in str(err.value)


def test_from_values_converts_ct_numbers():
    raw = np.array([0, 1024, 1524, 3024], dtype=np.uint16).reshape(1, 1, 4)
    v = Volume.from_values(raw, np.eye(4), rescale=(1, -1024))
    # mu = mu_water (1 + HU / 1000): air 0, water mu_water, 500 HU 1.5 mu_water, 2000 HU 3 mu_water
    np.testing.assert_allclose(v.attenuation_per_mm.ravel(), np.array([0, 1, 1.5, 3]) * MU_WATER_PER_MM, rtol=1e-6)
    thr = Volume.from_values(raw, np.eye(4), rescale=(1, -1024), threshold=600)
    np.testing.assert_allclose(thr.attenuation_per_mm.ravel(), np.array([0, 0, 0, 3]) * MU_WATER_PER_MM, rtol=1e-6)
    bone = Volume.from_values(raw, np.eye(4), rescale=(1, -1024), bone_only=100)
    np.testing.assert_allclose(bone.attenuation_per_mm.ravel(), np.array([0, 0, 0.4, 1.9]) * MU_WATER_PER_MM,
                               rtol=1e-5, atol=1e-9)
    per_mm = Volume.from_values(raw, np.eye(4), rescale=(1e-5, 0), value_unit="per_mm")
    np.testing.assert_allclose(per_mm.attenuation_per_mm.ravel(), raw.ravel() * 1e-5, rtol=1e-6)
    assert hu_to_attenuation(-1500) == 0


def test_from_values_masks_by_label_and_by_mesh(tmp_path):
    values = np.full((6, 6, 6), 1000.0)
    labels = np.zeros((6, 6, 6), int)
    labels[:3] = 1
    labels[3:] = 2
    v = Volume.from_values(values, np.eye(4), mask=labels, label=2)
    assert np.all(v.attenuation_per_mm[3:] > 0) and np.all(v.attenuation_per_mm[:3] == 0)
    box = trimesh.creation.box(extents=[2.2, 2.2, 2.2])
    box.apply_translation([2.5, 2.5, 2.5])  # voxel centres 2..3 in x, y, z (a 2x2x2 block) lie inside
    inside = Volume.from_values(values, np.eye(4), mesh=box).attenuation_per_mm > 0
    expected = np.zeros((6, 6, 6), bool)
    expected[2:4, 2:4, 2:4] = True
    np.testing.assert_array_equal(inside, expected)
    # the same through read_volume, the mesh as a mask file; a mesh elsewhere selects nothing
    tifffile = pytest.importorskip("tifffile")
    tifffile.imwrite(tmp_path / "ct.tif", np.full((6, 6, 6), 2024, np.uint16), photometric="minisblack")
    box.export(tmp_path / "box.stl")
    v = read_volume(tmp_path / "ct.tif", voxel_size_mm=(1, 1, 1), frame="index", mask=tmp_path / "box.stl")
    np.testing.assert_array_equal(v.attenuation_per_mm > 0, expected)
    box.apply_translation([50, 0, 0])
    box.export(tmp_path / "far.stl")
    with pytest.raises(InputError, match="no voxel centre"):
        read_volume(tmp_path / "ct.tif", voxel_size_mm=(1, 1, 1), frame="index", mask=tmp_path / "far.stl")


@pytest.mark.parametrize("kwargs, message", [
    ({"threshold": 5000}, "empty.*threshold"),
    ({"mask": np.zeros((2, 2, 2))}, "mask selects no voxel"),
    ({"mask": np.ones((3, 2, 2))}, "shape"),
    ({"rescale": (0, 1)}, "slope"),
    ({"rescale": 1}, "slope, intercept"),
    ({"value_unit": "gray"}, "value_unit"),
])
def test_from_values_errors_name_the_input(kwargs, message):
    with pytest.raises(InputError, match=message) as err:
        Volume.from_values(np.full((2, 2, 2), 100.0), np.eye(4), name="ct.nrrd", **kwargs)
    assert "ct.nrrd" in str(err.value)


# --------------------------------------------------------------------------
# readers


def test_nifti_affine_becomes_lps(tmp_path):
    nibabel = pytest.importorskip("nibabel")
    data = np.random.default_rng(1).integers(-1000, 2000, size=(5, 4, 3)).astype(np.int16)  # [i, j, k]
    affine = np.eye(4)
    affine[:3, :3] = rotation([0, 0, 1], 20) * [0.5, 0.7, 1.5]
    affine[:3, 3] = [-40, 25, 60]
    nibabel.save(nibabel.Nifti1Image(data, affine), tmp_path / "ct.nii.gz")
    values, matrix, rescale = read_volume_values(tmp_path / "ct.nii.gz")
    np.testing.assert_array_equal(values, data.transpose(2, 1, 0))
    np.testing.assert_allclose(matrix, np.diag([-1, -1, 1, 1]) @ affine, atol=1e-5)
    ras = read_volume_values(tmp_path / "ct.nii.gz", frame="ras").mesh_from_voxel
    np.testing.assert_allclose(ras, affine, atol=1e-5)
    v = read_volume(tmp_path / "ct.nii.gz")
    np.testing.assert_allclose(v.attenuation_per_mm, hu_to_attenuation(values), rtol=1e-6)
    with pytest.raises(InputError, match="voxel_size_mm"):
        read_volume(tmp_path / "ct.nii.gz", voxel_size_mm=(1, 1, 1))


def test_nrrd_space_directions_and_spacings(tmp_path):
    nrrd = pytest.importorskip("nrrd")
    data = np.arange(60, dtype=np.int16).reshape(3, 4, 5)  # [k, j, i]
    directions = rotation([1, 0, 0], 30) * [0.4, 0.6, 1.2]  # columns: i, j, k
    header = {"space": "right-anterior-superior", "space directions": directions.T, "space origin": [10, 20, 30]}
    nrrd.write(str(tmp_path / "ras.nrrd"), data, header, index_order="C")
    values, matrix, _ = read_volume_values(tmp_path / "ras.nrrd")
    np.testing.assert_array_equal(values, data)
    ras = np.eye(4)
    ras[:3, :3], ras[:3, 3] = directions, [10, 20, 30]
    np.testing.assert_allclose(matrix, np.diag([-1, -1, 1, 1]) @ ras)
    nrrd.write(str(tmp_path / "lps.nrrd"), data, dict(header, space="left-posterior-superior"), index_order="C")
    np.testing.assert_allclose(read_volume_values(tmp_path / "lps.nrrd").mesh_from_voxel, ras)
    nrrd.write(str(tmp_path / "spacings.nrrd"), data, {"spacings": [0.5, 0.5, 2.0]}, index_order="C")
    np.testing.assert_allclose(read_volume_values(tmp_path / "spacings.nrrd").mesh_from_voxel,
                               np.diag([0.5, 0.5, 2.0, 1.0]))
    nrrd.write(str(tmp_path / "bare.nrrd"), data, {}, index_order="C")
    with pytest.raises(InputError, match="no spacing") as err:
        read_volume(tmp_path / "bare.nrrd")
    assert "bare.nrrd" in str(err.value)
    assert read_volume(tmp_path / "bare.nrrd", voxel_size_mm=(1, 1, 3)).voxel_size_mm.tolist() == [1, 1, 3]
    nrrd.write(str(tmp_path / "4d.nrrd"), np.zeros((2, 3, 4, 5), np.int16), {}, index_order="C")
    with pytest.raises(InputError, match="3 dimensions"):
        read_volume(tmp_path / "4d.nrrd", voxel_size_mm=(1, 1, 1))


def write_dicom_series(folder, hu, orientation, spacing, positions, slope=1.0, intercept=-1024.0, series="1.2.3",
                       drop=()):
    """One CT slice file per entry of `positions`, in the given order; pixel values (HU - intercept) / slope."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

    folder.mkdir(parents=True, exist_ok=True)
    for n, (plane, position) in enumerate(zip(hu, positions)):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CTImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = Dataset()
        ds.file_meta = meta
        ds.SOPClassUID, ds.SOPInstanceUID = CTImageStorage, meta.MediaStorageSOPInstanceUID
        ds.Modality, ds.SeriesInstanceUID = "CT", series
        ds.ImagePositionPatient = [float(x) for x in position]
        ds.ImageOrientationPatient = [float(x) for x in orientation]
        ds.PixelSpacing = [float(x) for x in spacing]
        ds.RescaleSlope, ds.RescaleIntercept = slope, intercept
        ds.Rows, ds.Columns = plane.shape
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
        ds.PixelData = np.round((plane - intercept) / slope).astype(np.uint16).tobytes()
        for keyword in drop:
            delattr(ds, keyword)
        ds.save_as(folder / f"slice{n:03d}.dcm", enforce_file_format=True)


def dicom_case():
    rng = np.random.default_rng(3)
    hu = rng.integers(-1000, 2000, size=(4, 3, 5)).astype(float)  # [k, row, column]
    row_dir, col_dir = rotation([0, 1, 1], 25)[:, 0], rotation([0, 1, 1], 25)[:, 1]
    normal = np.cross(row_dir, col_dir)
    spacing = (0.6, 0.45)  # between rows, between columns
    first = np.array([-20.0, 15.0, 100.0])
    positions = [first + 1.25 * n * normal for n in range(4)]
    return hu, np.concatenate([row_dir, col_dir]), spacing, positions, row_dir, col_dir, normal, first


def test_dicom_series_geometry_order_and_rescale(tmp_path):
    hu, orientation, spacing, positions, row_dir, col_dir, normal, first = dicom_case()
    order = [2, 0, 3, 1]  # files named out of slice order
    write_dicom_series(tmp_path / "ct", hu[order], orientation, spacing, [positions[n] for n in order], slope=0.5,
                       intercept=-1000.0)
    values, matrix, _ = read_volume_values(tmp_path / "ct")
    np.testing.assert_allclose(values, hu, atol=0.5)
    np.testing.assert_allclose(matrix[:3, 0], row_dir * 0.45, atol=1e-6)
    np.testing.assert_allclose(matrix[:3, 1], col_dir * 0.6, atol=1e-6)
    np.testing.assert_allclose(matrix[:3, 2], normal * 1.25, atol=1e-6)
    np.testing.assert_allclose(matrix[:3, 3], first, atol=1e-6)
    # voxel (i=4, j=2, k=3) is the last column of the last row of the last slice
    np.testing.assert_allclose(matrix @ [4, 2, 3, 1], np.r_[first + 4 * 0.45 * row_dir + 2 * 0.6 * col_dir
                                                            + 3 * 1.25 * normal, 1], atol=1e-6)


@pytest.mark.parametrize("case, message", [
    ("uneven", "uneven slice spacing"),
    ("duplicate", "same position"),
    ("no_spacing", "no PixelSpacing: no spacing"),
    ("two_series", "mixes 2 DICOM series"),
    ("one_slice", "single slice"),
    ("singular", "singular"),
])
def test_dicom_series_errors(tmp_path, case, message):
    hu, orientation, spacing, positions, *_ = dicom_case()
    folder = tmp_path / "ct"
    if case == "uneven":
        write_dicom_series(folder, hu, orientation, spacing, positions[:3] + [positions[3] + 0.5 * (positions[1]
                                                                                                 - positions[0])])
    elif case == "duplicate":
        write_dicom_series(folder, hu, orientation, spacing, positions[:3] + [positions[2]])
    elif case == "no_spacing":
        write_dicom_series(folder, hu, orientation, spacing, positions, drop=("PixelSpacing",))
    elif case == "two_series":
        write_dicom_series(folder, hu[:2], orientation, spacing, positions[:2])
        write_dicom_series(tmp_path / "other", hu[2:], orientation, spacing, positions[2:], series="9.9")
        for n, f in enumerate(sorted((tmp_path / "other").iterdir())):
            f.rename(folder / f"other{n}.dcm")
    elif case == "one_slice":
        write_dicom_series(folder, hu[:1], orientation, spacing, positions[:1])
    else:
        write_dicom_series(folder, hu, [1, 0, 0, 1, 0, 0], spacing, positions)
    with pytest.raises(InputError, match=message) as err:
        read_volume(folder)
    assert str(folder) in str(err.value)


def autoscoper_voxel_from_mesh(point_mm, stack, voxel_size_mm, flip):
    """Autoscoper's lookup, transcribed from its source: mm -> (column, row, page) of the stored stack.

    VolumeDescription.cpp flips the stack (source index s stored at n - 1 - s along a flipped axis), crops
    it to its non-zero voxels (min..max per axis), and sets invScale = 1 / (size * dim), invTrans =
    (-min_x / dim_x, -(H - max_y - 1) / dim_y, min_z / dim_z); RayCaster.cl samples the cropped texture at
    normalized coordinates (box.x, 1 - box.y, -box.z) with box = mm * invScale + invTrans, texel centres
    at (t + 1/2) / dim.
    """
    nk, nj, ni = stack.shape
    flipped = stack[::-1 if flip[2] else 1, ::-1 if flip[1] else 1, ::-1 if flip[0] else 1]
    z, y, x = np.nonzero(flipped)
    lo, hi = np.array([x.min(), y.min(), z.min()]), np.array([x.max(), y.max(), z.max()])
    dim = hi - lo + 1
    inv_scale = 1.0 / (np.asarray(voxel_size_mm) * dim)
    inv_trans = np.array([-lo[0] / dim[0], -(nj - hi[1] - 1) / dim[1], lo[2] / dim[2]])
    box = np.asarray(point_mm, float) * inv_scale + inv_trans
    texture = np.array([box[0], 1.0 - box[1], -box[2]])
    flipped_index = texture * dim - 0.5 + lo
    n = np.array([ni, nj, nk])
    return np.where(flip, n - 1 - flipped_index, flipped_index)


@pytest.mark.parametrize("flip", [(0, 0, 0), (1, 0, 0), (0, 1, 1), (1, 1, 1)])
def test_tiff_stack_in_autoscopers_frame(tmp_path, flip):
    tifffile = pytest.importorskip("tifffile")
    stack = np.zeros((8, 9, 10), np.uint16)
    stack[2:7, 1:5, 3:9] = np.random.default_rng(0).integers(1, 4096, size=(5, 4, 6))  # Autoscoper crops to it
    tifffile.imwrite(tmp_path / "bone.tif", stack, photometric="minisblack", compression="lzw")
    size = (0.4, 0.5, 0.9)
    values, matrix, rescale = read_volume_values(tmp_path / "bone.tif", voxel_size_mm=size, flip=flip)
    np.testing.assert_array_equal(values, stack)
    assert rescale == (1.0, -1024.0)
    np.testing.assert_allclose(matrix, autoscoper_mesh_from_voxel(stack.shape, size, flip))
    rng = np.random.default_rng(1)
    for ijk in rng.uniform(-0.5, [9.5, 8.5, 7.5], size=(10, 3)):
        point = (matrix @ np.r_[ijk, 1])[:3]
        np.testing.assert_allclose(autoscoper_voxel_from_mesh(point, stack, size, np.array(flip, bool)), ijk,
                                   atol=1e-9)
    assert np.linalg.det(matrix[:3, :3]) * (-1) ** sum(flip) > 0  # right-handed unless an odd number of flips


def test_tiff_stack_options_and_index_frame(tmp_path):
    tifffile = pytest.importorskip("tifffile")
    stack = np.zeros((3, 4, 5), np.uint8)
    stack[1, 2, 3] = 200
    tifffile.imwrite(tmp_path / "u8.tif", stack, photometric="minisblack", compression="lzw")
    values, matrix, _ = read_volume_values(tmp_path / "u8.tif", voxel_size_mm=(1, 2, 3), frame="index",
                                           origin_mm=(10, 20, 30), flip=(0, 1, 0))
    np.testing.assert_allclose(matrix @ [3, 2, 1, 1], [13, 20 + 2 * (4 - 1 - 2), 33, 1])
    v = read_volume(tmp_path / "u8.tif", voxel_size_mm=(1, 2, 3), rescale=(10, -1000), origin_mm=(1, 2, 3))
    assert np.count_nonzero(v.attenuation_per_mm) == 1
    np.testing.assert_allclose(v.attenuation_per_mm[1, 2, 3], hu_to_attenuation(1000), rtol=1e-6)
    np.testing.assert_allclose(v.mesh_from_voxel[:3, 3],
                               autoscoper_mesh_from_voxel(stack.shape, (1, 2, 3))[:3, 3] + [1, 2, 3])


def test_tiff_stack_errors(tmp_path):
    tifffile = pytest.importorskip("tifffile")
    tifffile.imwrite(tmp_path / "one.tif", np.ones((4, 5), np.uint16))
    tifffile.imwrite(tmp_path / "rgb.tif", np.ones((2, 4, 5, 3), np.uint8), photometric="rgb")
    tifffile.imwrite(tmp_path / "ok.tif", np.full((2, 4, 5), 2000, np.uint16), photometric="minisblack")
    (tmp_path / "junk.tif").write_bytes(b"not a tiff")
    for name, kwargs, message in [("one.tif", {"voxel_size_mm": (1, 1, 1)}, "single page"),
                                  ("rgb.tif", {"voxel_size_mm": (1, 1, 1)}, "single-channel"),
                                  ("ok.tif", {}, "no spacing"),
                                  ("ok.tif", {"voxel_size_mm": (1, 0, 1)}, "positive"),
                                  ("ok.tif", {"voxel_size_mm": (1, 1, 1), "frame": "lps"}, "frame"),
                                  ("ok.tif", {"voxel_size_mm": (1, 1, 1), "threshold": 3000}, "empty"),
                                  ("junk.tif", {"voxel_size_mm": (1, 1, 1)}, "cannot read"),
                                  ("missing.tif", {}, "not found"),
                                  ("ct.mha", {}, "unsupported")]:
        if name == "ct.mha":
            (tmp_path / name).write_bytes(b"")
        with pytest.raises(InputError, match=message) as err:
            read_volume(tmp_path / name, **kwargs)
        assert name in str(err.value)


def test_volume_from_dict(tmp_path):
    tifffile = pytest.importorskip("tifffile")
    stack = np.full((3, 4, 5), 2024, np.uint16)
    labels = np.zeros((3, 4, 5), np.uint8)
    labels[1] = 7
    tifffile.imwrite(tmp_path / "rad.tif", stack, photometric="minisblack")
    tifffile.imwrite(tmp_path / "labels.tif", labels, photometric="minisblack")
    v = volume_from_dict({"path": "rad.tif", "voxel_size_mm": [0.4, 0.4, 0.6], "flip": [0, 0, 1],
                          "rescale": [1, -1024], "threshold": 100, "mask": {"path": "labels.tif", "label": 7}},
                         tmp_path, "scene.json: bones.radius.volume")
    assert np.count_nonzero(v.attenuation_per_mm) == 20 and np.all(v.attenuation_per_mm[1] > 0)
    np.testing.assert_allclose(v.mesh_from_voxel, autoscoper_mesh_from_voxel((3, 4, 5), (0.4, 0.4, 0.6), (0, 0, 1)))
    where = "scene.json: bones.radius.volume"
    for d, message in [({"path": "rad.tif", "voxel": 1}, "unknown key.*voxel"),
                       ({"voxel_size_mm": [1, 1, 1]}, r"volume\.path is missing"),
                       ({"path": "rad.tif", "voxel_size_mm": [1, -1, 1]}, r"volume\.voxel_size_mm must be three pos"),
                       ({"path": "rad.tif", "voxel_size_mm": [1, 1, 1], "flip": [0, 2, 0]}, r"volume\.flip"),
                       ({"path": "rad.tif", "voxel_size_mm": [1, 1, 1], "rescale": [0, 1]}, r"volume\.rescale"),
                       ({"path": "rad.tif", "voxel_size_mm": [1, 1, 1], "threshold": "high"}, r"volume\.threshold"),
                       ({"path": "rad.tif", "voxel_size_mm": [1, 1, 1], "mask": {"label": 1}}, r"volume\.mask"),
                       ({"path": "rad.tif"}, "no spacing"),
                       ("missing.tif", "not found"),
                       (3, "must be a path")]:
        with pytest.raises(InputError, match=message) as err:
            volume_from_dict(d, tmp_path, where)
        assert str(err.value).startswith(where)


@pytest.mark.skipif(not WRIST.is_dir(), reason="../shared/data/autoscoper_wrist is not present")
@pytest.mark.slow
def test_wrist_volumes_load_in_autoscopers_frame():
    expected = {"rad_dcm_cropped.tif": (128, 86, 68), "uln_dcm_cropped.tif": (112, 45, 65),
                "mc3_dcm_cropped.tif": (116, 59, 60), "mc2_mc3_dcm_cropped.tif": (116, 112, 65)}
    for name, shape in expected.items():
        v = read_volume(WRIST / name, voxel_size_mm=WRIST_VOXEL_MM)
        assert v.shape == shape
        nk, nj, ni = shape
        np.testing.assert_allclose(v.bounds_mm, [[0, 0, -nk * 0.625], [ni * 0.39625, nj * 0.39625, 0]])
        mu = v.attenuation_per_mm
        # cropped bone: masked-out background is air, bone voxels are denser than water
        assert 0.7 < np.mean(mu == 0) < 0.9
        assert np.median(mu[mu > 0]) > MU_WATER_PER_MM
        # a long bone: its long axis is the stack's page axis (z), the longest extent of its voxels
        k, j, i = np.nonzero(mu)
        extents = np.ptp(np.stack([i, j, k], 1) * WRIST_VOXEL_MM, axis=0)
        assert extents[2] > 1.5 * max(extents[:2])
        # drrreg mesh's surface: closed, one piece, within the volume's box
        mesh = mesh_from_volume(v, float(hu_to_attenuation(200)), max_faces=20000)
        assert mesh.is_watertight and mesh.body_count == 1 and len(mesh.faces) <= 20000 and mesh.volume > 0
        assert np.all(mesh.bounds[0] >= v.bounds_mm[0] - 1e-6) and np.all(mesh.bounds[1] <= v.bounds_mm[1] + 1e-6)


# --------------------------------------------------------------------------
# meshes from volumes


def ellipsoid_volume():
    """A smooth ellipsoid (semi-axes 9, 6, 4.5 mm, rotated) and a speck, on an oblique anisotropic grid."""
    matrix = oblique_matrix(size=(0.45, 0.6, 0.8), origin=(-14.0, -14.0, -14.0))
    shape = (36, 48, 64)
    k, j, i = np.meshgrid(*(np.arange(n) for n in shape), indexing="ij")
    points = np.stack([i, j, k, np.ones_like(i)], -1) @ matrix.T
    body = rotation([1, -1, 2], 50)
    centre = np.array([2.0, 1.0, -1.0])
    local = (points[..., :3] - centre) @ body
    q = np.sqrt(((local / [9.0, 6.0, 4.5]) ** 2).sum(-1))
    mu = 0.04 * np.clip(1.5 - q, 0, None)  # level 0.02 at q = 1: the ellipsoid surface
    speck = np.linalg.norm(points[..., :3] - np.array([10.0, 9.0, 6.0]), axis=-1)
    mu += 0.04 * np.clip(1.0 - speck / 1.5, 0, None)
    return Volume(mu, matrix, name="ellipsoid")


def test_mesh_vertices_lie_on_the_threshold_crossing_and_keep_the_largest_piece():
    volume = ellipsoid_volume()
    mesh = mesh_from_volume(volume, 0.02)
    assert mesh.is_watertight and mesh.volume > 0 and mesh.body_count == 1
    # the trilinear volume at the vertices is the threshold (marching cubes' vertices lie on grid edges):
    # most exactly, the rest within 1/20 voxel (voxels next to the level are pushed 0.1% of the range off it);
    # the attenuation falls at least 0.04 / 9 per mm across the surface
    error = np.abs(volume.sample(mesh.vertices) - 0.02)
    assert np.median(error) < 1e-6
    assert error.max() / (0.04 / 9) < 0.05 * volume.voxel_size_mm.min()
    # only the ellipsoid: its volume is 4/3 pi a b c, the speck (a 1 mm ball) is gone
    assert abs(mesh.volume / (4 / 3 * np.pi * 9 * 6 * 4.5) - 1) < 0.01
    assert np.linalg.norm(mesh.vertices - [10, 9, 6], axis=1).min() > 3


def silhouette_along_z(mesh, grid_x, grid_y):
    """The filled silhouette of a closed mesh projected along z: the union of its triangles' projections."""
    from skimage.draw import polygon

    image = np.zeros((len(grid_y), len(grid_x)), bool)
    step = grid_x[1] - grid_x[0]
    for tri in mesh.triangles:
        rows, cols = polygon((tri[:, 1] - grid_y[0]) / step, (tri[:, 0] - grid_x[0]) / step, image.shape)
        image[rows, cols] = True
    return image


def support_along_z(volume, threshold, grid_x, grid_y):
    """Pixels whose ray along z meets attenuation >= threshold (max projection of the trilinear volume)."""
    lo, hi = volume.bounds_mm
    zs = np.arange(lo[2], hi[2], 0.1)
    x, y = np.meshgrid(grid_x, grid_y)
    best = np.zeros(x.shape)
    for z in zs:
        best = np.maximum(best, volume.sample(np.stack([x, y, np.full_like(x, z)], -1).reshape(-1, 3))
                          .reshape(x.shape))
    return best >= threshold


@pytest.mark.slow
def test_mesh_silhouette_matches_the_volume_support():
    volume = ellipsoid_volume()
    grid = np.arange(-12.0, 14.0, 0.2)
    support = support_along_z(volume, 0.02, grid, grid)
    support_labels = __import__("scipy.ndimage", fromlist=["label"]).label(support)[0]
    biggest = np.argmax(np.bincount(support_labels.ravel())[1:]) + 1
    support = support_labels == biggest  # the speck's support is not the ellipsoid's
    for max_faces in (None, 3000):
        mesh = mesh_from_volume(volume, 0.02, max_faces=max_faces)
        silhouette = silhouette_along_z(mesh, grid, grid)
        iou = np.sum(silhouette & support) / np.sum(silhouette | support)
        print(f"IoU {iou:.4f} at max_faces={max_faces}")
        assert iou >= 0.98, (max_faces, iou)


def test_mesh_with_a_face_budget_stays_closed_and_near_the_crossing():
    volume = ellipsoid_volume()
    mesh = mesh_from_volume(volume, 0.02, max_faces=3000)
    assert len(mesh.faces) <= 3000 and mesh.is_watertight and mesh.volume > 0 and mesh.body_count == 1
    # the attenuation's slope across the surface is about 0.04 / 6 mm per mm: the value error in voxels
    slope_per_mm = 0.04 / 6.0
    distance_mm = np.abs(volume.sample(mesh.vertices) - 0.02) / slope_per_mm
    assert np.percentile(distance_mm, 95) < 0.5 * volume.voxel_size_mm.min()


def test_mesh_threshold_out_of_range():
    with pytest.raises(InputError, match="threshold"):
        mesh_from_volume(ellipsoid_volume(), 1.0)


def test_cli_mesh_writes_a_closed_stl(tmp_path, capsys):
    tifffile = pytest.importorskip("tifffile")
    k, j, i = np.meshgrid(np.arange(20), np.arange(24), np.arange(28), indexing="ij")
    ball = np.sqrt(((i - 14) * 0.5) ** 2 + ((j - 12) * 0.5) ** 2 + ((k - 10) * 0.8) ** 2)
    stack = np.where(ball < 5.0, 2524, 0).astype(np.uint16)  # 1500 HU bone in air
    tifffile.imwrite(tmp_path / "ball.tif", stack, photometric="minisblack", compression="lzw")
    out = tmp_path / "ball.stl"
    for flip in ("0", "1"):  # VolumeFlip 1 0 0 mirrors the index axes: the mesh must still face outward
        assert main(["mesh", str(tmp_path / "ball.tif"), "--threshold", "300", "--voxel-size", "0.5", "0.5", "0.8",
                     "--flip", flip, "0", "0", "--faces", "2000", "--out", str(out)]) == 0
        mesh = load_mesh(out)
        assert mesh.is_watertight and len(mesh.faces) <= 2000
        assert abs(mesh.volume / (4 / 3 * np.pi * 125) - 1) < 0.1
        volume = read_volume(tmp_path / "ball.tif", voxel_size_mm=(0.5, 0.5, 0.8), flip=(int(flip), 0, 0))
        np.testing.assert_allclose(mesh.center_mass, volume.centroid_mm, atol=0.1)  # the same frame
    assert main(["mesh", str(tmp_path / "ball.tif"), "--threshold", "300", "--out", str(out)]) == 2
    assert "no spacing" in capsys.readouterr().err


def test_bone_reaching_the_volumes_faces_is_closed_on_them():
    """Attenuation steps to 0 half a voxel beyond the last centres: a full volume's surface is its box.

    Its faces lie on the box's; marching cubes cuts the box's 12 edges by a chamfer of half a voxel
    (1/8 voxel^2 in section), at most 0.125 * 4 * (6 + 5 + 4) of the 120 voxels' volume.
    """
    matrix = oblique_matrix()
    volume = Volume(np.full((4, 5, 6), 0.03), matrix)
    mesh = mesh_from_volume(volume, 0.02)
    assert mesh.is_watertight
    loss = 1 - mesh.volume / (abs(np.linalg.det(matrix[:3, :3])) * 4 * 5 * 6)
    assert 0.04 < loss <= 0.125 * 4 * 15 / 120
    ijk = mesh.vertices @ volume.voxel_from_mesh[:3, :3].T + volume.voxel_from_mesh[:3, 3]
    np.testing.assert_allclose([ijk.min(axis=0), ijk.max(axis=0)], [[-0.5] * 3, [5.5, 4.5, 3.5]], atol=1e-9)
