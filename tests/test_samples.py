"""Measured facts about the committed sample CAD files in sample_cad/.

Every file is read back with OCP directly (not through prep), so a failure here means the
sample itself is wrong, not the pipeline. Lengths are asserted in mm, the OCCT session
unit: wheel_assembly.step is written in metres and patches.igs in inches, so sizes that
come back right prove the readers converted. gearbox.step is also checked against the
single-part files that make_samples.write_gearbox_parts writes.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import SAMPLES, make_samples_module
from OCP.BRep import BRep_Tool
from OCP.BRepAdaptor import BRepAdaptor_Curve, BRepAdaptor_Curve2d, BRepAdaptor_Surface
from OCP.BRepBndLib import BRepBndLib
from OCP.BRepCheck import BRepCheck_Analyzer
from OCP.BRepClass3d import BRepClass3d, BRepClass3d_SolidClassifier
from OCP.BRepGProp import BRepGProp
from OCP.BRepLProp import BRepLProp_SLProps
from OCP.Bnd import Bnd_Box
from OCP.gp import gp_Pnt
from OCP.GeomAbs import GeomAbs_BSplineSurface, GeomAbs_Plane
from OCP.GeomLib import GeomLib_IsPlanarSurface
from OCP.IFSelect import IFSelect_ReturnStatus
from OCP.GProp import GProp_GProps
from OCP.IGESControl import IGESControl_Reader
from OCP.Interface import Interface_Static
from OCP.Quantity import Quantity_Color
from OCP.STEPCAFControl import STEPCAFControl_Reader
from OCP.STEPControl import STEPControl_Reader
from OCP.TCollection import TCollection_ExtendedString
from OCP.TDataStd import TDataStd_Name
from OCP.TDF import TDF_Label, TDF_LabelSequence
from OCP.TDocStd import TDocStd_Document
from OCP.TopAbs import TopAbs_EDGE, TopAbs_FACE, TopAbs_IN, TopAbs_OUT, TopAbs_SHELL, TopAbs_SOLID
from OCP.TopExp import TopExp, TopExp_Explorer
from OCP.TopoDS import TopoDS, TopoDS_Shape
from OCP.TopTools import TopTools_IndexedDataMapOfShapeListOfShape, TopTools_IndexedMapOfShape
from OCP.XCAFApp import XCAFApp_Application
from OCP.XCAFDoc import (
    XCAFDoc_ColorGen,
    XCAFDoc_ColorSurf,
    XCAFDoc_ColorTool,
    XCAFDoc_DocumentTool,
    XCAFDoc_ShapeTool,
)

SCRIPT = SAMPLES / "make_samples.py"
FILES = ("rim.step", "body_panel.step", "wheel_assembly.step", "patches.igs", "gearbox.step")

# Linear RGB written by make_samples.py (XCAF stores linear; STEP carries sRGB).
RED = (0.50, 0.02, 0.03)
SILVER = (0.80, 0.80, 0.82)
TYRE_BLACK = (0.04, 0.04, 0.045)
HOUSING_GREY = (0.30, 0.31, 0.33)
BOLT_STEEL = (0.12, 0.12, 0.13)

GEARBOX_PARTS = (["housing"] + [f"gear_{i}" for i in (1, 2, 3)] + [f"shaft_{i}" for i in (1, 2, 3)]
                 + [f"bolt_{i}" for i in range(1, 9)])
BOLT_TURNS_DEG = (7, 23, 41, 58, 77, 94, 113, 131)  # bolt_1 .. bolt_8, about their own axes

DONE = IFSelect_ReturnStatus.IFSelect_RetDone


# ---------------------------------------------------------------- readers

def _session_unit_is_mm() -> None:
    # The size assertions below are only meaningful if the reader targets mm.
    assert Interface_Static.CVal_s("xstep.cascade.unit") == "MM"


def read_step(path: Path) -> TopoDS_Shape:
    reader = STEPControl_Reader()
    _session_unit_is_mm()
    status = reader.ReadFile(str(path))
    assert status == DONE, f"{path.name}: ReadFile -> {status}"
    assert reader.TransferRoots() > 0, f"{path.name}: nothing transferred"
    shape = reader.OneShape()
    assert not shape.IsNull()
    return shape


def read_step_doc(path: Path) -> TDocStd_Document:
    doc = TDocStd_Document(TCollection_ExtendedString("MDTV-XCAF"))
    XCAFApp_Application.GetApplication_s().InitDocument(doc)
    reader = STEPCAFControl_Reader()
    reader.SetColorMode(True)
    reader.SetNameMode(True)
    _session_unit_is_mm()
    status = reader.ReadFile(str(path))
    assert status == DONE, f"{path.name}: ReadFile -> {status}"
    assert reader.Transfer(doc), f"{path.name}: XCAF transfer failed"
    return doc


def read_iges(path: Path) -> tuple[TopoDS_Shape, IGESControl_Reader]:
    reader = IGESControl_Reader()
    _session_unit_is_mm()
    status = reader.ReadFile(str(path))
    assert status == DONE, f"{path.name}: ReadFile -> {status}"
    assert reader.TransferRoots() > 0, f"{path.name}: nothing transferred"
    shape = reader.OneShape()
    assert not shape.IsNull()
    return shape, reader


def read_any(path: Path) -> TopoDS_Shape:
    return read_iges(path)[0] if path.suffix == ".igs" else read_step(path)


# ---------------------------------------------------------------- measures

def subshapes(shape: TopoDS_Shape, kind) -> list[TopoDS_Shape]:
    """Every occurrence (instances counted once per placement)."""
    out, exp = [], TopExp_Explorer(shape, kind)
    while exp.More():
        out.append(exp.Current())
        exp.Next()
    return out


def bbox(shape: TopoDS_Shape) -> tuple[float, ...]:
    """Tight box from the exact geometry (no mesh, no tolerance gap): for size facts.

    AddOptimal takes ~2 s on the rim's tori, so assemblies go through `assembly_bbox`.
    """
    box = Bnd_Box()
    BRepBndLib.AddOptimal_s(shape, box, False, False)
    return box.Get()  # xmin, ymin, zmin, xmax, ymax, zmax (mm)


def quick_bbox(shape: TopoDS_Shape) -> tuple[float, ...]:
    """Fast, deterministic but loose box (B-spline pole hulls): for run-to-run comparison."""
    box = Bnd_Box()
    BRepBndLib.Add_s(shape, box, False)
    return box.Get()


def extents(box: tuple[float, ...]) -> tuple[float, float, float]:
    x0, y0, z0, x1, y1, z1 = box
    return x1 - x0, y1 - y0, z1 - z0


def edge_face_counts(shape: TopoDS_Shape) -> list[int]:
    """Face uses of each distinct edge: 1 = free boundary (a seam lists its face twice)."""
    ancestors = TopTools_IndexedDataMapOfShapeListOfShape()
    TopExp.MapShapesAndAncestors_s(shape, TopAbs_EDGE, TopAbs_FACE, ancestors)
    return [ancestors.FindFromIndex(i).Size() for i in range(1, ancestors.Extent() + 1)]


def label_name(label: TDF_Label) -> str | None:
    attr = TDataStd_Name()
    if not label.FindAttribute(TDataStd_Name.GetID_s(), attr):
        return None
    return attr.Get().ToExtString()


def label_color(label: TDF_Label) -> tuple[float, float, float] | None:
    """Linear RGB of a prototype label (the STEP reader files it as a surface colour)."""
    color = Quantity_Color()
    for kind in (XCAFDoc_ColorSurf, XCAFDoc_ColorGen):
        # The label overload is static (GetColor_s); the member GetColor takes a shape.
        if XCAFDoc_ColorTool.GetColor_s(label, kind, color):
            return color.Red(), color.Green(), color.Blue()
    return None


def close_rgb(a, b, tol=2e-3) -> bool:
    return a is not None and all(abs(x - y) <= tol for x, y in zip(a, b))


# ---------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def rim():
    return read_step(SAMPLES / "rim.step")


@pytest.fixture(scope="module")
def panel():
    return read_step(SAMPLES / "body_panel.step")


@pytest.fixture(scope="module")
def assembly_doc():
    return read_step_doc(SAMPLES / "wheel_assembly.step")


@pytest.fixture(scope="module")
def patches():
    return read_iges(SAMPLES / "patches.igs")


@pytest.fixture(scope="module")
def gearbox():
    """({name: (component label, prototype label, prototype shape)}, the document) of
    gearbox.step; the document owns the labels, so it stays alive beside them."""
    doc = read_step_doc(SAMPLES / "gearbox.step")
    _, root, inst = _assembly(doc)
    assert label_name(root) == "gearbox"
    parts = {n: (c, p, XCAFDoc_ShapeTool.GetShape_s(p)) for n, (c, p) in inst.items()}
    return parts, doc


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    """make_samples.py run once into a fresh folder."""
    out = tmp_path_factory.mktemp("regenerated")
    run = subprocess.run([sys.executable, str(SCRIPT), str(out)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    return out


# ---------------------------------------------------------------- files

@pytest.mark.parametrize("name", FILES)
def test_file_is_committed_size(name):
    path = SAMPLES / name
    assert path.is_file(), f"{name} missing: run sample_cad/make_samples.py"
    assert 1_000 < path.stat().st_size < 600_000


def test_total_size_under_2mb():
    assert sum((SAMPLES / n).stat().st_size for n in FILES) < 2_000_000


# ---------------------------------------------------------------- rim

def test_rim_is_one_valid_solid(rim):
    solids = subshapes(rim, TopAbs_SOLID)
    assert len(solids) == 1
    assert BRepCheck_Analyzer(solids[0]).IsValid()
    assert BRepCheck_Analyzer(rim).IsValid()


def test_rim_size_mm(rim):
    dx, dy, dz = extents(bbox(rim))
    assert dx == pytest.approx(430, abs=1)
    assert dy == pytest.approx(430, abs=1)
    assert dz == pytest.approx(200, abs=1)


def test_rim_closed_and_featured(rim):
    counts = edge_face_counts(rim)
    assert counts and all(c == 2 for c in counts), "solid must be closed (every edge on 2 faces)"
    assert len(subshapes(rim, TopAbs_FACE)) > 80  # barrel, blends, 5 windows, bore, 5 holes


def test_rim_named():
    doc = read_step_doc(SAMPLES / "rim.step")
    free = TDF_LabelSequence()
    XCAFDoc_DocumentTool.ShapeTool_s(doc.Main()).GetFreeShapes(free)
    assert free.Length() == 1
    assert label_name(free.Value(1)) == "rim"
    assert close_rgb(label_color(free.Value(1)), SILVER)
    text = (SAMPLES / "rim.step").read_text()
    assert "SI_UNIT(.MILLI.,.METRE.)" in text


# ---------------------------------------------------------------- body panel

def test_panel_is_one_open_bspline_shell(panel):
    assert not subshapes(panel, TopAbs_SOLID)
    shells = subshapes(panel, TopAbs_SHELL)
    assert len(shells) == 1
    assert BRepCheck_Analyzer(shells[0]).IsValid()
    faces = subshapes(panel, TopAbs_FACE)
    assert len(faces) >= 4
    for f in faces:
        face = TopoDS.Face_s(f)
        assert BRepAdaptor_Surface(face).GetType() == GeomAbs_BSplineSurface
        assert not GeomLib_IsPlanarSurface(BRep_Tool.Surface_s(face), 1e-3).IsPlanar()


def test_panel_faces_doubly_curved(panel):
    for f in subshapes(panel, TopAbs_FACE):
        surf = BRepAdaptor_Surface(TopoDS.Face_s(f))
        u = 0.5 * (surf.FirstUParameter() + surf.LastUParameter())
        v = 0.5 * (surf.FirstVParameter() + surf.LastVParameter())
        props = BRepLProp_SLProps(surf, u, v, 2, 1e-9)
        assert props.IsCurvatureDefined()
        # Both principal curvatures non-zero: radii of a few metres, not a cylinder.
        assert abs(props.MinCurvature()) > 1e-5 and abs(props.MaxCurvature()) > 1e-5
        assert props.GaussianCurvature() > 1e-9


def test_panel_has_free_boundary_and_shared_seams(panel):
    counts = edge_face_counts(panel)
    free, shared = counts.count(1), counts.count(2)
    assert free > 0, "a surface model must have a free outer boundary"
    assert shared > 0, "patches must be sewn (edges shared by two faces)"
    assert free + shared == len(counts)
    assert (free, shared) == (10, 7)  # a 3 x 2 grid


def test_panel_patches_meet_tangent(panel):
    """G1: along every shared edge both faces have the same normal."""
    ancestors = TopTools_IndexedDataMapOfShapeListOfShape()
    TopExp.MapShapesAndAncestors_s(panel, TopAbs_EDGE, TopAbs_FACE, ancestors)
    checked = 0
    for i in range(1, ancestors.Extent() + 1):
        faces = list(ancestors.FindFromIndex(i))
        if len(faces) != 2:
            continue
        edge = TopoDS.Edge_s(ancestors.FindKey(i))
        curve = BRepAdaptor_Curve(edge)
        for k in range(5):
            t0, t1 = curve.FirstParameter(), curve.LastParameter()
            t = t0 + (t1 - t0) * (k + 0.5) / 5
            normals = []
            for f in faces:
                face = TopoDS.Face_s(f)
                uv = BRepAdaptor_Curve2d(edge, face).Value(t)
                props = BRepLProp_SLProps(BRepAdaptor_Surface(face), uv.X(), uv.Y(), 1, 1e-9)
                assert props.IsNormalDefined()
                n = props.Normal()
                if face.Orientation() != faces[0].Orientation():
                    n.Reverse()
                normals.append(n)
            assert normals[0].Angle(normals[1]) < 1e-4  # radians
            checked += 1
    assert checked == 7 * 5


def test_panel_size_name_color(panel):
    dx, dy, dz = extents(bbox(panel))
    assert dx == pytest.approx(1200, abs=1)
    assert dy == pytest.approx(800, abs=1)
    assert 50 < dz < 200
    doc = read_step_doc(SAMPLES / "body_panel.step")
    free = TDF_LabelSequence()
    XCAFDoc_DocumentTool.ShapeTool_s(doc.Main()).GetFreeShapes(free)
    assert free.Length() == 1
    assert label_name(free.Value(1)) == "body_panel"
    assert close_rgb(label_color(free.Value(1)), RED)


# ---------------------------------------------------------------- assembly

def _assembly(doc):
    tool = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    free = TDF_LabelSequence()
    tool.GetFreeShapes(free)
    assert free.Length() == 1, "one root"
    root = free.Value(1)
    assert XCAFDoc_ShapeTool.IsAssembly_s(root)
    comps = TDF_LabelSequence()
    assert XCAFDoc_ShapeTool.GetComponents_s(root, comps, False)
    instances = {}
    for i in range(1, comps.Length() + 1):
        comp = comps.Value(i)
        assert XCAFDoc_ShapeTool.IsReference_s(comp)
        proto = TDF_Label()
        assert XCAFDoc_ShapeTool.GetReferredShape_s(comp, proto)
        instances[label_name(comp)] = (comp, proto)
    return tool, root, instances


def test_assembly_four_rims_share_one_prototype(assembly_doc):
    _, root, inst = _assembly(assembly_doc)
    assert label_name(root) == "car"
    rims = {n: v for n, v in inst.items() if n and n.startswith("rim_")}
    assert sorted(rims) == ["rim_FL", "rim_FR", "rim_RL", "rim_RR"]
    protos = {v[1].Tag() for v in rims.values()}
    assert len(protos) == 1, "the 4 rims must reference one prototype label"
    proto = next(iter(rims.values()))[1]
    assert label_name(proto) == "rim"
    assert XCAFDoc_ShapeTool.IsSimpleShape_s(proto)
    shapes = [XCAFDoc_ShapeTool.GetShape_s(v[0]) for v in rims.values()]
    assert all(s.TShape() == shapes[0].TShape() for s in shapes)  # one B-rep, 4 placements
    places = {tuple(round(c) for c in s.Location().Transformation().TranslationPart().Coord())
              for s in shapes}
    assert len(places) == 4


def test_assembly_tyres_and_body(assembly_doc):
    _, _, inst = _assembly(assembly_doc)
    tyres = {n: v for n, v in inst.items() if n and n.startswith("tyre_")}
    assert sorted(tyres) == ["tyre_FL", "tyre_FR", "tyre_RL", "tyre_RR"]
    assert len({v[1].Tag() for v in tyres.values()}) == 1
    assert label_name(next(iter(tyres.values()))[1]) == "tyre"
    assert label_name(inst["body"][1]) == "body"
    assert len(inst) == 9


def test_assembly_colors(assembly_doc):
    _, _, inst = _assembly(assembly_doc)
    assert close_rgb(label_color(inst["body"][1]), RED)
    assert close_rgb(label_color(inst["rim_FL"][1]), SILVER)
    assert close_rgb(label_color(inst["tyre_FL"][1]), TYRE_BLACK)


def test_assembly_step_is_instanced_in_the_file():
    """One rim PRODUCT, used by 4 NAUOs that all point at the same product definition."""
    flat = re.sub(r"\s*\n\s*", "", (SAMPLES / "wheel_assembly.step").read_text())
    assert len(re.findall(r"=PRODUCT\('rim',", flat.replace(" ", ""))) == 1
    nauo = re.findall(
        r"NEXT_ASSEMBLY_USAGE_OCCURRENCE\('[^']*','(rim_\w+)','[^']*',(#\d+),(#\d+)", flat)
    assert sorted(n for n, _, _ in nauo) == ["rim_FL", "rim_FR", "rim_RL", "rim_RR"]
    assert len({related for _, _, related in nauo}) == 1
    assert len({relating for _, relating, _ in nauo}) == 1  # all in the one 'car' assembly


def assembly_bbox(doc) -> tuple[tuple[float, ...], dict[str, tuple[float, ...]]]:
    """Exact box of a one-level assembly, and of each prototype (by name).

    Each prototype is measured once and its box placed: exact here, as every placement
    rotates by multiples of 90 degrees.
    """
    _, _, inst = _assembly(doc)
    proto_boxes: dict[str, Bnd_Box] = {}
    total = Bnd_Box()
    for comp, proto in inst.values():
        name = label_name(proto)
        if name not in proto_boxes:
            proto_boxes[name] = Bnd_Box()
            shape = XCAFDoc_ShapeTool.GetShape_s(proto)
            BRepBndLib.AddOptimal_s(shape, proto_boxes[name], False, False)
        trsf = XCAFDoc_ShapeTool.GetLocation_s(comp).Transformation()
        total.Add(proto_boxes[name].Transformed(trsf))
    return total.Get(), {n: b.Get() for n, b in proto_boxes.items()}


def test_assembly_written_in_metres_read_in_mm(assembly_doc):
    text = (SAMPLES / "wheel_assembly.step").read_text()
    assert "SI_UNIT($,.METRE.)" in text and ".MILLI." not in text
    (x0, y0, z0, x1, y1, z1), protos = assembly_bbox(assembly_doc)
    assert x1 - x0 == pytest.approx(4000, abs=1)  # body length: proves the m -> mm conversion
    assert y1 - y0 == pytest.approx(1820, abs=2)  # track 1600 + tyre width
    assert z0 == pytest.approx(0, abs=0.5)  # tyres stand on the ground
    assert 1000 < z1 - z0 < 1600
    assert extents(protos["rim"]) == pytest.approx((430, 430, 200), abs=0.5)  # in its own frame
    assert extents(protos["tyre"]) == pytest.approx((640, 640, 220), abs=0.5)


def test_assembly_placements_rotate(assembly_doc):
    _, _, inst = _assembly(assembly_doc)
    for tag, side in (("FL", 1), ("FR", -1), ("RL", 1), ("RR", -1)):
        trsf = XCAFDoc_ShapeTool.GetLocation_s(inst[f"rim_{tag}"][0]).Transformation()
        axis = trsf.HVectorialPart().Column(3)  # where the rim's own +Z (outboard) goes
        assert (axis.X(), axis.Y(), axis.Z()) == pytest.approx((0, side, 0), abs=1e-9)
        centre = gp_Pnt(0, 0, 100).Transformed(trsf)  # the rim's own centre, in mm
        assert (abs(centre.X()), centre.Y(), centre.Z()) == pytest.approx((1300, 800 * side, 320))


def test_assembly_solids_valid():
    solids = subshapes(read_step(SAMPLES / "wheel_assembly.step"), TopAbs_SOLID)
    assert len(solids) == 9  # body + 4 rims + 4 tyres
    assert all(BRepCheck_Analyzer(s).IsValid() for s in solids)


# ---------------------------------------------------------------- IGES patches

def test_patches_nine_unsewn_bspline_faces(patches):
    shape, _ = patches
    faces = subshapes(shape, TopAbs_FACE)
    assert len(faces) == 9
    assert not subshapes(shape, TopAbs_SHELL)
    for f in faces:
        face = TopoDS.Face_s(f)
        assert BRepAdaptor_Surface(face).GetType() == GeomAbs_BSplineSurface
        assert BRepCheck_Analyzer(face).IsValid()
    counts = edge_face_counts(shape)
    assert counts and all(c == 1 for c in counts), "no edge may be shared"


def test_patches_share_boundaries_geometrically(patches):
    """Unsewn but watertight-looking: every interior edge has a coincident twin."""
    shape, _ = patches
    edges = TopTools_IndexedMapOfShape()
    TopExp.MapShapes_s(shape, TopAbs_EDGE, edges)
    mids = []
    for i in range(1, edges.Extent() + 1):
        c = BRepAdaptor_Curve(TopoDS.Edge_s(edges.FindKey(i)))
        mids.append(c.Value(0.5 * (c.FirstParameter() + c.LastParameter())))
    twins = sum(1 for a in mids if sum(1 for b in mids if a.Distance(b) < 1e-3) == 2)
    assert twins == 2 * 12  # a 3 x 3 quilt has 12 interior seams, each seen twice


def test_patches_written_in_inches_read_in_mm(patches):
    shape, reader = patches
    gs = reader.IGESModel().GlobalSection()
    assert gs.UnitFlag() == 1 and gs.UnitName().ToCString() == "INCH"
    dx, dy, dz = extents(bbox(shape))
    assert dx == pytest.approx(600, abs=0.5)  # proves the inch -> mm conversion
    assert dy == pytest.approx(600, abs=0.5)
    assert 10 < dz < 100


# ---------------------------------------------------------------- gearbox

def volume_area(shape: TopoDS_Shape) -> tuple[float, float]:
    props = GProp_GProps()
    BRepGProp.VolumeProperties_s(shape, props)
    volume = props.Mass()
    BRepGProp.SurfaceProperties_s(shape, props)
    return volume, props.Mass()


def _housing_shells(housing: TopoDS_Shape) -> tuple[TopoDS_Shape, TopoDS_Shape]:
    """(outer skin, void skin) of the housing's one solid."""
    solids = subshapes(housing, TopAbs_SOLID)
    assert len(solids) == 1
    shells = subshapes(solids[0], TopAbs_SHELL)
    assert len(shells) == 2, "a closed casing is an outer shell and one void shell"
    outer = BRepClass3d.OuterShell_s(TopoDS.Solid_s(solids[0]))
    void = [s for s in shells if not s.IsSame(outer)]
    assert len(void) == 1
    return outer, void[0]


