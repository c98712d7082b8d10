"""Whole commands as a user runs them: `prep batch FILE -o OUT --tolerance 0.1`, each a fresh
process, against a one-file cascadio script; and a batch of many small parts.

In:  the corpus box (occt/bug25169_box-openshell.stp) and about ten other corpus files
     (../shared/cad_corpus, see its SOURCES.md); the prep on PYTHONPATH (so a baseline
     worktree can be measured: `PYTHONPATH=/tmp/wt .venv/bin/python bench/commands.py`).
Out: a table on stdout: per file the best wall time of each command over --repeat runs,
     their ratio (prep / cascadio) and the geometric mean of the ratios; the conversion
     itself (the same file converted in this process, warm, best of three) and what the
     command costs beyond it; the largest untimed gap in report.json (an entry's seconds
     minus the sum of its stage times). Then the batch of --parts small parts: its wall
     time and its cost per part beyond the conversions. With --json PATH, all of it as
     JSON (bench/results/commands.json).
Units: seconds.

    .venv/bin/python bench/commands.py [--repeat 3] [--parts 100] [--json bench/results/commands.json]

cascadio (pip) is the peer: `cascadio.load(data, file_type=..., tol_linear=..., tol_angular=...)`
gives GLB bytes; it runs in a fresh interpreter too, reading and writing the same files.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT.parent / "shared" / "cad_corpus"
BOX = "occt/bug25169_box-openshell.stp"
# Small and mid-sized parts, STEP and IGES, solids and unsewn patches; each converts in
# seconds at 0.1 mm, so that fixed costs show beside the conversion.
FILES = [BOX, "occt/screw.step", "gmsh/cube1000.igs", "occt/BIGES.igs", "gmsh/sewfaces.step",
         "gmsh/wing_fuselage.step", "occt/trj2_io1-ca-214.stp", "occt/bug32596_abc_0_13.step",
         "gmsh/wrenchnut.stp", "occt/as1-oc-214-mat.stp", "occt/linkrods.step"]
# The small parts the many-part batch cycles through.
SMALL = [BOX, "gmsh/cube1000.igs", "occt/screw.step", "occt/BIGES.igs"]
TOLERANCE_MM = 0.1
CASCADIO_ANGLE_RAD = 0.5  # cascadio's default angular deflection

CASCADIO = """\
import sys
import cascadio
src, out, tol, angle = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
kind = "iges" if src.lower().endswith((".igs", ".iges")) else "step"
with open(src, "rb") as fh:
    glb = cascadio.load(fh.read(), file_type=kind, tol_linear=tol, tol_angular=angle)
with open(out, "wb") as fh:
    fh.write(glb)
"""


def prep_command() -> list[str]:
    """`prep` as installed beside this interpreter (the console script), else `-m prep.cli`."""
    script = Path(sys.executable).with_name("prep")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "prep.cli"]


def timed(cmd: list[str], cwd: Path) -> tuple[float, int, str]:
    """(wall s, exit code, last stderr line) of one fresh process."""
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=1800)
    wall = time.perf_counter() - t0
    last = (proc.stderr.strip().splitlines() or [""])[-1]
    return wall, proc.returncode, last


def report_entries(out: Path) -> list[dict]:
    return json.loads((out / "report.json").read_text(encoding="utf-8"))["parts"]


def untimed_s(entry: dict) -> float:
    """An entry's seconds not covered by its stage times (0 for a failed entry)."""
    stages = entry.get("seconds_by_stage") or {}
    if not stages or entry.get("seconds") is None:
        return 0.0
    return float(entry["seconds"]) - sum(float(v) for v in stages.values() if v is not None)


def warm_conversion_s(paths: list[Path], tmp: Path, rounds: int = 3) -> dict[str, float]:
    """Best-of-`rounds` time of converting each file in this process once everything is
    loaded (`prep.pipeline.convert_file`, GLB written): the conversion itself."""
    # prep as installed (editable) or as PYTHONPATH names it; never ROOT forced first.
    from prep.config.settings import Settings
    from prep.pipeline import convert_file

    settings = Settings.from_options(chord_tolerance_mm=TOLERANCE_MM)
    out = tmp / "warm"
    out.mkdir(exist_ok=True)
    convert_file(str(paths[0]), str(out / "warmup.glb"), settings)  # imports, first-call costs
    best: dict[str, float] = {}
    for _ in range(rounds):
        for p in paths:
            t0 = time.perf_counter()
            convert_file(str(p), str(out / (p.stem + ".glb")), settings)
            t = time.perf_counter() - t0
            best[str(p)] = min(best.get(str(p), math.inf), t)
    return best


