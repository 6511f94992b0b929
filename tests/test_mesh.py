"""Mesh loading (STL, PLY, OBJ, VTK XML PolyData), validation, repair, centroid, LODs, faceting and its remedy."""

from __future__ import annotations

import base64
import contextlib
import logging
import re
import warnings
import zlib

import numpy as np
import pytest
import trimesh

from drrreg.mesh import (
    MeshError,
    facet_deviation_mm,
    levels_of_detail,
    load_mesh,
    mesh_centroid,
    read_vtp,
    smooth_subdivide,
    validate_mesh,
)

# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------


@contextlib.contextmanager
def logs_warning(caplog, pattern):
    """The block logs a warning on drrreg.mesh matching `pattern`."""
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="drrreg.mesh"):
        yield
    messages = [r.getMessage() for r in caplog.records if r.name == "drrreg.mesh" and r.levelno == logging.WARNING]
    assert any(re.search(pattern, m) for m in messages), messages


@contextlib.contextmanager
def quietly(caplog):
    """The block neither warns nor logs a warning."""
    caplog.clear()
    with caplog.at_level(logging.WARNING), warnings.catch_warnings():
        warnings.simplefilter("error")
        yield
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING], caplog.text


def canonical_triangles(mesh) -> np.ndarray:
    """Triangles as coordinates, independent of vertex numbering and face order.

    Each triangle is rotated (keeping its winding) to start at its
    lexicographically smallest vertex, then triangles are sorted.
    """
    tri = np.round(np.asarray(mesh.vertices)[np.asarray(mesh.faces)], 6)
    out = np.empty_like(tri)
    for i, t in enumerate(tri):
        k = min(range(3), key=lambda j: tuple(t[j]))
        out[i] = np.roll(t, -k, axis=0)
    flat = out.reshape(len(out), 9)
    return flat[np.lexsort(flat.T[::-1])]


def same_surface(a, b) -> bool:
    ca, cb = canonical_triangles(a), canonical_triangles(b)
    return ca.shape == cb.shape and np.allclose(ca, cb, atol=1e-5)


def box(extents=(10.0, 20.0, 30.0)):
    return trimesh.creation.box(extents=extents)


def open_box():
    m = box()
    return trimesh.Trimesh(m.vertices, m.faces[1:], process=False)


@pytest.fixture
def sphere():
    return trimesh.creation.icosphere(subdivisions=2, radius=25.0)


# --- a small VTK XML PolyData writer -----------------------------------------

_TYPES = {np.dtype("float32"): "Float32", np.dtype("float64"): "Float64", np.dtype("int32"): "Int32", np.dtype("int64"): "Int64"}


def _encode_block(data: bytes, header: str, compress: bool, block_size: int, order: str = "<") -> tuple[bytes, bytes]:
    """(header bytes, payload bytes) the way VTK lays out one binary DataArray."""
    hdt = np.dtype(order + ("u4" if header == "UInt32" else "u8"))
    if not compress:
        return np.array([len(data)], hdt).tobytes(), data
    blocks = [data[i : i + block_size] for i in range(0, len(data), block_size)] or [b""]
    packed = [zlib.compress(b) for b in blocks]
    last = len(blocks[-1]) if len(blocks[-1]) < block_size else 0
    head = np.array([len(blocks), block_size, last] + [len(p) for p in packed], hdt).tobytes()
    return head, b"".join(packed)