def test_gearbox_one_product_per_part(gearbox):
    parts, _ = gearbox
    assert sorted(parts) == sorted(GEARBOX_PARTS)
    assert len({p.Tag() for _, p, _ in parts.values()}) == len(GEARBOX_PARTS)
    for name, (comp, proto, shape) in parts.items():
        assert label_name(proto) == name
        assert XCAFDoc_ShapeTool.IsSimpleShape_s(proto)
        assert len(subshapes(shape, TopAbs_SOLID)) == 1, name
        assert BRepCheck_Analyzer(shape).IsValid(), name
        # The writer stores an identity placement per usage: geometry is in place already.
        trsf = XCAFDoc_ShapeTool.GetLocation_s(comp).Transformation()
        assert trsf.TranslationPart().Modulus() < 1e-9, name
        m = trsf.HVectorialPart()
        assert all(abs(m.Value(i, j) - (i == j)) < 1e-12
                   for i in (1, 2, 3) for j in (1, 2, 3)), name


def test_gearbox_colors(gearbox):
    parts, _ = gearbox
    color = {n: label_color(p) for n, (_, p, _) in parts.items()}
    assert close_rgb(color["housing"], HOUSING_GREY)
    assert all(close_rgb(color[f"bolt_{i}"], BOLT_STEEL) for i in range(1, 9))
    # Gears and shafts: each its own colour, unlike the housing's and the bolts'.
    palette = [color[n] for n in GEARBOX_PARTS if n.startswith(("gear_", "shaft_"))]
    palette += [color["housing"], color["bolt_1"]]
    assert len(palette) == 8
    for k, a in enumerate(palette):
        for b in palette[k + 1:]:
            assert max(abs(x - y) for x, y in zip(a, b)) > 0.05, (a, b)


