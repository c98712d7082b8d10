"""Fuzzing `prep batch` with broken and oddly named copies of the samples.

In:  sample_cad/body_panel.step, rim.step, wheel_assembly.step and patches.igs, mutated with
     a fixed seed (`PLAN`, `make_case`): truncated, truncated and terminated again, bytes
     changed in the DATA (STEP) or parameter (IGES) section, a reference to an entity that
     is not there, an entity deleted, a misspelt entity type (IGES: an unknown type number),
     a coordinate at 1e30, odd file names, gzip, empty and non-CAD files.
Out: one `prep batch` run (a subprocess in a session of its own) over all cases, then, for
     every case: no traceback on stderr, the exit code, its report entry (status; a
     failed entry's error is one line naming the file), no partial or temp file in OUT,
     no process of the batch's session left, and no file reported ok that lost entities
     (a case lossy by construction, or one whose faces are fewer than its sample's).
Units: mm (the batch runs at a coarse 1 mm), seconds.

`bench/fuzz.py` draws many more cases from the same generator (`random_plan`).
"""

from __future__ import annotations

import gzip
import json
import os
import random
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from conftest import REPO, SAMPLES, processes
SEED = 20261217
TOLERANCE = "1.0"  # mm: coarse, the cases are about reading, not meshing
PART_TIMEOUT_S = 60.0
ODD_NAMES = ("körper ünïcode Деталь 部品 🚗.step", " leading space and -dash.step", "n" * 236 + ".stp",
             "hash#percent%semi;quote'.step", "UPPER CASE.STEP", "no_extension")
_GEOMETRY_TYPES = ("CARTESIAN_POINT", "DIRECTION", "VERTEX_POINT", "EDGE_CURVE", "ORIENTED_EDGE",
                   "EDGE_LOOP", "FACE_BOUND", "FACE_OUTER_BOUND", "ADVANCED_FACE", "B_SPLINE_CURVE_WITH_KNOTS",
                   "B_SPLINE_SURFACE_WITH_KNOTS", "LINE", "CIRCLE", "PLANE", "CYLINDRICAL_SURFACE", "VECTOR",
                   "AXIS2_PLACEMENT_3D", "PCURVE", "SURFACE_CURVE", "TOROIDAL_SURFACE", "CONICAL_SURFACE")


@dataclass(frozen=True)
class Case:
    """One fuzz input.

    Attributes:
        name: file name to write it under.
        data: its bytes.
        kind: the mutation ("flip", "missing_ref", ...).
        base: the sample it came from, or None (empty, garbage).
        lossy: True where entities are lost by construction (it must not be reported ok
            unless allow_partial is on); False where nothing is lost; None where it
            depends (a changed byte may only move a point).
    """

    name: str
    data: bytes
    kind: str
    base: str | None
    lossy: bool | None


# --------------------------------------------------------------------------- the generator

def _step_records(text: str) -> tuple[int, int, list[tuple[int, int, int]]]:
    """(start, end) of the DATA section's body and its records as (id, start, end)."""
    start = text.index("\nDATA;") + len("\nDATA;")
    end = text.rindex("ENDSEC;")
    heads = [(int(m.group(1)), m.start()) for m in re.finditer(r"(?m)^#(\d+)\s*=", text[start:end])]
    records = [(rid, start + s, start + (heads[i + 1][1] if i + 1 < len(heads) else end - start))
               for i, (rid, s) in enumerate(heads)]
    return start, end, records


def _refs(body: str) -> list[re.Match]:
    """The references in a record's body (after its own `#id =`)."""
    return list(re.finditer(r"#(\d+)", body[body.index("=") + 1:]))


