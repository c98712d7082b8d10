"""Per-vertex glTF TANGENT frames: from texture coordinates (MikkTSpace's construction),
from the exact surface's parameter directions (brush direction), or from a projected axis.

In:  a part's vertex positions (n, 3) mm, unit normals (n, 3), triangles (m, 3) CCW seen
     from outside, and either texture coordinates (n, 2) (`uv_tangents`), the B-rep faces' surfaces
     with each vertex's (u, v) on its own face (`surface_tangents`), or an axis
     (`axis_tangents`).
Out: (n', 4) float32 glTF TANGENT: xyz a unit vector orthogonal to the vertex normal,
     w = +1 or -1 such that bitangent = cross(normal, xyz) * w. `uv_tangents` may split
     vertices (n' >= n) and says how in a `TangentSplit`; the other two keep n' = n.
     `frame_errors` measures how far a set of frames is from that definition.
Units: directions only (unitless); positions in mm and texture coordinates in any unit,
since only their directions and ratios matter.

The w convention is glTF's: texture coordinate v grows downwards in the image, and the
bitangent is the normal map's +Y, which is image up, i.e. the direction of *decreasing* v.
MikkTSpace itself takes v as growing upwards (Blender's convention), so MikkTSpace run on
glTF texture coordinates gives the same xyz and the opposite w (the npm `mikktspace`
README and KhronosGroup/glTF-Sample-Models#174 describe the same flip); `uv_tangents`
returns w in glTF's sense directly.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


from prep.mesh.part import Part
from prep.mesh.proximity import components

# The `tangent_source` names a material or config may pick (prep.config.settings validates them).
SOURCES = ("atlas", "surface_u", "surface_v", "axis")

# A UV triangle is treated as zero-area when the sine of its UV corner angle is below
# this: its gradient would be float32 noise (texture coordinates are stored as float32,
# about 7 significant digits), so it contributes nothing, as in MikkTSpace.
_UV_SINE_MIN = 1e-7
# A triangle whose corner sine is below this is collinear (no plane of its own).
_POS_SINE_MIN = 1e-9
# dP/ds shorter than this fraction of its natural size |edge| / |UV edge| is cancellation.
_TS_REL_MIN = 1e-6
# A surface derivative shorter than this fraction of the face's largest derivative, after
# removing its normal component, is singular (pole, apex, degenerate B-spline edge): its
# direction is rounding noise there.
_SINGULAR_REL = 1e-6
# Below this sine between axis and normal the projected axis is replaced (axis_tangents).
_AXIS_SINE_MIN = 1e-3


@dataclass(frozen=True, eq=False)
class TangentSplit:
    """How `uv_tangents` re-indexed the mesh so that every vertex has one tangent frame.

    Attributes:
        n_input: the number of input vertices.
        source: (n', ) int64, the input vertex each output vertex copies; the first n_input
            entries are 0..n_input-1 (input vertices keep their index), the rest are copies
            made where MikkTSpace keeps separate frames (mirrored UVs at a vertex).
        triangles: (m, 3) int64, the input triangles, same order, indexing output vertices.
    """

    n_input: int
    source: np.ndarray
    triangles: np.ndarray

    @property
    def n_added(self) -> int:
        return len(self.source) - self.n_input

    def take(self, per_vertex: np.ndarray) -> np.ndarray:
        """Any per-vertex array (n_input, ...) for the output vertices (n', ...)."""
        return np.asarray(per_vertex)[self.source]

    def apply(self, part: Part, tangent: np.ndarray) -> Part:
        """`part` with its vertices split as this says and `tangent` set (the texcoord,
        surface (u, v) and face of each copy are its source vertex's)."""
        assert len(part.positions) == self.n_input and len(tangent) == len(self.source)
        return part.gather_vertices(self.source, triangles=self.triangles.copy(),
                                    tangent=np.asarray(tangent, dtype=np.float32))


# --------------------------------------------------------------------------- helpers

def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def _project(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    """v without its component along the unit normals n (Gram-Schmidt step)."""
    return v - n * _dot(v, n)[:, None]


def _unit_rows(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit rows, lengths); rows of zero (or non-finite) length stay zero."""
    length = np.sqrt(_dot(v, v))
    ok = np.isfinite(length) & (length > 0)
    length = np.where(ok, length, 0.0)
    out = v / np.where(ok, length, 1.0)[:, None]
    out[~ok] = 0.0
    return out, length


def _unit_normals(normals) -> np.ndarray:
    n, length = _unit_rows(np.asarray(normals, dtype=np.float64))
    # Part guarantees finite unit normals; a zero row would still need some frame.
    n[length == 0] = (0.0, 0.0, 1.0)
    return n


def _any_perpendicular(n: np.ndarray) -> np.ndarray:
    """A unit vector orthogonal to each unit normal: the coordinate axis least aligned with
    it, projected. Finite for every unit n, and the same axis over whole regions, so
    neighbouring fallback frames agree."""
    e = np.zeros_like(n)
    e[np.arange(len(n)), np.argmin(np.abs(n), axis=1)] = 1.0
    return _unit_rows(_project(e, n))[0]


def _edge_pairs(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Directed vertex pairs (a, b) along every triangle edge, both ways."""
    t = triangles
    return (t[:, [0, 1, 2, 1, 2, 0]].ravel(), t[:, [1, 2, 0, 0, 1, 2]].ravel())


def _fill_from_neighbours(t: np.ndarray, ok: np.ndarray, normals: np.ndarray,
                          triangles: np.ndarray, passes: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Give each vertex that has no tangent of its own (ok false) the mean of its edge
    neighbours' tangents, projected into its own tangent plane; repeated so it spreads
    into regions with no usable contribution. Where the neighbours cancel (the fan around
    a pole) or there are none, the vertex stays unresolved. Returns (t, ok) updated."""
    t, ok = t.copy(), ok.copy()
    if ok.all() or len(triangles) == 0:
        return t, ok
    a, b = _edge_pairs(triangles)
    for _ in range(passes):
        sel = ~ok[a] & ok[b]
        if not sel.any():
            break
        acc = np.zeros_like(t)
        for k in range(3):
            acc[:, k] = np.bincount(a[sel], weights=t[b[sel], k], minlength=len(t))
        count = np.bincount(a[sel], minlength=len(t))
        cand, length = _unit_rows(_project(acc, normals))
        # The mean of unit vectors shorter than 1e-3 is a cancellation, not a direction.
        good = ~ok & (count > 0) & (length > 1e-3 * count)
        if not good.any():
            break
        t[good] = cand[good]
        ok |= good
    return t, ok


def _finish(t: np.ndarray, ok: np.ndarray, normals: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(n, 4) float32: unresolved rows get any perpendicular; a last Gram-Schmidt step in
    float64 so the float32 result is orthogonal and unit to float32 rounding."""
    t = np.where(ok[:, None], t, _any_perpendicular(normals))
    t, length = _unit_rows(_project(t, normals))
    lost = length == 0
    t[lost] = _any_perpendicular(normals[lost])
    w = np.where(np.asarray(w) < 0, -1.0, 1.0)
    return np.column_stack([t, w]).astype(np.float32)


def _fan_components(edge_id, a, corner_a, corner_b, allowed) -> np.ndarray:
    """(3m,) component label per corner: the corners of the `allowed` triangles that
    share an edge at the same vertex, transitively (every occurrence of an edge joined to
    its first one, which joins all of them). Components never span two vertices."""
    n_corners = len(corner_a)
    o = np.flatnonzero(allowed)
    _, first, inv = np.unique(edge_id[o], return_index=True, return_inverse=True)
    f = o[first[inv.ravel()]]
    keep = f != o
    o, f = o[keep], f[keep]
    same_dir = a[f] == a[o]                  # the neighbour runs the edge the same way
    rows = np.concatenate([corner_a[o], corner_b[o]])
    cols = np.concatenate([np.where(same_dir, corner_a[f], corner_b[f]),
                           np.where(same_dir, corner_b[f], corner_a[f])])
    return components(n_corners, np.stack([rows, cols], axis=1))


# --------------------------------------------------------------------------- from texture coordinates

def uv_tangents(positions, normals, texcoord, triangles, *,
                weld: bool = True) -> tuple[np.ndarray, TangentSplit]:
    """Tangent frames from texture coordinates, built the way MikkTSpace builds them.

    Args:
        positions: (n, 3) mm.
        normals: (n, 3) unit vertex normals (the ones the file will carry).
        texcoord: (n, 2) texture coordinates as written to TEXCOORD_0 (glTF: v down).
        triangles: (m, 3) int64, CCW seen from the side the normals point to.
        weld: treat vertices whose position, normal and texcoord are equal in float32 as one
            vertex while grouping, as MikkTSpace does (it takes unindexed triangles and
            identifies vertices by their attributes); they keep their own indices and get
            the same frame. False: only the caller's indexing joins corners.

    Returns:
        (tangent, split): tangent (n', 4) float32 for the output vertices, glTF w; split
        says which input vertex each output vertex copies and gives the re-indexed
        triangles (`TangentSplit`). n' = n unless some vertex had to be split.

    What is computed (MikkTSpace's published construction):
      * per triangle, dP/ds: the direction in which the first texture coordinate grows,
        from the inverse of the triangle's UV Jacobian; its handedness is the sign of the
        signed UV area (CCW triangles);
      * per corner, that direction projected into the vertex's tangent plane and
        normalised, weighted by the corner angle (also measured in the tangent plane);
      * per vertex, the corners are grouped: corners of triangles that share an edge at
        the vertex and have the same handedness belong together; each group is one tangent
        space, so a vertex where mirrored UV halves meet gets one frame per side (the
        split). Triangles with nothing to contribute (zero UV area, collinear or
        coincident corners) neither split a vertex nor join two groups: their corners take
        the vertex's first group (the reference MikkTSpace was measured to leave such
        corners out and give them (1, 0, 0), not always orthogonal to N);
      * per group, the normalised sum; w is the group's handedness, in glTF's convention
        (the opposite of MikkTSpace's own sign, see the module docstring).
    A group with no usable contribution (all its UV triangles zero-area, or collinear in
    3D) takes the mean of its neighbours' tangents, else any vector perpendicular to the
    normal: never NaN. Vertices are only ever split, never merged, so the caller's
    indexing stays valid for the first n vertices.
    """
    p = np.asarray(positions, dtype=np.float64)
    nrm = _unit_normals(normals)
    uv = np.asarray(texcoord, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    n, m = len(p), len(tri)
    assert p.shape == (n, 3) and nrm.shape == (n, 3) and uv.shape == (n, 2), (p.shape, uv.shape)
    if m == 0:
        split = TangentSplit(n, np.arange(n, dtype=np.int64), tri.copy())
        return _finish(np.zeros((n, 3)), np.zeros(n, bool), nrm, np.ones(n)), split
    uv = np.where(np.isfinite(uv), uv, 0.0)

    # Per triangle: the UV Jacobian [d1 d2] maps to the edges [e1 e2]; dP/ds is the first
    # column of [e1 e2] [d1 d2]^-1.
    e1 = p[tri[:, 1]] - p[tri[:, 0]]
    e2 = p[tri[:, 2]] - p[tri[:, 0]]
    d1 = uv[tri[:, 1]] - uv[tri[:, 0]]
    d2 = uv[tri[:, 2]] - uv[tri[:, 0]]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    uv_ok = np.abs(det) > _UV_SINE_MIN * np.hypot(*d1.T) * np.hypot(*d2.T)
    # A triangle with coincident or collinear corners has no plane of its own (OCCT makes
    # such slivers at apexes): its dP/ds is not defined, whatever the UVs say.
    l1, l2 = np.linalg.norm(e1, axis=1), np.linalg.norm(e2, axis=1)
    pos_ok = np.linalg.norm(np.cross(e1, e2), axis=1) > _POS_SINE_MIN * l1 * l2
    safe_det = np.where(uv_ok, det, 1.0)
    t_tri = (d2[:, 1, None] * e1 - d1[:, 1, None] * e2) / safe_det[:, None]
    # dP/ds is about |edge| / |UV edge| long; one far shorter is cancellation: s does not
    # move along the triangle (e.g. UVs interpolated along a collinear sliver). The
    # reference MikkTSpace was measured to ignore such a triangle too (gmsh presse_asm).
    ts_ok = (np.linalg.norm(t_tri, axis=1) * (np.hypot(*d1.T) + np.hypot(*d2.T))
             > _TS_REL_MIN * (l1 + l2))
    contributes = uv_ok & pos_ok & ts_ok
    # glTF handedness per triangle: a UV triangle CCW in (s, t) with t up (det > 0) is
    # right-handed for MikkTSpace, w = +1 there; glTF's t points down, hence the minus.
    # Triangles that contribute nothing are "free": 0 for now.
    hand = np.where(contributes, -np.sign(det), 0.0)

    # The vertex identity corners are grouped by: MikkTSpace's (equal attributes as the
    # file will store them, float32), or the caller's indices.
    if weld:
        # (+ 0 turns -0.0 into 0.0, which compare equal as floats but not as bits.)
        key = np.ascontiguousarray(np.column_stack([p, nrm, uv]).astype(np.float32) + np.float32(0))
        _, cid = np.unique(key.view(np.dtype((np.void, key.itemsize * 8))).ravel(),
                           return_inverse=True)
        cid = cid.ravel()
    else:
        cid = np.arange(n)
    n_ids = int(cid.max()) + 1
    # Occurrences of undirected edges: occurrence o = (triangle o // 3, edge o % 3) runs
    # from corner o (vertex a) to corner next(o) (vertex b).
    occ_t = np.repeat(np.arange(m), 3)
    a = cid[tri.ravel()]
    b = cid[tri[:, [1, 2, 0]].ravel()]
    corner_a = np.arange(3 * m)
    corner_b = 3 * occ_t + (np.tile([1, 2, 0], m))
    _, edge_id = np.unique(np.minimum(a, b) * n_ids + np.maximum(a, b), return_inverse=True)
    edge_id = edge_id.ravel()
    n_edges = int(edge_id.max()) + 1
    cls = (hand[occ_t] + 1).astype(np.int64)        # per occurrence: 0 for -1, 1 free, 2 for +1

    # Group the corners, per vertex: corners of triangles of one handedness that share an
    # edge at the vertex belong together. A free triangle (zero UV area, collinear or
    # coincident corners) has no handedness and no frame: it bridges its neighbours of
    # either handedness (as if it had theirs) but never joins + to -, and never splits a
    # vertex: its corner joins the vertex's group it touches, else (a vertex with free
    # corners only) the free corners make a group of their own.
    free = cls == 1
    plus, minus = cls == 2, cls == 0
    fan_plus = _fan_components(edge_id, a, corner_a, corner_b, plus | free)
    fan_minus = _fan_components(edge_id, a, corner_a, corner_b, minus | free)
    big = 3 * m
    label = np.where(plus, fan_plus, fan_minus + big)
    touches_plus = np.zeros(big, dtype=bool)
    touches_plus[fan_plus[plus]] = True
    touches_minus = np.zeros(big, dtype=bool)
    touches_minus[fan_minus[minus]] = True
    to_plus = free & touches_plus[fan_plus]
    to_minus = free & ~to_plus & touches_minus[fan_minus]
    alone = free & ~to_plus & ~to_minus
    label[to_plus] = fan_plus[to_plus]
    label[to_minus] = fan_minus[to_minus] + big
    label[alone] = fan_plus[alone] + 2 * big
    _, label = np.unique(label, return_inverse=True)
    label = label.ravel()
    n_groups = int(label.max()) + 1
    # w for triangles without a handedness: an edge neighbour's, spread a few rings; +1
    # where none is found (only lone free groups use it).
    spread = hand.copy()
    for _ in range(64):
        undecided = spread == 0
        if not undecided.any():
            break
        known = spread[occ_t] != 0
        edge_hand = np.zeros(n_edges)
        edge_hand[edge_id[known]] = spread[occ_t[known]]
        cand = edge_hand[edge_id].reshape(m, 3)
        pick = np.where(cand[:, 0] != 0, cand[:, 0], np.where(cand[:, 1] != 0, cand[:, 1], cand[:, 2]))
        newly = undecided & (pick != 0)
        if not newly.any():
            break
        spread[newly] = pick[newly]
    spread[spread == 0] = 1.0
    group_hand = np.ones(n_groups)
    group_hand[label[alone]] = spread[occ_t[alone]]
    group_hand[label[~free]] = hand[occ_t[~free]]   # uniform within a group by construction

    # Per corner: the triangle's dP/ds in the vertex's tangent plane, weighted by the corner
    # angle there (angle weighting makes the result independent of how a fan is split).
    vc = tri.ravel()
    nc = nrm[vc]
    tc = _unit_rows(_project(t_tri[occ_t], nc))[0]
    nxt = tri[:, [1, 2, 0]].ravel()
    prv = tri[:, [2, 0, 1]].ravel()
    ea = _unit_rows(_project(p[nxt] - p[vc], nc))[0]
    eb = _unit_rows(_project(p[prv] - p[vc], nc))[0]
    angle = np.arccos(np.clip(_dot(ea, eb), -1.0, 1.0))
    weight = np.where(contributes[occ_t], angle, 0.0)
    acc = np.column_stack([np.bincount(label, weights=tc[:, k] * weight, minlength=n_groups)
                           for k in range(3)])
    total = np.bincount(label, weights=weight, minlength=n_groups)

    # Output vertices, one per (input vertex, group) pair: each input vertex keeps its
    # index for its first pair (by corner order); further pairs at the same vertex (its
    # corners fall in several groups: mirrored UVs) become new vertices n, n+1, ...
    _, pair_first, pair_id = np.unique(vc * n_groups + label, return_index=True, return_inverse=True)
    pair_id = pair_id.ravel()
    pair_vertex = vc[pair_first]
    pair_group = label[pair_first]
    order = np.lexsort((pair_first, pair_vertex))
    pv = pair_vertex[order]
    primary = np.ones(len(order), dtype=bool)
    primary[1:] = pv[1:] != pv[:-1]
    out_index = np.empty(len(order), dtype=np.int64)
    out_index[order[primary]] = pv[primary]
    extra = order[~primary]
    out_index[extra] = n + np.arange(len(extra))
    source = np.concatenate([np.arange(n, dtype=np.int64), pair_vertex[extra]])
    new_tri = out_index[pair_id].reshape(m, 3)

    n_out = len(source)
    nrm_out = nrm[source]
    t_out = np.zeros((n_out, 3))
    ok_out = np.zeros(n_out, dtype=bool)
    w_out = np.ones(n_out)
    g_unit, g_len = _unit_rows(acc)
    g_ok = g_len > 1e-6 * np.maximum(total, 1e-300)
    t_out[out_index] = g_unit[pair_group]
    ok_out[out_index] = g_ok[pair_group]
    w_out[out_index] = group_hand[pair_group]
    t_out, ok_out = _fill_from_neighbours(t_out, ok_out, nrm_out, new_tri)
    return _finish(t_out, ok_out, nrm_out, w_out), TangentSplit(n, source, new_tri)


# --------------------------------------------------------------------------- from the exact surface

def _surface_derivatives(part: Part, surfaces) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Su, Sv, has_surface): the first derivatives at each vertex's (u, v) on its own
    face, in the part frame (`prep.kernel.surface.FaceSurfaces.derivatives`); NaN rows
    for faces without a surface."""
    n = len(part.positions)
    su = np.full((n, 3), np.nan)
    sv = np.full((n, 3), np.nan)
    has = np.zeros(n, dtype=bool)
    vf = np.asarray(part.vertex_face)
    uv = np.asarray(part.surface_uv, dtype=np.float64)
    order = np.argsort(vf, kind="stable")
    starts = np.flatnonzero(np.r_[True, vf[order][1:] != vf[order][:-1]])
    for s, e in zip(starts, np.r_[starts[1:], n]):
        idx = order[s:e]
        f = int(vf[idx[0]])
        if not surfaces.has_surface(f):
            continue  # tessellated-only face: no parameters to follow
        su[idx], sv[idx] = surfaces.derivatives(f, uv[idx])
        has[idx] = True
    return su, sv, has


def surface_tangents(part: Part, surfaces, direction: str = "u") -> np.ndarray:
    """Tangents along the exact surface's parameter direction: ∂S/∂u or ∂S/∂v of each
    vertex's own face at its surface_uv, projected orthogonal to the stored normal and
    normalised. For brush directions (anisotropy) that follow the CAD geometry: on a
    turned part, u of a surface of revolution runs around the axis.

    Args:
        part: the meshed part (its normals, surface_uv, vertex_face, triangles).
        surfaces: the exact surfaces of the B-rep faces, indexed like part.vertex_face
            (`prep.kernel.surface.FaceSurfaces`).
        direction: "u" or "v".

    Returns:
        (n, 4) float32, glTF tangents, one per vertex of `part` (nothing is split).

    w = +1 everywhere: bitangent = cross(N, T), which is the other derivative's direction
    or its opposite, whichever makes (T, B, N) right-handed about the stored (outward)
    normal. That is the frame of an unmirrored texture whose s runs along the chosen
    parameter, so:
      * it is what `uv_tangents` (MikkTSpace) gives, w included, on `prep.mesh.uv`'s surface
        texcoords (per face s = a u + b v, t = ±c v, t flipped so the texture is not
        mirrored from outside: holding t fixed holds v fixed, so dP/ds is along ∂S/∂u);
      * a brush rotation (KHR_materials_anisotropy turns from T towards B) turns the same
        way, seen from outside, on every face, whatever the face's parametrisation or
        orientation. Taking w from N·(Su × Sv) instead would flip it on REVERSED faces
        (their stored normal is flipped) and wherever the parametrisation is left-handed.

    Singular points (sphere poles, cone apexes, degenerate B-spline edges), where the
    derivative vanishes or is parallel to N, take in order: the derivative at the centroid
    of the vertex's neighbours' (u, v) on the same face (the limit direction inside the
    vertex's fan), the mean of the neighbours' tangents, the other derivative turned by
    90 degrees about N, any perpendicular. Always finite.
    """
    if direction not in ("u", "v"):
        raise ValueError(f"direction must be 'u' or 'v', not {direction!r}")
    n = len(part.positions)
    if n == 0:
        return np.zeros((0, 4), dtype=np.float32)
    nrm = _unit_normals(part.normals)
    vf = np.asarray(part.vertex_face)
    tri = np.asarray(part.triangles, dtype=np.int64)
    su, sv, has = _surface_derivatives(part, surfaces)
    main, other = (su, sv) if direction == "u" else (sv, su)
    # Per face derivative scale, for the relative singularity tests.
    mag = np.where(has, np.maximum(np.linalg.norm(np.nan_to_num(su), axis=1),
                                   np.linalg.norm(np.nan_to_num(sv), axis=1)), 0.0)
    face_scale = np.zeros(int(vf.max(initial=-1)) + 1)
    np.maximum.at(face_scale, vf, mag)
    scale = np.maximum(face_scale[vf], 1e-300)

    t, length = _unit_rows(_project(np.nan_to_num(main), nrm))
    ok = has & (length > _SINGULAR_REL * scale)

    # Which side of the surface the stored normal is on: sign of N·(Su x Sv) per vertex,
    # or the face's majority where that is too small to trust (singular points). Only the
    # last fallback below needs it.
    s = _dot(nrm, np.cross(np.nan_to_num(su), np.nan_to_num(sv)))
    s_ok = has & (np.abs(s) > _SINGULAR_REL * scale ** 2)
    vote = np.zeros(len(face_scale))
    np.add.at(vote, vf[s_ok], np.sign(s[s_ok]))
    sign = np.where(s_ok, np.sign(s), np.where(vote[vf] < 0, -1.0, 1.0))

    bad = np.flatnonzero(~ok & has)
    if len(bad):
        t[bad], ok[bad] = _nudged(part, surfaces, tri, bad, direction, nrm, scale)
    t, ok = _fill_from_neighbours(t, ok, nrm, tri)
    rest = ~ok & has
    if rest.any():
        # Su is along Sv x N_nat and Sv along N_nat x Su, N_nat = sign * N the natural
        # (Su x Sv) side.
        o = np.nan_to_num(other[rest])
        turned = (np.cross(o, nrm[rest]) if direction == "u" else np.cross(nrm[rest], o))
        cand, clen = _unit_rows(_project(sign[rest, None] * turned, nrm[rest]))
        good = clen > _SINGULAR_REL * scale[rest]
        idx = np.flatnonzero(rest)[good]
        t[idx], ok[idx] = cand[good], True
    return _finish(t, ok, nrm, np.ones(n))


def _nudged(part, surfaces, tri, bad, direction, nrm, scale) -> tuple[np.ndarray, np.ndarray]:
    """For singular vertices `bad`: the chosen derivative at the centroid of the (u, v) of
    their edge neighbours on the same face, projected into the vertex's tangent plane.
    Returns (tangents (k, 3), ok (k,))."""
    vf = np.asarray(part.vertex_face)
    uv = np.asarray(part.surface_uv, dtype=np.float64)
    a, b = _edge_pairs(tri)
    is_bad = np.zeros(len(uv), dtype=bool)
    is_bad[bad] = True
    sel = is_bad[a] & (vf[a] == vf[b]) & (a != b)
    acc = np.zeros((len(uv), 2))
    for k in range(2):
        acc[:, k] = np.bincount(a[sel], weights=uv[b[sel], k], minlength=len(uv))
    count = np.bincount(a[sel], minlength=len(uv))
    out = np.zeros((len(bad), 3))
    ok = np.zeros(len(bad), dtype=bool)
    for j, i in enumerate(bad):
        if count[i] == 0:
            continue
        f = int(vf[i])
        c = acc[i] / count[i]
        du, dv = surfaces.derivatives(f, c[None, :])
        d = (du if direction == "u" else dv)[0]
        d = d - nrm[i] * float(d @ nrm[i])
        length = float(np.linalg.norm(d))
        if length > _SINGULAR_REL * scale[i]:
            out[j], ok[j] = d / length, True
    return out, ok


# --------------------------------------------------------------------------- from an axis

def axis_tangents(normals, axis=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Tangents along a fixed axis (part frame) projected into each tangent plane: the
    fallback brush direction where no surface parameter is meaningful.

    Where the axis is within 0.06 degrees of the normal (sine < 1e-3) its projection is
    too short to carry a direction; there the coordinate axis least aligned with `axis`,
    made perpendicular to it, is projected instead: the same fixed vector for every such
    vertex, so the fallback is stable, not noise. w = +1 (bitangent = cross(N, T)).

    Returns (n, 4) float32.
    """
    nrm = _unit_normals(normals)
    a = np.asarray(axis, dtype=np.float64).reshape(3)
    if not (np.isfinite(a).all() and np.linalg.norm(a) > 0):
        raise ValueError(f"axis must be a finite non-zero 3-vector, not {axis!r}")
    a = a / np.linalg.norm(a)
    t, length = _unit_rows(_project(np.broadcast_to(a, nrm.shape).copy(), nrm))
    near = length < _AXIS_SINE_MIN
    if near.any():
        e = np.zeros(3)
        e[int(np.argmin(np.abs(a)))] = 1.0
        b = e - a * float(e @ a)
        b /= np.linalg.norm(b)
        t[near] = _unit_rows(_project(np.broadcast_to(b, (int(near.sum()), 3)).copy(), nrm[near]))[0]
    return _finish(t, np.ones(len(nrm), dtype=bool), nrm, np.ones(len(nrm)))


# --------------------------------------------------------------------------- checks and dispatch

def frame_errors(normals, tangent) -> dict:
    """How far tangent frames are from glTF's definition, for reports and tests.

    Returns {"count", "finite" (every value finite), "max_length_error" (max | |T| - 1 |),
    "max_normal_dot" (max |T·N|, N normalised), "max_w_error" (max | |w| - 1 |)}; the
    maxima are inf where some value is not finite, 0.0 for no vertices.
    """
    t = np.asarray(tangent, dtype=np.float64)
    n = _unit_normals(normals)
    finite = bool(np.isfinite(t).all())
    if len(t) == 0:
        return {"count": 0, "finite": True, "max_length_error": 0.0, "max_normal_dot": 0.0,
                "max_w_error": 0.0}
    with np.errstate(invalid="ignore"):
        length = float(np.max(np.abs(np.linalg.norm(t[:, :3], axis=1) - 1.0)))
        dot = float(np.max(np.abs(_dot(t[:, :3], n))))
        werr = float(np.max(np.abs(np.abs(t[:, 3]) - 1.0)))
    inf = float("inf")
    return {"count": len(t), "finite": finite,
            "max_length_error": length if finite else inf,
            "max_normal_dot": dot if finite else inf,
            "max_w_error": werr if finite else inf}


def with_tangents(part: Part, source: str, surfaces=None, axis=(0.0, 1.0, 0.0)) -> Part:
    """`part` with `tangent` from `source` (one of SOURCES): "atlas" needs part.texcoord
    and may split vertices (mirrored UVs); "surface_u" / "surface_v" need the faces'
    exact `surfaces` (`prep.kernel.surface.FaceSurfaces`) indexed like part.vertex_face; "axis" projects `axis`."""
    if source == "atlas":
        if part.texcoord is None:
            raise ValueError(f"part '{part.name}': tangent source 'atlas' needs texture coordinates")
        tangent, split = uv_tangents(part.positions, part.normals, part.texcoord, part.triangles)
        return split.apply(part, tangent)
    if source in ("surface_u", "surface_v"):
        if surfaces is None:
            raise ValueError(f"tangent source {source!r} needs the B-rep faces' surfaces")
        return dataclasses.replace(part, tangent=surface_tangents(part, surfaces, source[-1]))
    if source == "axis":
        return dataclasses.replace(part, tangent=axis_tangents(part.normals, axis))
    raise ValueError(f"tangent source must be one of {', '.join(SOURCES)}, not {source!r}")
