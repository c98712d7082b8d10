"""Fuzzing `prep batch` at scale, with the generator of tests/test_fuzz.py.

In:  the samples in sample_cad/, mutated into --count cases drawn with --seed
     (`test_fuzz.random_cases`: truncations, changed bytes, missing references, deleted
     entities, misspelt types, coordinates at 1e30, odd names, gzip, empty and non-CAD
     files), run through `prep batch` (a subprocess per chunk of --chunk cases, each in a
     session of its own) in a temp folder.
Out: counts on stdout: cases, ok / failed, tracebacks on stderr, hangs past the part
     timeout, processes left behind, files reported ok that lost entities, errors that
     are not one line naming the file, files left in OUT that no ok entry accounts for;
     with --json PATH the same as JSON. Exit code 1 when any of those is not 0.
Units: seconds.

Run: .venv/bin/python bench/fuzz.py [--count 1000] [--seed 1] [--chunk 50] [--jobs 2]
                                     [--part-timeout 60] [--json PATH]
A case counts as a hang when its entry's seconds exceed the part timeout by more than
HANG_SLACK_S, or its chunk ran past the bound every worker kept to the timeout would
give (then the chunk is killed and each of its unfinished cases counts).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import test_fuzz as fz  # noqa: E402

HANG_SLACK_S = 10.0
CONTROL_SEEDLESS = ("body_panel.step", "patches.igs", "rim.step", "wheel_assembly.step")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--chunk", type=int, default=50, help="cases per prep batch run")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--part-timeout", type=float, default=60.0)
    ap.add_argument("--json", metavar="PATH", help="also write the counts here")
    args = ap.parse_args(argv)

    cases = fz.random_cases(args.seed, args.count)
    counts = {"cases": len(cases), "ok": 0, "failed": 0, "tracebacks": 0, "hangs_past_part_timeout": 0,
              "processes_left": 0, "ok_with_entities_lost": 0, "errors_not_one_line_naming_the_file": 0,
              "no_report_entry": 0, "out_leftovers": 0, "seconds": 0.0}
    examples: dict[str, list[str]] = {}
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="prep-fuzz-") as tmp:
        # The faces each sample converts to, from its unmutated copy: fewer faces in an ok
        # entry of a mutant is a loss nobody reported.
        controls = [fz.make_case(None, "control", base, 90000 + i) for i, base in enumerate(CONTROL_SEEDLESS)]
        run = fz.run_cases(controls, Path(tmp) / "controls", jobs=args.jobs, part_timeout_s=args.part_timeout)
        entries = {e["source"]: e for e in (run["report"] or {"parts": []})["parts"]}
        base_faces = {c.base: fz.faces_of(entries[str(run["paths"][c.name])]) for c in controls
                      if entries.get(str(run["paths"][c.name]), {}).get("status") == "ok"}
        for k in range(0, len(cases), args.chunk):
            chunk = cases[k:k + args.chunk]
            bound = math.ceil(len(chunk) / args.jobs) * (args.part_timeout + HANG_SLACK_S) + 120.0
            run = fz.run_cases(chunk, Path(tmp) / f"chunk{k // args.chunk:03d}", jobs=args.jobs,
                               part_timeout_s=args.part_timeout, wall_limit_s=bound)
            _count(chunk, run, base_faces, args.part_timeout, counts, examples)
            done = min(k + args.chunk, len(cases))
            print(f"{done}/{len(cases)} cases, {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
    counts["seconds"] = round(time.monotonic() - t0, 1)
    for key, value in counts.items():
        print(f"{key:40s} {value}")
    for key, names in examples.items():
        print(f"e.g. {key}: {', '.join(names[:5])}")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "counts": counts, "examples": examples},
                                              indent=1) + "\n", encoding="utf-8")
    bad = [k for k in ("tracebacks", "hangs_past_part_timeout", "processes_left", "ok_with_entities_lost",
                       "errors_not_one_line_naming_the_file", "no_report_entry", "out_leftovers") if counts[k]]
    return 1 if bad else 0


def _count(chunk, run, base_faces, timeout, counts, examples) -> None:
    def note(key: str, what: str, n: int = 1) -> None:
        counts[key] += n
        examples.setdefault(key, []).append(what)

    report = run["report"] or {"parts": []}
    if run["stderr"].count("Traceback"):
        note("tracebacks", run["stderr"][run["stderr"].index("Traceback"):][:200].replace("\n", " | "),
             run["stderr"].count("Traceback"))
    if run["left"]:
        note("processes_left", str(run["left"][:3]), len(run["left"]))
    if run["report"] is None:  # the chunk was killed at its bound: every case is a hang
        note("hangs_past_part_timeout", f"chunk of {len(chunk)} killed after {run['seconds']:.0f} s", len(chunk))
        return
    found = fz.problems(chunk, run, base_faces)
    for key, target in (("ok_with_entities_lost", "ok_with_entities_lost"), ("no_entry", "no_report_entry"),
                        ("error_not_one_line", "errors_not_one_line_naming_the_file"),
                        ("error_names_no_file", "errors_not_one_line_naming_the_file")):
        for name in found[key]:
            note(target, name)
    for e in report["parts"]:
        counts["ok" if e["status"] == "ok" else "failed"] += 1
        if (e.get("seconds") or 0.0) > timeout + HANG_SLACK_S:
            note("hangs_past_part_timeout", f"{Path(e['source']).name} ({e['seconds']:.0f} s)")
    for name in fz.out_leftovers(run):
        note("out_leftovers", name)


if __name__ == "__main__":
    raise SystemExit(main())