def test_gearbox_file_facts():
    text = (SAMPLES / "gearbox.step").read_text()
    flat = re.sub(r"\s*\n\s*", "", text)
    assert "SI_UNIT(.MILLI.,.METRE.)" in text
    products = re.findall(r"=PRODUCT\('(\w+)',", flat.replace(" ", ""))
    assert sorted(products) == sorted(["gearbox", *GEARBOX_PARTS])
    # Written without pcurves (make_samples.GEARBOX_PCURVES): the reader rebuilds them.
    assert "PCURVE(" not in text


def test_gearbox_housing_closed_with_a_void(gearbox):
    parts, _ = gearbox
    housing = parts["housing"][2]
    counts = edge_face_counts(housing)
    assert counts and all(c == 2 for c in counts), "every edge on 2 faces"
    outer, void = _housing_shells(housing)
    assert bbox(outer) == pytest.approx((-150, -100, 0, 150, 100, 160), abs=1e-6)
    assert bbox(void) == pytest.approx((-140, -90, 10, 140, 90, 150), abs=1e-6)
    solid = subshapes(housing, TopAbs_SOLID)[0]
    # The centre is in the void, so outside the solid; the walls are in it.
    for point, state in (((0, 0, 80), TopAbs_OUT), ((0, 0, 155), TopAbs_IN),
                         ((0, -95, 80), TopAbs_IN), ((0, 0, 165), TopAbs_OUT)):
        assert BRepClass3d_SolidClassifier(solid, gp_Pnt(*point), 1e-7).State() == state, point
    # The walls' volume: outer box less its 4 rounded corners (r 15), void likewise (r 5).
    corners = (4 - math.pi) * (15 ** 2 * 160 - 5 ** 2 * 140)
    walls = 300 * 200 * 160 - 280 * 180 * 140 - corners
    assert volume_area(housing)[0] == pytest.approx(walls, rel=1e-9)


