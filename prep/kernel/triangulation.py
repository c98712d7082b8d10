"""Copy B-rep faces' OCCT triangulations (Poly_Triangulation) into numpy, many faces at once.

In:  B-rep faces (TopoDS_Face), each carrying the triangulation BRepMesh (or the file) left
     on it.
Out: per face a `FaceTriangulation` (or None where the face has no triangulation, or one
     without triangles): nodes (n, 3) float64 mm in the face's own frame, the face's
     location as rotation (3, 3) and translation (3,) mm, triangles (m, 3) int64 zero-based,
     and where OCCT stores them (u, v) (n, 2) float64 surface parameters and unit normals
     (n, 3) float64 in the face's own frame.
Units: mm; (u, v) in the surface's own parameters.

Why not one Python call per node: on the samples that was ~10% of the conversion time, and
OCP 7.9.3 hands over no Poly_Triangulation array as a buffer (`InternalNodes()` and
`MapNodeArray()` give OCCT arrays read element by element). So the triangulations are
written at once by OCCT's binary BRep writer (BinTools, format version 4) into memory, and
only its triangulation section is read, with np.frombuffer. Measured on one sphere face of
50 420 nodes: the write takes 18 ms where reading the nodes alone one call each takes 230 ms.
OCCT's mesh writers do not fit, as this copy must give bit-identical doubles: OCP 7.9.3
binds no RWPly or RWObj, and glTF (RWGltf) and STL (StlAPI) store float32 positions by
their formats, STL without (u, v) or shared nodes.

The section's layout (established by experiment on OCCT 7.9.3; little-endian, unpadded):
"Triangulations <count>\\n", then per triangulation int32 nodes, int32 triangles, byte
has-uv, byte has-normals, float64 deflection, nodes (n, 3) float64, uv (n, 2) float64 when
present, triangles (m, 3) int32 one-based, normals (n, 3) float32 when present. Every count,
flag and the first and last node are checked against OCCT's own accessors; a mismatch
raises `LayoutError`, and `copy_triangulations` then copies node by node, with a warning.
"""

from __future__ import annotations

import io
import logging
import struct
from dataclasses import dataclass

import numpy as np

from OCP.BinTools import BinTools_FormatVersion, BinTools_ShapeSet
from OCP.BRep import BRep_Builder, BRep_Tool
from OCP.Standard import Standard_ConstructionError
from OCP.TopLoc import TopLoc_Location
from OCP.TopoDS import TopoDS_Face

log = logging.getLogger(__name__)

_SECTION = b"Triangulations "
_HEADER = struct.Struct("<iiBBd")  # nodes, triangles, has-uv, has-normals, deflection
# gp_Dir refuses a vector of norm <= gp::Resolution() (DBL_MIN).
_RESOLUTION = np.finfo(np.float64).tiny


class LayoutError(RuntimeError):
    """BinTools wrote a triangulation section unlike the layout this module reads."""


@dataclass(frozen=True, eq=False)
class FaceTriangulation:
    """One face's triangulation, as OCCT stores it (not yet oriented by the face).

    Attributes:
        nodes: (n, 3) float64 mm, the face's own frame; the part frame is
            `nodes @ rotation.T + translation`.
        rotation: (3, 3) float64, the linear part of the face's location.
        translation: (3,) float64 mm, the location's translation.
        triangles: (m, 3) int64, zero-based node indices in OCCT's winding, which a
            reversed face flips.
        uv: (n, 2) float64 surface parameters per node, or None where OCCT stores none.
        normals: (n, 3) float64 unit normals per node in the face's own frame, or None
            where OCCT stores none. OCCT keeps them as float32 and `Normal(i)` normalises
            them again in double; a stored zero normal (which `Normal(i)` refuses) is NaN.
    """

    nodes: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray | None
    normals: np.ndarray | None


