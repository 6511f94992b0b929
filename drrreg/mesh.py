"""Bone meshes: loading, validation, repair, centroid and levels of detail.

Meshes are `trimesh.Trimesh` objects with coordinates in mm.  Registration
needs more of a mesh than display does: silhouettes only need the triangles to
cover the bone, but path-length (DRR-like) images integrate the thickness of
the bone along each ray, which is only defined for a *closed* (watertight),
consistently wound surface whose normals face outward.  `validate_mesh` checks
exactly that and, with ``repair=True``, fixes what it can.

Formats
-------
STL, PLY, OBJ
    Read by trimesh; duplicate vertices are merged (STL stores every triangle
    with its own three vertices).
VTP
    VTK XML PolyData, the geometry format of OpenSim models, read by a small
    parser of this module: ``format="ascii"``, ``"binary"`` (base64, with a
    ``UInt32`` or ``UInt64`` header, optionally ``vtkZLibDataCompressor``
    compressed) and ``"appended"`` (``<AppendedData encoding="raw"`` or
    ``"base64">``).  Points and Polys are read (polygons are triangulated as
    fans) and so are triangle Strips; Verts and Lines carry no surface and are
    ignored.
"""

from __future__ import annotations

import base64
import binascii
import logging
import os
import xml.etree.ElementTree as ET
import zlib
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import trimesh

from .checks import plain
from .errors import InputError

__all__ = [
    "MeshError",
    "SUPPORTED_EXTENSIONS",
    "UNITS_MM",
    "load_mesh",
    "read_vtp",
    "validate_mesh",
    "mesh_centroid",
    "levels_of_detail",
    "facet_deviation_mm",
    "smooth_subdivide",
]

#: File extensions `load_mesh` reads.
SUPPORTED_EXTENSIONS = (".stl", ".ply", ".obj", ".vtp")

#: Unit names accepted as `load_mesh`'s ``scale``: millimetres per unit.
UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}

logger = logging.getLogger(__name__)


class MeshError(ValueError):
    """A mesh that cannot be used: empty, non-finite, or with degenerate faces."""


# --------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------


def _scale_factor(scale) -> float:
    if isinstance(scale, str):
        key = scale.strip().lower()
        if key not in UNITS_MM:
            raise ValueError(
                f"unknown unit {plain(scale)} for scale: use one of {sorted(UNITS_MM)} "
                "(the unit the file's coordinates are in) or a number of mm per file unit"
            )
        return UNITS_MM[key]
    try:
        factor = float(scale)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"scale must be a positive number or a unit name {sorted(UNITS_MM)}, "
                         f"got {plain(scale)}") from None
    if not np.isfinite(factor) or factor <= 0:
        raise ValueError(
            f"scale must be a positive finite number, got {plain(scale)} "
            "(a negative scale would mirror the bone; mirror it explicitly if you mean to)"
        )
    return factor


def load_mesh(path, scale=1.0, repair: bool = False) -> trimesh.Trimesh:
    """Read a triangle mesh from a file and validate it.

    Parameters
    ----------
    path : str or path-like
        An ``.stl``, ``.ply``, ``.obj`` or ``.vtp`` (VTK XML PolyData) file.
    scale : float or {"mm", "cm", "m"}
        Factor applied to the file's coordinates to get mm (e.g. 1000 for a
        mesh in metres, as OpenSim's), or the name of the file's unit.
    repair : bool
        Passed to `validate_mesh`: remove degenerate faces, fill holes and fix
        the winding instead of raising or warning.

    Returns
    -------
    mesh : trimesh.Trimesh
        Coordinates in mm, duplicate vertices merged.

    Raises
    ------
    FileNotFoundError
        If `path` does not exist.
    ValueError
        If the extension is not supported or the file cannot be parsed.
    MeshError
        If the mesh is empty, has non-finite vertices or (without `repair`)
        degenerate faces; see `validate_mesh`.
    """
    path = Path(os.fspath(path))
    factor = _scale_factor(scale)
    if not path.is_file():
        if path.exists():
            raise ValueError(f"mesh path {str(path)!r} is not a file")
        raise FileNotFoundError(f"mesh file not found: {str(path)!r}")
    ext = path.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise ValueError(
            f"unsupported mesh format {path.suffix!r} of {str(path)!r}: "
            f"supported extensions are {', '.join(SUPPORTED_EXTENSIONS)}"
        )
    if ext == ".vtp":
        try:
            vertices, faces = read_vtp(path)
        except _VtpError as exc:
            raise ValueError(f"cannot read VTK PolyData file {str(path)!r}: {exc}") from None
        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    else:
        if ext == ".stl":
            _check_stl(path)
        try:
            loaded = trimesh.load(str(path), force="mesh", process=False)
        except Exception as exc:  # trimesh raises many types on corrupt input
            raise ValueError(f"cannot read mesh file {str(path)!r}: {type(exc).__name__}: {exc}") from None
        if not isinstance(loaded, trimesh.Trimesh):
            raise ValueError(
                f"cannot read mesh file {str(path)!r}: it holds no triangle mesh "
                f"(trimesh returned a {type(loaded).__name__})"
            )
        mesh = loaded
    vertices = np.asarray(mesh.vertices, dtype=float)
    if len(vertices) and np.all(np.isfinite(vertices)):
        # Merge after the finiteness check: trimesh's merge drops NaN vertices silently.
        mesh.merge_vertices(merge_tex=True, merge_norm=True)
    if factor != 1.0:
        mesh.vertices = np.asarray(mesh.vertices, dtype=float) * factor
    return validate_mesh(mesh, name=str(path), repair=repair)


