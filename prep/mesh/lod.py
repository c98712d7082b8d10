"""Levels of detail: coarser index buffers over a part's own vertices, with their measured
error and the screen size each is good for.

In:  a welded `Part` (mm), target triangle fractions (each in (0, 1), decreasing).
Out: per level a `Part` sharing the input's vertex arrays (only `triangles` and
     `triangle_face` differ) and a `LodInfo`: triangles, the Hausdorff distance to the full
     mesh (mm, measured both ways with pymeshlab), and the screen coverage below which
     the level is drawn (MSFT_lod's MSFT_screencoverage, written by `prep.gltf.write`).
Units: mm; coverage is a fraction of the window height.

Why meshoptimizer (bench/lod.py, bench/results/lod.json): of the three simplifiers the
field offers (fast-simplification, meshoptimizer, pymeshlab's quadric edge collapse) it
is the only one that reached every target with open boundaries and UV seams intact, at
10-20x the others' speed. It only drops indices and never moves or makes a vertex, so a
level keeps the exact-surface positions, normals, UVs and tangents of the vertices it
keeps, and `prep.gltf.write` can give it the full mesh's vertex accessors (a level costs its
index buffer only). Each primitive group (CAD colour and material, what `prep.gltf.write` makes
one primitive of) is simplified alone with its border locked: group borders, crease splits
and UV seams are borders in the index topology, so no crack or seam can open there.

The library is called through almeshopt, a Cython wrapper with wheels for CPython 3.11 to
3.13: the `meshoptimizer` wrapper it replaces had wheels for 3.11 only, and its source
distribution does not build, which held prep to one Python version. almeshopt vendors a
newer meshoptimizer, so its levels are other triangles than that wrapper's (the same
counts, Hausdorff distances of the same order); its wheels are built for AVX2 x86-64.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from prep.mesh.part import Part

# Screen height the coverage thresholds are computed for: a level is drawn where its
# error projects to at most one pixel of a 1080-line view.
REFERENCE_PIXELS = 1080


@dataclass(frozen=True)
class LodInfo:
    """One level's figures.

    Attributes:
        ratio: the requested fraction of the full triangle count.
        triangles: what the level has (the border lock can keep more than asked).
        hausdorff_mm: symmetric Hausdorff distance to the full-resolution mesh, mm.
        screen_coverage: the largest fraction of the window height at which this level's
            error stays under one pixel of REFERENCE_PIXELS (1 = always acceptable).
        seconds: simplification and measurement time.
    """

    ratio: float
    triangles: int
    hausdorff_mm: float
    screen_coverage: float
    seconds: float


def group_keys(part: Part) -> np.ndarray:
    """(n_triangles,) int64: the primitive group of each triangle (colour and material of
    its face), the groups `prep.gltf.write` writes one primitive each for."""
    from prep.gltf.write import primitive_keys

    return primitive_keys(part)[1][np.asarray(part.triangle_face)]


def simplify(part: Part, ratio: float, group: np.ndarray | None = None) -> Part:
    """`part` with about `ratio` of its triangles, per primitive group, borders locked.
    `group` is `group_keys(part)`, computed here when not given."""
    import almeshopt

    assert 0 < ratio < 1, ratio
    tris = np.asarray(part.triangles)
    if group is None:
        group = group_keys(part)
    # float32 relative to the part's centre: almeshopt takes float32, and far from the
    # origin absolute coordinates would lose the sub-micrometre steps the mesh has.
    pos = np.asarray(part.positions)
    centre = (pos.min(axis=0) + pos.max(axis=0)) / 2 if len(pos) else np.zeros(3)
    local = np.ascontiguousarray((pos - centre).astype(np.float32))
    out_tris, out_faces = [], []
    for g in np.unique(group):
        sel = np.flatnonzero(group == g)
        idx = np.ascontiguousarray(tris[sel].reshape(-1).astype(np.uint32))
        target = max(3, int(len(idx) * ratio) // 3 * 3)
        # target_error 1: the triangle target decides, not an error bound (the error is
        # measured afterwards instead). The target is an index count, as in the C API.
        kept, _ = almeshopt.simplify(idx, local, target, target_error=1.0,
                                     options=almeshopt.SIMPLIFY_LOCK_BORDER)
        kept = kept.reshape(-1, 3).astype(np.int64)
        out_tris.append(kept)
        # All of a group's faces share its colour and material, which is all the writer
        # reads from triangle_face; the first face stands for them.
        out_faces.append(np.full(len(kept), part.triangle_face[sel[0]], dtype=np.int32))
    triangles = np.concatenate(out_tris) if out_tris else tris[:0]
    faces = np.concatenate(out_faces) if out_faces else np.asarray(part.triangle_face)[:0]
    # The full mesh's per-triangle deviation does not describe the level's triangles.
    return dataclasses.replace(part, triangles=triangles, triangle_face=faces, triangle_deviation=None)


def _meshlab(p: Part):
    """A pymeshlab Mesh of the vertices `p`'s triangles use."""
    import pymeshlab

    used = np.unique(np.asarray(p.triangles))
    remap = np.full(len(p.positions), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return pymeshlab.Mesh(vertex_matrix=np.asarray(p.positions)[used],
                          face_matrix=remap[np.asarray(p.triangles)].astype(np.int32))


def hausdorff_mm(a: Part, b: Part, meshes=None) -> float:
    """Symmetric Hausdorff distance between two meshes over the same vertices, mm
    (pymeshlab's sampling filter, vertices, edges and faces, both directions).
    `meshes`: a pymeshlab MeshSet already holding `a` as its mesh 0 (`build_lods` keeps
    one, so the full mesh is converted once for all levels)."""
    import pymeshlab

    if not (len(a.triangles) and len(b.triangles)):
        return 0.0
    if meshes is None:
        meshes = pymeshlab.MeshSet()
        meshes.add_mesh(_meshlab(a))
    meshes.add_mesh(_meshlab(b))
    level = meshes.mesh_number() - 1
    samples = int(min(max(2 * len(a.triangles), 20_000), 1_000_000))
    worst = 0.0
    for sampled, target in ((level, 0), (0, level)):
        r = meshes.get_hausdorff_distance(sampledmesh=sampled, targetmesh=target, samplevert=True,
                                          sampleedge=True, sampleface=True, samplenum=samples)
        worst = max(worst, float(r["max"]))
    return worst


def build_lods(part: Part, ratios: tuple[float, ...]) -> list[tuple[Part, LodInfo]]:
    """The levels for `ratios` (decreasing), each measured against the full mesh."""
    pos = np.asarray(part.positions)
    diag = float(np.linalg.norm(pos.max(axis=0) - pos.min(axis=0))) if len(pos) else 0.0
    import pymeshlab

    group = group_keys(part)  # the same for every level
    meshes = pymeshlab.MeshSet()
    if part.n_triangles:
        meshes.add_mesh(_meshlab(part))
    out = []
    for ratio in ratios:
        t0 = time.perf_counter()
        level = simplify(part, ratio, group)
        h = hausdorff_mm(part, level, meshes)
        # Projected error in pixels = h / diag * coverage * REFERENCE_PIXELS; at most 1.
        coverage = 1.0 if h <= 0 else min(1.0, diag / (h * REFERENCE_PIXELS))
        out.append((level, LodInfo(float(ratio), int(level.n_triangles), h, coverage,
                                   time.perf_counter() - t0)))
    return out
