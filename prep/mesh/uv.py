"""Texture coordinates for parts whose material samples a texture: per-part xatlas atlases,
or each B-rep face's own (u, v) scaled to arc length, at one texel density for a scene.

In:  a `prep.mesh.part.Part` (welded or not), the exact surfaces of the prototype's B-rep
     faces (a `prep.kernel.surface.FaceSurfaces`, indexed like `vertex_face` /
     `triangle_face`; for the surface mode and the atlas mode's fallback) and `UVSettings`.
Out: a new Part with `texcoord` (n', 2) float32 set, its vertices split where one vertex
     needs two texcoords (chart and face boundaries, seams), every per-vertex array
     gathered through the split, and a `UVReport`.
Units: positions mm; texcoord in texture repeats: one texcoord unit is `mm_per_repeat` mm
of surface on every part of a scene, so flakes and brushed grain come out one size
everywhere. The [0, 1] square is one repeat of a tiling material texture; a part's
texcoords span [0, extent] (the report's texcoord_max), and a sampler set to REPEAT tiles
the texture over it.

Orientation: glTF's image convention (t grows down the image). A texture appears unmirrored
on a triangle that is counter-clockwise seen from outside when the triangle is clockwise in
(s, t) plotted with t up; `texcoord_areas` is positive then. The surface mode makes every
face so; xatlas mirrors some charts (measured: 560 of 1276 triangles of a filleted box), so
atlas-mode parts have charts of both handednesses (tangent generation must take w per
vertex; the report counts the mirrored triangles).

Time: xatlas can take hours on bad meshes, so it runs in a child process (multiprocessing
"spawn": the caller has OCCT threads, which a fork would copy mid-flight) that is killed
after `max_seconds`; the part then gets surface-mode texcoords and the report says why.
This module imports no OCP: the exact surfaces come in as a `prep.kernel.surface.FaceSurfaces`,
and the xatlas child, which imports this module to find its entry point, loads numpy and
xatlas only.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import time
import types
from dataclasses import dataclass

import numpy as np

from prep.mesh.part import Part

MODES = ("atlas", "surface")


@dataclass(frozen=True)
class UVSettings:
    """How texture coordinates are made.

    Attributes:
        mode: "atlas" (xatlas charts, packed) or "surface" (each face's (u, v) by arc
            length).
        mm_per_repeat: mm of surface that one texcoord unit (one texture repeat) covers, > 0;
            the same on every part of a scene.
        atlas_resolution: xatlas packing resolution, texels: the size of a per-part bake of
            the atlas. xatlas picks its texels per mm so that the part's charts fill about
            this square; the output is then rescaled to mm_per_repeat (see
            `atlas_texcoords`), so the resolution sets chart spacing, not texel density.
        atlas_padding: texels of that resolution between charts.
        max_chart_area: xatlas: mm^2 a chart may grow to; 0 for no limit.
        max_boundary_length: xatlas: mm of boundary a chart may grow to; 0 for no limit.
        max_cost: xatlas: chart growth stops where the cost (normal deviation, roundness,
            straightness, seams) exceeds this; lower gives more, flatter charts (xatlas's
            default 2).
        max_iterations: xatlas: chart-growing iterations; more gives better charts, slower.
        max_seconds: wall-time bound of the atlas step per part, s, including the child's
            start (~0.1 s measured); past it the part falls back to the surface mode.
    """

    mode: str = "atlas"
    mm_per_repeat: float = 100.0
    atlas_resolution: int = 1024
    atlas_padding: int = 2
    max_chart_area: float = 0.0
    max_boundary_length: float = 0.0
    max_cost: float = 2.0
    max_iterations: int = 1
    max_seconds: float = 60.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"UV mode must be one of {MODES}, not {self.mode!r}")
        if not (math.isfinite(self.mm_per_repeat) and self.mm_per_repeat > 0):
            raise ValueError(f"mm_per_repeat must be finite and > 0, not {self.mm_per_repeat}")
        if int(self.atlas_resolution) < 1 or int(self.atlas_padding) < 0:
            raise ValueError("atlas_resolution must be >= 1 and atlas_padding >= 0")
        if self.max_chart_area < 0 or self.max_boundary_length < 0 or self.max_cost <= 0:
            raise ValueError("max_chart_area and max_boundary_length must be >= 0, max_cost > 0")
        if int(self.max_iterations) < 1:
            raise ValueError("max_iterations must be >= 1")
        if not self.max_seconds > 0:
            raise ValueError(f"max_seconds must be > 0, not {self.max_seconds}")


@dataclass(frozen=True)
class UVReport:
    """What making one part's texcoords did.

    Attributes:
        mode_used: "atlas" or "surface" (the latter also when an atlas fell back).
        fallback: the atlas was asked for and the surface mode made the texcoords instead.
        fallback_reason: why ("xatlas time limit (60 s)", "xatlas failed: ..."), else None.
        seconds: wall time of the whole call, s (for a fallback: the failed atlas too).
        xatlas_seconds: time xatlas itself took in the child, s; None when it did not
            finish (time limit, failure) or did not run.
        charts: atlas charts; in the surface mode the number of faces mapped.
        vertices_before, vertices_after: vertex counts (splits at chart or face
            boundaries and seams add vertices; vertices no triangle uses are dropped).
        stretch_median: median over the edges of triangles with area of (3D length) /
            (texcoord length x mm_per_repeat): 1 for the intended density.
        stretch_p99, stretch_max: p99 and max over edges of max(ratio, 1 / ratio): 1 for
            a distortion-free map. Edges of degenerate triangles and collapsed edges
            (texcoord length 0) are left out; `collapsed_triangles` counts the latter.
        collapsed_triangles: triangles with 3D area but (near) zero texcoord area.
        mirrored_triangles: triangles with 3D area whose texcoords are mirrored (see the
            module's orientation note); 0 in the surface mode wherever a face's map does
            not fold.
        texcoord_min, texcoord_max: the range of the output texcoords, texture repeats.
        atlas_size: (width, height) of the packed atlas in texels; None in the surface mode.
        texels_per_mm: xatlas's texel density for this part (atlas_size / texels_per_mm is
            the atlas's extent in mm); None in the surface mode.
        planar_faces: surface mode: faces mapped by projection onto their best-fit plane
            because their (u, v) could not be used (no B-rep face given, no surface, or a
            degenerate parameterisation).
        projected_vertices: surface mode: (vertex, face) pairs whose (u, v) on that face
            was found by projecting the vertex onto its surface (vertices that welding
            shared with another face).
    """

    mode_used: str
    fallback: bool = False
    fallback_reason: str | None = None
    seconds: float = 0.0
    xatlas_seconds: float | None = None
    charts: int | None = None
    vertices_before: int = 0
    vertices_after: int = 0
    stretch_median: float | None = None
    stretch_p99: float | None = None
    stretch_max: float | None = None
    collapsed_triangles: int = 0
    mirrored_triangles: int = 0
    texcoord_min: tuple[float, float] | None = None
    texcoord_max: tuple[float, float] | None = None
    atlas_size: tuple[int, int] | None = None
    texels_per_mm: float | None = None
    planar_faces: int = 0
    projected_vertices: int = 0


# --------------------------------------------------------------------------- measures

def texcoord_areas(texcoord: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(m,) signed texcoord area of each triangle, repeats^2, in glTF's image orientation:
    positive where a texture appears unmirrored on the outward (counter-clockwise) side."""
    q = np.asarray(texcoord, dtype=np.float64)[triangles]
    a = q[:, 1] - q[:, 0]
    b = q[:, 2] - q[:, 0]
    # Standard (t-up) signed area, negated: t points down the image.
    return -0.5 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])