def _check_stl(path: Path) -> None:
    """Refuse a file that is neither a whole binary STL nor ASCII STL text, before trimesh guesses at it.

    (On anything that is not a binary STL trimesh falls back to decoding text,
    whose errors, e.g. a missing ``charset_normalizer``, say nothing about the file.)
    """
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(84)
        if size >= 84 and 84 + 50 * int.from_bytes(head[80:84], "little") == size:
            return  # a binary STL: an 80-byte header, a triangle count, 50 bytes a triangle
        text = head + fh.read() if head.lstrip().lower().startswith(b"solid") else b""
    what = f"{str(path)!r} is not a valid STL file"
    if size == 0:
        raise InputError(f"{what}: it is empty (0 bytes); export the mesh again")
    if text:
        try:
            text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise InputError(f"{what}: it starts as ASCII STL ('solid') but byte {exc.start} (0x{text[exc.start]:02x}) "
                             "is not UTF-8 text (binary data, or a name in another encoding); export the mesh again"
                             ) from None
        if b"endsolid" not in text.lower():
            raise InputError(f"{what}: the ASCII STL has no 'endsolid' line (a truncated file?); export the mesh again")
        return
    count = int.from_bytes(head[80:84], "little") if size >= 84 else None
    said = (f"its header says {count} triangles ({84 + 50 * count} bytes) but it has {size} bytes (truncated?)"
            if count is not None else f"it has only {size} bytes, less than a binary STL's 84-byte header")
    raise InputError(f"{what}: neither ASCII STL text ('solid ... endsolid') nor a whole binary STL: {said}; "
                     "export the mesh again")


# --------------------------------------------------------------------------
# VTK XML PolyData
# --------------------------------------------------------------------------


class _VtpError(ValueError):
    pass


_VTK_DTYPES = {
    "Int8": "i1",
    "UInt8": "u1",
    "Int16": "i2",
    "UInt16": "u2",
    "Int32": "i4",
    "UInt32": "u4",
    "Int64": "i8",
    "UInt64": "u8",
    "Float32": "f4",
    "Float64": "f8",
}