def one_file_rows(files: list[Path], tmp: Path, repeat: int, warm: dict[str, float]) -> list[dict]:
    rows = []
    prep = prep_command()
    for src in files:
        prep_walls, cas_walls, gaps = [], [], []
        status = cas_status = None
        for r in range(repeat):
            out = tmp / f"prep-{src.stem}-{r}"
            wall, rc, last = timed([*prep, "batch", str(src), "-o", str(out), "--tolerance", str(TOLERANCE_MM)],
                                   tmp)
            prep_walls.append(wall)
            entries = report_entries(out) if (out / "report.json").is_file() else []
            status = entries[0]["status"] if entries else f"exit {rc}: {last}"
            gaps.extend(untimed_s(e) for e in entries)
            shutil.rmtree(out, ignore_errors=True)
            glb = tmp / f"cascadio-{src.stem}.glb"
            wall, rc, last = timed([sys.executable, "-c", CASCADIO, str(src), str(glb), str(TOLERANCE_MM),
                                    str(CASCADIO_ANGLE_RAD)], tmp)
            cas_walls.append(wall)
            cas_status = "ok" if rc == 0 and glb.is_file() else f"exit {rc}: {last}"
        p, c = min(prep_walls), min(cas_walls)
        conv = warm.get(str(src))
        rows.append({"file": str(src.relative_to(CORPUS)), "bytes": src.stat().st_size,
                     "prep_s": p, "cascadio_s": c, "ratio": p / c, "prep_runs_s": prep_walls,
                     "cascadio_runs_s": cas_walls, "conversion_s": conv,
                     "beyond_conversion_s": None if conv is None else p - conv,
                     "max_untimed_s": max(gaps, default=0.0), "prep_status": status, "cascadio_status": cas_status})
    return rows


def many_parts(n: int, tmp: Path, warm: dict[str, float]) -> dict:
    """One `prep batch` over `n` small parts (copies of SMALL in turn, each its own name)."""
    src_dir = tmp / "many"
    src_dir.mkdir()
    conv = 0.0
    for i in range(n):
        src = CORPUS / SMALL[i % len(SMALL)]
        shutil.copyfile(src, src_dir / f"part{i:03d}{src.suffix}")
        conv += warm[str(src)]
    out = tmp / "many-out"
    wall, rc, last = timed([*prep_command(), "batch", str(src_dir), "-o", str(out), "--tolerance",
                            str(TOLERANCE_MM)], tmp)
    entries = report_entries(out) if (out / "report.json").is_file() else []
    return {"parts": n, "kinds": SMALL, "wall_s": wall, "exit_code": rc,
            "ok": sum(e["status"] == "ok" for e in entries), "conversion_s": conv,
            "reported_seconds": sum(float(e.get("seconds") or 0.0) for e in entries),
            "beyond_conversion_per_part_s": (wall - conv) / n,
            "max_untimed_s": max((untimed_s(e) for e in entries), default=0.0)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="fresh runs per command and file (the best counts)")
    ap.add_argument("--parts", type=int, default=100, help="small parts in the many-part batch (0: none)")
    ap.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    args = ap.parse_args()
    if not CORPUS.is_dir():
        print(f"{CORPUS} not found: nothing to measure", file=sys.stderr)
        return 2
    try:
        import cascadio  # noqa: F401
    except ImportError:
        print("cascadio missing: .venv/bin/pip install cascadio", file=sys.stderr)
        return 2
    files = [CORPUS / f for f in FILES if (CORPUS / f).is_file()]
    with tempfile.TemporaryDirectory(prefix="prep-commands-") as t:
        tmp = Path(t)
        warm = warm_conversion_s(sorted({*files, *(CORPUS / s for s in SMALL)}), tmp)
        rows = one_file_rows(files, tmp, args.repeat, warm)
        batch = many_parts(args.parts, tmp, warm) if args.parts else None
    geo = math.exp(sum(math.log(r["ratio"]) for r in rows) / len(rows))
    print(f"{'file':36} {'prep s':>7} {'casc s':>7} {'ratio':>6} {'conv s':>7} {'beyond':>7} {'untimed':>8}  status")
    for r in rows:
        print(f"{r['file'][:36]:36} {r['prep_s']:7.2f} {r['cascadio_s']:7.2f} {r['ratio']:6.2f} "
              f"{r['conversion_s']:7.2f} {r['beyond_conversion_s']:7.2f} {r['max_untimed_s']:8.3f}  {r['prep_status']}")
    print(f"geometric mean of prep / cascadio: {geo:.2f}")
    box = next(r for r in rows if r["file"] == BOX)
    print(f"box: prep {box['prep_s']:.2f} s, cascadio {box['cascadio_s']:.2f} s, ratio {box['ratio']:.2f} (target <= 3)")
    if batch:
        print(f"batch of {batch['parts']} small parts: {batch['wall_s']:.2f} s wall, conversions {batch['conversion_s']:.2f} s, "
              f"{batch['beyond_conversion_per_part_s']:.3f} s per part beyond them (target <= 0.2); "
              f"{batch['ok']} ok, largest untimed gap {batch['max_untimed_s']:.3f} s")
    if args.json:
        result = {"tolerance_mm": TOLERANCE_MM, "repeat": args.repeat, "machine": platform.node(),
                  "cpus": os.cpu_count(), "python": platform.python_version(),
                  "prep_command": prep_command(), "pythonpath": os.environ.get("PYTHONPATH"),
                  "files": rows, "geometric_mean_ratio": geo, "box_ratio": box["ratio"], "many_parts": batch}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
