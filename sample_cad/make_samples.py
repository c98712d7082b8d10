"""Regenerate prep's committed sample CAD files.

In:  nothing; every shape is built here with cadquery/OCP, no randomness, no input files.
Out: OUTDIR/rim.step, body_panel.step, wheel_assembly.step, patches.igs, gearbox.step
     (usage: make_samples.py [OUTDIR]; default OUTDIR is this script's folder).
     For tests, `gearbox_parts()` returns the gearbox's named shapes and
     `write_gearbox_parts(folder)` writes each as a single-part STEP file of its own.
Units: geometry is modelled in mm. rim.step, body_panel.step and gearbox.step are written
in mm, wheel_assembly.step in metres and patches.igs in inches, so that readers must convert.
Output is byte-identical between runs: header dates and author are pinned, and OCCT's
run-dependent order of colour blocks and its process-wide assembly usage ids are canonicalised.
"""

from __future__ import annotations

import math
import re
import sys
import time
from pathlib import Path

import cadquery as cq
from OCP.BRepBuilderAPI import (
    BRepBuilderAPI_MakeEdge,
    BRepBuilderAPI_MakeFace,
    BRepBuilderAPI_MakeWire,
    BRepBuilderAPI_Sewing,
    BRepBuilderAPI_Transform,
)
from OCP.BRepCheck import BRepCheck_Analyzer
from OCP.BRepLib import BRepLib
from OCP.BRepOffsetAPI import BRepOffsetAPI_ThruSections
from OCP.BRepPrimAPI import BRepPrimAPI_MakeRevol
from OCP.GC import GC_MakeEllipse
from OCP.GCE2d import GCE2d_MakeArcOfCircle, GCE2d_MakeSegment
from OCP.Geom import Geom_BSplineSurface
from OCP.gp import gp_Ax1, gp_Ax2, gp_Dir, gp_Elips, gp_Pnt, gp_Pnt2d, gp_Trsf, gp_Vec
from OCP.IFSelect import IFSelect_ReturnStatus
from OCP.IGESControl import IGESControl_Writer
from OCP.Interface import Interface_Static
from OCP.Quantity import Quantity_Color, Quantity_TOC_RGB
from OCP.ShapeFix import ShapeFix_Face
from OCP.STEPCAFControl import STEPCAFControl_Writer
from OCP.STEPControl import STEPControl_StepModelType
from OCP.TCollection import TCollection_ExtendedString, TCollection_HAsciiString
from OCP.TColgp import TColgp_Array2OfPnt
from OCP.TColStd import TColStd_Array1OfInteger, TColStd_Array1OfReal
from OCP.TDataStd import TDataStd_Name
from OCP.TDocStd import TDocStd_Document
from OCP.TopAbs import TopAbs_SHELL
from OCP.TopLoc import TopLoc_Location
from OCP.TopoDS import TopoDS, TopoDS_Shape
from OCP.XCAFApp import XCAFApp_Application
from OCP.XCAFDoc import XCAFDoc_ColorSurf, XCAFDoc_DocumentTool, XCAFDoc_ShapeTool

HERE = Path(__file__).resolve().parent

# Linear RGB, as XCAF stores colours.
RED = (0.50, 0.02, 0.03)
SILVER = (0.80, 0.80, 0.82)
TYRE_BLACK = (0.04, 0.04, 0.045)
HOUSING_GREY = (0.30, 0.31, 0.33)
GEAR_COLORS = ((0.80, 0.35, 0.02), (0.04, 0.25, 0.70), (0.06, 0.50, 0.10))  # orange, blue, green
SHAFT_COLORS = ((0.75, 0.62, 0.04), (0.40, 0.08, 0.55), (0.03, 0.45, 0.45))  # yellow, violet, teal
BOLT_STEEL = (0.12, 0.12, 0.13)

# Pinned so that regenerated files diff cleanly against the committed ones.
STEP_STAMP = "2025-01-01T00:00:00"
IGES_STAMP = "20250101.000000"


# ---------------------------------------------------------------- geometry

def _check(shape: TopoDS_Shape, what: str) -> TopoDS_Shape:
    if not BRepCheck_Analyzer(shape).IsValid():
        raise RuntimeError(f"{what}: BRepCheck_Analyzer says invalid")
    return shape


