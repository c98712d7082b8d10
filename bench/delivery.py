"""Delivery size and GPU friendliness: prep's GLBs against gltfpack -cc on the same geometry.

In:  the samples and up to 10 corpus parts (../shared/cad_corpus, where it is there), each
     converted by prep at --tolerance mm with no levels of detail and written three ways
     (float32, quantized, quantized + meshopt); gltfpack 1.3 from npm (`npm ci --prefix
     bench`, bench/package.json pins it), run with -cc (quantization and meshopt
     compression at its highest level) on prep's float32 GLB, alone and with -kv (which
     keeps the attributes prep's materials use and gltfpack's core material does not).
Out: a table on stdout, per file: triangles; bytes per triangle of prep's three files and
     gltfpack's; prep meshopt / gltfpack; the worst vertex-cache misses per triangle over
     prep's primitives (a 16-entry FIFO, simulated here); prep's max deviation as written
     (quantization included) against the tolerance; how far gltfpack's quantization moved
     vertices (nearest-vertex distance to prep's float32 file). bench/results/delivery.json.
Units: bytes, triangles, misses per triangle, mm.

Run: npm ci --prefix bench && .venv/bin/python bench/delivery.py [--tolerance MM]
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from collections import deque
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT.parent / "shared" / "cad_corpus"
GLTFPACK = ROOT / "bench" / "node_modules" / ".bin" / "gltfpack"
FILES = [ROOT / "sample_cad" / n for n in ("rim.step", "body_panel.step", "patches.igs", "wheel_assembly.step",
                                            "gearbox.step")] + [
    CORPUS / n for n in ("occt/as1-oc-214-mat.stp", "occt/as1_motor.step", "occt/bearing.iges", "occt/hammer.iges",
                         "occt/screw.step", "occt/trj5_s1-in-214.stp", "gmsh/wrenchnut.stp",
                         "gmsh/SampleCrankshaft4A.stp", "gmsh/U_Joint_2.stp", "gmsh/917_fusee.stp")]
FIFO = 16


def fifo_misses(indices: np.ndarray, size: int = FIFO) -> int:
    """Vertex-cache misses of a triangle list on a FIFO cache of `size` entries (the
    post-transform cache model gltfpack and meshoptimizer report)."""
    cache: deque = deque()
    held: set = set()
    misses = 0
    for v in indices.tolist():
        if v in held:
            continue
        misses += 1
        cache.append(v)
        held.add(v)
        if len(cache) > size:
            held.discard(cache.popleft())
    return misses


def worst_acmr(path: Path) -> float:
    """The largest misses per triangle over the file's primitives (and their LOD levels)."""
    sys.path.insert(0, str(ROOT))
    from prep.gltf.read import read_gltf

    g = read_gltf(path)
    worst = 0.0
    for mesh in g.document.get("meshes", []):
        for prim in mesh["primitives"]:
            if "indices" not in prim:
                continue
            idx = np.asarray(g.accessors[prim["indices"]]).reshape(-1)
            if len(idx) >= 3:
                worst = max(worst, fifo_misses(idx) / (len(idx) // 3))
    return worst


def world_points(path: Path) -> np.ndarray:
    """(n, 3) float64 metres: every vertex of the file's meshes placed by each node that
    draws it, decoded by prep's reader (which reads quantized and meshopt-coded data)."""
    sys.path.insert(0, str(ROOT))
    from prep.gltf.read import mesh_instances, read_gltf

    g = read_gltf(path)
    out = []
    for _, mesh, world in mesh_instances(g):
        for prim in g.document["meshes"][mesh]["primitives"]:
            p = np.asarray(g.accessors[prim["attributes"]["POSITION"]], dtype=np.float64)
            out.append(p @ world[:3, :3].T + world[:3, 3])
    return np.concatenate(out) if out else np.zeros((0, 3))


def moved_mm(plain: Path, other: Path) -> float:
    """The largest distance from a vertex of `other` to the nearest vertex of `plain` (prep's
    float32 file of the same geometry), mm: what a tool's quantization moved vertices by."""
    from scipy.spatial import cKDTree

    a, b = world_points(plain), world_points(other)
    if not len(a) or not len(b):
        return float("nan")
    return float(cKDTree(a).query(b)[0].max() * 1000.0)


VARIANTS = {"float": ["--no-quantize"], "quantized": [], "meshopt": ["--compress", "meshopt"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tolerance", type=float, default=0.1)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "delivery.json"))
    args = ap.parse_args(argv)
    if not GLTFPACK.exists():
        print(f"gltfpack not found at {GLTFPACK}: run `npm ci --prefix bench` first", file=sys.stderr)
        return 2
    sys.path.insert(0, str(ROOT))
    import prep

    rows = []
    print(f"{'file':26} {'triangles':>10} {'float B/t':>9} {'quant B/t':>9} {'meshopt B/t':>11} "
          f"{'gltfpack B/t':>12} {'-kv B/t':>8} {'ratio':>6} {'r -kv':>6} {'ACMR':>6} {'dev mm':>7} {'tol':>5} "
          f"{'gp moved mm':>11}")
    with tempfile.TemporaryDirectory() as tmp:
        for path in FILES:
            if not path.is_file():
                continue
            t0 = time.perf_counter()
            row = dict(file=path.name, tolerance_mm=args.tolerance)
            files = {}
            for variant, flags in VARIANTS.items():
                quantize = "--no-quantize" not in flags
                compress = "meshopt" if "meshopt" in flags else "none"
                c = prep.convert(path, chord_tolerance_mm=args.tolerance, lods=[], quantize=quantize,
                                 compress=compress)
                files[variant] = Path(tmp) / f"prep-{variant}.glb"
                report = c.save(files[variant])
                row[f"{variant}_bytes"] = files[variant].stat().st_size
                row[f"{variant}_max_deviation_mm"] = report.max_deviation_mm
                row[f"{variant}_guarantee"] = report.guarantee
                row["triangles"] = report.triangles
            theirs = Path(tmp) / "gltfpack.glb"
            kept = Path(tmp) / "gltfpack-kv.glb"
            failed = False
            # -cc alone drops what its core material does not use (prep's tangents, the paint's
            # texture coordinates); -kv keeps them, the same attributes as prep's file.
            for out, extra in ((theirs, []), (kept, ["-kv"])):
                r = subprocess.run([str(GLTFPACK), "-i", str(files["float"]), "-o", str(out), "-cc", *extra],
                                   capture_output=True, text=True, timeout=600)
                if r.returncode != 0:
                    print(f"{path.name}: gltfpack failed: {r.stderr.strip()[:200]}", file=sys.stderr)
                    failed = True
            if failed:
                continue
            tris = row["triangles"]
            row["gltfpack_kv_bytes"] = kept.stat().st_size
            row["gltfpack_kv_bytes_per_triangle"] = row["gltfpack_kv_bytes"] / tris
            row["ratio_kv"] = row["meshopt_bytes"] / row["gltfpack_kv_bytes"]
            row.update(gltfpack_bytes=theirs.stat().st_size, prep_acmr=worst_acmr(files["meshopt"]),
                       gltfpack_acmr=worst_acmr(theirs), gltfpack_moved_mm=moved_mm(files["float"], theirs),
                       prep_moved_mm=moved_mm(files["float"], files["meshopt"]),
                       seconds=time.perf_counter() - t0)
            for key in ("float", "quantized", "meshopt", "gltfpack"):
                row[f"{key}_bytes_per_triangle"] = row[f"{key}_bytes"] / tris
            row["ratio"] = row["meshopt_bytes"] / row["gltfpack_bytes"]
            rows.append(row)
            print(f"{path.name[:26]:26} {tris:>10,} {row['float_bytes_per_triangle']:9.2f} "
                  f"{row['quantized_bytes_per_triangle']:9.2f} {row['meshopt_bytes_per_triangle']:11.2f} "
                  f"{row['gltfpack_bytes_per_triangle']:12.2f} {row['gltfpack_kv_bytes_per_triangle']:8.2f} "
                  f"{row['ratio']:6.2f} {row['ratio_kv']:6.2f} {row['prep_acmr']:6.3f} "
                  f"{row['meshopt_max_deviation_mm']:7.4f} {args.tolerance:5.2f} {row['gltfpack_moved_mm']:11.4f}",
                  flush=True)

    def geomean(key):
        vals = [r[key] for r in rows]
        return float(np.exp(np.mean(np.log(vals)))) if vals else None

    summary = {"geomean_ratio_meshopt_to_gltfpack": geomean("ratio"),
               "geomean_ratio_meshopt_to_gltfpack_kv": geomean("ratio_kv"),
               "geomean_bytes_per_triangle": {k: geomean(f"{k}_bytes_per_triangle")
                                              for k in ("float", "quantized", "meshopt", "gltfpack", "gltfpack_kv")},
               "worst_prep_acmr": max((r["prep_acmr"] for r in rows), default=None),
               "files_over_tolerance_prep": sum(r["meshopt_max_deviation_mm"] > r["tolerance_mm"] for r in rows),
               "files_gltfpack_moved_over_budget": sum(
                   r["gltfpack_moved_mm"] > r["tolerance_mm"] - r["float_max_deviation_mm"] for r in rows)}
    print(f"prep meshopt / gltfpack -cc bytes, geometric mean: {summary['geomean_ratio_meshopt_to_gltfpack']:.2f} "
          f"(against -cc -kv: {summary['geomean_ratio_meshopt_to_gltfpack_kv']:.2f}); "
          f"bytes per triangle (geomean): " + ", ".join(f"{k} {v:.2f}" for k, v in
                                                        summary["geomean_bytes_per_triangle"].items())
          + f"; worst prep ACMR {summary['worst_prep_acmr']:.3f}; files where gltfpack moved vertices past "
          f"the deviation budget: {summary['files_gltfpack_moved_over_budget']} of {len(rows)}")
    result = {"command": "bench/delivery.py " + " ".join(argv or sys.argv[1:]), "machine": platform.node(),
              "gltfpack": "1.3 (bench/package.json), -cc on prep's float32 file", "fifo": FIFO,
              "summary": summary, "rows": rows}
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