def test_gearbox_gears_and_shafts_strictly_inside_the_void(gearbox):
    parts, _ = gearbox
    _, void = _housing_shells(parts["housing"][2])
    vx0, vy0, vz0, vx1, vy1, vz1 = bbox(void)
    inside = [n for n in GEARBOX_PARTS if n.startswith(("gear_", "shaft_"))]
    assert len(inside) == 6
    for name in inside:
        x0, y0, z0, x1, y1, z1 = bbox(parts[name][2])
        # 5 mm keeps them clear of the void's rounded vertical edges (r 5) too.
        margin = min(x0 - vx0, y0 - vy0, z0 - vz0, vx1 - x1, vy1 - y1, vz1 - z1)
        assert margin > 5, (name, margin)
    for i in (1, 2, 3):  # each shaft runs through its gear's bore
        gx0, gy0, gz0, gx1, gy1, gz1 = bbox(parts[f"gear_{i}"][2])
        sx0, sy0, sz0, sx1, sy1, sz1 = bbox(parts[f"shaft_{i}"][2])
        assert sy0 < gy0 and sy1 > gy1
        assert (sx0 + sx1) / 2 == pytest.approx((gx0 + gx1) / 2, abs=1e-3)
        assert (sz0 + sz1) / 2 == pytest.approx((gz0 + gz1) / 2, abs=1e-3)