def write_vtp(
    path,
    vertices,
    cells,
    fmt="ascii",
    header="UInt32",
    compress=False,
    block_size=32768,
    joint_base64=False,
    cell_kind="Polys",
    pieces=1,
    leading_zero_offsets=False,
    big_endian=False,
):
    """Write `cells` (list of vertex index lists) as Polys or Strips.

    fmt: "ascii", "binary" (inline base64), "raw" or "base64" (appended).
    """
    vertices = np.asarray(vertices, np.float64)
    conn = np.concatenate([np.asarray(c, np.int64) for c in cells])
    offsets = np.cumsum([len(c) for c in cells]).astype(np.int64)
    if leading_zero_offsets:
        offsets = np.concatenate([[0], offsets])
    arrays = [
        ("Points", vertices.astype(np.float32).ravel(), 3),
        ("connectivity", conn.astype(np.int32), 1),
        ("offsets", offsets.astype(np.int64), 1),
    ]
    order = ">" if big_endian else "<"
    attrs = f'byte_order="{"BigEndian" if big_endian else "LittleEndian"}" header_type="{header}"'
    if compress:
        attrs += ' compressor="vtkZLibDataCompressor"'
    appended = b""
    xml_arrays = {}
    for name, arr, ncomp in arrays:
        typ = _TYPES[arr.dtype]
        head = f'<DataArray type="{typ}" Name="{name}" NumberOfComponents="{ncomp}"'
        if fmt == "ascii":
            body = " ".join(repr(float(v)) if arr.dtype.kind == "f" else str(int(v)) for v in arr)
            xml_arrays[name] = f'{head} format="ascii">\n{body}\n</DataArray>'
            continue
        hdr, payload = _encode_block(arr.astype(arr.dtype.newbyteorder(order)).tobytes(), header, compress, block_size, order)
        if fmt == "binary":
            if joint_base64:
                text = base64.b64encode(hdr + payload).decode()
            else:
                text = base64.b64encode(hdr).decode() + base64.b64encode(payload).decode()
            # VTK may add <InformationKey> children after the data text
            xml_arrays[name] = f'{head} format="binary">\n{text}\n<InformationKey name="x"/></DataArray>'
        else:
            offset = len(appended)
            if fmt == "raw":
                appended += hdr + payload
            else:
                appended += base64.b64encode(hdr) + base64.b64encode(payload)
            xml_arrays[name] = f'{head} format="appended" offset="{offset}"/>'
    n_cells = len(cells)
    piece = (
        f'<Piece NumberOfPoints="{len(vertices)}" NumberOfVerts="0" NumberOfLines="0" '
        f'NumberOf{cell_kind}="{n_cells}" NumberOf{"Polys" if cell_kind == "Strips" else "Strips"}="0">\n'
        f'<PointData Normals="Normals"></PointData>\n'
        f'<Points>{xml_arrays["Points"]}</Points>\n'
        f'<{cell_kind}>{xml_arrays["connectivity"]}\n{xml_arrays["offsets"]}</{cell_kind}>\n</Piece>\n'
    )
    text = f'<?xml version="1.0"?>\n<VTKFile type="PolyData" version="1.0" {attrs}>\n<PolyData>\n'
    text += piece * pieces + "</PolyData>\n"
    data = text.encode()
    if fmt in ("raw", "base64"):
        data += f'<AppendedData encoding="{fmt}">\n_'.encode() + appended + b"\n</AppendedData>\n"
    data += b"</VTKFile>\n"
    path.write_bytes(data)
    return path


# --------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------


@pytest.mark.parametrize("ext", ["stl", "ply", "obj"])
def test_trimesh_formats_round_trip(tmp_path, sphere, ext):
    path = tmp_path / f"sphere.{ext}"
    sphere.export(path)
    mesh = load_mesh(path)
    assert isinstance(mesh, trimesh.Trimesh)
    assert mesh.is_watertight and mesh.is_winding_consistent
    # STL stores 3 vertices per face: they must have been merged back
    assert len(mesh.vertices) == len(sphere.vertices)
    assert len(mesh.faces) == len(sphere.faces)
    assert mesh.volume == pytest.approx(sphere.volume, rel=1e-5)
    assert same_surface(mesh, sphere)


def test_obj_with_per_face_normals_is_merged(tmp_path):
    # flat-shaded OBJ: every corner has its own normal index, which must not split vertices
    m = box()
    lines = [f"v {x} {y} {z}" for x, y, z in m.vertices]
    lines += [f"vn {x} {y} {z}" for x, y, z in m.face_normals]
    lines += [f"f {a + 1}//{i + 1} {b + 1}//{i + 1} {c + 1}//{i + 1}" for i, (a, b, c) in enumerate(m.faces)]
    path = tmp_path / "flat.obj"
    path.write_text("\n".join(lines) + "\n")
    mesh = load_mesh(path)
    assert len(mesh.vertices) == 8
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(6000.0)