def copy_triangulations(faces, fallback: bool = True) -> list[FaceTriangulation | None]:
    """Every face's triangulation, in the order of `faces`, copied in one BinTools write.

    With `fallback` (the default) an unexpected layout logs a warning and the faces are
    copied node by node instead (`copy_per_node`: identical values, 8-30x slower on the
    samples); without it, LayoutError is raised (tests use that to check the bulk path)."""
    located = [_located(f) for f in faces]
    tris = _distinct([e[0] for e in located if e is not None])
    try:
        arrays = _bulk_arrays(tris)
    except LayoutError as err:
        if not fallback:
            raise
        log.warning("copying triangulations node by node: %s", err)
        arrays = {id(t): _per_node_arrays(t) for t in tris}
    out: list[FaceTriangulation | None] = []
    given: set[int] = set()
    for e in located:
        if e is None:
            out.append(None)
            continue
        a = arrays[id(e[0])]
        if id(e[0]) in given:
            # Faces sharing a triangulation get arrays of their own: a later stage may
            # change one face's in place.
            a = tuple(None if x is None else x.copy() for x in a)
        given.add(id(e[0]))
        out.append(_make(a, e[1], e[2]))
    return out


def copy_per_node(faces) -> list[FaceTriangulation | None]:
    """The same as `copy_triangulations`, one OCCT call per node and per triangle: the
    reference the bulk copy is tested against, and its fallback."""
    located = [_located(f) for f in faces]
    return [None if e is None else _make(_per_node_arrays(e[0]), e[1], e[2]) for e in located]


def _located(face):
    """(triangulation, rotation, translation), or None where there are no triangles."""
    loc = TopLoc_Location()
    tri = BRep_Tool.Triangulation_s(face, loc)
    if tri is None or tri.NbTriangles() == 0:
        return None
    trsf = loc.Transformation()
    rot = np.array([[trsf.Value(i, j) for j in (1, 2, 3)] for i in (1, 2, 3)])
    shift = np.array([trsf.Value(i, 4) for i in (1, 2, 3)])
    return tri, rot, shift


def _distinct(tris) -> list:
    """The triangulations without repeats (faces sharing a TShape share one), first
    occurrence first, the order BinTools writes them in. pybind11 hands out one Python
    object per live C++ object, so identity finds the repeats while `tris` holds them."""
    seen: dict[int, object] = {}
    for t in tris:
        seen.setdefault(id(t), t)
    return list(seen.values())


def _make(arrays, rot, shift) -> FaceTriangulation:
    nodes, triangles, uv, normals = arrays
    return FaceTriangulation(nodes, rot, shift, triangles, uv, normals)


def _per_node_arrays(tri):
    n, m = tri.NbNodes(), tri.NbTriangles()
    nodes = np.array([tri.Node(i).Coord() for i in range(1, n + 1)], dtype=np.float64)
    triangles = np.array([tri.Triangle(i).Get() for i in range(1, m + 1)], dtype=np.int64) - 1
    uv = (np.array([tri.UVNode(i).Coord() for i in range(1, n + 1)], dtype=np.float64)
          if tri.HasUVNodes() else None)
    normals = (np.array([_normal(tri, i) for i in range(1, n + 1)], dtype=np.float64)
               if tri.HasNormals() else None)
    return nodes, triangles, uv, normals


def _normal(tri, i: int) -> tuple:
    try:
        return tri.Normal(i).Coord()
    except Standard_ConstructionError:  # a stored zero normal: gp_Dir refuses it
        return (np.nan, np.nan, np.nan)


def _bulk_arrays(tris) -> dict:
    """id(triangulation) -> (nodes, triangles, uv, normals), read from one BinTools write."""
    if not tris:
        return {}
    shapes = BinTools_ShapeSet()
    shapes.SetFormatNb(BinTools_FormatVersion.BinTools_FormatVersion_VERSION_4.value)
    shapes.SetWithTriangles(True)
    # A face without a surface gets its normals written whatever this says; set anyway.
    shapes.SetWithNormals(True)
    builder = BRep_Builder()
    for t in tris:
        # A face holding only the triangulation: BinTools then records nothing else for it
        # (no surface, edges or polygons on triangulation, which would add the neighbours'
        # triangulations out of order).
        face = TopoDS_Face()
        builder.MakeFace(face, t)
        shapes.Add(face)
    stream = io.BytesIO()
    shapes.WriteTriangulation(stream)
    return _parse(stream.getvalue(), tris)