def _areas3(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    p = positions[triangles]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def _scale(positions: np.ndarray) -> float:
    """The part's size for relative thresholds, mm."""
    return max(1.0, float(np.abs(positions).max(initial=0.0)))


def _measure(part: Part, texcoord: np.ndarray, mm: float) -> dict:
    """The report's density, distortion and range fields for texcoords of `part`."""
    P, T = part.positions, part.triangles
    tc = np.asarray(texcoord, dtype=np.float64)
    out = dict(texcoord_min=None, texcoord_max=None, stretch_median=None, stretch_p99=None,
               stretch_max=None, collapsed_triangles=0, mirrored_triangles=0)
    if len(tc):
        out["texcoord_min"] = tuple(float(x) for x in tc.min(axis=0))
        out["texcoord_max"] = tuple(float(x) for x in tc.max(axis=0))
    if len(T) == 0:
        return out
    # A triangle "has area" above float64 round-off at the part's size (three collinear
    # corners compute to ~1e-16 scale^2, not 0).
    scale = _scale(P)
    eps = 1e-12 * scale
    a3 = _areas3(P, T)
    real = a3 > 1e-14 * scale * scale
    at = texcoord_areas(tc, T) * mm * mm  # mm^2 of texture
    # Collapsed: texcoord area below a millionth of its 3D area (float32 texcoords of a
    # proper map keep ~1e-7 relative precision per coordinate).
    collapsed = real & (np.abs(at) <= 1e-6 * a3)
    out["collapsed_triangles"] = int(collapsed.sum())
    out["mirrored_triangles"] = int((real & ~collapsed & (at < 0)).sum())
    t = T[real]
    if len(t):
        e3 = np.linalg.norm(P[t[:, [1, 2, 0]]] - P[t], axis=2).ravel()
        et = np.linalg.norm(tc[t[:, [1, 2, 0]]] - tc[t], axis=2).ravel() * mm
        ok = (e3 > eps) & (et > 1e-9 * e3)
        if ok.any():
            r = e3[ok] / et[ok]
            sym = np.maximum(r, 1.0 / r)
            out.update(stretch_median=float(np.median(r)), stretch_p99=float(np.percentile(sym, 99)),
                       stretch_max=float(sym.max()))
    return out


def _with_texcoord(part: Part, src: np.ndarray | None, texcoord: np.ndarray, **arrays) -> Part:
    """A new Part with `texcoord`, every per-vertex array gathered through `src` (output
    vertex -> input vertex; None for the same vertices) unless given in `arrays`. A
    tangent present on the input is dropped: it was made for other texcoords."""
    tc = np.ascontiguousarray(texcoord, dtype=np.float32)
    assert np.isfinite(tc).all(), "non-finite texcoords"
    if src is None:
        return dataclasses.replace(part, texcoord=tc, tangent=None, **arrays)
    return part.gather_vertices(src, texcoord=tc, tangent=None, **arrays)


def _empty(part: Part, settings: UVSettings, t0: float) -> tuple[Part, UVReport]:
    """A part without triangles: geometry unchanged, zero texcoords for its vertices."""
    n = len(part.positions)
    out = _with_texcoord(part, None, np.zeros((n, 2), dtype=np.float32))
    return out, UVReport(mode_used=settings.mode, seconds=time.perf_counter() - t0, charts=0,
                         vertices_before=n, vertices_after=n,
                         texcoord_min=(0.0, 0.0) if n else None, texcoord_max=(0.0, 0.0) if n else None)


# --------------------------------------------------------------------------- surface mode
#
# Per B-rep face: texcoord = R (u, v) / mm_per_repeat, R upper triangular with R^T R the
# face's metric [[E, F], [F, G]] (|dS|^2 = E du^2 + 2F du dv + G dv^2). With F = 0 that is
# (u * s_u, v * s_v), s_u = sqrt(E) the arc length per unit u. A constant metric is exact
# (an isometry) for every affinely parameterised surface (planes, also as B-splines with
# skewed (u, v)) and for cylinders along u and v; cones, spheres, tori and free-form
# faces get the best constant fit, stretched where their metric varies.
#
# Metric from the mesh: each facet's exact metric J^T J (J its 3x2 Jacobian from (u, v) to
# xyz), averaged over the face weighted by 3D area, since texel density is a per-area
# property. Measured against two alternatives (edge ratios, and area-weighted distortion
# max(sigma1, 1/sigma2) of each facet's texcoord-to-mm map, welded meshes at 0.05 mm, the
# rim at 0.5 mm):
#   OCCT D1, mean |dS/du|, |dS/dv| at the vertices (F ignored): cylinder edge p99 1.0013
#     (the arcs, not the chords); area-weighted median distortion sphere 1.53, cone 1.37,
#     torus 1.22 (vertices crowd the poles and boundaries);
#   least squares of E du^2 + 2F du dv + G dv^2 = |edge|^2 over the edges: exact on the
#     cylinder, but sphere 5.33, cone 2.58 (edges near a pole outvote the area);
#   this area mean: cylinder exact (edge p99 1.0000), sphere 1.20, cone 1.12, torus 1.19,
#     filleted-box corners p90 1.02 (D1 1.13), rim p99 1.08 (D1 1.07, fit 1.08).
# It needs no OCCT call per vertex either. Where there is no metric (no triangle with area
# in both 3D and (u, v), or no (u, v): a face without a surface) the face is projected onto
# its best-fit plane instead: isometric for a plane, continuous anywhere.
#
# Vertices: a vertex welded across faces carries the (u, v) of its lowest face only, and a
# seam vertex of a welded periodic face one side's (u, v). So each triangle corner gets
# its own face's (u, v): the vertex's own where it belongs to that face, else the vertex
# projected onto that face's surface (OCCT's ShapeAnalysis_Surface); shifted by whole
# periods so that a triangle does not straddle a seam. At a pole or apex (a degenerated
# edge of the face) the free parameter is arbitrary, and OCCT's own value there belongs
# to some other triangle (measured on a sphere: a pole at u = 2 pi in a triangle at
# u = 3.1, which then mirrored): each such corner takes its triangle's mean, so a pole
# fan keeps its orientation. Corners then become vertices per (vertex, face, period
# shift), and per corner at a pole: the output is correct whatever the weld did, and
# equals the input's vertices (in input order, unused ones dropped) where nothing needed
# splitting.


def _unwrap(uv: np.ndarray, period: float | None, bounds: tuple[float, float],
            free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One coordinate of a face's corners uv (t, 3): (integer period shifts (t, 3), the
    unwrapped values). Each corner goes into the period centred on the face's domain
    `bounds`; a triangle that then spans more than half a period (across the seam) moves
    one side over to the other: the side that leaves its centre inside the domain (or
    nearer it), on a tie its minority side. `free` (t, 3): corners at a
    pole for this coordinate (any value is right there): they take the mean of their
    triangle's other corners, so a pole fan keeps its orientation; they neither vote nor
    shift."""
    k = np.zeros(uv.shape, dtype=np.int64)
    lo, hi = bounds
    if period is not None:
        k = -np.round((uv - 0.5 * (lo + hi)) / period).astype(np.int64)
        w = uv + k * period
        span = np.where(free, -np.inf, w).max(axis=1) - np.where(free, np.inf, w).min(axis=1)
        straddle = span > 0.5 * period
        if straddle.any():
            ws, fs = w[straddle], free[straddle]
            mid = 0.5 * (ws.max(axis=1, where=~fs, initial=-np.inf)
                         + ws.min(axis=1, where=~fs, initial=np.inf))
            low = (ws < mid[:, None]) & ~fs
            high = ~low & ~fs
            n = np.maximum((~fs).sum(axis=1), 1)

            def outside(shifted):
                c = np.where(fs, 0.0, shifted).sum(axis=1) / n
                return np.maximum(np.maximum(lo - c, c - hi), 0.0)

            out_down = outside(ws - high * period)  # the high side moved down
            out_up = outside(ws + low * period)     # the low side moved up
            tie = np.isclose(out_down, out_up, rtol=0.0, atol=1e-9 * period)
            down = np.where(tie, low.sum(axis=1) > high.sum(axis=1), out_down < out_up)
            k[straddle] += np.where(down[:, None], -high.astype(np.int64), low.astype(np.int64))
        out = uv + k * period
    else:
        out = uv.copy()
    if free.any():
        fixed = ~free
        n = fixed.sum(axis=1)
        mean = np.where(fixed, out, 0.0).sum(axis=1) / np.maximum(n, 1)
        out = np.where(free & (n > 0)[:, None], mean[:, None], out)
        k = np.where(free, 0, k)
    return k, out


def _metric(uv: np.ndarray, pos: np.ndarray, eps: float) -> np.ndarray | None:
    """R (2, 2) upper triangular, R^T R the area-weighted mean metric of a face, from its
    triangles' corners uv (t, 3, 2) and positions (t, 3, 3); None where there is none."""
    duv = np.stack([uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]], axis=-1)     # (t, 2, 2)
    dp = np.stack([pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0]], axis=-1)  # (t, 3, 2)
    det = duv[:, 0, 0] * duv[:, 1, 1] - duv[:, 0, 1] * duv[:, 1, 0]
    area = 0.5 * np.linalg.norm(np.cross(dp[..., 0], dp[..., 1]), axis=1)
    ok = np.isfinite(det) & (np.abs(det) > 0) & (area > eps * eps)
    if ok.any():
        # Triangles whose (u, v) collapsed (1000x below the face's typical (u, v) area per
        # mm^2) would dominate the mean with a huge metric: left out.
        rho = np.abs(det) / np.where(ok, area, 1.0)
        ok &= rho >= 1e-3 * float(np.median(rho[ok]))
    if not ok.any():
        return None
    jac = dp[ok] @ np.linalg.inv(duv[ok])  # (t, 3, 2): d(xyz)/d(u, v) of each facet
    met = np.einsum("tki,tkj->ij", jac * area[ok][:, None, None], jac) / float(area[ok].sum())
    e, f, g = float(met[0, 0]), float(met[0, 1]), float(met[1, 1])
    d = e * g - f * f
    if not (math.isfinite(d) and e > 0 and g > 0 and d > 1e-12 * e * g):
        return None
    se = math.sqrt(e)
    return np.array([[se, f / se], [0.0, math.sqrt(d / e)]])