VTP_CASES = {
    "ascii": dict(fmt="ascii"),
    "binary-uint32": dict(fmt="binary"),
    "binary-uint64": dict(fmt="binary", header="UInt64"),
    "binary-joint-base64": dict(fmt="binary", joint_base64=True),
    "binary-zlib-uint32": dict(fmt="binary", compress=True),
    "binary-zlib-uint64-multiblock": dict(fmt="binary", header="UInt64", compress=True, block_size=100),
    "appended-raw": dict(fmt="raw"),
    "appended-raw-zlib": dict(fmt="raw", compress=True, block_size=64),
    "appended-base64": dict(fmt="base64", header="UInt64"),
    "appended-base64-zlib": dict(fmt="base64", compress=True, block_size=128),
    "leading-zero-offsets": dict(fmt="binary", leading_zero_offsets=True),
    "big-endian-zlib": dict(fmt="binary", compress=True, big_endian=True, header="UInt64"),
    "big-endian-appended-raw": dict(fmt="raw", big_endian=True),
}


@pytest.mark.parametrize("case", sorted(VTP_CASES))
def test_vtp_round_trip(tmp_path, sphere, case):
    path = write_vtp(tmp_path / "sphere.vtp", sphere.vertices, list(sphere.faces), **VTP_CASES[case])
    mesh = load_mesh(path)
    assert len(mesh.faces) == len(sphere.faces)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(sphere.volume, rel=1e-5)
    assert same_surface(mesh, sphere)


def test_vtp_written_by_vtk(tmp_path, caplog):
    # DataArray payloads as written by VTK's vtkXMLWriter (zlib, UInt32 header, Int64 cells):
    # the unit square 0,0 1,0 1,1 0,1 as triangles (0 1 2) and (2 3 0).
    text = """<?xml version="1.0"?>
<VTKFile type="PolyData" version="0.1" byte_order="LittleEndian" header_type="UInt32" compressor="vtkZLibDataCompressor">
<PolyData><Piece NumberOfPoints="4" NumberOfPolys="2">
<Points><DataArray type="Float32" Name="Points" NumberOfComponents="3" format="binary">
AQAAAACAAAAwAAAAFQAAAA==eAFjYEAGDfYIHoiNzmdgAAA65AL9
<InformationKey name="L2_NORM_RANGE" location="vtkDataArray" length="2"><Value index="0">0</Value></InformationKey>
</DataArray></Points>
<Polys>
<DataArray type="Int64" Name="connectivity" format="binary">AQAAAACAAAAwAAAAFQAAAA==eAFjYIAARijNhEYzQ/kwCgAA+AAJ</DataArray>
<DataArray type="Int64" Name="offsets" format="binary">AQAAAACAAAAQAAAADgAAAA==eAFjZoAANigNAABwAAo=</DataArray>
</Polys></Piece></PolyData></VTKFile>"""
    path = tmp_path / "square.vtp"
    path.write_text(text)
    vertices, faces = read_vtp(path)
    np.testing.assert_array_equal(vertices, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(faces, [[0, 1, 2], [2, 3, 0]])
    with logs_warning(caplog, "not watertight"):
        load_mesh(path)


# a 2 mm cube as 6 quads, counter-clockwise seen from outside
CUBE = np.array([[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0], [0, 0, 2], [2, 0, 2], [2, 2, 2], [0, 2, 2]], float)
CUBE_QUADS = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [0, 4, 7, 3], [1, 2, 6, 5]]


def test_vtp_polygons_are_fan_triangulated(tmp_path):
    mesh = load_mesh(write_vtp(tmp_path / "quads.vtp", CUBE, CUBE_QUADS, fmt="ascii"))
    assert len(mesh.faces) == 12
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(8.0)
    # a pentagon becomes a fan of 3 triangles from its first vertex
    ang = np.radians(np.arange(5) * 72.0)
    pent = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(5)])
    _, faces = read_vtp(write_vtp(tmp_path / "pent.vtp", pent, [[0, 1, 2, 3, 4]], fmt="binary"))
    np.testing.assert_array_equal(faces, [[0, 1, 2], [0, 2, 3], [0, 3, 4]])


def test_vtp_polygons_with_too_few_points(tmp_path):
    path = write_vtp(tmp_path / "line.vtp", CUBE, [[0, 1, 2], [3, 4]], fmt="ascii")
    with pytest.raises(ValueError, match="line.vtp.*fewer than 3 points"):
        load_mesh(path)


