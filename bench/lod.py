"""Levels of detail from prep's full-resolution meshes: three simplifiers side by side.

In:  full-resolution meshes from prep (`prep.pipeline`'s stages, guarantee on, chord
     tolerance --tolerance, default 0.2 mm) of the rim and the body of
     sample_cad/wheel_assembly.step, sample_cad/body_panel.step (an open shell) and, when
     ../shared/cad_corpus is there, gmsh/917_fusee.stp and occt/trj7_k1-al-214.stp (an
     open surface model), each with TEXCOORD_0 from prep's uv stage (surface mode), so
     the vertices are split along the UV seams as the GLB writes them.
Out: a table on stdout (per mesh, simplifier and level: triangles kept, seconds,
     Hausdorff distance, open boundary and UV seams before and after), a winner with its
     reason, and bench/results/lod.json.
Units: mm, seconds; levels as fractions of the full triangle count (0.5, 0.1, 0.01).

Run: .venv/bin/python bench/lod.py [--tolerance MM]

Simplifiers, each with its option for keeping borders on (a CAD LOD that lets a panel's
outer edge or a UV seam wander shows gaps against its neighbours):
  * fast-simplification 0.2.0 `simplify(preserve_border=True)`; vertices move (quadric
    placement), so each output vertex takes the UV of an input vertex collapsed into it
    (`replay_simplification`'s mapping).
  * meshoptimizer (through almeshopt 0.1.12, the wrapper prep uses: wheels for Python 3.11
    to 3.13) `simplify(options=SIMPLIFY_LOCK_BORDER, target_error=1)`: keeps the
    input vertices (indices only), so UVs come along unchanged; target_error 1 (relative
    to the mesh extent) lets the triangle count decide.
  * pymeshlab `meshing_decimation_quadric_edge_collapse(preserveboundary=True,
    preservenormal=True, optimalplacement=True)` with per-vertex texture coordinates.
Measured per result:
  * Hausdorff: pymeshlab's `get_hausdorff_distance` both ways (LOD -> full, full -> LOD,
    vertices, edges and faces sampled), the max of the two, mm.
  * open boundary: the edges used once after merging coincident positions (prep's
    `edge_stats`, at its coincidence distance): the geometric boundary, which UV splits do
    not add to. Kept = its length within 5% of the input's and every output boundary
    edge's midpoint within 1e-3 of the diagonal of the input's boundary ("moved" below).
  * UV seams: edges where two vertices of one position meet with different UVs (edges
    open by index but closed by position). A seam is kept when it does not open: new open
    length off the input boundary ("cracks") is 0, and the seam length stays within 5%.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CORPUS = ROOT.parent / "shared" / "cad_corpus"
RESULTS = ROOT / "bench" / "results"
LEVELS = (0.5, 0.1, 0.01)
# (label, file, prototype name or None for the largest prototype)
MESHES = [("wheel rim", ROOT / "sample_cad/wheel_assembly.step", "rim"),
          ("wheel body", ROOT / "sample_cad/wheel_assembly.step", "body"),
          ("body_panel (open)", ROOT / "sample_cad/body_panel.step", None),
          ("917_fusee", CORPUS / "gmsh/917_fusee.stp", None),
          ("trj7_k1 (open)", CORPUS / "occt/trj7_k1-al-214.stp", None)]


# --------------------------------------------------------------------------- input meshes

def full_meshes(path: Path, tol: float) -> dict:
    """{prototype name: (positions (n, 3) mm, triangles (m, 3), texcoord (n, 2))}: prep's
    healed full-resolution mesh of every prototype (prep.pipeline's stages, as the batch
    runs them), with surface UVs (prep.mesh.uv)."""
    from prep import pipeline
    from prep.config.settings import Settings
    from prep.kernel.surface import FaceSurfaces
    from prep.mesh.uv import UVSettings, texcoords

    settings = Settings.from_options(chord_tolerance_mm=tol, material="plain")
    read = pipeline.read_model(str(path), settings)
    out = {}
    for k, (proto, ps) in enumerate(zip(read.model.prototypes, read.part_settings)):
        sewn = pipeline.sew_prototype(proto, ps, read.model.max_edge_tolerance_mm)
        part = pipeline.mesh_and_heal(sewn, ps, pipeline.face_presets(sewn.proto, read.names[k], ps)).part
        p2, _ = texcoords(part, FaceSurfaces(sewn.proto.faces), UVSettings(mode="surface"))
        # Writable copies: prep's Part arrays are frozen, and fast-simplification's binding
        # refuses read-only arrays.
        out[sewn.proto.name] = (np.array(p2.positions, dtype=np.float64), np.array(p2.triangles, dtype=np.int64),
                                np.array(p2.texcoord, dtype=np.float64))
    return out


# --------------------------------------------------------------------------- edges

def _edges(tri: np.ndarray, labels: np.ndarray):
    """Unique edges by `labels` with their use count: (edges (e, 2) label pairs, counts,
    one vertex-index pair (e, 2) per edge)."""
    v = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    lab = np.sort(labels[v], axis=1)
    keep = lab[:, 0] != lab[:, 1]
    lab, v = lab[keep], v[keep]
    uniq, first, counts = np.unique(lab, axis=0, return_index=True, return_counts=True)
    return uniq, counts, v[first]


def boundary_info(pos: np.ndarray, tri: np.ndarray) -> dict:
    """Geometric open edges (by merged position) and UV seam edges (open by index, closed
    by position): lengths in mm and the open edges' vertex pairs."""
    from prep.mesh.edges import coincidence_eps, merge_coincident

    plab = merge_coincident(pos, coincidence_eps(pos))
    _, pc, pv = _edges(tri, plab)
    open_v = pv[pc == 1]
    _, ic, iv = _edges(tri, np.arange(len(pos)))
    # Index-open edges whose position edge is shared: seams.
    idx_open = iv[ic == 1]
    key = lambda a: np.sort(plab[a], axis=1) @ np.array([len(pos) + 1, 1])  # noqa: E731
    pos_open_keys = np.unique(key(open_v)) if len(open_v) else np.zeros(0, dtype=np.int64)
    is_seam = ~np.isin(key(idx_open), pos_open_keys) if len(idx_open) else np.zeros(0, dtype=bool)
    seam_v = idx_open[is_seam]
    # A seam edge appears once on each side: half the index-open length is the seam's.
    length = lambda e: float(np.linalg.norm(pos[e[:, 0]] - pos[e[:, 1]], axis=1).sum()) if len(e) else 0.0  # noqa: E731
    return {"open_mm": length(open_v), "seam_mm": 0.5 * length(seam_v), "open_pairs": open_v}