def _hex_turn_deg(bolt: TopoDS_Shape, axis: str) -> float:
    """Turn of a bolt's hexagon about its own axis, mod 60 degrees (0: a corner on +X)."""
    turns = []
    for f in subshapes(bolt, TopAbs_FACE):
        surf = BRepAdaptor_Surface(TopoDS.Face_s(f))
        if surf.GetType() != GeomAbs_Plane:
            continue
        n = surf.Plane().Axis().Direction()
        # The flats' normals are perpendicular to the axis; the bolt's own Y went to +Z on
        # the side face.
        along, u, v = ((n.Z(), n.X(), n.Y()) if axis == "z" else (n.Y(), n.X(), n.Z()))
        if abs(along) < 1e-9:
            turns.append((math.degrees(math.atan2(v, u)) - 30) % 60)
    assert len(turns) == 6
    assert max(turns) - min(turns) < 1e-6 or max(turns) - min(turns) > 60 - 1e-6
    return turns[0]


def test_gearbox_bolts_congruent_but_not_instanced(gearbox):
    parts, _ = gearbox
    bolts = [parts[f"bolt_{i}"][2] for i in range(1, 9)]
    measures = [volume_area(b) for b in bolts]
    v0, a0 = measures[0]
    hexagon = math.sqrt(3) / 2 * 16 ** 2  # 16 mm across flats
    assert v0 == pytest.approx(hexagon * 6.4 + math.pi * 5 ** 2 * 8)
    for v, a in measures:
        assert v == pytest.approx(v0, rel=1e-6) and a == pytest.approx(a0, rel=1e-6)
    assert not any(a.IsPartner(b) for k, a in enumerate(bolts) for b in bolts[k + 1:]), \
        "8 B-reps, not one shared"
    # Heads on the housing's faces, shanks ending inside the 10 mm wall (not in the void).
    for i, b in enumerate(bolts):
        x0, y0, z0, x1, y1, z1 = bbox(b)
        if i < 4:
            assert (z0, z1) == pytest.approx((152, 166.4), abs=1e-6)
        else:
            assert (y0, y1) == pytest.approx((-106.4, -92), abs=1e-6)
    turns = [_hex_turn_deg(b, "z" if i < 4 else "y") for i, b in enumerate(bolts)]
    assert turns == pytest.approx([t % 60 for t in BOLT_TURNS_DEG], abs=1e-6)
    # In the file: one PRODUCT per part, each used by one NAUO, none shared.
    flat = re.sub(r"\s*\n\s*", "", (SAMPLES / "gearbox.step").read_text())
    nauo = re.findall(
        r"NEXT_ASSEMBLY_USAGE_OCCURRENCE\('[^']*','(\w+)','[^']*',(#\d+),(#\d+)", flat)
    assert sorted(n for n, _, _ in nauo) == sorted(GEARBOX_PARTS)
    assert len({related for _, _, related in nauo}) == len(GEARBOX_PARTS)