def test_vtp_triangle_strips(tmp_path):
    # quad (a, b, c, d) is the strip (a, b, d, c)
    strips = [[a, b, d, c] for a, b, c, d in CUBE_QUADS]
    mesh = load_mesh(write_vtp(tmp_path / "strips.vtp", CUBE, strips, fmt="binary", cell_kind="Strips"))
    assert len(mesh.faces) == 12
    assert mesh.is_watertight and mesh.volume == pytest.approx(8.0)
    # a 5-point strip gives 3 triangles, every other one reordered to keep the winding
    pts = np.array([[0, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0], [2, 0, 0]], float)
    _, faces = read_vtp(write_vtp(tmp_path / "s5.vtp", pts, [[0, 1, 2, 3, 4]], fmt="ascii", cell_kind="Strips"))
    np.testing.assert_array_equal(faces, [[0, 1, 2], [2, 1, 3], [2, 3, 4]])
    normals = np.cross(pts[faces[:, 1]] - pts[faces[:, 0]], pts[faces[:, 2]] - pts[faces[:, 0]])
    assert np.all(normals[:, 2] < 0)  # all wound the same way


def test_vtp_pieces_are_concatenated(tmp_path):
    m = box((2.0, 2.0, 2.0))
    path = write_vtp(tmp_path / "two.vtp", m.vertices, list(m.faces), fmt="binary", pieces=2)
    vertices, faces = read_vtp(path)
    assert len(vertices) == 16 and len(faces) == 24
    assert faces[12:].min() == 8  # second piece's indices are shifted


@pytest.mark.parametrize("scale, factor", [(1000, 1000.0), ("m", 1000.0), ("cm", 10.0), ("mm", 1.0), (2.5, 2.5)])
def test_scale(tmp_path, scale, factor):
    m = box((0.01, 0.02, 0.03))
    path = tmp_path / "box.stl"
    m.export(path)
    mesh = load_mesh(path, scale=scale)
    np.testing.assert_allclose(mesh.extents, np.array([0.01, 0.02, 0.03]) * factor, rtol=1e-5)
    assert mesh.volume > 0


@pytest.mark.parametrize("scale", ["inch", -1.0, 0.0, float("nan"), None])
def test_bad_scale(tmp_path, scale):
    path = tmp_path / "box.stl"
    box().export(path)
    with pytest.raises(ValueError, match="scale|unit"):
        load_mesh(path, scale=scale)


# --------------------------------------------------------------------------
# load errors
# --------------------------------------------------------------------------


def test_missing_file(tmp_path):
    path = tmp_path / "nope.stl"
    with pytest.raises(FileNotFoundError, match="nope.stl"):
        load_mesh(path)


def test_unsupported_extension(tmp_path):
    path = tmp_path / "bone.off"
    path.write_text("OFF\n")
    with pytest.raises(ValueError, match=r"\.off.*\.stl, \.ply, \.obj, \.vtp"):
        load_mesh(path)


@pytest.mark.parametrize(
    "name, content",
    [
        ("garbage.stl", b"\x01\x02this is not a mesh" * 7),
        ("empty.ply", b""),
        ("bad.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1 2\n"),
        ("bad.vtp", b"<VTKFile type='PolyData'><PolyData><Piece"),
        ("grid.vtp", b"<VTKFile type='UnstructuredGrid'><UnstructuredGrid/></VTKFile>"),
        (
            "truncated.vtp",
            b'<VTKFile type="PolyData"><PolyData><Piece NumberOfPoints="4"><Points>'
            b'<DataArray type="Float32" NumberOfComponents="3" format="binary">AQAAAACAAAAwAAAAFQ'
            b"</DataArray></Points></Piece></PolyData></VTKFile>",
        ),
    ],
)
def test_corrupt_files_name_the_file(tmp_path, name, content):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(ValueError, match=name.replace(".", r"\.")):
        load_mesh(path)


def test_vtp_with_bad_indices(tmp_path):
    path = write_vtp(tmp_path / "bad.vtp", np.eye(3), [[0, 1, 7]], fmt="ascii")
    with pytest.raises(ValueError, match="bad.vtp.*outside"):
        load_mesh(path)


# --------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------


def test_empty_mesh():
    with pytest.raises(MeshError, match="empty"):
        validate_mesh(trimesh.Trimesh())
    m = box()
    with pytest.raises(MeshError, match="empty"):
        validate_mesh(trimesh.Trimesh(m.vertices, np.zeros((0, 3), int), process=False))


def test_not_a_trimesh():
    with pytest.raises(TypeError, match="Trimesh"):
        validate_mesh(trimesh.Scene())


