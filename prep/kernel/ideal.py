"""N_ideal: the fewest triangles an ideal mesher would need to hold a chord error on every
face of a shape, the yardstick of issue 14 (bench/tradeoff.py reports N / N_ideal).

In:  B-rep faces (located TopoDS_Face) and each face's extent (mm); a chord error e (mm).
Out: N_ideal(e), a float (triangles).
Units: mm, 1/mm for curvatures.

Cost: a (grid x grid) sample of each curved face (classification, curvatures through
OCCT, one Python call each) and 16 curvature samples per edge: about a second on
rim.step, more than its meshing; so it is a benchmark's measure, not computed while
meshing (a MeshRecord field would cost more than the meshing it describes).
"""

from __future__ import annotations

import math

import numpy as np

# Constants of the ideal triangle (see IdealCount).
C_ELLIPTIC = 3.0 * math.sqrt(3.0) / 4.0  # equilateral in the curvature metric, exact
C_HYPERBOLIC = 2.2367                    # numerical optimum for a saddle (about sqrt(5))
C_STRIP = 1.0                            # a direction limited by the face's extent


class IdealCount:
    """N_ideal(e): the fewest triangles that hold a chord error e on every face of a shape.

    Derivation. Near a point, in principal directions, the surface is z = (k1 x^2 + k2 y^2)/2
    and a flat triangle's chord error is the linear-interpolation error of that quadratic.
    With X = sqrt|k1| x, Y = sqrt|k2| y the quadratic becomes (X^2 +- Y^2)/2.
      * Elliptic (k1 k2 > 0): for |X|^2/2 the interpolant minus the function is
        (R^2 - |X - c|^2)/2 (c, R: circumcentre and -radius), so the error is R^2/2 for an
        acute triangle; the largest triangle of circumradius R is equilateral, area
        (3 sqrt 3 / 4) R^2. With R^2 = 2e and back in (x, y):
            A = C l1 l2,  l_i = sqrt(2 e / |k_i|),  C = 3 sqrt(3) / 4 = 1.299.
        The optimal triangle is the equilateral one stretched by 1/sqrt|k_i|: long along
        the low-curvature direction.
      * Hyperbolic (k1 k2 < 0): the same form, C = 2.2367 (about sqrt 5), found by
        maximising area / max error over triangle shapes numerically (larger than the
        elliptic: along the asymptotic directions the error vanishes).
      * Where l_i exceeds the face's extent D (its bounding-box diagonal), the triangle is
        bounded by the trim instead: l_i = D, and C = 1, the exact value for a cylinder
        strip (two triangles per quad spanning the face, width 2 l1, sag k1 (2 l1)^2 / 8 = e).
        A plane has l1 = l2 = D.
    A triangle shape tiles the plane (by translates and half turns, under which the
    quadratic's error is unchanged), so the local optimum is reachable, and
        N_interior(e) = integral over the face of dA / A(k1, k2, e, D),
    computed on a (u, v) grid over the face's parameter bounds, points outside the trimmed
    face dropped (BRepTopAdaptor_FClass2d), curvatures from BRepLProp_SLProps, dA = |Su x Sv|
    du dv, the weights scaled to the face's exact area (BRepGProp).
    The trim bounds it from below as well: the face's boundary needs, per edge,
    ceil(integral of sqrt(kappa / (8 e)) ds) segments (a chord of length c on curvature
    kappa sags kappa c^2 / 8), at least one, and a polygon of n vertices with h holes
    needs n + 2h - 2 triangles. Per face N = max(N_interior, that); N_ideal is the sum over
    every face given (the bench passes the world-placed faces, instances counted, like
    the drawn triangles). `face_diag`: each face's extent, mm (its bounding-box diagonal).
    This is a model of an ideal mesher, not a proven lower bound: it ignores that
    neighbouring faces share their edge polygons and that triangles must conform across
    curvature changes, both of which cost real meshers triangles.
    """

    def __init__(self, faces, face_diag, grid: int = 24):
        from OCP.BRep import BRep_Tool
        from OCP.BRepAdaptor import BRepAdaptor_Curve, BRepAdaptor_Surface
        from OCP.BRepGProp import BRepGProp
        from OCP.BRepLProp import BRepLProp_CLProps, BRepLProp_SLProps
        from OCP.BRepTools import BRepTools
        from OCP.BRepTopAdaptor import BRepTopAdaptor_FClass2d
        from OCP.GCPnts import GCPnts_AbscissaPoint
        from OCP.GeomAbs import GeomAbs_SurfaceType as ST
        from OCP.gp import gp_Pnt2d
        from OCP.GProp import GProp_GProps
        from OCP.TopAbs import TopAbs_EDGE, TopAbs_IN, TopAbs_ON, TopAbs_WIRE
        from OCP.TopExp import TopExp_Explorer
        from OCP.TopoDS import TopoDS

        self.n_given = len(faces)
        self.faces = []  # per face: dict(index, k1, k2, w, D, edges_sqrtk, edges_len, holes)
        props = GProp_GProps()
        for index, (face, diag) in enumerate(zip(faces, face_diag)):
            # The face's extent from its reference mesh (ShapeDistance): OCCT's geometric
            # box of a B-spline face bounds its control net, not the trimmed face.
            if BRep_Tool.Surface_s(face) is None or not diag > 0:
                continue
            BRepGProp.SurfaceProperties_s(face, props)
            area = abs(float(props.Mass()))
            ad = BRepAdaptor_Surface(face, True)
            rec = {"index": index, "D": diag, "area": area, "k1": np.zeros(0), "k2": np.zeros(0), "w": np.zeros(0)}
            if ad.GetType() != ST.GeomAbs_Plane and area > 0:
                u0, u1, v0, v1 = BRepTools.UVBounds_s(face)
                cls = BRepTopAdaptor_FClass2d(face, 1e-7)
                sl = BRepLProp_SLProps(ad, 2, 1e-9)
                du, dv = (u1 - u0) / grid, (v1 - v0) / grid
                k1s, k2s, ws = [], [], []
                for i in range(grid):
                    u = u0 + (i + 0.5) * du
                    for j in range(grid):
                        v = v0 + (j + 0.5) * dv
                        if cls.Perform(gp_Pnt2d(u, v)) not in (TopAbs_IN, TopAbs_ON):
                            continue
                        sl.SetParameters(u, v)
                        if not sl.IsCurvatureDefined():
                            continue
                        jac = np.cross(sl.D1U().Coord(), sl.D1V().Coord())
                        k1s.append(sl.MaxCurvature())
                        k2s.append(sl.MinCurvature())
                        ws.append(float(np.linalg.norm(jac)) * du * dv)
                w = np.array(ws)
                if w.sum() > 0:
                    rec.update(k1=np.array(k1s), k2=np.array(k2s), w=w * (area / w.sum()))
            # Boundary: per edge, integral of sqrt(curvature) along the arc length.
            sqrtk, wires = [], 0
            wexp = TopExp_Explorer(face, TopAbs_WIRE)
            while wexp.More():
                wires += 1
                eexp = TopExp_Explorer(wexp.Current(), TopAbs_EDGE)
                while eexp.More():
                    edge = TopoDS.Edge_s(eexp.Current())
                    eexp.Next()
                    if BRep_Tool.Degenerated_s(edge):
                        continue
                    try:
                        cu = BRepAdaptor_Curve(edge)
                        length = GCPnts_AbscissaPoint.Length_s(cu)
                    except Exception:  # edge without a 3D curve
                        continue
                    a, b = cu.FirstParameter(), cu.LastParameter()
                    cl = BRepLProp_CLProps(cu, 2, 1e-9)
                    ks = []
                    for s in np.linspace(a, b, 17)[:-1] + (b - a) / 32:
                        cl.SetParameter(float(s))
                        ks.append(cl.Curvature() if cl.IsTangentDefined() else 0.0)
                    sqrtk.append(float(np.mean(np.sqrt(np.abs(ks)))) * length)
                wexp.Next()
            rec["sqrtk"] = np.array(sqrtk)
            rec["holes"] = max(wires - 1, 0)
            self.faces.append(rec)

    def __call__(self, e) -> float:
        """N_ideal at chord error `e` (mm): one value for every face, or (faces,) values,
        one per face given to the constructor (each face held to its own); NaN where one
        the sum needs is not positive."""
        per_face = np.ndim(e) > 0
        if per_face:
            e_all = np.asarray(e, dtype=float)
            assert e_all.shape == (self.n_given,), (e_all.shape, self.n_given)
        elif not (e > 0):
            return float("nan")
        total = 0.0
        for f in self.faces:
            if per_face:
                e = float(e_all[f["index"]])
                if not (e > 0):
                    return float("nan")
            n_b = float(np.maximum(1.0, np.ceil(f["sqrtk"] / math.sqrt(8.0 * e))).sum())
            n_trim = max(n_b + 2 * f["holes"] - 2, 1.0)
            if len(f["w"]):
                D = f["D"]
                with np.errstate(divide="ignore"):
                    l1 = np.sqrt(2 * e / np.abs(f["k1"]))
                    l2 = np.sqrt(2 * e / np.abs(f["k2"]))
                capped = (l1 >= D) | (l2 >= D)
                l1, l2 = np.minimum(l1, D), np.minimum(l2, D)
                c = np.where(capped, C_STRIP, np.where(f["k1"] * f["k2"] > 0, C_ELLIPTIC, C_HYPERBOLIC))
                n_int = float((f["w"] / (c * l1 * l2)).sum())
            else:
                n_int = f["area"] / max(f["D"] ** 2, 1e-300)
            total += max(n_int, n_trim)
        return total