def test_gearbox_part_files_match_the_assembly(gearbox, tmp_path):
    parts, _ = gearbox
    paths = make_samples_module().write_gearbox_parts(tmp_path)
    assert sorted(p.name for p in paths) == sorted(f"{n}.step" for n in GEARBOX_PARTS)
    for path in paths:
        doc = read_step_doc(path)
        free = TDF_LabelSequence()
        XCAFDoc_DocumentTool.ShapeTool_s(doc.Main()).GetFreeShapes(free)
        assert free.Length() == 1, path.name
        label = free.Value(1)
        assert label_name(label) == path.stem
        _, proto, shape = parts[path.stem]
        assert close_rgb(label_color(label), label_color(proto))
        single = XCAFDoc_ShapeTool.GetShape_s(label)
        assert volume_area(single) == pytest.approx(volume_area(shape), rel=1e-9)
        assert quick_bbox(single) == pytest.approx(quick_bbox(shape), abs=1e-6)


# ---------------------------------------------------------------- regeneration

def _facts(path: Path):
    shape = read_any(path)
    return len(subshapes(shape, TopAbs_FACE)), quick_bbox(shape)


def test_make_samples_reproduces_committed_files(regenerated):
    for name in FILES:
        new, old = _facts(regenerated / name), _facts(SAMPLES / name)
        assert new[0] == old[0], f"{name}: face count {new[0]} != committed {old[0]}"
        scale = max(abs(x) for x in old[1])
        for a, b in zip(new[1], old[1]):
            assert math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-6 * scale), (
                f"{name}: bbox {new[1]} != committed {old[1]}")


def test_make_samples_gearbox_byte_identical(regenerated):
    assert (regenerated / "gearbox.step").read_bytes() == (SAMPLES / "gearbox.step").read_bytes()