def test_nan_vertices():
    m = box()
    v = m.vertices.copy()
    v[3] = np.nan
    v[5, 1] = np.inf
    bad = trimesh.Trimesh(v, m.faces, process=False)
    with pytest.raises(MeshError, match="2 of 8 vertices with NaN or infinite"):
        validate_mesh(bad, name="femur")
    with pytest.raises(MeshError, match="NaN"):
        validate_mesh(bad, repair=True)


def test_nan_vertices_in_a_file(tmp_path):
    path = tmp_path / "nan.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 2 3 4\nf 1 3 4\n")
    with pytest.raises(MeshError, match="nan.obj.*NaN"):
        load_mesh(path)


def _with_degenerate_faces():
    m = box()
    extra = np.array([[0, 0, 1], [2, 3, 3]])  # repeated vertex indices
    v = np.vstack([m.vertices, [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]])
    collinear = np.array([[8, 9, 10]])  # zero area
    return trimesh.Trimesh(v, np.vstack([m.faces, extra, collinear]), process=False)


def test_degenerate_faces_raise_with_a_count():
    with pytest.raises(MeshError, match=r"3 degenerate faces.*repair=True"):
        validate_mesh(_with_degenerate_faces())


def test_degenerate_faces_are_removed_with_repair(caplog):
    bad = _with_degenerate_faces()
    with quietly(caplog):
        fixed = validate_mesh(bad, repair=True)
    assert len(fixed.faces) == 12 and len(fixed.vertices) == 8
    assert fixed.is_watertight
    assert len(bad.faces) == 15  # input untouched


def test_open_mesh_warns_and_repair_fills_the_hole(tmp_path, caplog):
    m = open_box()
    with logs_warning(caplog, r"not watertight.*path-length.*repair=True"):
        same = validate_mesh(m, name="open box")
    assert same is m
    with quietly(caplog):
        fixed = validate_mesh(m, repair=True)
    assert fixed.is_watertight and fixed.is_winding_consistent
    assert fixed.volume == pytest.approx(6000.0)
    assert not m.is_watertight  # input untouched
    # the same through a file
    path = tmp_path / "open.stl"
    m.export(path)
    with logs_warning(caplog, "open.stl"):
        load_mesh(path)
    assert load_mesh(path, repair=True).is_watertight


def test_repair_cannot_close_everything(caplog):
    # a lone triangle stays open: repair warns again instead of pretending
    tri = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False)
    with logs_warning(caplog, "after repair"):
        validate_mesh(tri, repair=True)


def test_inverted_winding(caplog):
    m = box()
    m.invert()
    assert m.volume < 0
    with logs_warning(caplog, "inside out.*repair=True"):
        validate_mesh(m)
    with quietly(caplog):
        fixed = validate_mesh(m, repair=True)
    assert fixed.volume == pytest.approx(6000.0)
    assert m.volume < 0  # input untouched
    # outward: each face normal points away from the centre
    assert np.all(np.einsum("ij,ij->i", fixed.face_normals, fixed.triangles_center) > 0)


def test_inconsistent_winding(caplog):
    m = box()
    faces = m.faces.copy()
    faces[0] = faces[0][::-1]
    bad = trimesh.Trimesh(m.vertices, faces, process=False)
    with logs_warning(caplog, "inconsistently wound"):
        validate_mesh(bad)
    fixed = validate_mesh(bad, repair=True)
    assert fixed.is_winding_consistent and fixed.volume == pytest.approx(6000.0)


def test_valid_mesh_passes_silently(sphere, caplog):
    with quietly(caplog):
        assert validate_mesh(sphere) is sphere


# --------------------------------------------------------------------------
# centroid and levels of detail
# --------------------------------------------------------------------------


def test_centroid_of_watertight_mesh_is_the_volume_centroid():
    moved = box((4.0, 6.0, 8.0)).apply_translation([1.0, 2.0, 3.0])
    np.testing.assert_allclose(mesh_centroid(moved), [1.0, 2.0, 3.0], atol=1e-12)
    # a solid cone's centroid is at a quarter of its height, unlike its surface's
    cone = trimesh.creation.cone(radius=5.0, height=100.0, sections=64)
    assert cone.is_watertight
    np.testing.assert_allclose(mesh_centroid(cone), [0.0, 0.0, 25.0], atol=1e-9)
    area = cone.area_faces
    surface = (cone.triangles_center * area[:, None]).sum(0) / area.sum()
    assert abs(surface[2] - 25.0) > 5.0