def _planar(pos: np.ndarray) -> np.ndarray:
    """(k, 2) mm coordinates of points (k, 3) in their best-fit plane."""
    c = pos - pos.mean(axis=0)
    if len(c) < 2 or not np.isfinite(c).all():
        return np.zeros((len(pos), 2))
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    basis = vt[:2] if len(vt) >= 2 else np.eye(3)[:2]
    return c @ basis.T


def surface_texcoords(part: Part, surfaces, settings: UVSettings) -> tuple[Part, UVReport]:
    """Texcoords from each B-rep face's (u, v), scaled to arc length (see the notes above):
    texcoord = R (u, v) / mm_per_repeat per face, shifted by whole repeats so that each
    face's texcoords start in [0, 1) (small numbers keep float32 precise; whole repeats
    keep the tiling continuous within the face). `surfaces`: the prototype's
    `FaceSurfaces`, indexed like `triangle_face`; None maps every face by planar projection. Returns
    (part with texcoord, vertices split per face and seam side, report)."""
    t0 = time.perf_counter()
    if len(part.triangles) == 0:
        return _empty(part, dataclasses.replace(settings, mode="surface"), t0)
    mm = float(settings.mm_per_repeat)
    P = part.positions
    T = part.triangles
    m = len(T)
    scale = _scale(P)
    eps = 1e-12 * scale
    corner_v = T.reshape(-1)
    corner_f = np.repeat(part.triangle_face.astype(np.int64), 3)
    corner_uv = np.asarray(part.surface_uv, dtype=np.float64)[corner_v].copy()
    corner_k = np.zeros((3 * m, 2), dtype=np.int64)
    corner_tex = np.zeros((3 * m, 2))
    corner_pole = np.full(3 * m, -1, dtype=np.int64)
    planar_faces = projected = 0

    order = np.argsort(part.triangle_face, kind="stable")
    tf_sorted = part.triangle_face[order]
    starts = np.flatnonzero(np.r_[True, tf_sorted[1:] != tf_sorted[:-1]])
    ends = np.r_[starts[1:], m]
    for s, e in zip(starts.tolist(), ends.tolist()):
        f = int(tf_sorted[s])
        tri = order[s:e]
        cidx = (3 * tri[:, None] + np.arange(3)).reshape(-1)  # this face's corners
        v = corner_v[cidx]
        geom = surfaces.geometry(f, scale) if surfaces is not None else None
        uv = corner_uv[cidx]
        usable = geom is not None
        if usable:
            per, dom, singular = geom.periods, geom.domain, geom.singular
            foreign = part.vertex_face[v] != f
            if foreign.any():
                fv = np.unique(v[foreign])
                puv = geom.project(P[fv])
                projected += len(fv)
                uv[foreign] = puv[np.searchsorted(fv, v[foreign])]
            usable = bool(np.isfinite(uv).all())
            free = np.zeros((len(v), 2), dtype=bool)
            for xyz, axis, dist in singular:
                free[:, axis] |= np.linalg.norm(P[v] - xyz, axis=1) <= dist
        pos3 = P[T[tri]]
        R = None
        if usable:
            ku, uu = _unwrap(uv[:, 0].reshape(-1, 3), per[0], dom[0], free[:, 0].reshape(-1, 3))
            kv, vv = _unwrap(uv[:, 1].reshape(-1, 3), per[1], dom[1], free[:, 1].reshape(-1, 3))
            k = np.stack([ku, kv], axis=-1).reshape(-1, 2)
            uv = np.stack([uu, vv], axis=-1).reshape(-1, 2)
            R = _metric(uv.reshape(-1, 3, 2), pos3, eps)
        if R is not None:
            tex = uv @ R.T
            corner_k[cidx] = k
            # A pole corner's (u, v) is its triangle's own: a vertex of its own.
            corner_pole[cidx] = np.where(free.any(axis=1), cidx, -1)
        else:
            # No usable (u, v): best-fit plane of the face's vertices. Corners of one
            # vertex get one value, so no seam split (k stays 0).
            planar_faces += 1
            uniq, inv = np.unique(v, return_inverse=True)
            tex = _planar(P[uniq])[inv]
        corner_uv[cidx] = uv
        # Orientation: glTF's image convention (t down), so that the texture is not
        # mirrored on the outside: flip t where the face maps counter-clockwise t-up.
        q = tex.reshape(-1, 3, 2)
        a, b = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
        if float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])) > 0:
            tex = tex * np.array([1.0, -1.0])
        tex = tex / mm
        # Whole repeats off, per face: texcoords start in [0, 1) (a minimum within 1e-9 of
        # a whole number, e.g. 0.99999999 for 10 mm at 10 mm per repeat, counts as it).
        tex -= np.floor(tex.min(axis=0) + 1e-9)
        corner_tex[cidx] = tex

    # One output vertex per (input vertex, face, period shift), and per corner at a pole.
    keys = np.column_stack([corner_v, corner_f, corner_k, corner_pole])
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    src = corner_v[first]
    texcoord = corner_tex[first]
    if not np.isfinite(texcoord).all():  # NaN positions in the input: nothing to map
        texcoord = np.nan_to_num(texcoord, nan=0.0, posinf=0.0, neginf=0.0)
    out = _with_texcoord(part, src, texcoord,
                         surface_uv=np.ascontiguousarray(corner_uv[first]),
                         vertex_face=corner_f[first].astype(part.vertex_face.dtype),
                         triangles=inverse.reshape(m, 3).astype(np.int64))
    n_faces = len(starts)
    report = UVReport(mode_used="surface", seconds=time.perf_counter() - t0, charts=n_faces,
                      vertices_before=len(P), vertices_after=len(src), planar_faces=planar_faces,
                      projected_vertices=projected, **_measure(out, out.texcoord, mm))
    return out, report


