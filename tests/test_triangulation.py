"""`prep.kernel.triangulation`: the bulk copy of OCCT triangulations (one BinTools write,
read with numpy) gives the same arrays, bit for bit, as one OCCT call per node.

Every face of the samples is meshed with real OCCT and copied both ways, as given, reversed,
and moved by a location with a rotation; tessellated-only faces (no surface, the kind STEP
tessellated geometry reads as) are built from those meshes with and without (u, v) and
normals. `np.array_equal` throughout: the GLBs prep writes must not change by one bit.
Run with -s to see the measured speed-up.
"""

from __future__ import annotations

import io
import logging
import math
import time

import cadquery as cq
import numpy as np
import pytest
from conftest import PANEL, PATCHES, RIM, WHEELS
from OCP.BinTools import BinTools_ShapeSet
from OCP.BRep import BRep_Builder, BRep_Tool
from OCP.BRepTools import BRepTools
from OCP.gp import gp_Ax1, gp_Dir, gp_Pnt, gp_Trsf, gp_Vec, gp_Vec3f
from OCP.Poly import Poly_Triangulation
from OCP.TopLoc import TopLoc_Location
from OCP.TopoDS import TopoDS, TopoDS_Face

from prep.kernel import tessellate as ts
from prep.kernel import triangulation as tr
from prep.kernel.read import read_cad

FIELDS = ("nodes", "rotation", "translation", "triangles", "uv", "normals")


def assert_same(bulk, per_node) -> None:
    """Same shape, dtype and values (NaN where NaN) field by field, None where None."""
    assert len(bulk) == len(per_node)
    for i, (a, b) in enumerate(zip(bulk, per_node)):
        assert (a is None) == (b is None), i
        if a is None:
            continue
        for name in FIELDS:
            x, y = getattr(a, name), getattr(b, name)
            assert (x is None) == (y is None), (i, name)
            if x is not None:
                assert x.dtype == y.dtype and x.shape == y.shape, (i, name)
                assert np.array_equal(x, y, equal_nan=True), (i, name)


def located(face):
    """The face moved by a rotation about a skew axis and a translation, mm."""
    trsf = gp_Trsf()
    trsf.SetRotation(gp_Ax1(gp_Pnt(1.0, 2.0, 3.0), gp_Dir(0.3, -0.5, 0.8)), 0.7)
    shift = gp_Trsf()
    shift.SetTranslation(gp_Vec(120.5, -33.25, 7.125))
    return TopoDS.Face_s(face.Moved(TopLoc_Location(shift.Multiplied(trsf))))


def reversed_(face):
    return TopoDS.Face_s(face.Reversed())


def bare_face(tri) -> TopoDS_Face:
    """A face holding only `tri`: no surface, no edges (tessellated-only input)."""
    face = TopoDS_Face()
    BRep_Builder().MakeFace(face, tri)
    return face


def single_precision(tri) -> Poly_Triangulation:
    """`tri`'s nodes and triangles in a triangulation storing nodes as float32 (as some
    readers do), with normals computed."""
    out = Poly_Triangulation()
    out.SetDoublePrecision(False)  # before any node is allocated, as OCCT requires
    out.ResizeNodes(tri.NbNodes(), False)
    out.ResizeTriangles(tri.NbTriangles(), False)
    for i in range(1, tri.NbNodes() + 1):
        out.SetNode(i, tri.Node(i))
    for i in range(1, tri.NbTriangles() + 1):
        out.SetTriangle(i, tri.Triangle(i))
    out.ComputeNormals()
    assert not out.IsDoublePrecision()
    return out


def meshed_faces(path) -> list:
    """Every face of every prototype of a sample file, meshed at 0.5 mm / 20 degrees."""
    faces = []
    for proto in read_cad(path).prototypes:
        BRepTools.Clean_s(proto.shape)
        ts._mesh(proto.shape, proto.faces, 0.5, math.radians(20), "delabella")
        faces.extend(proto.faces)
    return faces


@pytest.mark.parametrize("path", [RIM, WHEELS, PANEL, PATCHES], ids=lambda p: p.name)
def test_bulk_equals_per_node_on_samples(path):
    """Each face as read, reversed (OCCT keeps one triangulation; the copy must not flip
    it) and located; then the extracted part-frame meshes, whose positions apply the
    location with the same numpy operations either way."""
    faces = meshed_faces(path)
    assert all(BRep_Tool.Triangulation_s(f, TopLoc_Location()) is not None for f in faces)
    variants = faces + [reversed_(f) for f in faces] + [located(f) for f in faces]
    bulk = tr.copy_triangulations(variants, fallback=False)
    assert_same(bulk, tr.copy_per_node(variants))
    assert all(b.uv is not None for b in bulk)  # BRepMesh stores (u, v): the section has them
    moved = [located(f) for f in faces]
    for face, a, b in zip(moved, tr.copy_triangulations(moved, fallback=False), tr.copy_per_node(moved)):
        ma, mb = ts._extract_face(face, a), ts._extract_face(face, b)
        for name in ("positions", "normals", "uv", "tris"):
            assert np.array_equal(getattr(ma, name), getattr(mb, name)), name