def test_centroid_of_open_mesh_is_area_weighted():
    m = open_box()
    area = m.area_faces
    expected = (m.triangles_center * area[:, None]).sum(0) / area.sum()
    np.testing.assert_allclose(mesh_centroid(m), expected)
    assert not np.allclose(expected, 0.0)


def test_levels_of_detail_face_counts_and_closure():
    m = trimesh.creation.icosphere(subdivisions=4, radius=20.0)  # 5120 faces
    targets = [2000, 300, 1000, 10000]
    lods = levels_of_detail(m, targets)
    assert len(lods) == len(targets)
    for target, lod in zip(targets[:3], lods[:3]):
        assert abs(len(lod.faces) - target) <= 0.05 * target
        assert lod.is_watertight and lod.is_winding_consistent and lod.volume > 0
        assert lod.volume == pytest.approx(m.volume, rel=0.05)
    assert lods[3] is m  # nothing to decimate


def test_levels_of_detail_of_a_phantom_like_shape(caplog):
    # a capsule with a bump: not a sphere, so decimation really moves vertices
    m = trimesh.creation.capsule(height=60.0, radius=10.0, count=[64, 64])
    with quietly(caplog):
        (lod,) = levels_of_detail(m, [1500])
    assert abs(len(lod.faces) - 1500) <= 75
    assert lod.is_watertight


@pytest.mark.parametrize("bad", [[0], [-5], [12.5], [float("nan")]])
def test_levels_of_detail_bad_counts(bad, sphere):
    with pytest.raises(ValueError, match="face counts"):
        levels_of_detail(sphere, bad)


def test_levels_of_detail_needs_a_sequence(sphere):
    with pytest.raises(TypeError, match="sequence"):
        levels_of_detail(sphere, 100)


@pytest.mark.slow
def test_decimated_marching_cubes_mesh_stays_closed_without_slivers():
    # Decimation leaves sub-micron triangles that dropping (and refilling) could not remove: they are collapsed.
    from drrreg.synthetic import phantom_ct, target_model

    ct = phantom_ct("humerus", spacing_mm=1.5, seed=0, other_bone=False, n_ribs=0)
    _, mesh = target_model(ct, spacing_mm=1.5)
    lod = levels_of_detail(mesh, [40000])[0]
    assert lod.is_watertight and len(lod.faces) <= 40000
    assert validate_mesh(lod) is not None


# --------------------------------------------------------------------------
# faceting
# --------------------------------------------------------------------------
OPENSIM_HUMERUS = "/work/shared/data/opensim/humerus_rv.stl"


def _surface_distances(points, mesh, candidates=12):
    """Distances from points to a mesh's surface (exact point-triangle distances to the nearest faces)."""
    from scipy.spatial import cKDTree

    triangles = np.asarray(mesh.triangles)
    _, nearest = cKDTree(triangles.mean(axis=1)).query(points, k=candidates)
    closest = trimesh.triangles.closest_point(triangles[nearest.ravel()], np.repeat(points, candidates, axis=0))
    return np.linalg.norm(closest - np.repeat(points, candidates, axis=0), axis=1).reshape(-1, candidates).min(axis=1)


def test_facet_deviation_is_the_gap_between_facets_and_the_smooth_surface():
    radius = 20.0
    for level in (1, 2, 3):
        ico = trimesh.creation.icosphere(subdivisions=level, radius=radius)
        ends = ico.vertices[ico.edges_unique]
        gap = radius - np.linalg.norm(ends.mean(axis=1), axis=1)  # the sphere's height above each edge's middle
        # the arc turning by the dihedral angle over the edge's length: sqrt(3) below the sphere's over its faces'
        assert facet_deviation_mm(ico) == pytest.approx(gap.max() / np.sqrt(3), rel=0.15), level


@pytest.fixture(scope="module")
def coarse_humerus():
    """The OpenSim humerus as published (676 faces) where present, else the bundled one decimated to 676 faces."""
    import os

    if os.path.isfile(OPENSIM_HUMERUS):
        return load_mesh(OPENSIM_HUMERUS)
    from drrreg.phantoms import phantom_path

    return levels_of_detail(load_mesh(phantom_path("humerus")), [676])[0]