# --------------------------------------------------------------------------- atlas mode
#
# Density: xatlas scales each chart so that its texture area matches its 3D area, at a
# texel density (texels per mm) that it picks, with texels_per_unit left 0, for the
# charts to fill about atlas_resolution^2 texels (measured at 1024: 788 x 1143 texels for
# a filleted box, 1381 x 1442 for the sample rim at 0.5 mm). Its output (u, v) are
# normalised by the atlas's width and height. So texcoord = (u W, v H) / texels_per_mm /
# mm_per_repeat: texels -> mm -> repeats, the same mm per texcoord unit on every part
# whatever its size. Why not set texels_per_unit = resolution / mm_per_repeat for all
# parts instead: the atlas then grows with the part (measured: a 1000 mm cube at 10.24
# texels/mm packs 34762 x 27010 texels in 11.9 s, against 0.02 s at the estimated
# density), and with a resolution set too xatlas splits a large part over several
# atlases (6 for that cube) that overlap in (u, v). The packing resolution and padding
# are thus those of a per-part bake: the atlas spans [0, W / texels_per_mm /
# mm_per_repeat] x [0, H / ...] in texcoords (the report gives W, H and texels_per_mm),
# which a baker divides by to get [0, 1].
#
# Child process: a start costs the interpreter, numpy and xatlas imports and the arrays'
# pickling: measured 0.10-0.12 s per part (2-core development machine, a one-triangle
# mesh, start to result), with the caller's __main__ kept out of the child
# (`_bare_main`; with it, a main script importing cadquery made that 2.4-2.9 s).