def _step_case(rng: random.Random, kind: str, base: str, text: str) -> tuple[str, bool | None]:
    start, end, records = _step_records(text)
    if kind == "truncate":  # cut inside the DATA section: no terminator
        cut = rng.randrange(start + 10, end)
        return text[:cut], True
    if kind == "truncate_terminated":  # cut at a record, then terminated as if complete
        keep = rng.randrange(len(records) // 5, len(records) * 4 // 5)
        kept, dropped = records[:keep], {rid for rid, _, _ in records[keep:]}
        body = text[:kept[-1][2]]
        lossy = any(int(m.group(1)) in dropped for _, s, e in kept for m in _refs(text[s:e]))
        return body + "ENDSEC;\nEND-ISO-10303-21;\n", lossy
    if kind == "flip":  # 1-4 bytes changed in the DATA section
        chars = list(text)
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(start, end)
            chars[i] = rng.choice("#0123456789(),;'.=ABCDEFGHIJKLMNOPQRSTUVWXYZ_ \n")
        return "".join(chars), None
    if kind == "missing_ref":  # one reference to an entity the file does not hold
        with_refs = [(s, e) for _, s, e in records if _refs(text[s:e])]
        s, e = rng.choice(with_refs)
        body = text[s:e]
        m = rng.choice(_refs(body))
        at = s + body.index("=") + 1 + m.start(1)
        return text[:at] + "9999999" + text[at + len(m.group(1)):], True
    if kind == "drop_entity":  # one referenced record deleted
        referenced = {int(m.group(1)) for _, s, e in records for m in _refs(text[s:e])}
        s, e = rng.choice([(s, e) for rid, s, e in records if rid in referenced])
        return text[:s] + text[e:], True
    if kind == "unknown_type":  # a geometric entity's type misspelt: its users lose it
        typed = [(s, e, m) for _, s, e in records
                 if (m := re.match(r"#\d+\s*=\s*([A-Z_0-9]+)\(", text[s:e])) and m.group(1) in _GEOMETRY_TYPES]
        s, _, m = rng.choice(typed)
        at = s + m.end(1) - 1
        return text[:at] + "X" + text[at + 1:], True
    if kind == "extreme":  # one 3D point's coordinate at 1e30 or beyond
        points = [(s, e) for _, s, e in records if re.match(r"#\d+\s*=\s*CARTESIAN_POINT\('[^']*',\([^,)]+,[^,)]+,",
                                                            text[s:e])]
        s, e = rng.choice(points)
        body = text[s:e]
        head = body.index(",(") + 2
        coords = body[head:body.index(")", head)].split(",")
        coords[rng.randrange(3)] = rng.choice(("1.E30", "-1.E30", "1.E300", "1.E-300"))
        new = body[:head] + ",".join(coords) + body[body.index(")", head):]
        return text[:s] + new + text[e:], None
    raise AssertionError(kind)


def _iges_case(rng: random.Random, kind: str, text: str) -> tuple[str, bool | None]:
    lines = text.split("\n")
    section = [ln[72:73] if len(ln) >= 73 else "" for ln in lines]
    p_lines = [i for i, s in enumerate(section) if s == "P"]
    if kind == "truncate":  # cut inside the parameter section: no Terminate record
        i = rng.choice(p_lines)
        return "\n".join(lines[:i]) + "\n" + lines[i][:rng.randrange(1, 60)], True
    if kind == "flip":  # bytes changed in the parameter data (columns 1-64)
        for _ in range(rng.randint(1, 4)):
            i = rng.choice(p_lines)
            j = rng.randrange(0, 64)
            ln = lines[i]
            lines[i] = ln[:j] + rng.choice("0123456789,;.-E ") + ln[j + 1:]
        return "\n".join(lines), None
    faces = [i for i, s in enumerate(section) if s == "D" and lines[i][:8].strip() == "144"
             and int(lines[i][73:80]) % 2 == 1]
    if kind == "unknown_type":  # a trimmed surface's entity type number made unknown
        i = rng.choice(faces)
        for k in (i, i + 1):
            lines[k] = "     999" + lines[k][8:]
        return "\n".join(lines), True
    if kind == "missing_ref":  # a trimmed surface pointing at a surface that is not there
        i = rng.choice(faces)
        p = int(lines[i][8:16])  # the pointer to its first parameter line
        k = next(j for j in p_lines if int(lines[j][73:80]) == p)
        head, rest = lines[k][:64].split(",", 2)[:2], lines[k][:64].split(",", 2)[2]
        data = f"{head[0]},99999,{rest}"
        lines[k] = data[:64].ljust(64) + lines[k][64:]
        return "\n".join(lines), True
    raise AssertionError(kind)


def make_case(rng: random.Random, kind: str, base: str | None, index: int) -> Case:
    """The case of `kind` made from the sample `base` with `rng` (named with `index`)."""
    if kind == "empty":
        return Case(f"{index:04d}_empty.step", b"", kind, None, True)
    if kind == "garbage":
        return Case(f"{index:04d}_garbage.step", bytes(rng.randrange(256) for _ in range(4096)), kind, None, True)
    raw = (SAMPLES / base).read_bytes()
    stem, ext = base.rsplit(".", 1)
    if kind == "control":
        return Case(f"{index:04d}_{base}", raw, kind, base, False)
    if kind == "name":
        odd = ODD_NAMES[index % len(ODD_NAMES)]  # by index: a run of six covers them all
        odd_stem, dot, odd_ext = odd.rpartition(".")
        return Case(f"{odd_stem}{index:04d}.{odd_ext}" if dot else f"{odd}{index:04d}", raw, kind, base, False)
    if kind == "gzip":
        return Case(f"{index:04d}_{base}.gz", gzip.compress(raw, mtime=0), kind, base, False)
    if kind == "gzip_truncated":
        packed = gzip.compress(raw, mtime=0)
        return Case(f"{index:04d}_{base}.gz", packed[:rng.randrange(20, len(packed) - 8)], kind, base, True)
    text = raw.decode("latin-1")
    if ext == "igs":
        data, lossy = _iges_case(rng, kind, text)
    else:
        data, lossy = _step_case(rng, kind, base, text)
    return Case(f"{index:04d}_{kind}_{stem}.{ext}", data.encode("latin-1"), kind, base, lossy)


# (kind, base, how many): the suite's fixed set, about 40 cases.
PLAN = (
    [("control", "body_panel.step", 1), ("control", "patches.igs", 1)]
    + [(k, "body_panel.step", n) for k, n in (("truncate", 2), ("truncate_terminated", 2), ("flip", 7),
                                              ("missing_ref", 2), ("drop_entity", 2), ("unknown_type", 2),
                                              ("extreme", 3))]
    + [("missing_ref", "wheel_assembly.step", 1), ("flip", "rim.step", 1)]
    + [(k, "patches.igs", n) for k, n in (("truncate", 1), ("flip", 3), ("unknown_type", 1), ("missing_ref", 1))]
    + [("name", "body_panel.step", 6), ("gzip", "body_panel.step", 1), ("gzip_truncated", "body_panel.step", 1),
       ("empty", None, 1), ("garbage", None, 1)]
)
# Weights for bench/fuzz.py's random draw; the small samples mostly, as in PLAN.
KIND_WEIGHTS = {"truncate": 2, "truncate_terminated": 2, "flip": 10, "missing_ref": 3, "drop_entity": 3,
                "unknown_type": 3, "extreme": 3, "name": 2, "gzip": 1, "gzip_truncated": 1, "empty": 0.3,
                "garbage": 0.3}
STEP_ONLY = {"truncate_terminated", "drop_entity", "extreme"}
BASE_WEIGHTS = {"body_panel.step": 6, "patches.igs": 3, "rim.step": 1, "wheel_assembly.step": 0.5}


def fixed_cases(seed: int = SEED) -> list[Case]:
    rng = random.Random(seed)
    out = []
    for kind, base, n in PLAN:
        for _ in range(n):
            out.append(make_case(rng, kind, base, len(out)))
    return out


def random_cases(seed: int, count: int, start: int = 0) -> list[Case]:
    """`count` cases drawn by KIND_WEIGHTS and BASE_WEIGHTS (bench/fuzz.py)."""
    rng = random.Random(seed)
    kinds, kw = zip(*KIND_WEIGHTS.items())
    bases, bw = zip(*BASE_WEIGHTS.items())
    out = []
    while len(out) < count:
        kind = rng.choices(kinds, kw)[0]
        base = None if kind in ("empty", "garbage") else rng.choices(bases, bw)[0]
        if base and base.endswith(".igs") and kind in STEP_ONLY:
            continue
        out.append(make_case(rng, kind, base, start + len(out)))
    return out


# --------------------------------------------------------------------------- running and checking

def session_processes(sid: int) -> list[tuple[int, str]]:
    """(pid, command name) of every live process in session `sid`."""
    return [(p["pid"], p["name"]) for p in processes() if p["sid"] == sid and p["state"] != "Z"]


def run_cases(cases: list[Case], folder: Path, *, jobs: int = 2, part_timeout_s: float = PART_TIMEOUT_S,
              extra: tuple[str, ...] = (), wall_limit_s: float = 1800.0) -> dict:
    """Write `cases` into folder/in, run `prep batch` on them into folder/out in a session
    of its own, and gather what the checks need: {"code", "stderr", "report" (or None),
    "paths" (case name -> the input path), "left" (processes of the session after the
    batch exited, waited for up to 2 s), "out", "seconds"}."""
    src = folder / "in"
    out = folder / "out"
    src.mkdir(parents=True)
    paths = {}
    for case in cases:
        path = src / case.name
        path.write_bytes(case.data)
        paths[case.name] = path
    cmd = [sys.executable, "-m", "prep.cli", "batch", *map(str, paths.values()), "-o", str(out),
           "--tolerance", TOLERANCE, "--jobs", str(jobs), "--part-timeout", f"{part_timeout_s:g}", "-q", *extra]
    env = dict(os.environ, PYTHONPATH=str(REPO), TMPDIR=str(folder))
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=folder, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        _, stderr = proc.communicate(timeout=wall_limit_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)
        _, stderr = proc.communicate()
    seconds = time.monotonic() - t0
    left = session_processes(proc.pid)
    for _ in range(8):
        if not left:
            break
        time.sleep(0.25)
        left = session_processes(proc.pid)
    report = json.loads((out / "report.json").read_text(encoding="utf-8")) if (out / "report.json").exists() else None
    return {"code": proc.returncode, "stderr": stderr.decode("utf-8", "replace"), "report": report,
            "paths": paths, "left": left, "out": out, "seconds": seconds}


def faces_of(entry: dict) -> int:
    return sum(m["faces"] for m in entry.get("meshes") or [])


def problems(cases: list[Case], run: dict, base_faces: dict[str, int], *, allow_partial: bool = False) -> dict:
    """Every check over every case: {check name: [case names that fail it]}; empty lists
    where all pass. `base_faces`: the faces each sample converts to (its control case)."""
    found = {k: [] for k in ("traceback", "no_entry", "bad_status", "error_not_one_line", "error_names_no_file",
                             "ok_with_entities_lost", "ok_without_output", "failed_with_output")}
    report = run["report"] or {"parts": []}
    entries = {e["source"]: e for e in report["parts"]}
    if "Traceback" in run["stderr"]:
        found["traceback"].append(run["stderr"][run["stderr"].index("Traceback"):][:300])
    for case in cases:
        path = str(run["paths"][case.name])
        e = entries.get(path)
        if e is None:
            found["no_entry"].append(case.name)
            continue
        if e["status"] not in ("ok", "failed"):
            found["bad_status"].append(case.name)
        if e["status"] == "ok":
            out = e.get("output")
            if not out or not os.path.isfile(out):
                found["ok_without_output"].append(case.name)
            lost = case.lossy is True or (case.base in base_faces and faces_of(e) < base_faces[case.base]) \
                or not e.get("triangles")
            # Under allow_partial a lossy file may convert, but its entry must say so.
            if lost and not (allow_partial and (e.get("partial") or {}).get("lost")):
                found["ok_with_entities_lost"].append(case.name)
        else:
            err = e.get("error") or ""
            if "\n" in err or not err:
                found["error_not_one_line"].append(case.name)
            if not err.startswith(path):
                found["error_names_no_file"].append(case.name)
            if e.get("output") is not None:
                found["failed_with_output"].append(case.name)
    return found


def out_leftovers(run: dict) -> list[str]:
    """Files in OUT that no ok entry accounts for: temp files, a lock, partial outputs."""
    report = run["report"] or {"parts": []}
    wanted = {"report.json", "report.html", "report-assets", ".prep-cache"}
    for e in report["parts"]:
        if e["status"] == "ok" and e.get("output"):
            wanted.add(Path(e["output"]).name)
            wanted.add(Path(e["output"]).stem + ".inspect.json")  # written beside a converted file
    left = [p.name for p in run["out"].iterdir() if p.name not in wanted]
    cache = run["out"] / ".prep-cache"
    if cache.is_dir():
        left += [f".prep-cache/{p.name}" for p in cache.iterdir() if not p.name.endswith(".json")
                 or p.name[:-5] not in wanted]
    return left


@pytest.fixture(scope="module")
def fuzz_run(tmp_path_factory):
    cases = fixed_cases()
    run = run_cases(cases, tmp_path_factory.mktemp("fuzz"))
    assert run["report"] is not None, run["stderr"][-2000:]
    entries = {e["source"]: e for e in run["report"]["parts"]}
    base_faces = {c.base: faces_of(entries[str(run["paths"][c.name])]) for c in cases if c.kind == "control"}
    return cases, run, base_faces


def test_fuzz_plan_is_fixed_and_covers_every_kind():
    cases = fixed_cases()
    assert 30 <= len(cases) <= 45
    assert [c.data for c in cases] == [c.data for c in fixed_cases()]  # the seed decides everything
    assert {c.kind for c in cases} == {k for k, _, _ in PLAN}
    # Each mutation changed its sample (a no-op case would test nothing).
    for c in cases:
        if c.base and c.kind not in ("control", "name", "gzip"):
            assert c.data != (SAMPLES / c.base).read_bytes(), c.name


def test_fuzz_no_traceback_and_exit_code(fuzz_run):
    cases, run, _ = fuzz_run
    assert "Traceback" not in run["stderr"], run["stderr"][-3000:]
    # Every "prep: failed:" line is one failed entry; the exit code says some failed.
    failed = [e for e in run["report"]["parts"] if e["status"] != "ok"]
    assert failed and run["code"] == 1, (run["code"], run["stderr"][-2000:])
    assert run["stderr"].count("prep: failed: ") == len(failed)


def test_fuzz_every_entry_checks_out(fuzz_run):
    cases, run, base_faces = fuzz_run
    assert base_faces == {"body_panel.step": 6, "patches.igs": 9}
    found = problems(cases, run, base_faces)
    assert not any(found.values()), {k: v for k, v in found.items() if v}
    by_kind = {}
    entries = {e["source"]: e for e in run["report"]["parts"]}
    for c in cases:
        by_kind.setdefault(c.kind, []).append(entries[str(run["paths"][c.name])]["status"])
    # Lossy by construction: never ok; the odd names and gzip: always ok.
    for kind in ("truncate", "truncate_terminated", "missing_ref", "drop_entity", "unknown_type",
                 "gzip_truncated", "empty", "garbage"):
        assert set(by_kind[kind]) == {"failed"}, (kind, by_kind[kind])
    for kind in ("control", "name", "gzip"):
        assert set(by_kind[kind]) == {"ok"}, (kind, by_kind[kind])


def test_fuzz_partial_files_say_what_was_lost(fuzz_run):
    cases, run, _ = fuzz_run
    entries = {e["source"]: e for e in run["report"]["parts"]}
    partial = [entries[str(run["paths"][c.name])] for c in cases
               if c.kind in ("missing_ref", "drop_entity", "unknown_type")]
    for e in partial:
        assert "partial file" in e["error"], e["error"]
        assert e["partial"]["lost"] >= 1 and e["partial"]["messages"], e


def test_fuzz_out_holds_only_finished_outputs(fuzz_run):
    _, run, _ = fuzz_run
    assert out_leftovers(run) == []
    assert not any(p.name.startswith("prep-gz-") for p in run["out"].parent.iterdir())


def test_fuzz_no_process_left(fuzz_run):
    _, run, _ = fuzz_run
    assert run["left"] == []


# --------------------------------------------------------------------------- allow_partial

PARTIAL_KINDS = ("truncate_terminated", "flip", "missing_ref", "drop_entity", "unknown_type")


@pytest.fixture(scope="module")
def fuzz_partial_run(tmp_path_factory, fuzz_run):
    """The lossy and changed cases again, with --allow-partial: a file that lost entities
    may now convert, and then its entry must say what it lost."""
    _, _, base_faces = fuzz_run
    cases = [c for c in fixed_cases() if c.kind in PARTIAL_KINDS]
    run = run_cases(cases, tmp_path_factory.mktemp("fuzz_partial"), extra=("--allow-partial",))
    assert run["report"] is not None, run["stderr"][-2000:]
    return cases, run, base_faces


def test_fuzz_allow_partial_never_hides_a_loss(fuzz_partial_run):
    cases, run, base_faces = fuzz_partial_run
    assert "Traceback" not in run["stderr"], run["stderr"][-3000:]
    found = problems(cases, run, base_faces, allow_partial=True)
    assert not any(found.values()), {k: v for k, v in found.items() if v}
    entries = [e for e in run["report"]["parts"]]
    converted = [e for e in entries if e["status"] == "ok" and e.get("partial")]
    assert converted, "no partial file converted under allow_partial"
    for e in converted:
        assert e["partial"]["lost"] >= 1 and e["triangles"] > 0, e["source"]
    # A crash inside OCCT on such data is one failed entry naming the signal.
    for e in entries:
        if "crashed" in (e.get("error") or ""):
            assert re.search(r"\(signal SIG[A-Z]+\)", e["error"]), e["error"]
    assert out_leftovers(run) == [] and run["left"] == []
