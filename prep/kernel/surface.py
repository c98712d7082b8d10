"""The exact surfaces of a prototype's B-rep faces, for the mesh stages that follow them.

In:  the prototype's B-rep faces (`CadPrototype.faces`, in the order `vertex_face` and
     `triangle_face` index), then per call a face index and (u, v) parameters or points.
Out: first derivatives (k, 3) at (u, v), in the part frame (the face's location applied);
     a face's periods, parameter domain and singular points (poles, apexes); points (k, 3)
     projected to (u, v) (k, 2).
Units: mm for points and lengths, the surface's own parameters for (u, v).

`prep.mesh.uv` and `prep.mesh.tangents` take a `FaceSurfaces` instead of OCCT faces, so
that they stay numpy-only and the kernel's calls stay in this package. Tests build one
from faces they made themselves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from OCP.BRep import BRep_Tool
from OCP.BRepAdaptor import BRepAdaptor_Surface
from OCP.BRepTools import BRepTools
from OCP.gp import gp_Pnt, gp_Pnt2d, gp_Vec
from OCP.ShapeAnalysis import ShapeAnalysis_Surface
from OCP.TopAbs import TopAbs_EDGE
from OCP.TopExp import TopExp, TopExp_Explorer
from OCP.TopLoc import TopLoc_Location
from OCP.TopoDS import TopoDS

from prep.kernel import geometry


@dataclass(frozen=True, eq=False)
class FaceGeometry:
    """What `prep.mesh.uv` needs of one face's surface.

    Attributes:
        periods: (T_u, T_v), each None where the surface is neither periodic nor closed in
            that direction.
        domain: ((u0, u1), (v0, v1)), the face's parameter bounds.
        singular: [(xyz (3,) mm, free axis 0 = u / 1 = v, distance mm)]: the poles and
            apexes (degenerated edges), where one parameter is arbitrary.
    """

    periods: tuple[float | None, float | None]
    domain: tuple[tuple[float, float], tuple[float, float]]
    singular: list
    _analysis: object
    _scale: float

    def project(self, points: np.ndarray) -> np.ndarray:
        """(k, 2) (u, v) of points (k, 3) mm projected onto the surface."""
        out = np.empty((len(points), 2))
        p = gp_Pnt()
        for i, xyz in enumerate(np.asarray(points).tolist()):
            p.SetCoord(*xyz)
            out[i] = self._analysis.ValueOfUV(p, 1e-9 * self._scale).Coord()
        return out


class FaceSurfaces:
    """The faces of one prototype, indexed as its mesh's `vertex_face` / `triangle_face`."""

    def __init__(self, faces):
        self.faces = tuple(faces) if faces is not None else ()
        self._adaptors: dict[int, BRepAdaptor_Surface] = {}

    def __len__(self) -> int:
        return len(self.faces)

    def has_surface(self, f: int) -> bool:
        """False for a face without geometry (tessellated-only), or an index out of range."""
        return 0 <= f < len(self.faces) and BRep_Tool.Surface_s(self.faces[f], TopLoc_Location()) is not None

    def derivatives(self, f: int, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Su (k, 3), Sv (k, 3)): the exact first derivatives at (u, v) (k, 2) on face `f`,
        in the part frame (the face's location applied, as the tessellation's evaluation
        does): in bulk (`prep.kernel.geometry`), or OCCT's point by point for a surface
        kind that lacks. Call only where `has_surface(f)`."""
        ev = geometry.cached_evaluator(self.faces[f])
        if ev is not None:
            _, su, sv = ev.d1(uv)
            return su, sv
        adaptor = self._adaptors.get(f)
        if adaptor is None:
            adaptor = self._adaptors[f] = BRepAdaptor_Surface(self.faces[f], True)
        uv = np.asarray(uv, dtype=np.float64)
        su = np.empty((len(uv), 3))
        sv = np.empty((len(uv), 3))
        pnt, du, dv = gp_Pnt(), gp_Vec(), gp_Vec()
        for i in range(len(uv)):
            adaptor.D1(uv[i, 0], uv[i, 1], pnt, du, dv)
            su[i] = du.Coord()
            sv[i] = dv.Coord()
        return su, sv

    def geometry(self, f: int, scale: float) -> FaceGeometry | None:
        """Face `f`'s periods, domain, singular points and projector, or None for a face
        without a surface (or an index out of range). `scale` (mm, the part's size) sets
        the projection tolerance and the smallest singular-point distance."""
        if not (0 <= f < len(self.faces)):
            return None
        face = self.faces[f]
        if face is None or BRep_Tool.Surface_s(face, TopLoc_Location()) is None:
            return None
        adaptor = BRepAdaptor_Surface(face, False)
        u0, u1, v0, v1 = BRepTools.UVBounds_s(face)
        singular = []
        exp = TopExp_Explorer(face, TopAbs_EDGE)
        while exp.More():
            edge = TopoDS.Edge_s(exp.Current())
            exp.Next()
            if not BRep_Tool.Degenerated_s(edge):
                continue
            a, b = gp_Pnt2d(), gp_Pnt2d()
            BRep_Tool.UVPoints_s(edge, face, a, b)
            free = 0 if abs(b.X() - a.X()) >= abs(b.Y() - a.Y()) else 1
            xyz = np.array(adaptor.Value(a.X(), a.Y()).Coord())
            vtx = TopExp.FirstVertex_s(edge)
            tol = 10.0 * BRep_Tool.Tolerance_s(vtx) if not vtx.IsNull() else 0.0
            singular.append((xyz, free, max(tol, 1e-7 * scale)))
        # The surface with the face's location applied, as the tessellation's (u, v) and the
        # part's positions are (prep.kernel.tessellate.distances uses the same).
        analysis = ShapeAnalysis_Surface(BRep_Tool.Surface_s(face))
        return FaceGeometry((_period(adaptor, "U"), _period(adaptor, "V")), ((u0, u1), (v0, v1)),
                            singular, analysis, scale)


def _period(adaptor, which: str) -> float | None:
    """The period of a periodic or closed direction ("U" or "V") of a face's surface."""
    if getattr(adaptor, f"Is{which}Periodic")():
        return float(getattr(adaptor, f"{which}Period")())
    if getattr(adaptor, f"Is{which}Closed")():
        first = float(getattr(adaptor, f"First{which}Parameter")())
        last = float(getattr(adaptor, f"Last{which}Parameter")())
        span = last - first
        return span if math.isfinite(span) and span > 0 else None
    return None
