"""Exact-surface geometry in bulk: evaluation and projection over whole arrays at once.

In:  a B-rep face (its surface as `BRep_Tool.Surface_s` gives it: the face's location
     applied, which is the frame of the tessellation's positions), then arrays of (u, v)
     parameters (k, 2) or points (k, 3) mm with (u, v) guesses (k, 2).
Out: `SurfaceEvaluator.d1` / `.d2`: points and first (and second) derivatives (k, 3);
     `project`: distances (k,) mm, foot (u, v) (k, 2), and which points converged.
Units: mm for points and lengths, the surface's own parameters for (u, v): the
     parametrisation is OCCT's (`Geom_*` classes), so (u, v) from a triangulation or from
     OCCT's projector mean the same point here.

Covered: planes, cylinders, cones, spheres, tori, B-spline and Bezier surfaces (rational and
periodic too), surfaces of revolution and of linear extrusion whose basis curve is a line,
circle, ellipse, B-spline or Bezier curve; trimmed surfaces through their basis. Anything
else (offset surfaces, other basis curves) gives None and the caller keeps OCCT's per-point
path, as it does for the B-spline kinds where the C extension was not built. The closed
forms are numpy here; the B-spline kinds run in `prep.kernel.nurbs` (compiled: why is
written there).
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from OCP.BRep import BRep_Tool
from OCP.GeomAbs import GeomAbs_CurveType as CT
from OCP.GeomAbs import GeomAbs_SurfaceType as ST
from OCP.GeomAdaptor import GeomAdaptor_Surface

from prep.kernel import nurbs


D2 = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------- threads

# Below twice this many points a call stays on one thread: starting a thread costs some
# 50 us, and a B-spline Newton projection some 3 us a point.
THREADED_MIN_POINTS = 4096


def threads() -> int:
    """Threads the compiled kernels may use: PREP_THREADS where set (a batch worker of
    `jobs` sets it to its share of the cores), else the cores this process may run on."""
    env = os.environ.get("PREP_THREADS", "")
    if env.isdigit() and int(env) > 0:
        return int(env)
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def _chunked(kernel, fixed: tuple, arrays: tuple) -> tuple:
    """kernel(*fixed, *arrays) over the rows of `arrays`, split across `threads()` threads:
    the C kernels release the GIL, and each row's answer depends on that row alone, so the
    result is the same as one call's, bit for bit. Returns the kernel's outputs, rows
    concatenated.

    Why Python threads and not OpenMP in the kernels: GNU OpenMP is not fork-safe (the
    sewing stage forks this process), and the count follows PREP_THREADS at run time."""
    k = len(arrays[0])
    n = min(threads(), k // THREADED_MIN_POINTS)
    if n <= 1:
        return kernel(*fixed, *arrays)
    cuts = np.linspace(0, k, n + 1).astype(np.int64)
    # A pool per call, gone when it returns: the sewing stage forks this process, and a
    # fork must not find threads alive (starting two costs some 0.1 ms, against the
    # 25 ms or more of work a threaded call has).
    with ThreadPoolExecutor(max_workers=n, thread_name_prefix="prep-kernel") as pool:
        parts = list(pool.map(lambda j: kernel(*fixed, *(a[cuts[j]:cuts[j + 1]] for a in arrays)), range(n)))
    if isinstance(parts[0], tuple):
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(len(parts[0])))
    return np.concatenate(parts)


# --------------------------------------------------------------------------- packing OCCT's data

def _vec(v) -> np.ndarray:
    return np.array(v.Coord(), dtype=np.float64)


def _flat_knots(seq) -> np.ndarray:
    return np.array([seq.Value(i) for i in range(seq.Lower(), seq.Upper() + 1)], dtype=np.float64)


def _bezier_knots(degree: int) -> np.ndarray:
    # A Bezier patch is one span over [0, 1]: OCCT's parametrisation.
    return np.array([0.0] * (degree + 1) + [1.0] * (degree + 1))


def _homogeneous(poles: np.ndarray, weights: np.ndarray) -> np.ndarray:
    return np.concatenate([poles * weights[..., None], weights[..., None]], axis=-1)


def _pack_curve(adaptor):
    """(curve kind, degree, knots, poles (n, 1, 4), vecs rows, radii, period, period start)
    of an Adaptor3d curve, or None for a kind not covered."""
    kind = adaptor.GetType()
    if kind == CT.GeomAbs_Line:
        ax = adaptor.Line().Position()
        return (nurbs.CURVE_LINE, 0, np.zeros(2), np.zeros((1, 1, 4)), (_vec(ax.Location()), _vec(ax.Direction()),
                np.zeros(3)), (0.0, 0.0), 0.0, 0.0)
    if kind in (CT.GeomAbs_Circle, CT.GeomAbs_Ellipse):
        circle = kind == CT.GeomAbs_Circle
        conic = adaptor.Circle() if circle else adaptor.Ellipse()
        ax = conic.Position()
        radii = (conic.Radius(), conic.Radius()) if circle else (conic.MajorRadius(), conic.MinorRadius())
        return (nurbs.CURVE_CONIC, 0, np.zeros(2), np.zeros((1, 1, 4)),
                (_vec(ax.Location()), _vec(ax.XDirection()), _vec(ax.YDirection())), radii, 0.0, 0.0)
    if kind not in (CT.GeomAbs_BSplineCurve, CT.GeomAbs_BezierCurve):
        return None
    curve = adaptor.BSpline() if kind == CT.GeomAbs_BSplineCurve else adaptor.Bezier()
    period = 0.0
    if kind == CT.GeomAbs_BSplineCurve:
        if curve.IsPeriodic():
            period = float(curve.Period())
            curve = curve.Copy()
            curve.SetNotPeriodic()  # same parametrisation, one period of flat knots
        knots = _flat_knots(curve.KnotSequence())
    else:
        knots = _bezier_knots(curve.Degree())
    n = curve.NbPoles()
    poles = np.array([curve.Pole(i).Coord() for i in range(1, n + 1)])
    weights = np.array([curve.Weight(i) for i in range(1, n + 1)]) if curve.IsRational() else np.ones(n)
    pw = _homogeneous(poles, weights)[:, None, :]
    return (nurbs.CURVE_BSPLINE, curve.Degree(), knots, pw, (), (0.0, 0.0), period, float(knots[curve.Degree()]))


def _pack_bspline_surface(surf):
    """(ints, ku, kv, pw, reals, bounds, periods) of a Geom_BSplineSurface or Geom_BezierSurface."""
    tu = tv = 0.0
    if hasattr(surf, "UKnots"):
        if surf.IsUPeriodic() or surf.IsVPeriodic():
            tu = float(surf.UPeriod()) if surf.IsUPeriodic() else 0.0
            tv = float(surf.VPeriod()) if surf.IsVPeriodic() else 0.0
            surf = surf.Copy()  # made non-periodic: same parametrisation, one period of knots
            if tu:
                surf.SetUNotPeriodic()
            if tv:
                surf.SetVNotPeriodic()
        ku, kv = _flat_knots(surf.UKnotSequence()), _flat_knots(surf.VKnotSequence())
    else:
        ku, kv = _bezier_knots(surf.UDegree()), _bezier_knots(surf.VDegree())
    p, q = surf.UDegree(), surf.VDegree()
    nu, nv = surf.NbUPoles(), surf.NbVPoles()
    poles = np.array([[surf.Pole(i, j).Coord() for j in range(1, nv + 1)] for i in range(1, nu + 1)])
    rational = surf.IsURational() or surf.IsVRational()
    weights = (np.array([[surf.Weight(i, j) for j in range(1, nv + 1)] for i in range(1, nu + 1)])
               if rational else np.ones((nu, nv)))
    bounds = ((float(ku[p]), float(ku[nu])), (float(kv[q]), float(kv[nv])))
    ints = np.array([nurbs.BSPLINE, p, q, 0, 0], dtype=np.int64)
    reals = np.array([0.0, 0.0, tu, tv, bounds[0][0], bounds[1][0]])
    return ints, ku, kv, _homogeneous(poles, weights), reals, bounds, (tu or None, tv or None)


# --------------------------------------------------------------------------- the evaluator

@dataclass(frozen=True, eq=False)
class SurfaceEvaluator:
    """One face's surface, evaluated over arrays.

    Attributes:
        kind: "plane", "cylinder", "cone", "sphere", "torus" (closed forms, numpy);
            "bspline", "revolution", "extrusion" (compiled, `prep.kernel.nurbs`).
        bounds: ((u0, u1), (v0, v1)) of the untrimmed surface (infinite where it is).
        periods: (T_u, T_v), None where a direction is not periodic.
    """

    kind: str
    bounds: tuple[tuple[float, float], tuple[float, float]]
    periods: tuple[float | None, float | None]
    _data: tuple

    @property
    def compiled(self) -> bool:
        return self.kind in ("bspline", "revolution", "extrusion")

    def d2(self, uv: np.ndarray) -> D2:
        """(S, Su, Sv, Suu, Suv, Svv), each (k, 3), at (u, v) (k, 2)."""
        uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 2)
        if self.compiled:
            out = _chunked(nurbs.d2_many, self._data, (uv,))
            return tuple(out[:, i] for i in range(6))
        return _CLOSED[self.kind](self._data, uv[:, 0], uv[:, 1])

    def d1(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(S, Su, Sv), each (k, 3), at (u, v) (k, 2)."""
        s, su, sv, *_ = self.d2(uv)
        return s, su, sv