def _samples_on(pos, pairs, step):
    if not len(pairs):
        return np.zeros((0, 3))
    a, b = pos[pairs[:, 0]], pos[pairs[:, 1]]
    n = np.clip(np.ceil(np.linalg.norm(b - a, axis=1) / step).astype(int), 1, 1000)
    out = [a]
    for k in np.unique(n):
        sel = n == k
        s = (np.arange(1, k) / k)[None, :, None]
        out.append((a[sel, None] * (1 - s) + b[sel, None] * s).reshape(-1, 3))
    return np.concatenate(out)


# --------------------------------------------------------------------------- simplifiers

def run_fast_simplification(pos, tri, uv, ratio):
    import fast_simplification as fs

    p, t, collapses = fs.simplify(pos, tri, target_reduction=1.0 - ratio, preserve_border=True,
                                  return_collapses=True)
    _, _, mapping = fs.replay_simplification(pos, tri, collapses)
    new_uv = np.zeros((len(p), 2))
    new_uv[mapping] = uv  # each output vertex: the UV of one input vertex merged into it
    return p, t, new_uv


def run_meshoptimizer(pos, tri, uv, ratio):
    import almeshopt

    idx = tri.reshape(-1).astype(np.uint32)
    target = max(3, int(len(idx) * ratio) // 3 * 3)
    kept, _ = almeshopt.simplify(idx, np.ascontiguousarray(pos.astype(np.float32)), target,
                                 target_error=1.0, options=almeshopt.SIMPLIFY_LOCK_BORDER)
    t = kept.reshape(-1, 3).astype(np.int64)
    return pos, t, uv


def run_pymeshlab(pos, tri, uv, ratio):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=pos, face_matrix=tri.astype(np.int32), v_tex_coords_matrix=uv))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=max(1, int(len(tri) * ratio)),
                                                preserveboundary=True, preservenormal=True,
                                                optimalplacement=True)
    m = ms.current_mesh()
    return m.vertex_matrix(), m.face_matrix().astype(np.int64), m.vertex_tex_coord_matrix()