def rim_solid(detailed: bool = True) -> TopoDS_Shape:
    """Rim with its axis on +Z, z = 0 inboard flange .. 200 outboard flange, OD 430 mm.

    `detailed` adds 2.5 mm blends on the outboard disc face; the assembly uses the lighter
    variant to stay small.
    """
    # (radius, z) of the rim section: outer skin inboard->outboard, inner skin back; ~5 mm wall.
    section = [
        (215, 0), (215, 6), (207, 10), (203, 25), (203, 42), (180, 58), (175, 72),
        (175, 132), (186, 150), (203, 162), (203, 178), (207, 190), (215, 194), (215, 200),
        (209, 200), (209, 196), (202, 193), (198, 180), (198, 166), (181, 154), (170, 134),
        (170, 70), (175, 56), (198, 40), (198, 27), (202, 14), (209, 8), (209, 0),
    ]
    face = cq.Face.makeFromWires(
        cq.Wire.makePolygon([cq.Vector(r, 0, z) for r, z in section], close=True)
    )
    # Round in 2D before revolving (exact tori). Each round costs ~8 kB of STEP, so the inner
    # skin's corners, hidden behind the disc, stay sharp; the tyre side and lips are rounded.
    sharp = set(section[16:26])
    face = face.fillet2D(1.5, [v for v in face.Vertices() if (round(v.X), round(v.Z)) not in sharp])
    barrel = cq.Solid.revolve(face, 360, cq.Vector(0, 0, 0), cq.Vector(0, 0, 1))

    hub = (
        cq.Workplane("XY").workplane(offset=110).circle(172.5).extrude(18)  # disc into the well
        .union(cq.Workplane("XY").workplane(offset=100).circle(75).extrude(36))  # boss
    )
    window = (
        cq.Sketch().polygon([(92, -22), (152, -38), (152, 38), (92, 22), (92, -22)])
        .vertices().fillet(10)
    )
    for k in range(5):
        cutter = (
            cq.Workplane("XY").workplane(offset=90).placeSketch(window).extrude(60)
            .rotate((0, 0, 0), (0, 0, 1), 90 + 72 * k)
        )
        hub = hub.cut(cutter)
    hub = hub.cut(cq.Workplane("XY").workplane(offset=90).circle(33.3).extrude(60))  # bore
    for k in range(5):  # M14 bolts on a 5x112 pitch circle, between the windows
        a = math.radians(126 + 72 * k)
        hub = hub.cut(
            cq.Workplane("XY").workplane(offset=90)
            .center(56 * math.cos(a), 56 * math.sin(a)).circle(7).extrude(60)
        )
    if detailed:
        # Blend only the edges on the outboard disc face (windows, bore, bolt holes): they
        # carry the highlights and plane/cylinder blends always succeed.
        hub = hub.edges(cq.selectors.BoxSelector((-160, -160, 127), (160, 160, 129))).fillet(2.5)

    rim = cq.Workplane().add(barrel).union(hub).val()
    solids = rim.Solids()
    if len(solids) != 1:
        raise RuntimeError(f"rim: expected one solid, got {len(solids)}")
    return _check(solids[0].wrapped, "rim")


def tyre_solid() -> TopoDS_Shape:
    """Torus-like tyre in the rim's frame (axis +Z, mid-plane z = 100), OD 640 mm."""
    # Elliptic section: inner radius 204 sits just off the bead seat, outer radius 320.
    ellipse = gp_Elips(gp_Ax2(gp_Pnt(262, 0, 100), gp_Dir(0, 1, 0), gp_Dir(0, 0, 1)), 110, 58)
    edge = BRepBuilderAPI_MakeEdge(ellipse).Edge()
    face = BRepBuilderAPI_MakeFace(BRepBuilderAPI_MakeWire(edge).Wire()).Face()
    solid = BRepPrimAPI_MakeRevol(face, gp_Ax1(gp_Pnt(0, 0, 0), gp_Dir(0, 0, 1))).Shape()
    return _check(solid, "tyre")


def car_body_solid() -> TopoDS_Shape:
    """A 4 m lofted stand-in for a car body, X along the car, Z up, ground at z = 0."""
    # (x, half-width, half-height, centre z): narrower than the wheels' inner face |y| = 690.
    sections = [
        (-2000, 520, 160, 500),
        (-1300, 660, 300, 580),
        (0, 680, 470, 740),
        (1300, 660, 400, 700),
        (2000, 560, 250, 660),
    ]
    loft = BRepOffsetAPI_ThruSections(True, False, 1e-6)
    for x, hy, hz, zc in sections:
        ax = gp_Ax2(gp_Pnt(x, 0, zc), gp_Dir(1, 0, 0), gp_Dir(0, 1, 0))
        edge = BRepBuilderAPI_MakeEdge(GC_MakeEllipse(ax, hy, hz).Value()).Edge()
        loft.AddWire(BRepBuilderAPI_MakeWire(edge).Wire())
    loft.Build()
    return _check(loft.Shape(), "car body")