# Faces (TopoDS hashes and compares by shape, location and orientation) to their
# evaluators: the measuring and refining rounds ask for the same face many times, and
# packing a B-spline's poles is a Python loop. Bounded, oldest out first.
_CACHE: dict = {}
_CACHE_SIZE = 4096


def cached_evaluator(face) -> SurfaceEvaluator | None:
    """`evaluator(face)`, kept for the next call with the same face."""
    try:
        return _CACHE[face]
    except KeyError:
        pass
    ev = evaluator(face)
    if len(_CACHE) >= _CACHE_SIZE:
        del _CACHE[next(iter(_CACHE))]
    _CACHE[face] = ev
    return ev


def forget_evaluators() -> None:
    """Empty the cache: each entry keeps its face, and so the face's triangulation, alive."""
    _CACHE.clear()


def evaluator(face) -> SurfaceEvaluator | None:
    """The bulk evaluator of a face's surface (with the face's location, the frame of its
    triangulation), or None for a face without a surface or of a kind not covered."""
    surf = BRep_Tool.Surface_s(face)
    if surf is None:
        return None
    return surface_evaluator(GeomAdaptor_Surface(surf))


def surface_evaluator(adaptor) -> SurfaceEvaluator | None:
    """The bulk evaluator of a GeomAdaptor_Surface, or None where the kind is not covered."""
    kind = adaptor.GetType()
    bounds = ((adaptor.FirstUParameter(), adaptor.LastUParameter()),
              (adaptor.FirstVParameter(), adaptor.LastVParameter()))
    if kind == ST.GeomAbs_Plane:
        return SurfaceEvaluator("plane", bounds, (None, None), _frame(adaptor.Plane().Position()))
    closed = {ST.GeomAbs_Cylinder: ("cylinder", adaptor.Cylinder, lambda c: (c.Radius(), 0.0)),
              ST.GeomAbs_Cone: ("cone", adaptor.Cone, lambda c: (c.RefRadius(), c.SemiAngle())),
              ST.GeomAbs_Sphere: ("sphere", adaptor.Sphere, lambda c: (c.Radius(), 0.0)),
              ST.GeomAbs_Torus: ("torus", adaptor.Torus, lambda c: (c.MajorRadius(), c.MinorRadius()))}
    if kind in closed:
        name, get, radii = closed[kind]
        surf = get()
        periods = (TWO_PI, TWO_PI if name == "torus" else None)
        return SurfaceEvaluator(name, bounds, periods, (_frame(surf.Position()), name, *radii(surf)))
    if not nurbs.AVAILABLE:  # the extension was not built: OCCT's per-point path measures the rest
        return None
    if kind in (ST.GeomAbs_BSplineSurface, ST.GeomAbs_BezierSurface):
        surf = adaptor.BSpline() if kind == ST.GeomAbs_BSplineSurface else adaptor.Bezier()
        ints, ku, kv, pw, reals, full, periods = _pack_bspline_surface(surf)
        return SurfaceEvaluator("bspline", full, periods, (ints, ku, kv, pw, np.zeros((5, 3)), reals))
    if kind not in (ST.GeomAbs_SurfaceOfRevolution, ST.GeomAbs_SurfaceOfExtrusion):
        return None
    curve = _pack_curve(adaptor.BasisCurve())
    if curve is None:
        return None
    ckind, degree, knots, pw, rows, radii, period, start = curve
    vecs = np.zeros((5, 3))  # rows as prep.kernel.nurbs reads them
    if ckind == nurbs.CURVE_LINE:
        vecs[4], vecs[2] = rows[0], rows[1]
    elif ckind == nurbs.CURVE_CONIC:
        vecs[4], vecs[2], vecs[3] = rows
        period, start = TWO_PI, 0.0
    if kind == ST.GeomAbs_SurfaceOfRevolution:
        ax = adaptor.AxeOfRevolution()
        vecs[0], vecs[1] = _vec(ax.Location()), _vec(ax.Direction())
        name, kind_id, periods = "revolution", nurbs.REVOLUTION, (TWO_PI, period or None)
        reals = np.array([*radii, TWO_PI, period, 0.0, start])
    else:
        vecs[1] = _vec(adaptor.Direction())
        name, kind_id, periods = "extrusion", nurbs.EXTRUSION, (period or None, None)
        reals = np.array([*radii, period, 0.0, start, 0.0])
    ints = np.array([kind_id, 0, 0, ckind, degree], dtype=np.int64)
    return SurfaceEvaluator(name, bounds, periods, (ints, knots, np.zeros(2), pw, vecs, reals))