def test_subdivision_approaches_the_smooth_limit_closed_and_of_the_same_volume(coarse_humerus):
    import os

    limit = smooth_subdivide(coarse_humerus, 2)  # within a few % of Loop's limit surface
    loop = smooth_subdivide(coarse_humerus, 1)
    assert len(loop.faces) == 4 * len(coarse_humerus.faces) and loop.is_watertight
    off_raw = np.sqrt(np.mean(_surface_distances(limit.vertices, coarse_humerus) ** 2))
    assert np.sqrt(np.mean(_surface_distances(limit.vertices, loop) ** 2)) < 0.3 * off_raw
    assert facet_deviation_mm(limit) < 0.2 * facet_deviation_mm(coarse_humerus)
    # Loop shrinks the convex parts: 7% of the OpenSim humerus, 24% of the sliver-rich decimated phantom ...
    assert limit.volume == pytest.approx(coarse_humerus.volume, rel=0.1 if os.path.isfile(OPENSIM_HUMERUS) else 0.3)
    assert limit.volume < coarse_humerus.volume
    kept = smooth_subdivide(coarse_humerus, 2, keep_volume=True)
    assert kept.volume == pytest.approx(coarse_humerus.volume, rel=1e-3)  # ... which keep_volume gives back
    assert kept.is_watertight and facet_deviation_mm(kept) < 0.2 * facet_deviation_mm(coarse_humerus)
    with pytest.raises(ValueError, match="whole number >= 1"):
        smooth_subdivide(coarse_humerus, 0)


def test_the_opensim_humerus_is_coarse_at_a_fluoroscope_s_pixels_and_its_smooth_twin_is_not():
    import os

    if not os.path.isfile(OPENSIM_HUMERUS):
        pytest.skip(f"{OPENSIM_HUMERUS} absent (the shared OpenSim meshes)")
    raw = load_mesh(OPENSIM_HUMERUS)
    px_per_mm = 1000 / 700 / 0.5  # 0.5 mm pixels, magnification 1.43
    assert facet_deviation_mm(raw) * px_per_mm > 2.0
    assert facet_deviation_mm(smooth_subdivide(raw, 2)) * px_per_mm < 0.2


def test_registration_warns_about_a_coarse_mesh_once_naming_it(renderer, caplog, tmp_path):
    from drrreg.fluoroscope import single_plane
    from drrreg.registration import RegistrationSettings, register
    from drrreg.targets import make_target

    views = single_plane(1000.0, 700.0, 0.25, (64, 64))  # 5.7 px per mm at the isocentre
    settings = RegistrationSettings(global_algorithm=None, local_max_evals=2, coarse_size_px=64, restarts=0)
    for level, warned in ((1, True), (4, False)):
        trimesh.creation.icosphere(subdivisions=level, radius=4.0).export(tmp_path / f"ico{level}.stl")
        ball = load_mesh(tmp_path / f"ico{level}.stl")
        target = {"A": make_target((64, 64), mask=renderer.render(views["A"], ball, np.eye(4), "silhouette"))}
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="drrreg.registration"):
            for _ in range(2):
                register(ball, views, target, np.eye(4), settings=settings, renderer=renderer)
        faceted = [r.getMessage() for r in caplog.records if "faceted coarsely" in r.getMessage()]
        assert len(faceted) == (1 if warned else 0), faceted
        if warned:
            assert f"mesh 'ico{level}.stl' ({len(ball.faces)} faces)" in faceted[0]
            assert "px at the bone" in faceted[0] and "--subdivide" in faceted[0]


def test_cli_subdivides_a_mesh_file(coarse_humerus, tmp_path, capsys):
    from drrreg.cli import main

    coarse_humerus.export(tmp_path / "coarse.stl")
    assert main(["mesh", str(tmp_path / "coarse.stl"), "--subdivide", "1", "--out", str(tmp_path / "smooth.stl")]) == 0
    smooth = load_mesh(tmp_path / "smooth.stl")
    assert len(smooth.faces) == 4 * len(coarse_humerus.faces) and smooth.is_watertight
    assert "facets off a smooth surface by" in capsys.readouterr().out
    assert main(["mesh", str(tmp_path / "coarse.stl"), "--out", str(tmp_path / "x.stl")]) == 2
    assert "give --subdivide N" in capsys.readouterr().err
