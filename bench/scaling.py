"""Batch scaling: the same files with 1 and 2 local workers, on a Dask LocalCluster of 2,
and a rerun with nothing changed (the incremental cache).

In:  sample_cad/ and, where ../shared/cad_corpus exists, a fixed subset of it.
Out: a table on stdout and bench/results/scaling.json: wall seconds per configuration, the
     speed-up of 2 workers over 1, the rerun's share of the first run, and whether the
     outputs were byte-identical across configurations.
Units: seconds.

    .venv/bin/python bench/scaling.py [TOLERANCE_MM]
"""

from __future__ import annotations

import json
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from prep.jobs.batch import run_batch  # noqa: E402
from prep.config.settings import Settings  # noqa: E402

CORPUS = ROOT.parent / "shared" / "cad_corpus"
# Mid-sized parts that each take seconds, none minutes, so the run stays short.
SUBSET = ["gmsh/wrenchnut.stp", "gmsh/U_Joint_2.stp", "occt/screw.step", "occt/linkrods.step",
          "gmsh/917_fusee.stp", "trimesh/featuretype.STEP", "occt/bearing.iges",
          "gmsh/SampleCrankshaft4A.stp"]


def inputs() -> list[Path]:
    files = sorted(p for p in (ROOT / "sample_cad").iterdir() if p.suffix in (".step", ".igs"))
    if CORPUS.is_dir():
        files += [CORPUS / s for s in SUBSET if (CORPUS / s).is_file()]
    else:
        print(f"note: {CORPUS} not found; samples only")
    return files


def outputs(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.glob("*.glb"))}


def main() -> int:
    tol = float(sys.argv[1]) if len(sys.argv) > 1 else 0.2
    files = inputs()
    base = Settings.from_options(chord_tolerance_mm=tol, material="plain", preview_images=False,
                                 report_html=False)
    rows, outs = [], {}
    with tempfile.TemporaryDirectory(prefix="prep-scaling-") as tmp:
        runs = [("local, 1 worker", dict(jobs=1, cache=False)), ("local, 2 workers", dict(jobs=2, cache=False)),
                ("dask LocalCluster, 2 workers", dict(jobs=2, cache=False, executor="dask")),
                ("first run with the cache", dict(jobs=2, cache=True)),
                ("rerun, nothing changed", dict(jobs=2, cache=True))]
        for label, kw in runs:
            s = base.with_options(**kw)
            out = Path(tmp) / ("cached" if kw.get("cache") else label.replace(" ", "_").replace(",", ""))
            t0 = time.perf_counter()
            report = run_batch(files, out, s, jobs=s.jobs.jobs)
            seconds = time.perf_counter() - t0
            outs[label] = outputs(out)
            rows.append({"run": label, "seconds": seconds, "ok": report["totals"]["ok"],
                         "cached": report["totals"]["cached"]})
            print(f"{label:32s} {seconds:8.1f} s  ok {report['totals']['ok']:3d}  cached {report['totals']['cached']:3d}",
                  flush=True)
    t = {r["run"]: r["seconds"] for r in rows}
    identical = len({tuple(sorted(o.items())) for o in outs.values()}) == 1
    result = {
        "machine": f"{platform.node()} ({platform.machine()}, {__import__('os').cpu_count()} cores)",
        "tolerance_mm": tol, "files": [str(f.relative_to(ROOT.parent)) if CORPUS in f.parents else f.name for f in files],
        "runs": rows,
        "speedup_2_over_1": t["local, 1 worker"] / t["local, 2 workers"],
        "dask_over_local_2": t["dask LocalCluster, 2 workers"] / t["local, 2 workers"],
        "rerun_share_of_first": t["rerun, nothing changed"] / t["first run with the cache"],
        "outputs_identical": identical,
    }
    print()
    print(f"2 workers over 1: {result['speedup_2_over_1']:.2f}x faster; Dask/local at 2 workers: "
          f"{result['dask_over_local_2']:.2f}; rerun / first run: {result['rerun_share_of_first']:.1%}; "
          f"outputs identical across all runs: {identical}")
    dest = ROOT / "bench" / "results" / "scaling.json"
    dest.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {dest.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