def _bspline_grid(fn, x0, x1, y0, y1, nu, nv, deg=3) -> Geom_BSplineSurface:
    """Clamped uniform B-spline whose control net samples z = fn(x, y): smooth and exact."""
    poles = TColgp_Array2OfPnt(1, nu, 1, nv)
    for i in range(nu):
        for j in range(nv):
            x = x0 + (x1 - x0) * i / (nu - 1)
            y = y0 + (y1 - y0) * j / (nv - 1)
            poles.SetValue(i + 1, j + 1, gp_Pnt(x, y, fn(x, y)))

    def knots(n):
        spans = n - deg
        k = TColStd_Array1OfReal(1, spans + 1)
        m = TColStd_Array1OfInteger(1, spans + 1)
        for s in range(spans + 1):
            k.SetValue(s + 1, s / spans)
            m.SetValue(s + 1, deg + 1 if s in (0, spans) else 1)
        return k, m

    uk, um = knots(nu)
    vk, vm = knots(nv)
    return Geom_BSplineSurface(poles, uk, vk, um, vm, deg, deg)


def _segment(surf: Geom_BSplineSurface, u0, u1, v0, v1) -> Geom_BSplineSurface:
    # Pieces of one C2 surface: neighbours meet with G1 (indeed C2) continuity by construction.
    piece = surf.Copy()
    piece.Segment(u0, u1, v0, v1)
    return piece


def _panel_surface() -> Geom_BSplineSurface:
    # Crowned in both directions plus a slight twist, so every patch is doubly curved and
    # none is symmetric to another.
    def z(x, y):
        return (
            70.0 * (1 - (x / 600) ** 2) + 45.0 * (1 - (y / 400) ** 2)
            + 12.0 * (x / 600) * (y / 400) - 8.0 * (x / 600) ** 3
        )
    return _bspline_grid(z, -600, 600, -400, 400, 9, 7)


def body_panel_shell() -> TopoDS_Shape:
    """3 x 2 B-spline patches sewn into one open shell, 1200 x 800 mm."""
    surf = _panel_surface()
    sewing = BRepBuilderAPI_Sewing(1e-3)
    cols, rows = 3, 2
    for i in range(cols):
        for j in range(rows):
            piece = _segment(surf, i / cols, (i + 1) / cols, j / rows, (j + 1) / rows)
            sewing.Add(BRepBuilderAPI_MakeFace(piece, 1e-6).Face())
    sewing.Perform()
    sewn = sewing.SewedShape()
    if sewn.ShapeType() != TopAbs_SHELL:
        raise RuntimeError(f"body panel: sewing gave {sewn.ShapeType()}, not one shell")
    return _check(TopoDS.Shell_s(sewn), "body panel")


