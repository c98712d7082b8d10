"""Which OCCT 2D mesher prep uses, by measurement: Watson (OCCT's default) against Delabella.

In:  the sample parts and, when present, a slice of ../shared/cad_corpus.
Out: a table on stdout (time, triangles, measured max deviation per mesher, and the ratios
     Delabella / Watson) and bench/results/mesh_algo.json.
Units: seconds, mm.

Run: .venv/bin/python bench/mesh_algo.py [--tolerance MM ...]
Both meshers run in this one process on the same shapes, guarantee mode off, so the
numbers compare what each mesher gives by itself at the same requested deflection.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from prep.kernel.read import read_cad  # noqa: E402
from prep.kernel.tessellate import MeshSettings, mesh_prototype  # noqa: E402

CORPUS = ROOT.parent / "shared" / "cad_corpus"
FILES = [ROOT / "sample_cad" / n for n in ("rim.step", "body_panel.step", "patches.igs")] + [
    CORPUS / n for n in ("occt/screw.step", "occt/linkrods.step", "gmsh/917_fusee.stp",
                         "gmsh/SampleCrankshaft4A.stp", "occt/bearing.iges", "gmsh/wrenchnut.stp",
                         "occt/trj2_io1-ca-214.stp")]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tolerance", type=float, nargs="+", default=[0.1, 0.01])
    args = ap.parse_args()
    rows = []
    for path in FILES:
        if not path.exists():
            continue
        model = read_cad(path)
        for tol in args.tolerance:
            row = {"file": str(path.relative_to(path.parents[1])), "tolerance_mm": tol}
            for algo in ("watson", "delabella"):
                t0 = time.perf_counter()
                tri = dev = 0.0
                for proto in model.prototypes:
                    _, rep = mesh_prototype(proto, MeshSettings(chord_tolerance_mm=tol, guarantee=False, algo=algo))
                    tri += rep.triangles
                    dev = max(dev, rep.max_deviation_mm)
                row[algo] = {"seconds": time.perf_counter() - t0, "triangles": int(tri), "max_deviation_mm": dev}
            rows.append(row)
            w, d = row["watson"], row["delabella"]
            print(f"{row['file']:34s} {tol:6g}  watson {w['seconds']:7.2f}s {w['triangles']:8d} tri {w['max_deviation_mm']:.4f} mm"
                  f"  delabella {d['seconds']:7.2f}s {d['triangles']:8d} tri {d['max_deviation_mm']:.4f} mm"
                  f"  time x{d['seconds'] / max(w['seconds'], 1e-9):.2f} tri x{d['triangles'] / max(w['triangles'], 1):.2f}",
                  flush=True)
    tw = sum(r["watson"]["seconds"] for r in rows)
    td = sum(r["delabella"]["seconds"] for r in rows)
    print(f"\ntotal: watson {tw:.2f}s, delabella {td:.2f}s, delabella/watson time ratio {td / max(tw, 1e-9):.2f}")
    out = ROOT / "bench" / "results" / "mesh_algo.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "total_seconds": {"watson": tw, "delabella": td}}, indent=1) + "\n")


if __name__ == "__main__":
    main()