METHODS = {"fast-simplification": run_fast_simplification, "meshoptimizer": run_meshoptimizer,
           "pymeshlab-qec": run_pymeshlab}


def hausdorff(p0, t0, p1, t1) -> float:
    """max of the two one-sided Hausdorff distances (pymeshlab), mm."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(p0, t0.astype(np.int32)))
    ms.add_mesh(pymeshlab.Mesh(p1, t1.astype(np.int32)))
    n = int(min(max(2 * len(t0), 50_000), 1_000_000))
    d = []
    for a, b in ((1, 0), (0, 1)):
        r = ms.get_hausdorff_distance(sampledmesh=a, targetmesh=b, samplevert=True, sampleedge=True,
                                      sampleface=True, samplenum=n)
        d.append(float(r["max"]))
    return max(d)


def _compact(p, t, uv):
    used = np.unique(t)
    remap = np.full(len(p), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return p[used], remap[t], uv[used]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tolerance", type=float, default=0.2)
    args = ap.parse_args()
    if not CORPUS.is_dir():
        print(f"note: {CORPUS} not found; the corpus meshes are skipped", file=sys.stderr)
    from scipy.spatial import cKDTree

    rows, cache = [], {}
    for label, path, proto in MESHES:
        if not path.is_file():
            continue
        if path not in cache:
            cache[path] = full_meshes(path, args.tolerance)
        meshes = cache[path]
        name = proto if proto in meshes else max(meshes, key=lambda k: len(meshes[k][1]))
        pos, tri, uv = meshes[name]
        diag = float(np.linalg.norm(pos.max(0) - pos.min(0)))
        b0 = boundary_info(pos, tri)
        near = 1e-3 * diag
        ref = _samples_on(pos, b0["open_pairs"], near)
        tree = cKDTree(ref) if len(ref) else None
        print(f"\n{label}: {len(tri)} triangles, diagonal {diag:.0f} mm, open boundary {b0['open_mm']:.1f} mm, "
              f"UV seams {b0['seam_mm']:.1f} mm", flush=True)
        for method, fn in METHODS.items():
            for level in LEVELS:
                t0 = time.perf_counter()
                try:
                    p1, t1, uv1 = fn(pos, tri, uv, level)
                except Exception as err:
                    rows.append({"mesh": label, "method": method, "level": level, "error": str(err)})
                    print(f"  {method:20s} {level:5.0%} failed: {err}")
                    continue
                sec = time.perf_counter() - t0
                p1, t1, uv1 = _compact(p1, t1, uv1)
                h = hausdorff(pos, tri, p1, t1)
                b1 = boundary_info(p1, t1)
                mids = 0.5 * (p1[b1["open_pairs"][:, 0]] + p1[b1["open_pairs"][:, 1]]) if len(b1["open_pairs"]) else np.zeros((0, 3))
                if len(mids) and tree is not None:
                    dist = tree.query(mids)[0]
                elif len(mids):
                    dist = np.full(len(mids), np.inf)
                else:
                    dist = np.zeros(0)
                elen = (np.linalg.norm(p1[b1["open_pairs"][:, 0]] - p1[b1["open_pairs"][:, 1]], axis=1)
                        if len(mids) else np.zeros(0))
                cracks = float(elen[dist > near].sum())
                moved = float(dist[dist <= near].max()) if (dist <= near).any() else 0.0
                keep_b = (abs(b1["open_mm"] - b0["open_mm"]) <= 0.05 * max(b0["open_mm"], 1e-9) + 1e-9
                          and cracks == 0.0)
                keep_s = cracks == 0.0 and abs(b1["seam_mm"] - b0["seam_mm"]) <= 0.05 * max(b0["seam_mm"], 1e-9) + 1e-9
                row = {"mesh": label, "method": method, "level": level, "triangles_in": int(len(tri)),
                       "triangles": int(len(t1)), "achieved": len(t1) / len(tri), "seconds": sec,
                       "hausdorff_mm": h, "hausdorff_rel": h / diag, "diagonal_mm": diag,
                       "open_mm_before": b0["open_mm"], "open_mm_after": b1["open_mm"],
                       "seam_mm_before": b0["seam_mm"], "seam_mm_after": b1["seam_mm"],
                       "cracks_mm": cracks, "boundary_moved_max_mm": moved,
                       "boundary_kept": bool(keep_b), "seams_kept": bool(keep_s)}
                rows.append(row)
                print(f"  {method:20s} {level:5.0%} -> {len(t1):8d} ({row['achieved']:6.2%}) {sec:6.2f}s  "
                      f"H {h:8.3f} mm  open {b1['open_mm']:9.1f} mm  seams {b1['seam_mm']:9.1f} mm  "
                      f"cracks {cracks:8.1f} mm  {'B' if keep_b else '-'}{'S' if keep_s else '-'}", flush=True)
    # Summary per method: geometric mean of the Hausdorff distance relative to the diagonal
    # at each level, total time, and how often borders and seams held.
    summary = {}
    for method in METHODS:
        mine = [r for r in rows if r["method"] == method and "error" not in r]
        s = {"seconds": sum(r["seconds"] for r in mine), "runs": len(mine),
             "failed": sum(1 for r in rows if r["method"] == method and "error" in r),
             "boundary_kept": sum(r["boundary_kept"] for r in mine),
             "seams_kept": sum(r["seams_kept"] for r in mine),
             "cracks_mm": sum(r["cracks_mm"] for r in mine)}
        for level in LEVELS:
            at = [r for r in mine if r["level"] == level]
            hs = [r["hausdorff_rel"] for r in at if r["hausdorff_rel"] > 0]
            s[f"hausdorff_rel_gmean_{level:g}"] = float(math.exp(np.mean(np.log(hs)))) if hs else None
            s[f"achieved_mean_{level:g}"] = float(np.mean([r["achieved"] for r in at])) if at else None
        summary[method] = s
    print(f"\n{'method':20s} {'time s':>7s} {'H/diag 50%':>10s} {'H/diag 10%':>10s} {'H/diag 1%':>10s} "
          f"{'kept 10%':>8s} {'kept 1%':>8s} {'borders':>8s} {'seams':>6s} {'cracks mm':>10s}")
    for m, s in summary.items():
        def g(k):
            v = s[k]
            return f"{v:10.2e}" if v is not None else f"{'-':>10s}"
        print(f"{m:20s} {s['seconds']:7.1f} {g('hausdorff_rel_gmean_0.5')} {g('hausdorff_rel_gmean_0.1')} "
              f"{g('hausdorff_rel_gmean_0.01')} {s['achieved_mean_0.1'] or 0:8.2%} {s['achieved_mean_0.01'] or 0:8.2%} "
              f"{s['boundary_kept']:>4d}/{s['runs']:<3d} {s['seams_kept']:>3d}/{s['runs']:<2d} {s['cracks_mm']:10.1f}")
    # The winner: first the levels a method reaches (at most 1.5x the target count: a
    # simplifier that locks every seam as a border may stop far above 10%, and its small
    # Hausdorff distance is then that of a barely simplified mesh), then the runs whose
    # borders and seams held, then the Hausdorff distance at 10%, then time.
    for m, s in summary.items():
        mine = [r for r in rows if r["method"] == m and "error" not in r]
        s["levels_reached"] = sum(r["achieved"] <= 1.5 * r["level"] for r in mine)

    def score(m):
        s = summary[m]
        return (-s["levels_reached"], -(s["boundary_kept"] + s["seams_kept"]),
                s["hausdorff_rel_gmean_0.1"] or float("inf"), s["seconds"])

    winner = min(summary, key=score)
    s = summary[winner]
    reason = (f"{winner}: reached {s['levels_reached']}/{s['runs']} targets (within 1.5x), "
              f"borders kept in {s['boundary_kept']}/{s['runs']} runs, seams in "
              f"{s['seams_kept']}/{s['runs']}, Hausdorff/diagonal {s['hausdorff_rel_gmean_0.1']:.2e} at 10% "
              f"(geometric mean), reaches {s['achieved_mean_0.01']:.2%} at the 1% level, {s['seconds']:.1f} s in all")
    print(f"\nwinner: {reason}")
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "lod.json").write_text(json.dumps({"tolerance_mm": args.tolerance, "levels": LEVELS,
                                                  "rows": rows, "summary": summary, "winner": winner,
                                                  "reason": reason}, indent=1) + "\n")
    print(f"wrote {(RESULTS / 'lod.json').relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