def _parse(data: bytes, tris) -> dict:
    if not data.startswith(_SECTION) or b"\n" not in data[:64]:
        raise LayoutError(f"section starts {data[:32]!r}, not {_SECTION!r}")
    eol = data.index(b"\n")
    try:
        count = int(data[len(_SECTION):eol])
    except ValueError as err:
        raise LayoutError(f"section header {data[:eol]!r} has no count") from err
    if count != len(tris):
        raise LayoutError(f"{count} triangulations written for {len(tris)} distinct ones given")
    pos = eol + 1
    out = {}
    for t in tris:
        if pos + _HEADER.size > len(data):
            raise LayoutError("section ends inside a triangulation's header")
        n, m, has_uv, has_normals, deflection = _HEADER.unpack_from(data, pos)
        expected = (t.NbNodes(), t.NbTriangles(), int(t.HasUVNodes()), int(t.HasNormals()), t.Deflection())
        if (n, m, has_uv, has_normals, deflection) != expected:
            raise LayoutError(f"header {(n, m, has_uv, has_normals, deflection)} where OCCT says {expected}")
        pos += _HEADER.size
        end = pos + 24 * n + (16 * n if has_uv else 0) + 12 * m + (12 * n if has_normals else 0)
        if end > len(data):
            raise LayoutError(f"section ends before a triangulation's {n} nodes and {m} triangles")
        nodes = np.frombuffer(data, "<f8", 3 * n, pos).reshape(n, 3)
        pos += 24 * n
        uv = None
        if has_uv:
            uv = np.frombuffer(data, "<f8", 2 * n, pos).reshape(n, 2)
            pos += 16 * n
        triangles = np.frombuffer(data, "<i4", 3 * m, pos).reshape(m, 3)
        pos += 12 * m
        normals = None
        if has_normals:
            normals = _normalised(np.frombuffer(data, "<f4", 3 * n, pos).reshape(n, 3))
            pos += 12 * n
        _spot_check(t, nodes, triangles, uv)
        # np.array: an aligned, native-order copy, as the per-node path builds, so that the
        # same numpy operations on it (BLAS or not) give the same bits.
        out[id(t)] = (np.array(nodes, dtype=np.float64), np.array(triangles, dtype=np.int64) - 1,
                      None if uv is None else np.array(uv, dtype=np.float64), normals)
    if pos != len(data):
        raise LayoutError(f"{len(data) - pos} bytes left after the last triangulation")
    return out


def _spot_check(t, nodes, triangles, uv) -> None:
    """The first and last node, triangle and (u, v) read equal OCCT's own accessors: a
    shifted or re-typed field would not."""
    n, m = len(nodes), len(triangles)
    if n and (nodes[[0, -1]].tolist() != [list(t.Node(1).Coord()), list(t.Node(n).Coord())]):
        raise LayoutError("nodes read differ from Poly_Triangulation::Node")
    if m and (triangles[[0, -1]].tolist() != [list(t.Triangle(1).Get()), list(t.Triangle(m).Get())]):
        raise LayoutError("triangles read differ from Poly_Triangulation::Triangle")
    if uv is not None and n and uv[[0, -1]].tolist() != [list(t.UVNode(1).Coord()), list(t.UVNode(n).Coord())]:
        raise LayoutError("(u, v) read differ from Poly_Triangulation::UVNode")


def _normalised(stored: np.ndarray) -> np.ndarray:
    """float32 normals (n, 3) as gp_Dir(x, y, z) makes them: in double, divided by
    sqrt(x*x + y*y + z*z) summed left to right, so the bits equal `Normal(i).Coord()`."""
    v = stored.astype(np.float64)
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    norm = np.sqrt(x * x + y * y + z * z)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = v / norm[:, None]
    out[norm <= _RESOLUTION] = np.nan
    return out