def quilt_faces() -> list[TopoDS_Shape]:
    """3 x 3 unsewn B-spline faces, 600 x 600 mm; the four corner faces are trimmed round."""
    def z(x, y):
        return (30.0 * (1 - (x / 300) ** 2) + 18.0 * (1 - (y / 300) ** 2)
                + 6.0 * (x / 300) * (y / 300))

    surf = _bspline_grid(z, -300, 300, -300, 300, 7, 7)
    n = 3
    r = 0.12  # corner round, in surface parameters (1 unit = 600 mm, so ~72 mm)
    faces = []
    for i in range(n):
        for j in range(n):
            u0, u1, v0, v1 = i / n, (i + 1) / n, j / n, (j + 1) / n
            piece = _segment(surf, u0, u1, v0, v1)
            if i not in (0, n - 1) or j not in (0, n - 1):
                faces.append(_check(BRepBuilderAPI_MakeFace(piece, 1e-6).Face(), "quilt face"))
            else:
                corner = (i // (n - 1), j // (n - 1))  # 0 = low side, 1 = high side
                faces.append(_rounded_corner_face(piece, (u0, u1, v0, v1), corner, r))
    return faces


def _rounded_corner_face(surf, box, corner, r) -> TopoDS_Shape:
    """Face on `surf` over the parameter box with one corner cut by a quarter circle (in UV)."""
    u0, u1, v0, v1 = box
    loop = [(u0, v0), (u1, v0), (u1, v1), (u0, v1)]  # counter-clockwise in UV
    k = loop.index((u0 if corner[0] == 0 else u1, v0 if corner[1] == 0 else v1))
    c, prev, nxt = loop[k], loop[k - 1], loop[(k + 1) % 4]

    def toward(p, q, d):  # point d from p toward q
        length = math.dist(p, q)
        return (p[0] + (q[0] - p[0]) * d / length, p[1] + (q[1] - p[1]) * d / length)

    a, b = toward(c, prev, r), toward(c, nxt, r)
    centre = (a[0] + b[0] - c[0], a[1] + b[1] - c[1])
    mid = toward(centre, c, r)
    pts = loop[k + 1:] + loop[:k]  # the three plain corners, starting after the round one
    edges = [GCE2d_MakeArcOfCircle(gp_Pnt2d(*a), gp_Pnt2d(*mid), gp_Pnt2d(*b)).Value()]
    for p, q in zip([b] + pts, pts + [a]):
        edges.append(GCE2d_MakeSegment(gp_Pnt2d(*p), gp_Pnt2d(*q)).Value())
    wire = BRepBuilderAPI_MakeWire()
    for c2d in edges:
        wire.Add(BRepBuilderAPI_MakeEdge(c2d, surf).Edge())
    face = BRepBuilderAPI_MakeFace(surf, wire.Wire(), True).Face()
    BRepLib.BuildCurves3d_s(face)  # the edges were made from pcurves only
    fix = ShapeFix_Face(face)  # sets tolerances / orientation consistently
    fix.Perform()
    return _check(fix.Face(), "trimmed quilt face")


# ----------------------------------------------------------------- gearbox
# A closed casing with gears and shafts sealed inside (nothing of them visible) and 8
# identical bolts outside, each its own solid turned by its own angle: a case for hidden-part
# removal and for finding instances that the file does not declare. Casing in the box
# x -150..150, y -100..100, z 0..160; gear axes along Y, in the plane z = 80.

HOUSING_SIZE = (300.0, 200.0, 160.0)
HOUSING_WALL = 10.0
GEAR_MODULE = 4.0
GEAR_WIDTH = 24.0
SHAFT_RADIUS = 10.0
# The void is 180 deep in Y. Lengths differ so that the bolts are the only congruent parts.
SHAFT_LENGTHS = (150.0, 140.0, 130.0)
BORE_RADIUS = 10.5  # clearance, so that no two parts touch
AXIS_Z = 80.0
# (teeth, x of the axis, angle in the XZ plane from +X toward +Z at which a tooth points).
# Each tooth faces the neighbour's gap; centre distances are the pitch radii plus 1.5 mm,
# which keeps the straight-flanked teeth 0.6 mm apart (at +0.5 they come within 0.01 mm).
GEARS = (
    (18, -85.5, 0.0),
    (24, 0.0, math.pi + math.pi / 24),
    (16, 81.5, math.pi),
)
BOLT_ACROSS_FLATS = 16.0
BOLT_HEAD = 6.4
BOLT_SHANK_RADIUS = 5.0
BOLT_SHANK = 8.0  # shorter than the wall: the shank ends in the wall, not in the void
# Turn of each bolt about its own axis, in degrees: no two alike modulo the hexagon's 60.
BOLT_TURNS = (7.0, 23.0, 41.0, 58.0, 77.0, 94.0, 113.0, 131.0)
# The gears' 232 planar side faces would carry two pcurves per edge: 1.3 MB of file instead
# of 0.54 MB. Planes need none, and OCCT's reader rebuilds those of the cylinders.
GEARBOX_PCURVES = False


def _rotation(axis: gp_Dir, degrees: float) -> gp_Trsf:
    trsf = gp_Trsf()
    trsf.SetRotation(gp_Ax1(gp_Pnt(0, 0, 0), axis), math.radians(degrees))
    return trsf


def _translation(x: float, y: float, z: float) -> gp_Trsf:
    trsf = gp_Trsf()
    trsf.SetTranslation(gp_Vec(x, y, z))
    return trsf


def _moved(shape: TopoDS_Shape, trsf: gp_Trsf, what: str) -> TopoDS_Shape:
    # copy=True bakes the placement into new geometry: no TopLoc_Location is left for a
    # writer to turn into a STEP placement, so each part is a product of its own.
    return _check(BRepBuilderAPI_Transform(shape, trsf, True).Shape(), what)


def housing_solid() -> TopoDS_Shape:
    """The casing in place: one solid of two shells, the outer skin and the sealed void."""
    dx, dy, dz = HOUSING_SIZE
    w = HOUSING_WALL
    outer = cq.Workplane().box(dx, dy, dz, centered=(True, True, False)).edges("|Z").fillet(15)
    # The void's vertical edges are rounded too (15 - 10) so that the wall is 10 mm all round.
    void = (cq.Workplane().box(dx - 2 * w, dy - 2 * w, dz - 2 * w, centered=(True, True, False))
            .translate((0, 0, w)).edges("|Z").fillet(15 - w))
    solids = outer.cut(void).solids().vals()
    if len(solids) != 1:
        raise RuntimeError(f"housing: expected one solid, got {len(solids)}")
    return _check(solids[0].wrapped, "housing")


def gear_solid(teeth: int, phase: float = 0.0) -> TopoDS_Shape:
    """Spur gear in its own frame: axis +Z, z = 0 .. GEAR_WIDTH, a tooth at angle `phase`.

    Trapezoid teeth (straight flanks at 20 degrees, as a rack's) on a polygonal root: every
    side face is a plane, which keeps the mesh small.
    """
    m = GEAR_MODULE
    r = m * teeth / 2
    tip, root = r + m, r - 1.25 * m
    slope = math.tan(math.radians(20))
    thick = math.pi * m / 2 - 0.4  # at the pitch circle, less 0.4 mm of backlash
    half = {tip: (thick - 2 * m * slope) / 2 / tip, root: (thick + 2.5 * m * slope) / 2 / root}
    pts = []
    for k in range(teeth):
        c = phase + 2 * math.pi * k / teeth
        for rad, sign in ((root, -1), (tip, -1), (tip, 1), (root, 1)):
            a = c + sign * half[rad]
            pts.append((rad * math.cos(a), rad * math.sin(a)))
    gear = cq.Workplane().polyline(pts).close().circle(BORE_RADIUS).extrude(GEAR_WIDTH)
    return _check(gear.val().wrapped, f"gear {teeth}")


def bolt_solid() -> TopoDS_Shape:
    """Hex-head bolt in its own frame: axis +Z, head z = 0 .. BOLT_HEAD, shank below z = 0.

    No chamfer on the head: the cone splits into 6 faces and 12 hyperbolic edges per bolt,
    70 kB of the file for 8 bolts.
    """
    head = cq.Workplane().polygon(6, 2 * BOLT_ACROSS_FLATS / math.sqrt(3)).extrude(BOLT_HEAD).val()
    shank = cq.Solid.makeCylinder(BOLT_SHANK_RADIUS, BOLT_SHANK, cq.Vector(0, 0, -BOLT_SHANK))
    solids = head.fuse(shank).clean().Solids()
    if len(solids) != 1:
        raise RuntimeError(f"bolt: expected one solid, got {len(solids)}")
    return _check(solids[0].wrapped, "bolt")


def _bolt_places() -> list[gp_Trsf]:
    """Bolt frame -> housing frame: 4 upright on the top face, 4 on the front face (y = -100)
    pointing -Y; each first turned about its own axis by its BOLT_TURNS angle."""
    dx, dy, dz = HOUSING_SIZE
    top = [(-115, -65), (115, -65), (115, 65), (-115, 65)]
    front = [(-110, 40), (110, 40), (110, 120), (-110, 120)]
    places = [_translation(x, y, dz) for x, y in top]
    tilt = _rotation(gp_Dir(1, 0, 0), 90)  # +Z to -Y
    places += [_translation(x, -dy / 2, z).Multiplied(tilt) for x, z in front]
    # Multiplied(b) applies b first: the turn about the bolt's own axis comes first.
    return [p.Multiplied(_rotation(gp_Dir(0, 0, 1), turn)) for p, turn in zip(places, BOLT_TURNS)]


def gearbox_parts() -> list[tuple[str, TopoDS_Shape, tuple[float, float, float]]]:
    """(name, solid in its final place in mm, linear RGB) of every part of the gearbox."""
    parts = [("housing", housing_solid(), HOUSING_GREY)]
    axis_to_y = _rotation(gp_Dir(1, 0, 0), -90)  # +Z to +Y
    for i, (teeth, x, angle) in enumerate(GEARS):
        # Under axis_to_y a local angle t lands at -t in the XZ plane, hence -angle.
        gear = gear_solid(teeth, -angle)
        place = _translation(x, -GEAR_WIDTH / 2, AXIS_Z).Multiplied(axis_to_y)
        parts.append((f"gear_{i + 1}", _moved(gear, place, f"gear_{i + 1}"), GEAR_COLORS[i]))
    for i, ((_, x, _), length) in enumerate(zip(GEARS, SHAFT_LENGTHS)):
        shaft = cq.Solid.makeCylinder(SHAFT_RADIUS, length).wrapped
        place = _translation(x, -length / 2, AXIS_Z).Multiplied(axis_to_y)
        parts.append((f"shaft_{i + 1}", _moved(shaft, place, f"shaft_{i + 1}"), SHAFT_COLORS[i]))
    bolt = bolt_solid()
    for i, place in enumerate(_bolt_places()):
        parts.append((f"bolt_{i + 1}", _moved(bolt, place, f"bolt_{i + 1}"), BOLT_STEEL))
    return parts


# ------------------------------------------------------------------ writing

def _new_doc() -> tuple[TDocStd_Document, XCAFDoc_ShapeTool]:
    doc = TDocStd_Document(TCollection_ExtendedString("MDTV-XCAF"))
    XCAFApp_Application.GetApplication_s().InitDocument(doc)
    XCAFDoc_DocumentTool.SetLengthUnit_s(doc, 0.001)  # shapes are in mm (value in metres)
    tool = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    tool.SetAutoNaming_s(False)
    return doc, tool


def _name(label, name: str) -> None:
    TDataStd_Name.Set_s(label, TCollection_ExtendedString(name))


def _color(doc, label, rgb) -> None:
    ctool = XCAFDoc_DocumentTool.ColorTool_s(doc.Main())
    ctool.SetColor(label, Quantity_Color(*rgb, Quantity_TOC_RGB), XCAFDoc_ColorSurf)


def _set_static(name: str, value) -> None:
    # Statics exist only once a controller is initialised; a miss would silently be ignored.
    ok = (Interface_Static.SetIVal_s(name, value) if isinstance(value, int)
          else Interface_Static.SetCVal_s(name, value))
    if not ok:
        raise RuntimeError(f"Interface_Static {name!r} = {value!r} was not accepted")


def _write_step(doc: TDocStd_Document, path: Path, unit: str, pcurves: bool = True) -> None:
    writer = STEPCAFControl_Writer()  # also registers the write.step.* statics
    writer.SetColorMode(True)
    writer.SetNameMode(True)
    # Transfer() reads the statics, so set them right before it.
    _set_static("write.step.unit", unit)  # unit written to the file; shapes stay in mm
    _set_static("write.step.schema", "AP214IS")
    # Keep pcurves, as most CAD systems do; `pcurves=False` writes 3D edges only, as some do.
    _set_static("write.surfacecurve.mode", 1 if pcurves else 0)
    try:
        if not writer.Transfer(doc, STEPControl_StepModelType.STEPControl_AsIs):
            raise RuntimeError(f"{path.name}: STEP transfer failed")
        if writer.Write(str(path)) != IFSelect_ReturnStatus.IFSelect_RetDone:
            raise RuntimeError(f"{path.name}: STEP write failed")
    finally:
        _set_static("write.step.unit", "MM")  # statics are process-wide
        _set_static("write.surfacecurve.mode", 1)
    text = path.read_text(encoding="ascii")
    path.write_text(_canonical_step(text), encoding="ascii", newline="\n")


_ENTITY_START = re.compile(r"^#(\d+) = ", re.M)
_REF = re.compile(r"#(\d+)")


def _canonical_step(text: str) -> str:
    """Pin the header time stamp, the assembly usages' ids and the order of the colour blocks.

    OCCT numbers NEXT_ASSEMBLY_USAGE_OCCURRENCE ids with a counter that lives as long as the
    process, so an assembly's ids depend on what was written before it; they are renumbered
    from 1 in file order.

    OCCT appends one MECHANICAL_DESIGN_GEOMETRIC_PRESENTATION_REPRESENTATION block per
    coloured prototype by iterating a map hashed on shape addresses, so the block order
    changes between runs. The blocks are the file's tail and nothing refers to them; sort
    them by the (stable) ids of the shape items they style and renumber the tail. An entity
    that several blocks share (one COLOUR_RGB for all parts of one colour) was written with
    whichever of them came first; it moves after the blocks, in order of first use.
    """
    text, n = re.subn(r"'\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d'", f"'{STEP_STAMP}'", text, count=1)
    if n != 1:
        raise RuntimeError("no time stamp in the STEP header")
    usage = iter(range(1, text.count("NEXT_ASSEMBLY_USAGE_OCCURRENCE(") + 1))
    text = re.sub(r"NEXT_ASSEMBLY_USAGE_OCCURRENCE\('\d+'",
                  lambda m: f"NEXT_ASSEMBLY_USAGE_OCCURRENCE('{next(usage)}'", text)
    mdgpr = text.find("MECHANICAL_DESIGN_GEOMETRIC_PRESENTATION_REPRESENTATION(")
    if mdgpr < 0:
        return text
    tail_start = text.rindex("\n#", 0, mdgpr) + 1
    tail_end = text.index("ENDSEC;", tail_start)
    head, tail, rest = text[:tail_start], text[tail_start:tail_end], text[tail_end:]

    starts = list(_ENTITY_START.finditer(tail))
    ends = [m.start() for m in starts[1:]] + [len(tail)]
    entities = [(int(m.group(1)), tail[m.end():end]) for m, end in zip(starts, ends)]
    ids = [i for i, _ in entities]
    if ids != list(range(ids[0], ids[0] + len(ids))):
        raise RuntimeError("STEP tail is not a run of consecutive entities")
    tail_ids = set(ids)
    if any(int(r) in tail_ids for r in _REF.findall(head)):
        raise RuntimeError("STEP body refers to a colour block; cannot reorder safely")

    blocks: list[list[tuple[int, str]]] = []
    for eid, body in entities:
        if body.startswith("MECHANICAL_DESIGN_GEOMETRIC_PRESENTATION_REPRESENTATION("):
            blocks.append([])
        if not blocks:
            raise RuntimeError("STEP tail does not start with a presentation block")
        blocks[-1].append((eid, body))

    home = {eid: k for k, block in enumerate(blocks) for eid, _ in block}
    users: dict[int, set[int]] = {}
    for k, block in enumerate(blocks):
        for _, body in block:
            for r in _REF.findall(body):
                if int(r) in tail_ids:
                    users.setdefault(int(r), set()).add(k)
    shared = {eid for eid, ks in users.items() if ks != {home[eid]}}
    bodies = dict(entities)
    if any(int(r) in tail_ids for eid in shared for r in _REF.findall(bodies[eid])):
        raise RuntimeError("a shared STEP colour entity refers to others; cannot reorder safely")
    blocks = [[e for e in block if e[0] not in shared] for block in blocks]

    def key(block):
        return sorted({int(r) for _, b in block for r in _REF.findall(b)} - tail_ids)

    ordered = [e for block in sorted(blocks, key=key) for e in block]
    first_use = [int(r) for _, body in ordered for r in _REF.findall(body) if int(r) in shared]
    ordered += [(eid, bodies[eid]) for eid in dict.fromkeys(first_use)]
    new_id = {old: ids[0] + k for k, (old, _) in enumerate(ordered)}

    def renumber(body: str) -> str:
        return _REF.sub(lambda m: f"#{new_id.get(int(m.group(1)), int(m.group(1)))}", body)

    tail = "".join(f"#{new_id[eid]} = {renumber(body)}" for eid, body in ordered)
    return head + tail + rest


def write_rim(outdir: Path) -> Path:
    doc, tool = _new_doc()
    label = tool.AddShape(rim_solid(detailed=True), False)
    _name(label, "rim")
    _color(doc, label, SILVER)
    path = outdir / "rim.step"
    _write_step(doc, path, "MM")
    return path


def write_body_panel(outdir: Path) -> Path:
    doc, tool = _new_doc()
    label = tool.AddShape(body_panel_shell(), False)
    _name(label, "body_panel")
    _color(doc, label, RED)
    path = outdir / "body_panel.step"
    _write_step(doc, path, "MM")
    return path


def _wheel_trsf(x: float, y: float, right: bool) -> gp_Trsf:
    """Rim/tyre frame (axis +Z, mid-plane z = 100) -> car frame, outboard face pointing out."""
    to_mid = gp_Trsf()
    to_mid.SetTranslation(gp_Vec(0, 0, -100))
    axis_to_y = gp_Trsf()  # -90 deg about X takes +Z to +Y (the left side's outboard)
    axis_to_y.SetRotation(gp_Ax1(gp_Pnt(0, 0, 0), gp_Dir(1, 0, 0)), -math.pi / 2)
    turn = gp_Trsf()  # right side: same wheel turned 180 deg about the vertical
    turn.SetRotation(gp_Ax1(gp_Pnt(0, 0, 0), gp_Dir(0, 0, 1)), math.pi if right else 0.0)
    place = gp_Trsf()
    place.SetTranslation(gp_Vec(x, y, 320))
    # Multiplied(b) applies b first.
    return place.Multiplied(turn).Multiplied(axis_to_y).Multiplied(to_mid)


def write_wheel_assembly(outdir: Path) -> Path:
    doc, tool = _new_doc()
    body = tool.AddShape(car_body_solid(), False)
    rim = tool.AddShape(rim_solid(detailed=False), False)
    tyre = tool.AddShape(tyre_solid(), False)
    for label, name, rgb in ((body, "body", RED), (rim, "rim", SILVER), (tyre, "tyre", TYRE_BLACK)):
        _name(label, name)
        _color(doc, label, rgb)

    car = tool.NewShape()
    _name(car, "car")
    _name(tool.AddComponent(car, body, TopLoc_Location()), "body")
    wheels = {"FL": (-1300, 800, False), "FR": (-1300, -800, True),
              "RL": (1300, 800, False), "RR": (1300, -800, True)}
    for tag, (x, y, right) in wheels.items():
        loc = TopLoc_Location(_wheel_trsf(x, y, right))
        # AddComponent on the prototype label makes a reference, i.e. one shared product.
        _name(tool.AddComponent(car, rim, loc), f"rim_{tag}")
        _name(tool.AddComponent(car, tyre, loc), f"tyre_{tag}")
    tool.UpdateAssemblies()
    path = outdir / "wheel_assembly.step"
    _write_step(doc, path, "M")
    return path


def write_gearbox(outdir: Path) -> Path:
    """gearbox.step: assembly `gearbox`, one PRODUCT per part, every placement the identity."""
    doc, tool = _new_doc()
    root = tool.NewShape()
    _name(root, "gearbox")
    for name, shape, rgb in gearbox_parts():
        label = tool.AddShape(shape, False)
        _name(label, name)
        _color(doc, label, rgb)
        _name(tool.AddComponent(root, label, TopLoc_Location()), name)
    tool.UpdateAssemblies()
    path = outdir / "gearbox.step"
    _write_step(doc, path, "MM", pcurves=GEARBOX_PCURVES)
    return path


def write_gearbox_parts(folder: Path) -> list[Path]:
    """FOLDER/<name>.step for every gearbox part: one named, coloured solid per file, in mm,
    in its place in the gearbox (a directory of parts that merges into the assembly)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, shape, rgb in gearbox_parts():
        doc, tool = _new_doc()
        label = tool.AddShape(shape, False)
        _name(label, name)
        _color(doc, label, rgb)
        paths.append(folder / f"{name}.step")
        _write_step(doc, paths[-1], "MM", pcurves=GEARBOX_PCURVES)
    return paths


def write_patches(outdir: Path) -> Path:
    writer = IGESControl_Writer("IN", 0)  # 0 = Faces: each face an IGES 144, no topology
    _set_static("write.iges.unit", "INCH")  # the enum spells it INCH; the constructor took "IN"
    _set_static("write.iges.brep.mode", 0)
    try:
        for face in quilt_faces():
            if not writer.AddShape(face):
                raise RuntimeError("patches.igs: AddShape failed")
        writer.ComputeModel()
        # The global section carries the date and the login name; pin them.
        model = writer.Model()
        gs = model.GlobalSection()
        gs.SetDate(TCollection_HAsciiString(IGES_STAMP))
        gs.SetLastChangeDate(TCollection_HAsciiString(IGES_STAMP))
        gs.SetFileName(TCollection_HAsciiString("patches.igs"))
        gs.SetAuthorName(TCollection_HAsciiString("prep sample_cad"))
        gs.SetCompanyName(TCollection_HAsciiString("prep"))
        model.SetGlobalSection(gs)
        path = outdir / "patches.igs"
        if not writer.Write(str(path)):
            raise RuntimeError("patches.igs: IGES write failed")
    finally:
        _set_static("write.iges.unit", "MM")
    return path


def main(argv: list[str]) -> int:
    outdir = Path(argv[1]) if len(argv) > 1 else HERE
    outdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    for write in (write_rim, write_body_panel, write_wheel_assembly, write_patches, write_gearbox):
        t = time.perf_counter()
        path = write(outdir)
        print(f"{path}  {path.stat().st_size / 1000:7.1f} kB  {time.perf_counter() - t:5.2f} s")
    print(f"total {time.perf_counter() - t0:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
