"""Cracks left by OCCT's plain meshing against prep's healing, on the crack subset.

In:  the crack subset of ../shared/cad_corpus (SOURCES.md, "Crack/sewing") and the
     sample patches.igs.
Out: a table on stdout (open-edge length with plain meshing and with prep's sewing and
     welding, the B-rep's true free boundary after sewing, the reduction, deviation,
     triangles, time) and bench/results/cracks.json.
Units: mm, seconds.

Run: .venv/bin/python bench/cracks.py [--tolerance MM] [--jobs N]
Both runs go through `prep.jobs.batch.run_batch` in this one process, on the same files, with
the same chord tolerance; the baseline is the same pipeline with sew and weld off, i.e.
each face meshed by BRepMesh on its own and vertices merged only where they coincide
(1e-9 of the part size), which is what a converter built on plain BRepMesh writes.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from prep.jobs.batch import run_batch  # noqa: E402
from prep.config.settings import Settings  # noqa: E402

CORPUS = ROOT.parent / "shared" / "cad_corpus"
SUBSET = ("occt/bearing.iges", "occt/hammer.iges", "occt/BIGES.igs", "gmsh/model1.igs",
          "gmsh/cube1000.igs", "gmsh/sewfaces.step", "occt/trj7_k1-al-214.stp",
          "occt/ec_turbine-A.stp", "gmsh/component4.step", "occt/trj3_s1-al-214.stp")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tolerance", type=float, default=0.1)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    files = [CORPUS / f for f in SUBSET if (CORPUS / f).is_file()]
    files.append(ROOT / "sample_cad" / "patches.igs")
    if not (CORPUS / SUBSET[0]).is_file():
        print(f"note: {CORPUS} not found; measuring the sample only", file=sys.stderr)
    prep = Settings.from_options(chord_tolerance_mm=args.tolerance, jobs=args.jobs)
    plain = prep.with_options(sew=False, weld=False)
    runs = {}
    for name, settings in (("plain", plain), ("prep", prep)):
        with tempfile.TemporaryDirectory() as out:
            runs[name] = {p["source"]: p for p in run_batch(files, Path(out), settings, jobs=args.jobs)["parts"]}
    rows = []
    head = (f"{'file':28s} {'plain open mm':>13s} {'prep open mm':>12s} {'boundary mm':>11s} "
            f"{'cut':>6s} {'T-jn':>5s} {'dev plain':>9s} {'dev prep':>9s} {'tri plain':>9s} "
            f"{'tri prep':>9s} {'s plain':>7s} {'s prep':>7s}")
    print(f"chord tolerance {args.tolerance:g} mm\n{head}")
    tot = {"plain": 0.0, "prep": 0.0, "boundary": 0.0}
    for f in files:
        a, b = runs["plain"][str(f)], runs["prep"][str(f)]
        name = f.relative_to(CORPUS).as_posix() if CORPUS in f.parents else f.name
        if a["status"] != "ok" or b["status"] != "ok":
            print(f"{name:28s} failed: {a['error'] or b['error']}")
            rows.append({"file": name, "plain": a, "prep": b})
            continue
        boundary = sum((m["healing"]["brep_free_length_mm"] or 0.0) for m in b["meshes"])
        cut = 1 - b["open_edge_length_mm"] / a["open_edge_length_mm"] if a["open_edge_length_mm"] else 0.0
        tot["plain"] += a["open_edge_length_mm"]
        tot["prep"] += b["open_edge_length_mm"]
        tot["boundary"] += boundary
        print(f"{name:28s} {a['open_edge_length_mm']:13.1f} {b['open_edge_length_mm']:12.1f} "
              f"{boundary:11.1f} {cut:6.1%} {b['tjunctions_fixed']:5d} {a['max_deviation_mm']:9.4f} "
              f"{b['max_deviation_mm']:9.4f} {a['triangles']:9d} {b['triangles']:9d} "
              f"{a['seconds']:7.2f} {b['seconds']:7.2f}")
        rows.append({"file": name, "plain_open_mm": a["open_edge_length_mm"],
                     "prep_open_mm": b["open_edge_length_mm"], "brep_boundary_mm": boundary,
                     "prep_crack_mm": b["crack_length_mm"], "reduction": cut,
                     "tjunctions_fixed": b["tjunctions_fixed"],
                     "plain_max_dev_mm": a["max_deviation_mm"], "prep_max_dev_mm": b["max_deviation_mm"],
                     "prep_guarantee": b["guarantee"], "bound_mm": max(b["tolerance_mm"], b["model_tolerance_mm"]),
                     "plain_triangles": a["triangles"], "prep_triangles": b["triangles"],
                     "plain_seconds": a["seconds"], "prep_seconds": b["seconds"],
                     "sew_seconds": b["seconds_by_stage"]["sew"], "weld_seconds": b["seconds_by_stage"]["weld"]})
    cut = 1 - tot["prep"] / tot["plain"] if tot["plain"] else 0.0
    print(f"{'total':28s} {tot['plain']:13.1f} {tot['prep']:12.1f} {tot['boundary']:11.1f} {cut:6.1%}")
    out = ROOT / "bench" / "results" / "cracks.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"tolerance_mm": args.tolerance, "files": rows,
                               "total_plain_open_mm": tot["plain"], "total_prep_open_mm": tot["prep"],
                               "total_brep_boundary_mm": tot["boundary"], "reduction": cut},
                              indent=1, default=str) + "\n", encoding="utf-8")
    print(f"wrote {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
