"""Delivery size and GPU friendliness: prep's GLBs against gltfpack -cc on the same geometry.

In:  the samples and up to 10 corpus parts (../shared/cad_corpus, where it is there), each
     converted by prep at --tolerance mm with no levels of detail; gltfpack 1.3 from npm
     (`npm ci --prefix bench`, bench/package.json pins it), run on prep's own GLB with
     -cc (quantization and meshopt compression at its highest level).
Out: a table on stdout, per file: triangles, prep's bytes and bytes per triangle,
     gltfpack's, their ratio, and the worst vertex-cache misses per triangle over prep's
     primitives (a 16-entry FIFO, simulated here); bench/results/delivery.json.
Units: bytes, triangles, misses per triangle.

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
    print(f"{'file':26} {'triangles':>10} {'prep B':>10} {'B/tri':>7} {'gltfpack B':>11} {'B/tri':>7} "
          f"{'ratio':>6} {'ACMR':>6}")
    with tempfile.TemporaryDirectory() as tmp:
        for path in FILES:
            if not path.is_file():
                continue
            t0 = time.perf_counter()
            c = prep.convert(path, chord_tolerance_mm=args.tolerance, lods=[])
            ours = Path(tmp) / "prep.glb"
            report = c.save(ours)
            theirs = Path(tmp) / "gltfpack.glb"
            r = subprocess.run([str(GLTFPACK), "-i", str(ours), "-o", str(theirs), "-cc"], capture_output=True,
                               text=True, timeout=600)
            if r.returncode != 0:
                print(f"{path.name}: gltfpack failed: {r.stderr.strip()[:200]}", file=sys.stderr)
                continue
            tris = report.triangles
            row = dict(file=path.name, triangles=tris, prep_bytes=ours.stat().st_size,
                       gltfpack_bytes=theirs.stat().st_size, prep_acmr=worst_acmr(ours),
                       gltfpack_acmr=worst_acmr_decoded(theirs, tmp),
                       max_deviation_mm=report.max_deviation_mm, tolerance_mm=args.tolerance,
                       seconds=time.perf_counter() - t0)
            row["prep_bytes_per_triangle"] = row["prep_bytes"] / tris
            row["gltfpack_bytes_per_triangle"] = row["gltfpack_bytes"] / tris
            row["ratio"] = row["prep_bytes"] / row["gltfpack_bytes"]
            rows.append(row)
            print(f"{path.name[:26]:26} {tris:>10,} {row['prep_bytes']:>10,} {row['prep_bytes_per_triangle']:7.2f} "
                  f"{row['gltfpack_bytes']:>11,} {row['gltfpack_bytes_per_triangle']:7.2f} {row['ratio']:6.2f} "
                  f"{row['prep_acmr']:6.3f}", flush=True)
    ratios = [r["ratio"] for r in rows]
    summary = {"geomean_ratio": float(np.exp(np.mean(np.log(ratios)))) if ratios else None,
               "worst_prep_acmr": max((r["prep_acmr"] for r in rows), default=None)}
    print(f"prep / gltfpack bytes, geometric mean: {summary['geomean_ratio']:.2f}; "
          f"worst prep ACMR: {summary['worst_prep_acmr']:.3f}")
    result = {"command": "bench/delivery.py " + " ".join(argv or sys.argv[1:]), "machine": platform.node(),
              "gltfpack": "1.3 (bench/package.json)", "fifo": FIFO, "summary": summary, "rows": rows}
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


def worst_acmr_decoded(path: Path, tmp: str) -> float | None:
    """gltfpack's worst misses per triangle, its file decoded back to plain buffers by
    gltf-transform (prep's reader does not decode EXT_meshopt_compression)."""
    tool = ROOT / "bench" / "node_modules" / ".bin" / "gltf-transform"
    if not tool.exists():
        return None
    plain = Path(tmp) / "gltfpack_plain.glb"
    r = subprocess.run([str(tool), "copy", str(path), str(plain)], capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        return None
    try:
        return worst_acmr(plain)
    except Exception:  # a file prep's reader refuses (a quantized attribute it does not read)
        return None


if __name__ == "__main__":
    raise SystemExit(main())