def test_tessellated_only_faces():
    """Faces with no surface, from the rim's meshes: with and without (u, v), with normals
    (stored as float32, given back normalised in double as gp_Dir does: the bits must
    match `Normal(i)`), single-precision nodes, located and reversed."""
    faces = meshed_faces(RIM)[:40]
    bare = []
    for i, f in enumerate(faces):
        tri = BRep_Tool.Triangulation_s(f, TopLoc_Location()).Copy()
        tri.ComputeNormals()
        if i % 2:
            tri.RemoveUVNodes()
        if i % 3 == 0:
            tri = single_precision(tri)
        bare.append(bare_face(tri))
    variants = bare + [located(f) for f in bare] + [reversed_(located(f)) for f in bare]
    bulk = tr.copy_triangulations(variants, fallback=False)
    assert all(b.normals is not None for b in bulk)
    assert sum(b.uv is None for b in bulk) == 3 * (20 + 7)  # odd faces, and every third
    assert_same(bulk, tr.copy_per_node(variants))
    for face, a, b in zip(variants, bulk, tr.copy_per_node(variants)):
        ma, mb = ts._extract_face(face, a), ts._extract_face(face, b)
        assert np.array_equal(ma.positions, mb.positions) and np.array_equal(ma.normals, mb.normals)


def test_shared_zero_normal_and_empty():
    """Two placements of one face share one triangulation, which BinTools writes once:
    each still gets arrays of its own. A stored zero normal (gp_Dir refuses it) reads as
    NaN both ways; a face without triangulation is None."""
    face = meshed_faces(PATCHES)[0]
    tri = BRep_Tool.Triangulation_s(face, TopLoc_Location()).Copy()
    tri.ComputeNormals()
    tri.SetNormal(2, gp_Vec3f(0.0, 0.0, 0.0))
    shared = bare_face(tri)
    unmeshed = cq.Workplane().rect(10, 10).extrude(1).faces(">Z").val().wrapped
    variants = [shared, located(shared), unmeshed, bare_face(tri.Copy())]
    bulk = tr.copy_triangulations(variants, fallback=False)
    assert_same(bulk, tr.copy_per_node(variants))
    assert bulk[2] is None
    assert np.isnan(bulk[0].normals[1]).all() and np.isfinite(np.delete(bulk[0].normals, 1, axis=0)).all()
    assert not np.shares_memory(bulk[0].nodes, bulk[1].nodes)
    assert not np.shares_memory(bulk[0].triangles, bulk[1].triangles)


def test_unexpected_layout_is_refused(caplog, monkeypatch):
    """The parser checks what it reads against OCCT's accessors: bytes cut short, a wrong
    count or another triangulation's bytes raise LayoutError; `copy_triangulations` then
    warns and copies node by node, with the same result."""
    faces = meshed_faces(PATCHES)[:3]
    tris = [BRep_Tool.Triangulation_s(f, TopLoc_Location()) for f in faces]
    good = tr._bulk_arrays(tris)
    assert set(good) == {id(t) for t in tris}
    shapes = BinTools_ShapeSet()
    shapes.Add(bare_face(tris[0]))
    stream = io.BytesIO()
    shapes.WriteTriangulation(stream)
    one = stream.getvalue()
    with pytest.raises(tr.LayoutError):
        tr._parse(one[:-1], tris[:1])
    with pytest.raises(tr.LayoutError):
        tr._parse(one + b"\0", tris[:1])
    with pytest.raises(tr.LayoutError):
        tr._parse(one.replace(b"Triangulations 1", b"Triangulations 2", 1), tris[:1])
    with pytest.raises(tr.LayoutError):
        tr._parse(one, tris[1:2])
    with pytest.raises(tr.LayoutError):
        tr._parse(b"Polygons 1\n", tris[:1])

    def refuse(_):
        raise tr.LayoutError("test: layout changed")

    monkeypatch.setattr(tr, "_bulk_arrays", refuse)
    with caplog.at_level(logging.WARNING, logger="prep.kernel.triangulation"):
        fell_back = tr.copy_triangulations(faces)
    assert "node by node" in caplog.text
    assert_same(fell_back, tr.copy_per_node(faces))
    with pytest.raises(tr.LayoutError):
        tr.copy_triangulations(faces, fallback=False)


def test_bulk_is_faster():
    """The reason for the module: on the rim's 140 faces the bulk copy is several times
    faster than the per-node one (measured ~10x; asserted 3x, the machine is shared)."""
    faces = meshed_faces(RIM)
    t_bulk, t_node = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        tr.copy_triangulations(faces, fallback=False)
        t_bulk.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        tr.copy_per_node(faces)
        t_node.append(time.perf_counter() - t0)
    print(f"\nrim, {len(faces)} faces: per node {min(t_node) * 1e3:.1f} ms, bulk {min(t_bulk) * 1e3:.1f} ms")
    assert min(t_bulk) * 3 < min(t_node)