def _frame(ax3) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return _vec(ax3.Location()), _vec(ax3.XDirection()), _vec(ax3.YDirection()), _vec(ax3.Direction())


# --------------------------------------------------------------------------- closed forms

def _zeros(k: int) -> np.ndarray:
    return np.zeros((k, 3))


def _eval_plane(data, u, v) -> D2:
    o, x, y, _ = data
    k = len(u)
    return (o + u[:, None] * x + v[:, None] * y, np.broadcast_to(x, (k, 3)).copy(),
            np.broadcast_to(y, (k, 3)).copy(), _zeros(k), _zeros(k), _zeros(k))


def _eval_revolved_circle(data, u, v) -> D2:
    """Cylinder, cone, sphere, torus: S = o + rho(v) (cos u x + sin u y) + h(v) z, with the
    radius rho and height h of the meridian and their first two derivatives per kind
    (OCCT's ElSLib parametrisations)."""
    (o, x, y, z), kind, a, b = data
    c, s = np.cos(u)[:, None], np.sin(u)[:, None]
    if kind == "cylinder":  # a: radius
        rho, rho1, rho2 = np.full_like(v, a), np.zeros_like(v), np.zeros_like(v)
        h, h1, h2 = v, np.ones_like(v), np.zeros_like(v)
    elif kind == "cone":  # a: reference radius, b: semi-angle
        rho, rho1, rho2 = a + v * math.sin(b), np.full_like(v, math.sin(b)), np.zeros_like(v)
        h, h1, h2 = v * math.cos(b), np.full_like(v, math.cos(b)), np.zeros_like(v)
    elif kind == "sphere":  # a: radius
        rho, rho1, rho2 = a * np.cos(v), -a * np.sin(v), -a * np.cos(v)
        h, h1, h2 = a * np.sin(v), a * np.cos(v), -a * np.sin(v)
    else:  # torus; a: major, b: minor radius
        rho, rho1, rho2 = a + b * np.cos(v), -b * np.sin(v), -b * np.cos(v)
        h, h1, h2 = b * np.sin(v), b * np.cos(v), -b * np.sin(v)
    radial = c * x + s * y
    tangent = -s * x + c * y
    rho, rho1, rho2, h, h1, h2 = (q[:, None] for q in (rho, rho1, rho2, h, h1, h2))
    return (o + rho * radial + h * z, rho * tangent, rho1 * radial + h1 * z,
            -rho * radial, rho1 * tangent, rho2 * radial + h2 * z)