def _xatlas_options(settings: UVSettings) -> dict:
    return dict(resolution=int(settings.atlas_resolution), padding=int(settings.atlas_padding),
                max_chart_area=float(settings.max_chart_area),
                max_boundary_length=float(settings.max_boundary_length),
                max_cost=float(settings.max_cost), max_iterations=int(settings.max_iterations))


def _xatlas_child(conn, positions, triangles, normals, options: dict) -> None:
    """Child-process entry: run xatlas and send a dict of its result (or {"error": ...})."""
    try:
        t0 = time.perf_counter()
        import xatlas

        atlas = xatlas.Atlas()
        atlas.add_mesh(positions, triangles, normals)
        co = xatlas.ChartOptions()
        co.max_chart_area = options["max_chart_area"]
        co.max_boundary_length = options["max_boundary_length"]
        co.max_cost = options["max_cost"]
        co.max_iterations = options["max_iterations"]
        po = xatlas.PackOptions()
        po.resolution = options["resolution"]
        po.padding = options["padding"]
        po.texels_per_unit = 0.0  # xatlas picks the density for the resolution
        atlas.generate(chart_options=co, pack_options=po)
        vmapping, indices, uvs = atlas[0]
        atlas_index, _ = atlas.get_mesh_vertex_assignment(0)
        result = dict(vmapping=np.asarray(vmapping, dtype=np.int64), indices=np.asarray(indices, dtype=np.int64),
                      uvs=np.asarray(uvs, dtype=np.float64), atlas_index=np.asarray(atlas_index, dtype=np.int64),
                      width=int(atlas.width), height=int(atlas.height), atlas_count=int(atlas.atlas_count),
                      chart_count=int(atlas.chart_count), texels_per_unit=float(atlas.texels_per_unit),
                      seconds=time.perf_counter() - t0, ocp_loaded="OCP" in sys.modules)
    except BaseException as err:  # everything goes back to the parent as a reason
        result = dict(error=f"{type(err).__name__}: {err}")
    conn.send(result)
    conn.close()