def _b64_chars(nbytes: int) -> int:
    """Length of the base64 text of `nbytes` bytes (with padding)."""
    return 4 * (-(-int(nbytes) // 3))


def _b64decode(text: str) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise _VtpError(f"invalid base64 data ({exc})") from None


class _Encoding:
    """How the DataArrays of one file are stored."""

    def __init__(self, root: ET.Element, appended: bytes | None):
        order = root.get("byte_order", "LittleEndian")
        if order not in ("LittleEndian", "BigEndian"):
            raise _VtpError(f"unknown byte_order {order!r}")
        self.order = "<" if order == "LittleEndian" else ">"
        header_type = root.get("header_type", "UInt32")
        if header_type not in ("UInt32", "UInt64"):
            raise _VtpError(f"header_type must be UInt32 or UInt64, got {header_type!r}")
        self.header = np.dtype(self.order + _VTK_DTYPES[header_type])
        compressor = root.get("compressor")
        if compressor not in (None, "", "vtkZLibDataCompressor"):
            raise _VtpError(
                f"compressor {compressor!r} is not supported (only vtkZLibDataCompressor); "
                "re-save the file uncompressed or with zlib compression"
            )
        self.compressed = bool(compressor)
        self.appended = appended
        self.appended_encoding = None
        if appended is not None:
            node = root.find("AppendedData")
            self.appended_encoding = node.get("encoding", "raw") if node is not None else "raw"
            if self.appended_encoding not in ("raw", "base64"):
                raise _VtpError(f"AppendedData encoding must be 'raw' or 'base64', got {self.appended_encoding!r}")

    # -- header arithmetic ---------------------------------------------------
    def _ints(self, raw: bytes, count: int) -> np.ndarray:
        size = self.header.itemsize * count
        if len(raw) < size:
            raise _VtpError("truncated binary data header")
        return np.frombuffer(raw[:size], dtype=self.header).astype(np.int64)

    def _blocks(self, header: np.ndarray, payload: bytes) -> bytes:
        nblocks, block_size, last_size = (int(v) for v in header[:3])
        sizes = header[3 : 3 + nblocks]
        if np.any(sizes < 0) or int(sizes.sum()) > len(payload):
            raise _VtpError("truncated compressed data")
        out = []
        start = 0
        for k, size in enumerate(sizes):
            try:
                block = zlib.decompress(payload[start : start + int(size)])
            except zlib.error as exc:
                raise _VtpError(f"corrupt zlib block ({exc})") from None
            expected = last_size if (k == nblocks - 1 and last_size) else block_size
            if len(block) != expected:
                raise _VtpError(f"zlib block {k} holds {len(block)} bytes, its header says {expected}")
            out.append(block)
            start += int(size)
        return b"".join(out)

    # -- raw bytes (appended raw) ----------------------------------------------
    def _from_raw(self, raw: bytes) -> bytes:
        h = self.header.itemsize
        if self.compressed:
            nblocks = int(self._ints(raw, 1)[0])
            header = self._ints(raw, 3 + nblocks)
            return self._blocks(header, raw[(3 + nblocks) * h :])
        nbytes = int(self._ints(raw, 1)[0])
        if len(raw) < h + nbytes:
            raise _VtpError("truncated binary data")
        return raw[h : h + nbytes]

    # -- base64 text (inline binary, appended base64) ---------------------------
    def _split_b64(self, text: str, nhead: int, payload_bytes) -> tuple[bytes, bytes]:
        """Header bytes and payload bytes of base64 `text`.

        VTK encodes the header and the payload separately (the header's text
        then ends in ``=`` padding unless its length is a multiple of 3); some
        writers encode them together.  Both are accepted.  `payload_bytes`
        maps the header to the payload's length in bytes.
        """
        nchars = _b64_chars(nhead)
        head = _b64decode(text[:nchars])
        if len(head) == nhead:  # separately encoded (or aligned, which reads the same)
            n = payload_bytes(head)
            payload = _b64decode(text[nchars : nchars + _b64_chars(n)])
        else:  # jointly encoded: decode header and payload as one stream
            n = payload_bytes(head[:nhead])
            joint = _b64decode(text[: _b64_chars(nhead + n)])
            head, payload = joint[:nhead], joint[nhead:]
        if len(payload) < n:
            raise _VtpError("truncated base64 data")
        return head, payload[:n]

    def _from_b64(self, text: str) -> bytes:
        h = self.header.itemsize
        if self.compressed:
            nblocks = int(self._ints(_b64decode(text[: _b64_chars(h)]), 1)[0])
            nhead = (3 + nblocks) * h
            head, payload = self._split_b64(text, nhead, lambda b: int(self._ints(b, 3 + nblocks)[3:].sum()))
            return self._blocks(self._ints(head, 3 + nblocks), payload)
        _, payload = self._split_b64(text, h, lambda b: int(self._ints(b, 1)[0]))
        return payload

    # -- one DataArray -----------------------------------------------------------
    def array(self, elem: ET.Element, what: str) -> np.ndarray:
        vtk_type = elem.get("type")
        if vtk_type not in _VTK_DTYPES:
            raise _VtpError(f"{what} has unsupported type {vtk_type!r}")
        dtype = np.dtype(self.order + _VTK_DTYPES[vtk_type])
        fmt = elem.get("format", "ascii")
        # Only the element's own text: VTK may append <InformationKey> children.
        text = elem.text or ""
        if fmt == "ascii":
            tokens = text.split()
            try:
                values = np.array(tokens, dtype=np.float64 if dtype.kind == "f" else np.int64)
            except ValueError:
                raise _VtpError(f"{what} holds non-numeric ASCII values") from None
            return values
        if fmt == "binary":
            raw = self._from_b64("".join(text.split()))
        elif fmt == "appended":
            if self.appended is None:
                raise _VtpError(f"{what} is 'appended' but the file has no <AppendedData> section")
            try:
                offset = int(elem.get("offset", ""))
            except ValueError:
                raise _VtpError(f"{what} is 'appended' without a valid offset") from None
            if not 0 <= offset < len(self.appended):
                raise _VtpError(f"{what} has offset {offset} outside the appended data")
            if self.appended_encoding == "raw":
                raw = self._from_raw(self.appended[offset:])
            else:
                raw = self._from_b64(self.appended[offset:].decode("ascii", errors="replace"))
        else:
            raise _VtpError(f"{what} has unknown format {fmt!r}")
        if len(raw) % dtype.itemsize:
            raise _VtpError(f"{what} holds {len(raw)} bytes, not a whole number of {vtk_type} values")
        return np.frombuffer(raw, dtype=dtype).astype(np.float64 if dtype.kind == "f" else np.int64)


def _split_appended(data: bytes) -> tuple[bytes, bytes | None]:
    """XML text without the appended payload (which may be raw binary), and the payload."""
    start = data.find(b"<AppendedData")
    if start < 0:
        return data, None
    tag_end = data.find(b">", start)
    end = data.rfind(b"</AppendedData>")
    if tag_end < 0 or end < tag_end:
        raise _VtpError("unterminated <AppendedData> section")
    underscore = data.find(b"_", tag_end, end)
    if underscore < 0:
        raise _VtpError("<AppendedData> must start with '_'")
    payload = data[underscore + 1 : end]
    return data[: tag_end + 1] + data[end:], payload


def _cells(section: ET.Element | None, enc: _Encoding, what: str, npoints: int):
    """Connectivity and per-cell vertex counts of a Polys or Strips section."""
    if section is None:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    arrays = {a.get("Name"): a for a in section.findall("DataArray")}
    if "connectivity" not in arrays or "offsets" not in arrays:
        raise _VtpError(f"{what} needs DataArrays named 'connectivity' and 'offsets'")
    conn = enc.array(arrays["connectivity"], f"{what} connectivity")
    offsets = enc.array(arrays["offsets"], f"{what} offsets")
    if len(offsets) and offsets[0] == 0:
        offsets = offsets[1:]  # the newer layout with a leading zero
    ends = offsets
    if len(ends) == 0:
        if len(conn):
            raise _VtpError(f"{what} has connectivity but no offsets")
        return conn, ends
    if np.any(np.diff(ends) < 0) or ends[-1] != len(conn):
        raise _VtpError(f"{what} offsets must increase and end at the connectivity length {len(conn)}")
    if len(conn) and (conn.min() < 0 or conn.max() >= npoints):
        raise _VtpError(f"{what} refers to points outside 0..{npoints - 1}")
    counts = np.diff(np.concatenate([[0], ends]))
    return conn, counts


def _fans(conn: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Triangulate polygons (vertex lists back to back) as fans from their first vertex."""
    if np.any(counts < 3):
        raise _VtpError(f"{int(np.sum(counts < 3))} polygons have fewer than 3 points")
    starts = np.cumsum(counts) - counts
    ntri = counts - 2
    cell = np.repeat(np.arange(len(counts)), ntri)
    k = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri)
    s = starts[cell]
    return np.column_stack([conn[s], conn[s + k + 1], conn[s + k + 2]])


def _strips(conn: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Triangulate triangle strips, flipping every other triangle to keep the winding."""
    if np.any(counts < 3):
        raise _VtpError(f"{int(np.sum(counts < 3))} triangle strips have fewer than 3 points")
    starts = np.cumsum(counts) - counts
    ntri = counts - 2
    cell = np.repeat(np.arange(len(counts)), ntri)
    k = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri)
    i = starts[cell] + k
    odd = (k % 2).astype(bool)
    a = np.where(odd, conn[i + 1], conn[i])
    b = np.where(odd, conn[i], conn[i + 1])
    return np.column_stack([a, b, conn[i + 2]])


def read_vtp(path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) and triangles (M, 3) of a VTK XML PolyData file.

    All Pieces are concatenated.  Use `load_mesh` for a validated mesh.

    Raises
    ------
    ValueError
        If the file is not PolyData or cannot be decoded.
    """
    data = Path(path).read_bytes()
    xml, appended = _split_appended(data)
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise _VtpError(f"not valid XML ({exc})") from None
    if root.tag != "VTKFile" or root.get("type") != "PolyData":
        raise _VtpError(f"not a VTK PolyData file (root <{root.tag} type={root.get('type')!r}>)")
    enc = _Encoding(root, appended)
    polydata = root.find("PolyData")
    if polydata is None:
        raise _VtpError("missing <PolyData> element")
    all_vertices, all_faces, base = [], [], 0
    for p, piece in enumerate(polydata.findall("Piece")):
        try:
            npoints = int(piece.get("NumberOfPoints", "0"))
        except ValueError:
            raise _VtpError(f"piece {p} has an invalid NumberOfPoints") from None
        points = piece.find("Points/DataArray")
        if points is None:
            if npoints:
                raise _VtpError(f"piece {p} has no <Points> DataArray")
            continue
        ncomp = int(points.get("NumberOfComponents", "3"))
        xyz = enc.array(points, f"piece {p} Points")
        if ncomp != 3 or len(xyz) != 3 * npoints:
            raise _VtpError(
                f"piece {p} Points must hold NumberOfPoints={npoints} 3-component points, "
                f"got {len(xyz)} values with {ncomp} components"
            )
        faces = [
            _fans(*_cells(piece.find("Polys"), enc, f"piece {p} Polys", npoints)),
            _strips(*_cells(piece.find("Strips"), enc, f"piece {p} Strips", npoints)),
        ]
        all_vertices.append(xyz.reshape(-1, 3))
        all_faces.extend(f + base for f in faces)
        base += npoints
    vertices = np.concatenate(all_vertices) if all_vertices else np.zeros((0, 3))
    faces = np.concatenate(all_faces).astype(np.int64) if all_faces else np.zeros((0, 3), np.int64)
    return vertices, faces.reshape(-1, 3)


# --------------------------------------------------------------------------
# validation and repair
# --------------------------------------------------------------------------


def _degenerate_faces(mesh: trimesh.Trimesh) -> np.ndarray:
    """Mask of faces with a repeated vertex index or (numerically) zero area."""
    f = np.asarray(mesh.faces)
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    tri = np.asarray(mesh.vertices, dtype=float)[f]
    double_area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    extent = float(np.ptp(mesh.vertices, axis=0).max()) if len(mesh.vertices) else 0.0
    return repeated | (double_area <= 1e-12 * max(extent, 1e-300) ** 2)


def _open_edge_count(mesh: trimesh.Trimesh) -> int:
    """Edges not shared by exactly two faces (boundary or non-manifold)."""
    _, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    return int(np.sum(counts != 2))


def _drop_faces(mesh: trimesh.Trimesh, keep: np.ndarray) -> None:
    mesh.update_faces(keep)
    mesh.remove_unreferenced_vertices()


def _collapse_faces(mesh: trimesh.Trimesh, collapse: np.ndarray) -> None:
    """Merge each masked face's vertices into their centroid, and drop the faces that leaves degenerate.

    Dropping a sliver would open a hole that `trimesh.repair.fill_holes` fills
    with the same sliver; collapsing it to a point keeps the surface closed.
    """
    faces = np.asarray(mesh.faces)
    n = len(mesh.vertices)
    ends = faces[collapse][:, [0, 1, 1, 2]].reshape(-1, 2)
    graph = scipy.sparse.coo_matrix((np.ones(len(ends)), (ends[:, 0], ends[:, 1])), shape=(n, n))
    count, group = scipy.sparse.csgraph.connected_components(graph, directed=False)
    first = np.full(count, n)
    np.minimum.at(first, group, np.arange(n))
    size = np.bincount(group, minlength=count)
    vertices = np.asarray(mesh.vertices, dtype=float)
    centroid = np.stack([np.bincount(group, vertices[:, a], count) for a in range(3)], axis=1) / size[:, None]
    vertices = vertices.copy()
    vertices[first] = centroid
    mesh.vertices = vertices
    mesh.faces = first[group][faces]
    _drop_faces(mesh, ~_degenerate_faces(mesh) & mesh.unique_faces())


def validate_mesh(mesh, name: str = "mesh", repair: bool = False) -> trimesh.Trimesh:
    """Check that a mesh can be rendered as a solid bone, optionally repairing it.

    Checks, in order: not empty; finite vertices; no degenerate faces (a
    repeated vertex or zero area); watertight; outward normals (positive
    volume).  With ``repair=True`` a copy is repaired first: vertices merged,
    degenerate and duplicate faces removed, holes filled, winding made
    consistent and normals turned outward (trimesh.repair).

    Parameters
    ----------
    mesh : trimesh.Trimesh
    name : str
        What to call the mesh in messages (e.g. its file name).
    repair : bool
        Repair instead of raising on degenerate faces and of warning on holes
        or inverted normals.  The input mesh is never modified.

    Returns
    -------
    mesh : trimesh.Trimesh
        `mesh` itself when ``repair=False``, else a repaired copy.

    Raises
    ------
    MeshError
        Empty mesh, NaN/inf vertices, faces indexing missing vertices, or
        (without `repair`) degenerate faces.

    Notes
    -----
    Logs a warning (logger ``drrreg.mesh``) where the mesh is not watertight
    (after repair, if requested), its winding is inconsistent, or its normals
    face inward and `repair` is False: it can be used, with care.
    """
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(
            f"{name} must be a trimesh.Trimesh, got {type(mesh).__name__} "
            "(load files with drrreg.mesh.load_mesh, which concatenates scenes)"
        )
    nv, nf = len(mesh.vertices), len(mesh.faces)
    if nv == 0 or nf == 0:
        raise MeshError(f"{name} is empty: it has {nv} vertices and {nf} faces")
    vertices = np.asarray(mesh.vertices, dtype=float)
    bad = ~np.all(np.isfinite(vertices), axis=1)
    if bad.any():
        raise MeshError(
            f"{name} has {int(bad.sum())} of {nv} vertices with NaN or infinite coordinates; "
            "fix the export (or drop those vertices and their faces) before using it"
        )
    faces = np.asarray(mesh.faces)
    if faces.min() < 0 or faces.max() >= nv:
        raise MeshError(f"{name} has faces that refer to vertices outside 0..{nv - 1}")

    if repair:
        mesh = mesh.copy()
        mesh.merge_vertices(merge_tex=True, merge_norm=True)
    degenerate = _degenerate_faces(mesh)
    if degenerate.any():
        if not repair:
            raise MeshError(
                f"{name} has {int(degenerate.sum())} degenerate faces (zero area or a repeated "
                f"vertex) out of {len(mesh.faces)}; pass repair=True to remove them"
            )
        _drop_faces(mesh, ~degenerate)
        if len(mesh.faces) == 0:
            raise MeshError(f"{name} has only degenerate faces")

    if repair:
        _drop_faces(mesh, mesh.unique_faces())
        if not mesh.is_watertight:
            trimesh.repair.fill_holes(mesh)
            still = _degenerate_faces(mesh)
            if still.any():
                _drop_faces(mesh, ~still)
        trimesh.repair.fix_normals(mesh, multibody=True)

    if not mesh.is_watertight:
        logger.warning(
            f"{name} is not watertight ({_open_edge_count(mesh)} boundary or non-manifold edges"
            f"{' left after repair' if repair else ''}): silhouettes are fine, but path-length "
            "(DRR-like) images and volume-based centroids will be wrong"
            + ("; fill the holes in a mesh editor" if repair else "; pass repair=True to fill holes")
        )
    elif not mesh.is_winding_consistent:
        logger.warning(f"{name} has inconsistently wound faces: some normals point inward; pass repair=True")
    elif mesh.volume < 0:
        if repair:
            mesh.invert()
        else:
            logger.warning(
                f"{name} is inside out (normals face inward, volume {mesh.volume:.6g} < 0): "
                "back-face culling and path-length images will be wrong; pass repair=True to invert it"
            )
    return mesh


def mesh_centroid(mesh: trimesh.Trimesh) -> np.ndarray:
    """Default rotation pivot of a mesh, mm.

    The volume centroid (centre of mass at uniform density) of a watertight,
    consistently wound mesh; otherwise the area-weighted centroid of its
    triangles, which does not need a closed surface.

    Returns
    -------
    centroid : ndarray, shape (3,), float64
    """
    if len(mesh.faces) == 0:
        raise MeshError("cannot take the centroid of a mesh without faces")
    if mesh.is_watertight and mesh.is_winding_consistent and abs(mesh.volume) > 0:
        return np.asarray(mesh.center_mass, dtype=float).copy()
    area = np.asarray(mesh.area_faces, dtype=float)
    if area.sum() <= 0:
        return np.asarray(mesh.vertices, dtype=float).mean(axis=0)
    return (np.asarray(mesh.triangles_center, dtype=float) * area[:, None]).sum(axis=0) / area.sum()


# --------------------------------------------------------------------------
# levels of detail
# --------------------------------------------------------------------------


def levels_of_detail(mesh: trimesh.Trimesh, face_counts, name: str = "mesh") -> list[trimesh.Trimesh]:
    """Quadric-decimated versions of a mesh, one per target face count.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The full-resolution mesh (ideally validated).
    face_counts : sequence of int
        Target numbers of faces, in any order.  A target at or above the
        mesh's face count returns `mesh` itself.
    name : str
        What to call the mesh in warnings.

    Returns
    -------
    meshes : list of trimesh.Trimesh
        In the order of `face_counts`.  Each decimated mesh is cleaned
        (degenerate/duplicate faces removed) and checked with `validate_mesh`.

    Notes
    -----
    Logs a warning (logger ``drrreg.mesh``) where decimating a watertight
    mesh opened it (after an attempt to fill the holes), or another
    `validate_mesh` warning.
    """
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"{name} must be a trimesh.Trimesh, got {type(mesh).__name__}")
    if np.ndim(face_counts) != 1:
        raise TypeError(f"face_counts must be a sequence of face counts, e.g. [5000, 20000], got {plain(face_counts)}")
    closed = mesh.is_watertight
    out = []
    for count in face_counts:
        if not np.isfinite(float(count)) or int(count) != count or count < 4:
            raise ValueError(f"face counts must be whole numbers >= 4, got {plain(count)}")
        count = int(count)
        if count >= len(mesh.faces):
            out.append(mesh)
            continue
        lod = mesh.simplify_quadric_decimation(face_count=count)
        degenerate = _degenerate_faces(lod)
        if degenerate.any():
            _collapse_faces(lod, degenerate)
        keep = lod.unique_faces()
        if not keep.all():
            _drop_faces(lod, keep)
        if closed and not lod.is_watertight:
            trimesh.repair.fill_holes(lod)
            trimesh.repair.fix_winding(lod)
        out.append(validate_mesh(lod, name=f"{name} decimated to {count} faces"))
    return out


# --------------------------------------------------------------------------
# offset surfaces
# --------------------------------------------------------------------------


def offset_surface(mesh: trimesh.Trimesh, distance_mm: float, smoothing_iterations: int = 10) -> trimesh.Trimesh:
    """The surface moved along its normals by `distance_mm` (negative: inward), same topology.

    Vertex normals are smoothed first (Laplacian averaging over neighbours,
    `smoothing_iterations` times) so that sharp creases of a coarse mesh do
    not fold the offset surface.  The result is watertight when `mesh` is,
    and is wound the same way; where the bone is thinner than
    ``2 |distance_mm|`` it folds through itself, so keep `distance_mm` below
    the half-thickness of the bone's thinnest part that matters.
    """
    if not np.isfinite(distance_mm):
        raise ValueError(f"distance_mm must be finite, got {plain(distance_mm)}")
    normals = np.asarray(mesh.vertex_normals, dtype=float).copy()
    edges = np.asarray(mesh.edges_unique)
    n = len(mesh.vertices)
    # each vertex and its neighbours, equally weighted
    adjacency = scipy.sparse.coo_matrix((np.ones(2 * len(edges) + n), (np.r_[edges[:, 0], edges[:, 1], np.arange(n)],
                                         np.r_[edges[:, 1], edges[:, 0], np.arange(n)])), shape=(n, n)).tocsr()
    for _ in range(int(smoothing_iterations)):
        normals = adjacency @ normals
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return trimesh.Trimesh(mesh.vertices + distance_mm * normals, mesh.faces.copy(), process=False)


# --------------------------------------------------------------------------
# faceting: coarse meshes of smooth bones
# --------------------------------------------------------------------------
#: Percentile of the edges' sagittas that `facet_deviation_mm` reports (a few sharp ridges are bone, not facets).
FACET_PERCENTILE = 90.0


def facet_deviation_mm(mesh: trimesh.Trimesh) -> float:
    """How far a smooth surface through the vertices departs from the facets, mm.

    Each edge of length ``L`` between faces whose normals turn by the
    dihedral angle ``theta`` is taken as the chord of an arc that turns by
    ``theta`` over its length, whose sagitta (the gap between chord and arc)
    is ``L theta / 8``; this returns the `FACET_PERCENTILE` percentile over
    the edges.  (For equilateral faces the arc through the vertices turns by
    ``theta`` over the ``L / sqrt(3)`` between the faces' centres and bulges
    ``sqrt(3)`` times more; measured over the edge's own length the estimate
    stays sound on the slivers of decimated meshes.)  A silhouette outline
    runs along such edges, so this is about how far (mm at the bone) a
    coarse mesh's outline is off the smooth bone's: multiply by the pixels
    per mm at the bone for the outline error in pixels.  The 676-face
    OpenSim humerus gives 0.78 mm, its Loop-subdivided twins 0.044 (10k
    faces) and 0.011 mm (43k); the bundled humerus decimated to 3000 faces
    0.22 mm.

    Examples
    --------
    >>> sphere = trimesh.creation.icosphere(subdivisions=1, radius=20.0)
    >>> finer = trimesh.creation.icosphere(subdivisions=4, radius=20.0)
    >>> bool(facet_deviation_mm(sphere) > 20 * facet_deviation_mm(finer))
    True
    """
    if len(mesh.face_adjacency) == 0:
        return 0.0
    ends = np.asarray(mesh.vertices)[np.asarray(mesh.face_adjacency_edges)]
    length = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1)
    return float(np.percentile(length * np.asarray(mesh.face_adjacency_angles) / 8.0, FACET_PERCENTILE))


def smooth_subdivide(mesh: trimesh.Trimesh, iterations: int = 2, keep_volume: bool = False,
                     name: str = "mesh") -> trimesh.Trimesh:
    """A faceted mesh made smooth: Loop subdivision, each iteration 4x the faces.

    The surface approaches Loop's smooth limit surface (two iterations are
    within about 5% of it).  Loop's vertices move off the facets, inward
    where the surface is convex, so the volume shrinks (7% for the 676-face
    OpenSim humerus, 13% for a 20-face icosahedron).  With `keep_volume` the
    result is then moved along its vertex normals by the one offset that
    gives back the input's volume (0.3 mm for that humerus): for a coarse
    mesh whose vertices were sampled on the bone, which bulges out of the
    facets between them.  Where the images are of Loop's surface (the
    OpenSim meshes' smooth twins) that offset costs accuracy:
    ``benchmarks/faceted_mesh.py`` measures both.  A watertight mesh stays
    watertight.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    iterations : int
        Number of subdivisions, >= 1 (faces x 4 each).
    keep_volume : bool
        Restore the input's volume (watertight meshes), or keep Loop's surface as it is.
    name : str
        What to call the mesh in messages.

    Returns
    -------
    trimesh.Trimesh

    Examples
    --------
    >>> coarse = trimesh.creation.icosphere(subdivisions=1, radius=20.0)
    >>> smooth = smooth_subdivide(coarse, 2)
    >>> len(smooth.faces), bool(facet_deviation_mm(smooth) < facet_deviation_mm(coarse) / 3)
    (1280, True)
    >>> round(float(smooth_subdivide(coarse, 2, keep_volume=True).volume / coarse.volume), 4)
    1.0
    """
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
        raise ValueError(f"iterations must be a whole number >= 1, got {plain(iterations)}")
    if len(mesh.faces) * 4 ** int(iterations) > 5_000_000:
        raise ValueError(f"{name}: {len(mesh.faces)} faces subdivided {iterations} times would make "
                         f"{len(mesh.faces) * 4 ** int(iterations)} faces; subdivide fewer times")
    smooth = mesh.subdivide_loop(iterations=int(iterations))
    if mesh.is_watertight and not smooth.is_watertight:
        raise MeshError(f"{name}: Loop subdivision opened the surface (a non-manifold edge?): repair the mesh first")
    if keep_volume and mesh.is_watertight and mesh.volume > 0:
        for _ in range(3):  # the volume is nearly linear in the offset (area x offset): a few steps are exact
            offset_mm = (mesh.volume - smooth.volume) / smooth.area
            smooth = trimesh.Trimesh(smooth.vertices + offset_mm * smooth.vertex_normals, smooth.faces, process=False)
    return smooth