_CLOSED = {"plane": _eval_plane, "cylinder": _eval_revolved_circle, "cone": _eval_revolved_circle,
           "sphere": _eval_revolved_circle, "torus": _eval_revolved_circle}


# --------------------------------------------------------------------------- projection

def project(ev: SurfaceEvaluator, points: np.ndarray, guess: np.ndarray, scale: float,
            max_iter: int = 40, reach=None, bound_ok: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points on the surface to `points` (k, 3) mm by Newton's method on the squared
    distance from the (u, v) `guess` (k, 2), as OCCT's ShapeAnalysis_Surface.NextValueOfUV
    starts from the same guess; the feet stay within the untrimmed surface's bounds, or
    within `reach` ((u0, u1), (v0, v1)) where that is wider (the face's trimming box).

    Returns (distance (k,) mm, foot (u, v) (k, 2), converged (k,) bool). A point that did
    not converge is for the caller to project another way; so is a foot on a bound where
    not `bound_ok`: from a guess far from the foot, Newton can stop on a bound at a local
    minimum (measured on U_Joint_2's welded triangles, guessed from their nearest vertex:
    1.34 mm reported where OCCT's projector gives 0.80 mm). `scale` (mm, the part's size)
    sets the tolerance: a foot that moves less than 1e-11 of it has converged.
    """
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    guess = np.ascontiguousarray(guess, dtype=np.float64).reshape(-1, 2)
    if not ev.compiled:
        raise ValueError(f"project: closed-form kind {ev.kind} has an exact distance (tessellate)")
    b = np.array(ev.bounds, dtype=np.float64)
    if reach is not None:
        # The face's own (u, v) box where its trimming runs past the surface's bounds:
        # OCCT evaluates the end spans' polynomials there, and so BRepMesh placed the
        # face's nodes on that extension; the distance is to the surface as meshed.
        r = np.asarray(reach, dtype=np.float64)
        b[:, 0] = np.minimum(b[:, 0], r[:, 0])
        b[:, 1] = np.maximum(b[:, 1], r[:, 1])
    for axis, period in enumerate(ev.periods):
        if period:
            b[axis] = (-np.inf, np.inf)
    tol = 1e-11 * max(scale, 1e-3)
    return _chunked(lambda *a: nurbs.project_many(*ev._data, b, a[0], a[1], tol, max_iter, bool(bound_ok)),
                    (), (points, guess))
