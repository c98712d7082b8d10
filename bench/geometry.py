"""The bulk exact-surface geometry against OCCT's, over every corpus file and the samples.

In:  sample_cad/ and ../shared/cad_corpus (every STEP and IGES file), through
     tests/test_geometry.py's `compare_file`: each part meshed at 1% of its size, its
     measuring samples (triangle centroids, edge midpoints, at most 400 a face) and points
     off the surface and off the trim projected by prep.kernel.geometry and by OCCT's
     ShapeAnalysis_Surface.NextValueOfUV from the same (u, v) guesses.
Out: per file and surface kind, the largest differences (evaluation, relative; distance
     and foot, mm), the points left to OCCT, the faces of kinds not covered, and the
     projection time of each (seconds); totals; with --json PATH the same as JSON
     (bench/results/geometry.json). Exit 1 where a difference passes the test's limits.
Units: mm, seconds.

Run: .venv/bin/python bench/geometry.py [--json bench/results/geometry.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import test_geometry as tg  # noqa: E402
from conftest import CORPUS  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    files = list(tg.SAMPLES)
    if CORPUS.exists():
        files += sorted(p for p in CORPUS.rglob("*") if p.suffix.lower() in (".step", ".stp", ".igs", ".iges"))
    results, failures = {}, []
    totals = {"points": 0, "off_points": 0, "not_converged": 0, "occt_farther": 0, "off_unexplained": 0,
              "seconds_bulk": 0.0, "seconds_occt": 0.0}
    worst = {"eval": 0.0, "distance": 0.0, "foot": 0.0}
    t_start = time.perf_counter()
    for path in files:
        name = str(path.relative_to(CORPUS)) if CORPUS in path.parents else path.name
        try:
            stats = tg.compare_file(path)
        except Exception as err:  # a file prep cannot read is no comparison
            print(f"{name}: skipped ({str(err).splitlines()[0][:100]})")
            continue
        results[name] = stats
        try:
            tg._check(stats, name)
        except AssertionError as err:
            failures.append(f"{name}: {str(err)[:300]}")
        for kind, st in stats.items():
            for key in totals:
                totals[key] += st.get(key, 0)
            for key in worst:
                worst[key] = max(worst[key], st.get(key, 0.0))
            print(f"{name:45s} {kind:28s} faces {st['faces']:5d} points {st.get('points', 0):7d} "
                  f"eval {st.get('eval', 0):.1e} dist {st.get('distance', 0):.1e} foot {st.get('foot', 0):.1e} "
                  f"to-occt {st.get('not_converged', 0):5d}")
    speed = totals["seconds_occt"] / max(totals["seconds_bulk"], 1e-9)
    print(f"\n{len(results)} files; worst: {worst}; points {totals['points']} + {totals['off_points']} off, "
          f"left to OCCT {totals['not_converged']}; projection bulk {totals['seconds_bulk']:.2f} s, "
          f"OCCT {totals['seconds_occt']:.2f} s ({speed:.1f}x); {time.perf_counter() - t_start:.0f} s")
    for line in failures:
        print("FAIL", line)
    if args.json:
        args.json.write_text(json.dumps({"files": results, "totals": totals, "worst": worst,
                                         "occt_over_bulk": speed, "failures": failures}, indent=1) + "\n")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
