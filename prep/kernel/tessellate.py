"""Tessellate a B-rep prototype by chord error, measure the error achieved, and refine the
faces that miss it.

In:  a `CadPrototype` (OCCT shape, faces in a fixed order, colours) and `MeshSettings`.
Out: a `prep.mesh.part.Part` (triangles per B-rep face, exact-surface normals and (u, v), each
     triangle's measured deviation) and a
     `MeshReport` with the measured deviation against the exact surfaces.
Units: mm for lengths, degrees for angles in settings (OCCT takes radians).

OCCT's deflection is a target, not a guarantee: its mesher checks the chord error at a few
points only. So every face is measured here (triangle centroids and edge midpoints, where
the chord error of a flat triangle over a curved surface peaks), and in guarantee mode the
faces over the tolerance are re-meshed tighter, alone, until they hold or the budget runs
out. Neighbouring faces are re-meshed after them so they reuse the finer edge polygons:
shared B-rep edges stay conforming, with no cracks.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from OCP.BRep import BRep_Builder, BRep_Tool
from OCP.BRepAdaptor import BRepAdaptor_Surface
from OCP.BRepGProp import BRepGProp
from OCP.BRepMesh import BRepMesh_IncrementalMesh
from OCP.BRepTools import BRepTools
from OCP.GeomAbs import GeomAbs_SurfaceType as ST
from OCP.gp import gp_Pnt, gp_Pnt2d, gp_Vec
from OCP.GProp import GProp_GProps
from OCP.IMeshTools import (IMeshTools_MeshAlgoType_Delabella, IMeshTools_MeshAlgoType_Watson,
                            IMeshTools_Parameters)
from OCP.ShapeAnalysis import ShapeAnalysis_Surface
from OCP.TopAbs import TopAbs_EDGE, TopAbs_FACE, TopAbs_REVERSED
from OCP.TopExp import TopExp, TopExp_Explorer
from OCP.TopLoc import TopLoc_Location
from OCP.TopoDS import TopoDS, TopoDS_Compound
from OCP.TopTools import TopTools_IndexedDataMapOfShapeListOfShape, TopTools_IndexedMapOfShape

from prep.kernel import geometry
from prep.kernel.read import CadPrototype
from prep.kernel.triangulation import FaceTriangulation, copy_triangulations
from prep.errors import TessellationError
from prep.mesh.part import Part
from prep.mesh.canonical import canonical_mesh
from prep.mesh.subdivide import boundary_edges, split_edges, unique_edges
from prep.mesh.edges import coincidence_eps, merge_coincident
from prep.mesh.proximity import nearest, nearest_within

log = logging.getLogger(__name__)

_ALGOS = {"delabella": IMeshTools_MeshAlgoType_Delabella, "watson": IMeshTools_MeshAlgoType_Watson}

# How the triangle count of a face grows as the chord tolerance shrinks: N ~ d^-e. Doubly
# curved faces refine in both directions (e = 1), singly curved ones in one (e = 1/2),
# planes not at all. Used to predict budgets before meshing.
_GROWTH = {ST.GeomAbs_Plane: 0.0, ST.GeomAbs_Cylinder: 0.5, ST.GeomAbs_Cone: 0.5,
           ST.GeomAbs_SurfaceOfExtrusion: 0.5}


@dataclass(frozen=True)
class MeshSettings:
    """What the tessellation stage uses.

    Attributes:
        chord_tolerance_mm: absolute chord (sag) error allowed, mm, > 0.
        angle_deg: angular deflection between adjacent segments, degrees, (0, 90].
        angle_interior_deg: BRepMesh's angular deflection inside the faces, degrees, (0, 180],
            or None for angle_deg.
        max_edge_length_mm: longest triangle edge allowed, mm, or None for no limit.
        guarantee: measure and refine faces until each holds the tolerance.
        max_triangles: the part's triangle budget; refinement stops there, and a request
            predicted to need more fails before meshing.
        max_seconds: the part's time budget for refinement rounds.
        algo: OCCT 2D mesher, "delabella" (default, measured faster) or "watson".
        max_rounds: refinement rounds at most.
        optimize: after the guarantee, simplify each face's mesh as far as its exact
            surface allows (`prep.kernel.optimize`); False keeps BRepMesh's mesh as refined.
            False here (a direct caller asks for the stage); prep's settings table turns
            it on by default (`tessellation.optimize`).
        ideal: compute N_ideal (`prep.kernel.ideal`) at the measured deviation for the report.
    """

    chord_tolerance_mm: float
    angle_deg: float = 20.0
    angle_interior_deg: float | None = None
    max_edge_length_mm: float | None = None
    guarantee: bool = True
    max_triangles: int = 5_000_000
    max_seconds: float = 300.0
    algo: str = "delabella"
    max_rounds: int = 8
    optimize: bool = False
    ideal: bool = False


@dataclass(frozen=True)
class MeshReport:
    """What meshing one prototype achieved.

    guarantee is one of: "met" (every measured face within its target), "model_tolerance"
    (met, but some faces only to the file's own edge tolerance, which exceeds the request),
    "budget_triangles" / "budget_time" / "rounds" (refinement stopped with faces over),
    "stalled" (the faces still over did not improve when meshed tighter),
    "off" (guarantee mode disabled; measured only).
    """

    triangles: int
    tolerance_mm: float
    model_tolerance_mm: float
    max_deviation_mm: float
    p99_deviation_mm: float
    guarantee: str
    faces: int
    faces_over: int
    faces_refined: int
    faces_unmeshed: int
    faces_area_mismatch: int
    faces_unmeasured: int
    faces_occt_geometry: int
    rounds: int
    estimated_triangles: int
    seconds_mesh: float
    seconds_measure: float
    message: str = ""
    triangles_removed: int = 0
    seconds_optimize: float = 0.0
    ideal_triangles: float | None = None  # N_ideal at max_deviation_mm; None unless asked
    seconds_ideal: float = 0.0


@dataclass
class _FaceMesh:
    positions: np.ndarray  # (k, 3) float64 mm
    normals: np.ndarray    # (k, 3) float64 unit
    uv: np.ndarray         # (k, 2) float64
    tris: np.ndarray       # (t, 3) int64, outward CCW
    fingerprint: tuple     # of the OCCT triangulation these arrays came from
    cent_err: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (t,) mm, centroid samples
    edges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))  # (e, 2)
    edge_err: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (e,) mm, midpoint samples

    @property
    def deviations(self) -> np.ndarray:
        return np.concatenate([self.cent_err, self.edge_err])


# BRepMesh's curve tessellator holds every edge polygon to half the `Deflection` and half
# the `Angle` it is given (measured on a cylinder's circles: a 1 mm deflection and 20 degrees
# gave 10-degree segments, 0.01 mm gave 0.0049 mm chords; on rim.step at 0.1 mm the boundary
# midpoints peaked at 0.50 of the tolerance), while the faces get `DeflectionInterior` as
# given. Edges were therefore twice as fine as the settings ask, and since both faces of an
# edge share its polygon and the per-face optimize stage must keep it, they set the triangle
# count of boundary-dominated parts (rim.step at 0.1 mm: 17,666 of 34,425 vertices were
# boundary nodes). prep gives BRepMesh twice the angle and twice (1 - EDGE_RESERVE) of the
# deflection, so that each polygon turns by the angular setting per segment and keeps its
# chord error a little under the tolerance (rim.step at 0.1 mm: 50,956 triangles to
# 29,976, the boundary midpoints then peaking at 0.89 of it). The reserve: GCPnts samples
# the chord error, it does not bound it, and the guarantee re-meshes a face whose edge
# polygon passes the tolerance, which costs more than the triangles saved.
EDGE_RESERVE = 0.1


# BRepMesh's shortest segment, as a fraction of the deflection (OCCT's own default ratio).
# Below it the angular criterion alone refines: curvature radii far under the deflection
# turn by angle_deg per segment whatever the chord error, down to this size. At 0.01 (the
# earlier value) bearing.iges (faces 0.02 mm across) took 5,724 triangles at 0.1 mm and
# 13,921 at 0.01 mm, measuring 0.0007 mm, where 583 hold 0.0025 mm; the chord guarantee
# refines on its own wherever a face needs it, so the floor costs no accuracy.
MIN_SIZE = 0.1


def _params(deflection: float, angle_rad: float, algo: str, parallel: bool = True,
            interior_rad: float | None = None) -> IMeshTools_Parameters:
    p = IMeshTools_Parameters()
    p.Deflection = 2.0 * (1.0 - EDGE_RESERVE) * deflection
    p.DeflectionInterior = deflection
    # ForceFaceDeflection stays off: BRepMesh then meshes a face at the larger of its
    # DeflectionInterior and its edges' deflection, and the guarantee refines what passes
    # the tolerance, locally. That measured far fewer triangles than BRepMesh's own
    # interior at the tolerance, every face within it: at 0.1 mm body_panel.step 3,886
    # against 8,312, wheel_assembly.step 184,782 against 266,744; as1-oc-214-mat.stp at
    # 0.03 mm 1,956 against 25,308 (its B-spline hole faces took 1,513 each).
    p.Angle = min(2.0 * angle_rad, math.pi)
    # Inside the faces BRepMesh takes AngleInterior as given (OCCT's own default is twice
    # its Angle): `interior_rad` where the settings give one, else the edges' angle.
    p.AngleInterior = angle_rad if interior_rad is None else interior_rad
    p.MeshAlgo = _ALGOS[algo]
    p.Relative = False
    p.InParallel = parallel
    p.MinSize = max(deflection * MIN_SIZE, 1e-7)
    p.ControlSurfaceDeflection = True
    return p


def _compound(faces) -> TopoDS_Compound:
    comp = TopoDS_Compound()
    builder = BRep_Builder()
    builder.MakeCompound(comp)
    for f in faces:
        builder.Add(comp, f)
    return comp


def _run_mesher(shape, deflection, angle_rad, algo, parallel: bool = True, interior_rad: float | None = None) -> None:
    try:
        mesher = BRepMesh_IncrementalMesh(shape, _params(deflection, angle_rad, algo, parallel, interior_rad))
    except Exception as err:  # Standard_Failure from inside BRepMesh
        raise TessellationError(f"OCCT mesher failed ({err})") from err
    if not mesher.IsDone():
        raise TessellationError("OCCT mesher reported failure (IsDone() is false)")


def _unmeshed(faces) -> list:
    """The faces with a surface but no triangles."""
    out = []
    for f in faces:
        tri = BRep_Tool.Triangulation_s(f, TopLoc_Location())
        if (tri is None or tri.NbTriangles() == 0) and _has_geometry(f):
            out.append(f)
    return out


def _mesh(shape, faces, deflection, angle_rad, algo, interior_rad: float | None = None) -> int:
    """Mesh `shape` (whose faces include `faces`); where Delabella leaves a face with no
    triangles, mesh the shape again with Watson. Returns the number of faces that needed
    Watson.

    Why: on some valid faces (e.g. IGES surfaces of extrusion of gmsh/model1.igs, 6 of 28
    faces) OCCT 7.9.3's Delabella returns no triangles and no error flag, while Watson
    meshes them. The second call keeps every face already meshed at this deflection (BRepMesh
    reuses a consistent triangulation) and reuses their edge polygons, so the faces stay
    conforming.
    """
    _run_mesher(shape, deflection, angle_rad, algo, interior_rad=interior_rad)
    if algo == "watson":
        return 0
    missing = _unmeshed(faces)
    if missing:
        _run_mesher(shape, deflection, angle_rad, "watson", interior_rad=interior_rad)
    return len(missing)


# --------------------------------------------------------------------------- extraction

def _fingerprint(face) -> tuple | None:
    loc = TopLoc_Location()
    tri = BRep_Tool.Triangulation_s(face, loc)
    if tri is None:
        return None
    return (tri.NbNodes(), tri.NbTriangles(), tri.Deflection(), tri.Node(1).Coord())


def _surface_normals(face, adaptor, uv, positions) -> np.ndarray:
    """(k, 3) unit normals of the exact surface, natural orientation (Su x Sv); NaN where
    the surface is singular (sphere poles, cone apexes)."""
    kind = adaptor.GetType()
    grad = _analytic_gradient(adaptor, kind, positions)
    ev = geometry.cached_evaluator(face)
    if grad is not None:
        # The analytic gradient points away from the axis/centre; the parametric normal
        # may point the other way (indirect axis systems). Take the sign by a vote over
        # sampled vertices weighted by |Su x Sv|: one vertex is not enough, since at a
        # pole stored a hair past -pi/2 the parametric normal itself flips. (In bulk: the
        # vote point by point through OCCT was most of this stage's time on parts of
        # hundreds of small analytic faces.)
        pick = np.unique(np.linspace(0, len(uv) - 1, min(len(uv), 64)).astype(int))
        _, su, sv = ev.d1(uv[pick]) if ev is not None else _occt_d1(adaptor, uv[pick])
        g = grad[pick]
        ok = np.all(np.isfinite(g), axis=1)
        vote = float(np.einsum("ij,ij->i", cross(su, sv)[ok], g[ok]).sum())
        return grad if vote >= 0 else -grad
    _, su, sv = ev.d1(uv) if ev is not None else _occt_d1(adaptor, uv)
    return _unit_or_nan(cross(su, sv))


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (k, 3) arrays: np.cross written out, which costs a third
    of np.cross's time on large arrays and a tenth on the small ones of one face."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                     a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def _occt_d1(adaptor, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OCCT's points, Su and Sv (each (k, 3)) at (u, v) (k, 2), one call a point: the path
    for the surface kinds `prep.kernel.geometry` lacks."""
    pnt, du, dv = gp_Pnt(), gp_Vec(), gp_Vec()
    pts = np.empty((len(uv), 3))
    su = np.empty((len(uv), 3))
    sv = np.empty((len(uv), 3))
    for i in range(len(uv)):
        adaptor.D1(uv[i, 0], uv[i, 1], pnt, du, dv)
        pts[i] = pnt.Coord()
        su[i] = du.Coord()
        sv[i] = dv.Coord()
    return pts, su, sv


def _unit_or_nan(v: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(v, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = v / length
    u[(length[:, 0] < 1e-12 * max(1.0, float(np.max(length, initial=0.0))))] = np.nan
    return u


def _axis(ax3):
    return (np.array(ax3.Location().Coord()), np.array(ax3.Direction().Coord()))


def _analytic_gradient(adaptor, kind, p: np.ndarray) -> np.ndarray | None:
    """Unit gradient of the distance to an analytic surface at points p, or None."""
    if kind == ST.GeomAbs_Plane:
        _, n = _axis(adaptor.Plane().Position())
        return np.broadcast_to(n, p.shape).copy()
    if kind == ST.GeomAbs_Sphere:
        c, _ = _axis(adaptor.Sphere().Position())
        return _unit_or_nan(p - c)
    if kind in (ST.GeomAbs_Cylinder, ST.GeomAbs_Cone, ST.GeomAbs_Torus):
        surf = {ST.GeomAbs_Cylinder: adaptor.Cylinder, ST.GeomAbs_Cone: adaptor.Cone,
                ST.GeomAbs_Torus: adaptor.Torus}[kind]()
        o, a = _axis(surf.Position())
        q = p - o
        z = q @ a
        radial = _unit_or_nan(q - z[:, None] * a)
        if kind == ST.GeomAbs_Cylinder:
            return radial
        rho = np.linalg.norm(q - z[:, None] * a, axis=1)
        # Faces may lie on the far nappe of a cone or the inner sheet of a spindle torus
        # (minor radius > major): take, per point, the branch the point lies on.
        side = _branch(surf, kind, rho, z)[:, None]
        if kind == ST.GeomAbs_Cone:
            alpha = surf.SemiAngle()
            return _unit_or_nan(math.cos(alpha) * side * radial - math.sin(alpha) * a)
        centre = o + surf.MajorRadius() * side * radial
        return _unit_or_nan(p - centre)
    return None


def _branch_distances(surf, kind, rho, z):
    """Distances (2, s) to the two branches (+rho side, -rho side) of a cone or torus."""
    out = []
    for s in (1.0, -1.0):
        if kind == ST.GeomAbs_Cone:
            alpha = surf.SemiAngle()
            out.append(np.abs((s * rho - surf.RefRadius()) * math.cos(alpha) - z * math.sin(alpha)))
        else:
            out.append(np.abs(np.hypot(s * rho - surf.MajorRadius(), z) - surf.MinorRadius()))
    return np.array(out)


def _branch(surf, kind, rho, z) -> np.ndarray:
    d = _branch_distances(surf, kind, rho, z)
    return np.where(d[0] <= d[1], 1.0, -1.0)


def _extract_face(face, copied: FaceTriangulation | None = None) -> _FaceMesh | None:
    """The face's mesh in the part frame, or None where it has no triangles. `copied` is
    the face's entry from `copy_triangulations` where the caller copied many faces in one
    call (the copy costs far less per face that way); None copies it here."""
    tri = copied if copied is not None else copy_triangulations([face])[0]
    if tri is None:
        return None
    n = len(tri.nodes)
    positions = tri.nodes @ tri.rotation.T + tri.translation
    tris = tri.triangles
    has_surface = BRep_Tool.Surface_s(face) is not None if _has_geometry(face) else False
    uv = tri.uv if tri.uv is not None else np.zeros((n, 2))
    if has_surface and tri.uv is not None:
        normals = _surface_normals(face, BRepAdaptor_Surface(face, True), uv, positions)
    elif tri.normals is not None:
        normals = _unit_or_nan(tri.normals @ tri.rotation.T)
    else:
        normals = np.full((n, 3), np.nan)
    if face.Orientation() == TopAbs_REVERSED:
        tris = tris[:, [0, 2, 1]]
        normals = -normals
    normals = _fill_singular_normals(positions, tris, normals)
    # At a pole or apex OCCT joins the two seam-side copies of the singular node in a
    # triangle of zero area; it carries no surface and only confuses later stages.
    p = positions[tris]
    scale = 1e-12 * max(1.0, float(np.abs(positions).max(initial=0.0)))
    collapsed = ((np.linalg.norm(p[:, 0] - p[:, 1], axis=1) <= scale) | (np.linalg.norm(p[:, 1] - p[:, 2], axis=1) <= scale)
                 | (np.linalg.norm(p[:, 2] - p[:, 0], axis=1) <= scale))
    if collapsed.any() and not collapsed.all():
        tris = tris[~collapsed]
    return _FaceMesh(positions, normals, uv, tris, _fingerprint(face))


def _has_geometry(face) -> bool:
    loc = TopLoc_Location()
    return BRep_Tool.Surface_s(face, loc) is not None


def _fill_singular_normals(positions, tris, normals) -> np.ndarray:
    """Replace NaN normals (poles, apexes, tessellated-only faces) by the area-weighted
    mean of the adjacent triangles' normals: at a pole that is the pole's normal."""
    bad = ~np.all(np.isfinite(normals), axis=1)
    if not bad.any():
        return normals
    tn = cross(positions[tris[:, 1]] - positions[tris[:, 0]], positions[tris[:, 2]] - positions[tris[:, 0]])
    acc = np.zeros_like(positions)
    for k in range(3):
        np.add.at(acc, tris[:, k], tn)
    # OCCT gives an apex or pole one node per seam side (u = 0 and u = 2 pi), each with
    # part of the fan only: pool coincident singular nodes so they share the whole fan.
    idx = np.nonzero(bad)[0]
    labels = merge_coincident(positions[idx], 1e-9 * max(1.0, float(np.abs(positions).max(initial=0.0))))
    pooled = np.zeros((labels.max(initial=-1) + 1, 3))
    np.add.at(pooled, labels, acc[idx])
    acc[idx] = pooled[labels]
    filled = _unit_or_nan(acc)
    normals = normals.copy()
    normals[bad] = filled[bad]
    still = ~np.all(np.isfinite(normals), axis=1)
    normals[still] = (0.0, 0.0, 1.0)  # isolated vertex of zero-area triangles only
    return normals


# --------------------------------------------------------------------------- measuring

def distances(face, pts: np.ndarray, uvs: np.ndarray, close_guesses: bool = True) -> np.ndarray | None:
    """Distances (s,) float64 mm from points (s, 3) mm to the face's exact surface, given
    (s, 2) (u, v) guesses near their feet; None for a face without a surface
    (tessellated-only input). `close_guesses` False: the guesses may lie far from the
    feet (a nearest vertex's (u, v)), and feet on a surface bound go to OCCT's projector,
    whose global search stands behind its Newton."""
    if not _has_geometry(face):
        return None
    if len(pts) == 0:
        return np.zeros(0)
    adaptor = BRepAdaptor_Surface(face, True)
    d = _analytic_distance(adaptor, adaptor.GetType(), pts)
    if d is not None:
        return d
    out = np.empty(len(pts))
    todo = np.ones(len(pts), dtype=bool)
    ev = geometry.cached_evaluator(face)
    if ev is not None and ev.compiled:
        # Newton from the interpolated (u, v) over all samples at once (tests/test_geometry.py
        # holds it to OCCT's projector below within 1e-6 mm); the points where it did not
        # converge go to OCCT. With close guesses a foot on one bound of the surface is
        # kept: it is the closest point of the bounded surface (OCCT's projector at times
        # follows the end span's polynomial past the bound instead, and reports less than
        # any point of the face is off); a foot in a corner goes to OCCT (nurbs.project_many).
        # Measured on the trade-off sweep (bench/tradeoff.py, 73 settings): the same meshes
        # and deviations, measuring 29.9 s -> 17.0 s, bound feet having cost 0.2 to 0.4 ms
        # each through OCCT.
        u0, u1, v0, v1 = BRepTools.UVBounds_s(face)
        dist, _, ok = geometry.project(ev, pts, uvs, float(np.abs(pts).max(initial=1.0)),
                                       reach=((u0, u1), (v0, v1)), bound_ok=close_guesses)
        out[ok] = dist[ok]
        todo = ~ok
    if not todo.any():
        return out
    # OCCT's Newton projection from the interpolated (u, v); it falls back to a global
    # search where Newton fails.
    sas = ShapeAnalysis_Surface(BRep_Tool.Surface_s(face))
    p3, p2 = gp_Pnt(), gp_Pnt2d()
    for i in np.flatnonzero(todo).tolist():
        p3.SetCoord(*pts[i])
        p2.SetCoord(*uvs[i])
        sas.NextValueOfUV(p2, p3, 1e-9)
        out[i] = sas.Gap()
    return out


def remeasure_changed(faces, before: Part, after: Part) -> tuple[float, int, np.ndarray | None]:
    """Measure the triangles of `after` (a healed copy of `before`) that healing changed,
    against their faces' exact surfaces. Returns (max deviation mm over their centroid and
    edge-midpoint samples, number of changed triangles, `after`'s triangle_deviation:
    (m,) float32 mm, an unchanged triangle's value carried over from `before`, a changed
    one's the max of its fresh samples, NaN where its face has no surface; None where
    `before` carries none).

    Each corner of a triangle of face f is matched to a vertex face f had before within
    the coincidence distance (welding at that distance moves nothing a measurement could
    see). A triangle is unchanged when all three corners match and face f had a triangle
    of exactly those vertices. Every other triangle (a corner moved by a crack weld, a
    vertex zipped in from the neighbouring face, a hole fill) is sampled afresh, each
    sample's (u, v) guess that of the nearest vertex face f had. `faces` are the
    prototype's faces, indexed like `triangle_face`. Why not a bound (measured + most moved): a T-junction vertex moves
    its triangle onto the exact edge, closer to the surface, and the bound would fail
    parts whose mesh in fact holds.
    """
    m = len(after.triangles)
    if m == 0 or len(before.positions) == 0:
        return 0.0, 0, None if before.triangle_deviation is None else np.full(m, np.nan, dtype=np.float32)
    eps = coincidence_eps(before.positions)
    k = min(8, len(before.positions))
    near = nearest_within(before.positions, after.positions, eps, k)
    corners = after.triangles.reshape(-1)
    cand = near[corners]                                     # (3m, k), len(before) = none
    valid = cand < len(before.positions)
    face_of = np.where(valid, before.vertex_face[np.minimum(cand, len(before.positions) - 1)], -1)
    same = face_of == np.repeat(after.triangle_face, 3)[:, None]
    hit = same.any(axis=1)
    match = np.where(hit, cand[np.arange(len(cand)), same.argmax(axis=1)], -1).reshape(m, 3)
    known = (match >= 0).all(axis=1)
    # A triangle of matched corners is unchanged if face f had it (any corner order).
    n_old = len(before.positions) + 1
    key_old = np.sort(before.triangles, axis=1) @ np.array([n_old * n_old, n_old, 1], dtype=np.int64)
    key_new = np.sort(np.where(match >= 0, match, 0), axis=1) @ np.array([n_old * n_old, n_old, 1], dtype=np.int64)
    order = np.argsort(key_old, kind="stable")
    pos = np.clip(np.searchsorted(key_old[order], key_new), 0, len(key_old) - 1)
    had = (key_old[order][pos] == key_new) & (before.triangle_face[order][pos] == after.triangle_face)
    changed = ~(known & had)
    worst = 0.0
    p = after.positions
    per_triangle = None
    if before.triangle_deviation is not None:
        per_triangle = np.full(m, np.nan, dtype=np.float32)
        per_triangle[~changed] = before.triangle_deviation[order[pos[~changed]]]
    for f in np.unique(after.triangle_face[changed]).tolist():
        mine = np.flatnonzero(before.vertex_face == f)
        if len(mine) == 0:
            continue
        sel = np.flatnonzero(changed & (after.triangle_face == f))
        t = after.triangles[sel]
        pts = np.concatenate([p[t].mean(axis=1), 0.5 * (p[t[:, [0, 1, 2]]] + p[t[:, [1, 2, 0]]]).reshape(-1, 3)])
        # The guess is the nearest vertex's own (u, v): averaging corners' (u, v) would
        # land on the far side of a periodic surface where a triangle touches its seam.
        _, j = nearest(before.positions[mine], pts)
        uvs = before.surface_uv[mine[j]]
        d = distances(faces[f], pts, uvs, close_guesses=False)
        if d is not None and len(d):
            worst = max(worst, float(d.max()))
            if per_triangle is not None:
                # pts: the centroids, then three edge midpoints per triangle.
                per_triangle[sel] = np.maximum(d[:len(t)], d[len(t):].reshape(len(t), 3).max(axis=1))
    return worst, int(changed.sum()), per_triangle


def measure(face, fm: _FaceMesh, old: _FaceMesh | None = None, kept: np.ndarray | None = None) -> bool:
    """Fill fm's centroid and edge-midpoint errors, where the chord error of a flat
    triangle over a curved surface peaks. With `old` and `kept` (triangles carried over
    unchanged from `old`, first in fm.tris), samples of unchanged triangles and edges are
    reused. Returns False for a face without an exact surface."""
    if not _has_geometry(face):
        fm.cent_err, fm.edge_err = np.zeros(0), np.zeros(0)
        return False
    t = fm.tris
    edges, _ = unique_edges(t)
    fm.edges = edges
    cent_err = np.full(len(t), np.nan)
    edge_err = np.full(len(edges), np.nan)
    if old is not None and kept is not None:
        cent_err[: int(kept.sum())] = old.cent_err[kept]
        n = max(int(fm.positions.shape[0]), 1)
        old_keys = old.edges[:, 0] * n + old.edges[:, 1]
        keys = edges[:, 0] * n + edges[:, 1]
        if len(old_keys):
            pos = np.clip(np.searchsorted(old_keys, keys), 0, len(old_keys) - 1)
            same = old_keys[pos] == keys
            edge_err[same] = old.edge_err[pos[same]]
    todo_t = np.isnan(cent_err)
    todo_e = np.isnan(edge_err)
    pts = np.concatenate([fm.positions[t[todo_t]].mean(axis=1), fm.positions[edges[todo_e]].mean(axis=1)])
    uvs = np.concatenate([fm.uv[t[todo_t]].mean(axis=1), fm.uv[edges[todo_e]].mean(axis=1)])
    d = distances(face, pts, uvs)
    k = int(todo_t.sum())
    cent_err[todo_t] = d[:k]
    edge_err[todo_e] = d[k:]
    fm.cent_err, fm.edge_err = cent_err, edge_err
    return True


def _evaluate(face, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact points (s, 3) mm and outward unit normals (s, 3) at (u, v) (s, 2)."""
    ev = geometry.cached_evaluator(face)
    pts, su, sv = ev.d1(uv) if ev is not None else _occt_d1(BRepAdaptor_Surface(face, True), uv)
    nor = _unit_or_nan(cross(su, sv))
    if face.Orientation() == TopAbs_REVERSED:
        nor = -nor
    return pts, nor


def _split(face, fm: _FaceMesh, marked: np.ndarray, boundary: np.ndarray) -> np.ndarray:
    """Split fm's marked edges in place: interior edges at the exact surface point of the
    (u, v) midpoint, boundary edges at the chord midpoint, which leaves the B-rep edge
    polyline, shared with the neighbouring face, exactly as it was. Returns `kept`."""
    edges, tri_edge = unique_edges(fm.tris)
    n0 = len(fm.positions)
    new_tris, split, kept = split_edges(fm.tris, tri_edge, marked, n0)
    uv_mid = fm.uv[edges[split]].mean(axis=1)
    pts = fm.positions[edges[split]].mean(axis=1)
    nor = fm.normals[edges[split]].sum(axis=1)
    inner = ~boundary[split]
    if _has_geometry(face) and inner.any():
        p_in, n_in = _evaluate(face, uv_mid[inner])
        pts[inner] = p_in
        nor[inner] = n_in
    nor = _unit_or_nan(nor)
    nor[~np.all(np.isfinite(nor), axis=1)] = fm.normals[edges[split]][:, 0][~np.all(np.isfinite(nor), axis=1)]
    fm.positions = np.concatenate([fm.positions, pts])
    fm.normals = np.concatenate([fm.normals, nor])
    fm.uv = np.concatenate([fm.uv, uv_mid])
    fm.tris = new_tris
    return kept


def _canonical_ties(face, fm: _FaceMesh) -> None:
    """Re-break BRepMesh's (u, v) Delaunay ties and its choice among a pole's copies on fm
    by a numbering that does not depend on where the part sits (`prep.mesh.canonical`),
    re-measuring the triangles that changed, in place. Refinement splits by triangle, so
    without it a part and its copy 4 m out (other ties: measured on a filleted box's
    corner spheres) refine to other meshes."""
    tris = canonical_mesh(fm.positions, fm.uv, fm.tris)[3]
    changed = (tris != fm.tris).any(axis=1)
    if not changed.any():
        return
    old = _FaceMesh(fm.positions, fm.normals, fm.uv, fm.tris, fm.fingerprint, fm.cent_err, fm.edges, fm.edge_err)
    fm.tris = np.concatenate([tris[~changed], tris[changed]])
    measure(face, fm, old, ~changed)
    used = np.zeros(len(fm.positions), dtype=bool)
    used[fm.tris] = True
    if not used.all():  # a pole copy no triangle takes any more
        remap = np.cumsum(used) - 1  # monotonic: fm.edges stay sorted pairs
        fm.positions, fm.normals, fm.uv = fm.positions[used], fm.normals[used], fm.uv[used]
        fm.tris, fm.edges = remap[fm.tris], remap[fm.edges]


def refine_locally(face, fm: _FaceMesh, target: float, max_iter: int = 12) -> bool:
    """Split the interior edges around samples over `target` until the face holds it.
    Returns True when it does; False when offending samples remain on the face's boundary
    (the B-rep edge discretisation itself is too coarse: only OCCT can re-mesh that)."""
    _canonical_ties(face, fm)
    for _ in range(max_iter):
        edges, tri_edge = unique_edges(fm.tris)
        boundary = boundary_edges(tri_edge, len(edges))
        bad_e = fm.edge_err > target
        bad_t = fm.cent_err > target
        if not bad_e.any() and not bad_t.any():
            return True
        if (bad_e & boundary).any():
            return False
        # The edges over the target, and for a triangle over it at its centroid with no
        # such edge, its worst interior edge: not every edge of every bad triangle. On
        # BRepMesh's grids of analytic faces the error is anisotropic (as1_motor.step's
        # 32 m tori: 243 mm cells along the major circle, 65 mm across, the error on the
        # long edges): splitting all three edges of each bad triangle took that part to
        # 2,901,510 triangles, these to 1,784,740 (and on the trade-off files at 0.1 mm
        # never to more, e.g. bug27693_cornetta 20,024 to 17,854).
        marked = bad_e & ~boundary
        lone = bad_t & ~marked[tri_edge].any(axis=1)
        if lone.any():
            # Every edge within rounding of the worst: a symmetric triangle's equal edges
            # must not be chosen by the order of its corners, which differs between a part
            # and its copy moved 4 m out.
            te = tri_edge[lone]
            err = np.where(boundary[te], -np.inf, fm.edge_err[te])
            top = err.max(axis=1, keepdims=True)
            marked[te[(err >= top - 1e-6 * np.abs(top)) & np.isfinite(err)]] = True
        if not marked.any():
            return False
        old = _FaceMesh(fm.positions, fm.normals, fm.uv, fm.tris, fm.fingerprint,
                        fm.cent_err, fm.edges, fm.edge_err)
        kept = _split(face, fm, marked, boundary)
        measure(face, fm, old, kept)
    return not ((fm.edge_err > target).any() or (fm.cent_err > target).any())


def split_long_edges(face, fm: _FaceMesh, max_len: float, max_iter: int = 24) -> None:
    """Split edges longer than max_len (mm) until none is left, then re-measure."""
    for _ in range(max_iter):
        edges, tri_edge = unique_edges(fm.tris)
        length = np.linalg.norm(fm.positions[edges[:, 0]] - fm.positions[edges[:, 1]], axis=1)
        marked = length > max_len
        if not marked.any():
            break
        old = _FaceMesh(fm.positions, fm.normals, fm.uv, fm.tris, fm.fingerprint,
                        fm.cent_err, fm.edges, fm.edge_err)
        kept = _split(face, fm, marked, boundary_edges(tri_edge, len(edges)))
        if len(old.cent_err) == len(old.tris):
            measure(face, fm, old, kept)


def _analytic_distance(adaptor, kind, p) -> np.ndarray | None:
    """Exact distance from points p (s, 3) to an analytic surface, vectorised."""
    if kind == ST.GeomAbs_Plane:
        o, n = _axis(adaptor.Plane().Position())
        return np.abs((p - o) @ n)
    if kind == ST.GeomAbs_Sphere:
        s = adaptor.Sphere()
        c, _ = _axis(s.Position())
        return np.abs(np.linalg.norm(p - c, axis=1) - s.Radius())
    if kind in (ST.GeomAbs_Cylinder, ST.GeomAbs_Cone, ST.GeomAbs_Torus):
        surf = {ST.GeomAbs_Cylinder: adaptor.Cylinder, ST.GeomAbs_Cone: adaptor.Cone,
                ST.GeomAbs_Torus: adaptor.Torus}[kind]()
        o, a = _axis(surf.Position())
        q = p - o
        z = q @ a
        rho = np.linalg.norm(q - z[:, None] * a, axis=1)
        if kind == ST.GeomAbs_Cylinder:
            return np.abs(rho - surf.Radius())
        return _branch_distances(surf, kind, rho, z).min(axis=0)
    return None


# --------------------------------------------------------------------------- topology

def _face_adjacency(shape, faces) -> list[set[int]]:
    fmap = TopTools_IndexedMapOfShape()
    for f in faces:
        fmap.Add(f)
    emap = TopTools_IndexedDataMapOfShapeListOfShape()
    TopExp.MapShapesAndAncestors_s(shape, TopAbs_EDGE, TopAbs_FACE, emap)
    adj = [set() for _ in faces]
    for i in range(1, emap.Extent() + 1):
        idx = {fmap.FindIndex(f) - 1 for f in emap.FindFromIndex(i)}
        idx.discard(-1)
        for a in idx:
            adj[a] |= idx - {a}
    return adj


def _face_tolerance(face) -> float:
    tol = BRep_Tool.Tolerance_s(face)
    exp = TopExp_Explorer(face, TopAbs_EDGE)
    while exp.More():
        tol = max(tol, BRep_Tool.Tolerance_s(TopoDS.Edge_s(exp.Current())))
        exp.Next()
    return tol


def _growth(face) -> float:
    if not _has_geometry(face):
        return 0.0
    return _GROWTH.get(BRepAdaptor_Surface(face, False).GetType(), 1.0)


# --------------------------------------------------------------------------- the stage

def _box_diagonal(shape, use_triangulation: bool) -> float:
    from OCP.Bnd import Bnd_Box
    from OCP.BRepBndLib import BRepBndLib
    box = Bnd_Box()
    BRepBndLib.Add_s(shape, box, use_triangulation)
    if box.IsVoid():
        return 0.0
    x0, y0, z0, x1, y1, z1 = box.Get()
    return float(math.hypot(x1 - x0, y1 - y0, z1 - z0))  # hypot: no overflow at 1e300


def shape_diagonal(shape) -> float:
    """Bounding-box diagonal of a shape, mm, tight to within 1%.

    OCCT's geometric box can be far too loose (a 0.3 m motor part measured 137 m: surface
    bounds, not trimmed faces), and the exact one (AddOptimal) takes seconds on tori. So
    mesh coarsely and box the triangulation, tightening once more if the box shrank a lot.
    The coarse mesh runs on one thread: callers may fork afterwards (`prep.kernel.sew.sew`), and
    a fork is only safe before OCCT's thread pool exists.
    """
    diag = _box_diagonal(shape, False)
    for _ in range(3):
        if diag <= 0:
            return 0.0
        BRepTools.Clean_s(shape)
        _run_mesher(shape, diag * 0.005, 0.5, "delabella", parallel=False)
        tight = _box_diagonal(shape, True)
        BRepTools.Clean_s(shape)
        if tight > 0.5 * diag:
            return min(tight, diag)
        diag = tight
    return diag


def estimate_triangles(proto: CadPrototype, settings: MeshSettings, diagonal_mm: float) -> int:
    """The triangle count a prototype will need at `settings`' chord tolerance, predicted
    from a coarse pass (0 where the tolerance is coarse enough not to need one). Raises
    TessellationError, with the tolerance that would fit, when it is over max_triangles:
    a caller meshing several parts checks them all first (`prep.pipeline`), so a file whose
    last part cannot be met fails at once rather than after the others are meshed."""
    growth = np.array([_growth(f) for f in proto.faces])
    return _check_budget(proto, float(settings.chord_tolerance_mm), diagonal_mm, growth, settings)


def mesh_prototype(proto: CadPrototype, settings: MeshSettings,
                   diagonal_mm: float | None = None, estimate: int | None = None) -> tuple[Part, MeshReport]:
    """Mesh one prototype to the chord tolerance, measuring and (in guarantee mode)
    refining per face. `diagonal_mm` is `shape_diagonal(proto.shape)` when the caller
    has it already, `estimate` what `estimate_triangles` returned for these settings (its
    coarse pass is then not run again). Raises TessellationError when the predicted
    triangle count exceeds the budget or OCCT fails outright."""
    t_start = time.perf_counter()
    tol = float(settings.chord_tolerance_mm)
    angle = math.radians(settings.angle_deg)
    interior = None if settings.angle_interior_deg is None else math.radians(settings.angle_interior_deg)
    faces = proto.faces
    n_faces = len(faces)
    # Re-meshing must be explicit: BRepMesh keeps whatever triangulation is stored on the
    # shape and would silently reuse a coarser one. Clean keeps the triangulation of
    # faces that have no surface (tessellated-only input), which is all they have.
    BRepTools.Clean_s(proto.shape)
    growth = np.array([_growth(f) for f in faces])
    if diagonal_mm is None:
        diagonal_mm = shape_diagonal(proto.shape)
    if estimate is None:
        estimate = _check_budget(proto, tol, diagonal_mm, growth, settings)

    deflection = np.full(n_faces, tol)
    _mesh(proto.shape, faces, tol, angle, settings.algo, interior)
    t_mesh = time.perf_counter() - t_start
    meshes: list[_FaceMesh | None] = [_extract_face(f, c) for f, c in zip(faces, copy_triangulations(faces))]

    t0 = time.perf_counter()
    targets = np.array([max(tol, _face_tolerance(f)) for f in faces])
    measured = np.array([m is not None and measure(f, m) for f, m in zip(faces, meshes)], dtype=bool)
    t_measure = time.perf_counter() - t0

    def face_err(i: int) -> float:
        m = meshes[i]
        return float(m.deviations.max(initial=0.0)) if (m is not None and measured[i]) else 0.0

    status = "off"
    rounds = 0
    refined: set[int] = set()
    stalled: set[int] = set()
    adjacency = None
    last_err: dict[int, float] = {}
    while settings.guarantee:
        over = [i for i in range(n_faces) if face_err(i) > targets[i]]
        # Cheap first: split the interior edges around the offending samples, on the
        # exact surface. Faces whose boundary polygon is too coarse need OCCT.
        t0 = time.perf_counter()
        need_occt = []
        for i in over:
            refined.add(i)
            if not refine_locally(faces[i], meshes[i], targets[i]):
                need_occt.append(i)
        t_measure += time.perf_counter() - t0
        # A face whose error did not fall after a tighter mesh cannot be helped by more
        # triangles (its mesh boundary sits off the surface, say): stop refining it.
        for i in need_occt:
            if i in last_err and face_err(i) > 0.9 * last_err[i]:
                stalled.add(i)
        need_occt = [i for i in need_occt if i not in stalled]
        if not need_occt:
            left = [i for i in range(n_faces) if face_err(i) > targets[i]]
            status = "met" if not left else "stalled"
            break
        total = sum(len(m.tris) for m in meshes if m is not None)
        if rounds >= settings.max_rounds:
            status = "rounds"
            break
        new_defl = deflection.copy()
        for i in need_occt:
            # Chord error scales about linearly with deflection; aim a little under.
            new_defl[i] *= float(np.clip(0.7 * targets[i] / face_err(i), 0.2, 0.6))
        grow = sum(len(meshes[i].tris) * ((deflection[i] / new_defl[i]) ** max(growth[i], 0.5) - 1)
                   for i in need_occt)
        if total + grow > settings.max_triangles:
            status = "budget_triangles"
            break
        # Predict the round's time from the meshing rate so far.
        elapsed = time.perf_counter() - t_start
        if elapsed + (t_mesh / max(total, 1)) * 3 * grow > settings.max_seconds:
            status = "budget_time"
            break
        if adjacency is None:
            adjacency = _face_adjacency(proto.shape, faces)
        log.debug("part %s round %d: faces to re-mesh %s, errors %s, new deflections %s", proto.name,
                  rounds + 1, need_occt, [round(face_err(i), 5) for i in need_occt],
                  [round(float(new_defl[i]), 6) for i in need_occt])
        last_err = {i: face_err(i) for i in need_occt}
        deflection = new_defl
        rounds += 1
        t0 = time.perf_counter()
        redo = _remesh(faces, set(need_occt), adjacency, deflection, angle, settings.algo, interior)
        t_mesh += time.perf_counter() - t0
        t0 = time.perf_counter()
        # BRepMesh may also replace a kept face's triangulation: compare fingerprints.
        stale = [i for i in range(n_faces)
                 if i in redo or (meshes[i] is not None and _fingerprint(faces[i]) != meshes[i].fingerprint)]
        for i, copied in zip(stale, copy_triangulations([faces[i] for i in stale])):
            meshes[i] = _extract_face(faces[i], copied)
            measured[i] = meshes[i] is not None and measure(faces[i], meshes[i])
        t_measure += time.perf_counter() - t0

    if settings.max_edge_length_mm:
        for i, m in enumerate(meshes):
            if m is not None:
                split_long_edges(faces[i], m, settings.max_edge_length_mm)
    removed = 0
    t_optimize = 0.0
    if settings.optimize:
        t0 = time.perf_counter()
        removed = _optimize(faces, meshes, measured, tol, settings)
        t_optimize = time.perf_counter() - t0
    errs = np.array([face_err(i) for i in range(n_faces)])
    over_mask = errs > targets
    if status == "met" and np.any(errs > tol):
        status = "model_tolerance"
    part = _assemble(proto, meshes, measured)
    devs = [m.deviations for i, m in enumerate(meshes) if m is not None and measured[i]]
    alld = np.concatenate(devs) if devs else np.zeros(0)
    message = ""
    if status in ("budget_triangles", "budget_time", "rounds", "stalled"):
        message = (f"{int(over_mask.sum())} of {n_faces} faces still over the tolerance when refinement "
                   f"stopped ({status}); worst {float(errs.max()):.3g} mm")
    unmeshed = sum(1 for m in meshes if m is None)
    if unmeshed:
        message = (message + "; " if message else "") + f"{unmeshed} faces could not be meshed"
    t0 = time.perf_counter()
    area_off = _area_mismatch(faces, meshes, tol)
    t_measure += time.perf_counter() - t0
    if area_off:
        worst = max(area_off, key=lambda r: abs(r[1] - r[2]) / max(r[2], 1e-300))
        message = ((message + "; " if message else "")
                   + f"{len(area_off)} faces meshed over an area unlike their trimmed B-rep face "
                   f"(worst: face {worst[0]}, mesh {worst[1]:.4g} mm2 against {worst[2]:.4g} mm2): "
                   "OCCT's mesh does not follow the trimming there (e.g. an inner wire touching "
                   "the outer one)")
    report = MeshReport(
        triangles=part.n_triangles,
        tolerance_mm=tol,
        model_tolerance_mm=float(targets.max(initial=tol)),
        max_deviation_mm=float(alld.max()) if len(alld) else 0.0,
        p99_deviation_mm=float(np.percentile(alld, 99)) if len(alld) else 0.0,
        guarantee=status,
        faces=n_faces,
        faces_over=int(over_mask.sum()),
        faces_refined=len(refined),
        faces_unmeshed=unmeshed,
        faces_area_mismatch=len(area_off),
        faces_unmeasured=int(n_faces - measured.sum() - unmeshed),
        # Measured through OCCT point by point: a surface kind the bulk kernel lacks.
        faces_occt_geometry=sum(1 for f in faces if _has_geometry(f) and geometry.cached_evaluator(f) is None),
        rounds=rounds,
        estimated_triangles=estimate,
        seconds_mesh=t_mesh,
        seconds_measure=t_measure,
        message=message,
        triangles_removed=removed,
        seconds_optimize=t_optimize,
    )
    if settings.ideal:
        t0 = time.perf_counter()
        report = dataclasses.replace(report, ideal_triangles=_ideal_triangles(faces, meshes, report),
                                     seconds_ideal=time.perf_counter() - t0)
    return part, report


def _ideal_triangles(faces, meshes, report: MeshReport) -> float | None:
    """N_ideal (`prep.kernel.ideal.IdealCount`) of the meshed faces at the part's measured
    deviation (at the tolerance where it measured 0: planes only), each face's extent
    from its mesh; None where it is not finite."""
    from prep.kernel.ideal import IdealCount

    kept = [(f, m) for f, m in zip(faces, meshes) if m is not None and len(m.positions)]
    diag = [float(np.linalg.norm(np.ptp(m.positions, axis=0))) for _, m in kept]
    e = report.max_deviation_mm if report.max_deviation_mm > 0 else report.tolerance_mm
    n = IdealCount([f for f, _ in kept], diag)(e)
    return float(n) if math.isfinite(n) and n > 0 else None


def _optimize(faces, meshes, measured, tol: float, settings: MeshSettings) -> int:
    """The optimize stage over every measured face (`prep.kernel.optimize`), in place on
    `meshes`: returns the triangles removed. A face within the request may reach the
    request less the quantization reserve (never less than it measures); a face over the
    request (held to its B-rep's looser tolerance, or stalled over its target) may reach
    only what it measures already."""
    from prep.kernel.optimize import face_limit, optimize_face

    removed = 0
    for i, m in enumerate(meshes):
        if m is None or not measured[i]:
            continue
        err = float(m.deviations.max(initial=0.0))
        # A face over the request keeps its deviation, never grows (`face_limit`): one held
        # to its B-rep's looser tolerance does not grow to it, and one whose refinement
        # stalled over its target is still simplified within what it measures (hammer.iges
        # at 1 mm: its stalled face 19 from 1,218 to 516 triangles; skipped before).
        limit = face_limit(tol, err)
        if limit is None:
            continue
        meshes[i], k = optimize_face(faces[i], m, limit, settings.angle_deg, settings.max_edge_length_mm,
                                     ceiling_mm=tol if err <= tol else err)
        removed += k
    return removed


# A face's mesh area may fall short of its surface area by the chord error (a flat
# facet is shorter than its arc) and differ by OCCT's integration error; beyond this
# fraction, the mesh covers another region than the trimmed face.
AREA_MISMATCH = 0.05


def _area_mismatch(faces, meshes, tol: float) -> list[tuple[int, float, float]]:
    """The faces whose mesh area differs from the B-rep face's area (BRepGProp, over the
    trimmed face) by more than AREA_MISMATCH of it and more than a chord error's worth
    along its boundary:
    [(face index, mesh area, B-rep area)] in mm^2.

    Why: deviation is measured from the mesh to the surface, so a mesh that covers an
    untrimmed region (measured on ec_turbine-A: a plane face whose round inner wire
    touches the outer wire at one vertex; both of OCCT's meshers mesh the hole, 1516 mm2
    against 629 mm2) lies on the surface and measures perfect. Comparing areas catches
    it; the check costs one surface integral per face."""
    def limit(area: float) -> float:
        return max(AREA_MISMATCH * area, 8.0 * tol * math.sqrt(area))

    out = []
    props = GProp_GProps()
    for i, (face, m) in enumerate(zip(faces, meshes)):
        if m is None or not _has_geometry(face) or len(m.tris) == 0:
            continue
        p = m.positions[m.tris]
        mesh_area = 0.5 * float(np.linalg.norm(cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum())
        # Facets cut corners of a curved boundary: up to about tol times the perimeter,
        # taken as that of a square of the same area, twice. OCCT's default Gauss rule
        # was measured 30% off on a small trimmed B-spline face (tough_second_order,
        # face 835), and its adaptive rule at a relative precision of 1e-3 measured 0.3 to
        # 3x its time (U_Joint_2: 0.075 s against 0.25 s for 133 faces): that first, and a
        # face it flags integrated again at 1e-4.
        BRepGProp.SurfaceProperties_s(face, props, 1e-3)
        brep_area = abs(float(props.Mass()))
        # A zero or non-finite area is OCCT failing to integrate an invalid face
        # (measured on trj3_s1-al), not evidence about the mesh.
        if not (math.isfinite(brep_area) and brep_area > 0) or abs(mesh_area - brep_area) <= limit(brep_area):
            continue
        BRepGProp.SurfaceProperties_s(face, props, 1e-4, False)
        brep_area = abs(float(props.Mass()))
        if math.isfinite(brep_area) and brep_area > 0 and abs(mesh_area - brep_area) > limit(brep_area):
            out.append((i, mesh_area, brep_area))
    return out


def _check_budget(proto, tol, diag, growth, settings) -> int:
    """Predict the triangle count from a coarse pass before committing to a fine one: a
    5 m body at 0.01 mm must stop with a message, not exhaust memory. Returns the estimate
    (0 when the tolerance is coarse enough not to need one)."""
    coarse = diag * 1e-3
    if not (diag > 0 and tol < coarse):
        return 0
    # A wide angle keeps the coarse pass limited by chord error alone, which is what the
    # extrapolation to the fine tolerance assumes.
    _run_mesher(proto.shape, coarse, 1.0, settings.algo)
    counts = np.array([(_fingerprint(f) or (0, 0))[1] for f in proto.faces], dtype=np.float64)
    BRepTools.Clean_s(proto.shape)

    def predict(d: float) -> float:
        return float(np.sum(counts * (coarse / d) ** growth))

    estimate = int(predict(tol))
    if estimate > settings.max_triangles:
        lo, hi = math.log(tol), math.log(coarse)  # bisection on log d for predict(d) = budget
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if predict(math.exp(mid)) > settings.max_triangles else (lo, mid)
        raise TessellationError(
            f"part '{proto.name}': chord tolerance {tol:g} mm needs about {estimate:,} triangles, "
            f"over the budget of {settings.max_triangles:,} (max_triangles); loosen the tolerance "
            f"to about {math.exp(hi):.3g} mm or raise the budget")
    return estimate


def _remesh(faces, over: set[int], adjacency, deflection, angle, algo, interior_rad: float | None = None) -> set[int]:
    """Re-mesh the faces in `over` at their new deflection and their neighbours at theirs,
    keeping every shared edge conforming. Returns the faces re-meshed.

    BRepMesh reuses an existing edge polygon when it is at least as fine as requested,
    but only for faces inside the shape it is given. So the faces are meshed level by level,
    finest first, each call given every face at or below that level: a coarser face then
    finds the finer polygons of its already-meshed neighbours and takes them.
    """
    redo = set(over)
    for i in over:
        redo |= adjacency[i]
    # A kept face next to a re-meshed one must not be coarser than it, or the re-meshed
    # face would discretise their common edge afresh (a crack): re-mesh it too.
    changed = True
    while changed:
        changed = False
        for c in list(redo):
            for g in adjacency[c]:
                if g not in redo and deflection[g] > deflection[c]:
                    redo.add(g)
                    changed = True
    for i in redo:
        BRepTools.Clean_s(faces[i])
    levels = sorted({float(deflection[i]) for i in redo})
    for level in levels:
        members = [faces[i] for i in range(len(faces)) if deflection[i] <= level]
        _mesh(_compound(members), members, level, angle, algo, interior_rad)
    return redo


def _triangle_errors(fm: _FaceMesh, measured: bool) -> np.ndarray:
    """(t,) float32 mm: per triangle of one face, the largest of its centroid sample and
    its three edges' midpoint samples; NaN for a face not measured. Every sample belongs
    to a triangle, so the maximum over the triangles is the face's measured maximum."""
    if not measured:
        return np.full(len(fm.tris), np.nan, dtype=np.float32)
    _, tri_edge = unique_edges(fm.tris)
    assert len(fm.cent_err) == len(fm.tris) and len(fm.edge_err) == len(fm.edges), "stale samples"
    return np.maximum(fm.cent_err, fm.edge_err[tri_edge].max(axis=1)).astype(np.float32)


def _assemble(proto: CadPrototype, meshes: list[_FaceMesh | None], measured=None) -> Part:
    """The part of the faces' meshes, in face order. `measured` ((n_faces,) bool, which
    faces `measure` sampled) gives the part its `triangle_deviation`; None leaves it None."""
    pos, nor, uv, vf, tri, tf, dev = [], [], [], [], [], [], []
    offset = 0
    for i, m in enumerate(meshes):
        if m is None:
            continue
        pos.append(m.positions)
        nor.append(m.normals)
        uv.append(m.uv)
        vf.append(np.full(len(m.positions), i, dtype=np.int32))
        tri.append(m.tris + offset)
        tf.append(np.full(len(m.tris), i, dtype=np.int32))
        if measured is not None:
            dev.append(_triangle_errors(m, bool(measured[i])))
        offset += len(m.positions)
    if not pos:
        raise TessellationError(f"part '{proto.name}': no face could be meshed")
    return Part(
        name=proto.name,
        positions=np.concatenate(pos),
        normals=np.concatenate(nor).astype(np.float32),
        surface_uv=np.concatenate(uv),
        vertex_face=np.concatenate(vf),
        triangles=np.concatenate(tri),
        triangle_face=np.concatenate(tf),
        face_colors=proto.face_colors.copy(),
        color=None if proto.color is None else np.asarray(proto.color, dtype=np.float32),
        triangle_deviation=np.concatenate(dev) if measured is not None else None,
    )