@contextlib.contextmanager
def _bare_main():
    """While starting the child: an empty `__main__`, so that spawn does not import the
    caller's main module in the child. Why: multiprocessing re-imports it there (as
    __mp_main__) to find functions defined in it; ours lives in this module, and the
    caller's main may import cadquery/OCP at its top (measured: a script that does made
    each start 2.4-2.9 s with OCP loaded in the child, against 0.1 s) or be a script without
    a __main__ guard, which would run again in the child. Only `proc.start()` runs inside
    (it reads __main__ synchronously; the target is pickled by this module's name)."""
    saved = sys.modules.get("__main__")
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        if saved is not None:
            sys.modules["__main__"] = saved


def _run_xatlas(positions, triangles, normals, options: dict, max_seconds: float):
    """Run `_xatlas_child` in a spawned process for at most max_seconds of wall time
    (from before the start). Returns (result dict or None, failure reason or None)."""
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_xatlas_child, args=(child, positions, triangles, normals, options),
                       name="prep-xatlas", daemon=True)
    deadline = time.monotonic() + max_seconds
    try:
        with _bare_main():
            proc.start()
    except Exception as err:  # e.g. called from a daemonic process, which may not have children
        parent.close()
        child.close()
        return None, f"xatlas failed: could not start its process ({err})"
    child.close()  # the child holds its own end: EOF here when it dies
    try:
        if not parent.poll(max(0.0, deadline - time.monotonic())):
            return None, f"xatlas time limit ({max_seconds:g} s)"
        try:
            result = parent.recv()
        except (EOFError, OSError):
            proc.join(timeout=5)
            return None, f"xatlas failed: its process exited with code {proc.exitcode}"
        if "error" in result:
            return None, f"xatlas failed: {result['error']}"
        return result, None
    finally:
        parent.close()
        if proc.is_alive():
            proc.kill()
        proc.join()


