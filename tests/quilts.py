"""Unsewn and gappy B-rep cases built with OCCT/cadquery, shared by test_heal and test_weld.

In:  sizes and gaps in mm.
Out: OCCT shapes (compounds of separate faces) and prep prototypes of them.
Units: mm.
"""

from __future__ import annotations

import math

import cadquery as cq
import numpy as np
from OCP.BRep import BRep_Builder
from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace, BRepBuilderAPI_Transform
from OCP.GeomAPI import GeomAPI_PointsToBSplineSurface
from OCP.gp import gp_Pnt, gp_Trsf, gp_Vec
from OCP.TColgp import TColgp_Array2OfPnt
from OCP.TopoDS import TopoDS, TopoDS_Compound

from prep.kernel.read import CadPrototype
from prep.kernel.sew import face_map

SIZE = 90.0  # mm, side of the quilts


def height(x: float, y: float) -> float:
    """The quilt's height field, mm: a doubly curved sheet 8 mm high."""
    return 8.0 * math.sin(x / SIZE * math.pi) * math.cos(y / SIZE * 2.0)


def patch(x0: float, x1: float, y0: float, y1: float, n: int):
    """A face of its own B-spline surface fitted to `height` over [x0, x1] x [y0, y1]
    through n x n points."""
    grid = TColgp_Array2OfPnt(1, n, 1, n)
    for i in range(n):
        for j in range(n):
            x, y = x0 + (x1 - x0) * i / (n - 1), y0 + (y1 - y0) * j / (n - 1)
            grid.SetValue(i + 1, j + 1, gp_Pnt(x, y, height(x, y)))
    surface = GeomAPI_PointsToBSplineSurface(grid).Surface()
    u0, u1, v0, v1 = surface.Bounds()
    return BRepBuilderAPI_MakeFace(surface, u0, u1, v0, v1, 1e-7).Face()


def compound(shapes) -> TopoDS_Compound:
    builder, comp = BRep_Builder(), TopoDS_Compound()
    builder.MakeCompound(comp)
    for s in shapes:
        builder.Add(comp, s)
    return comp


def quilt(k: int = 3, gap: float = 0.0, fit_points=(5, 7, 9)) -> TopoDS_Compound:
    """k x k separate patches tiling the SIZE square, `gap` mm between neighbours (the
    outer boundary stays the square). Fitting neighbours with different point counts
    makes their common edges differ slightly, and their meshes differ along them
    (T-junctions)."""
    step, g = SIZE / k, gap / 2
    faces = []
    for i in range(k):
        for j in range(k):
            x0, x1 = i * step + (g if i else 0.0), (i + 1) * step - (g if i < k - 1 else 0.0)
            y0, y1 = j * step + (g if j else 0.0), (j + 1) * step - (g if j < k - 1 else 0.0)
            faces.append(patch(x0, x1, y0, y1, fit_points[(i + 2 * j) % len(fit_points)]))
    return compound(faces)


def gap_box(side: float = 100.0, gap: float = 0.02) -> TopoDS_Compound:
    """The 6 faces of a box as separate faces, each moved `gap` mm outward along its
    normal: all 12 edges are gaps (neighbouring edges gap*sqrt(2) apart)."""
    box = cq.Workplane().box(side, side, side).val()
    moved = []
    for face in box.Faces():
        n = face.normalAt()
        trsf = gp_Trsf()
        trsf.SetTranslation(gp_Vec(n.x * gap, n.y * gap, n.z * gap))
        moved.append(BRepBuilderAPI_Transform(face.wrapped, trsf, True).Shape())
    return compound(moved)


def prototype(shape, colors: bool = False) -> CadPrototype:
    """A prototype of a shape (or a cadquery Workplane's first solid), faces in prep's
    order; with `colors`, face i gets the colour (i / 100, 0.5, 0.25, 1) so that a test
    can trace faces through sewing."""
    shape = shape.val().wrapped if isinstance(shape, cq.Workplane) else shape
    fmap = face_map(shape)
    faces = tuple(TopoDS.Face_s(fmap.FindKey(i)) for i in range(1, fmap.Extent() + 1))
    fc = np.full((len(faces), 4), np.nan, dtype=np.float32)
    if colors:
        fc[:] = [(i / 100.0, 0.5, 0.25, 1.0) for i in range(len(faces))]
    return CadPrototype("case", shape, faces, fc, None)