def _atlas_from_result(part: Part, res: dict, mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | str:
    """(src vertex per output vertex, triangles, texcoord) from xatlas's result, or a
    failure reason."""
    vm, idx, uv = res["vmapping"], res["indices"].reshape(-1, 3), res["uvs"]
    w, h, tpu = res["width"], res["height"], res["texels_per_unit"]
    if not (w > 0 and h > 0 and tpu > 0 and math.isfinite(tpu)):
        return "xatlas made no charts (no triangle with area)"
    bad_vm = len(vm) and (vm.min() < 0 or vm.max() >= len(part.positions))
    if len(idx) != len(part.triangles) or len(vm) != len(uv) or bad_vm:
        return "xatlas returned a mesh of another size"
    # xatlas keeps the input triangle order; check it, since triangle_face relies on it.
    if not np.array_equal(vm[idx], part.triangles):
        return "xatlas reordered the triangles"
    placed = res["atlas_index"] >= 0
    placed &= res["atlas_index"] < max(1, res["atlas_count"])
    texel = np.where(placed[:, None] & np.isfinite(uv), uv * np.array([w, h], dtype=np.float64), 0.0)
    # Several atlases (not expected with texels_per_unit left to xatlas) are laid side
    # by side so texcoords stay unique.
    texel[:, 0] += np.where(placed, res["atlas_index"], 0) * w
    return vm, idx, texel / tpu / mm


def atlas_texcoords(part: Part, settings: UVSettings, surfaces=None) -> tuple[Part, UVReport]:
    """Texcoords from an xatlas atlas of the part, one texcoord unit = mm_per_repeat mm
    (see the notes above), charts packed at the settings' resolution and padding. Vertices
    are split along chart boundaries (xatlas's vertex mapping). Past `max_seconds` or on
    any xatlas failure the part gets `surface_texcoords(part, surfaces, settings)` instead,
    and the report says so (fallback, fallback_reason)."""
    t0 = time.perf_counter()
    if len(part.triangles) == 0:
        return _empty(part, dataclasses.replace(settings, mode="atlas"), t0)
    mm = float(settings.mm_per_repeat)
    P = part.positions
    # float32 for xatlas, relative to the part's centre: 1000 mm from the origin float32
    # keeps only 6e-5 mm; xatlas is translation-invariant.
    lo, hi = P.min(axis=0), P.max(axis=0)
    pos32 = np.ascontiguousarray(P - 0.5 * (lo + hi), dtype=np.float32)
    nor32 = np.ascontiguousarray(np.nan_to_num(part.normals, nan=0.0), dtype=np.float32)
    tri32 = np.ascontiguousarray(part.triangles, dtype=np.uint32)
    res, reason = None, None
    if not np.isfinite(pos32).all():
        reason = "xatlas failed: non-finite positions"
    else:
        res, reason = _run_xatlas(pos32, tri32, nor32, _xatlas_options(settings), float(settings.max_seconds))
    built = _atlas_from_result(part, res, mm) if res is not None else reason
    if isinstance(built, str):
        out, rep = surface_texcoords(part, surfaces, settings)
        return out, dataclasses.replace(
            rep, fallback=True, fallback_reason=built, seconds=time.perf_counter() - t0,
            xatlas_seconds=None if res is None else float(res["seconds"]))
    src, tris, texcoord = built
    out = _with_texcoord(part, src, texcoord, triangles=tris)
    report = UVReport(mode_used="atlas", seconds=time.perf_counter() - t0, xatlas_seconds=float(res["seconds"]),
                      charts=res["chart_count"], vertices_before=len(P), vertices_after=len(src),
                      atlas_size=(res["width"] * max(1, res["atlas_count"]), res["height"]),
                      texels_per_mm=res["texels_per_unit"], **_measure(out, out.texcoord, mm))
    return out, report


def texcoords(part: Part, surfaces, settings: UVSettings) -> tuple[Part, UVReport]:
    """Texcoords by `settings.mode`: "atlas" (falling back to "surface" past the time
    bound or on failure) or "surface". `surfaces`: the prototype's `FaceSurfaces`, indexed
    like `triangle_face`."""
    if settings.mode == "surface":
        return surface_texcoords(part, surfaces, settings)
    return atlas_texcoords(part, settings, surfaces=surfaces)
