"""The whole public corpus through `prep.jobs.batch.run_batch`: nothing crashes, every output is
valid glTF, the deviation guarantee holds or the report says why not.

In:  every STEP/IGES file under ../shared/cad_corpus (40 files, ~39 MiB; see its
     SOURCES.md), converted once per session at CORPUS_TOLERANCE_MM with 2 workers.
Out: assertions on report.json entries and the GLB files (Khronos validator, names).
Units: mm in the report; the GLB names as UTF-8 text.

Why 0.2 mm: the whole corpus, measured on the 2-core dev box (shared, load ~5, so the wall
times are inflated; CPU is the sum over the worker processes), jobs=2:

    tolerance   wall       worker CPU   triangles    result
    0.5 mm      261 s      173 s        2.15 M       39 ok, 1 failed
    0.2 mm      426 s      301 s        4.42 M       40 ok
    0.1 mm      > 1480 s   > 1300 s     -            39 files in 620 s, then
                                                     bug22869_Spring.igs alone > 930 s CPU
                                                     in OCCT's mesher (killed, unfinished)

Later, on an idle machine, with sewing, healing, re-measurement, the area check and surface
UVs and tangents for every part: 0.2 mm in 157 to 173 s wall, 40 ok, 4.41 M triangles (the
spring stops at its time budget, 106 s); the crack subset's plain run adds about 50 s.

bug22869_Spring.igs dominates at every tolerance (one B-spline face takes ~100 s in
BRepMesh with ControlSurfaceDeflection); PART_TIMEOUT_S caps it, so the module stays under
~10 minutes even where that file runs long. Set PREP_CORPUS_TOLERANCE_MM to try another.
Skipped when the corpus is not beside the checkout.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import pytest
from conftest import CORPUS, corpus_missing, read_glb

pytestmark = [pytest.mark.corpus, pytest.mark.slow]

if corpus_missing():
    pytest.skip(corpus_missing(), allow_module_level=True)

from prep.jobs.batch import run_batch  # noqa: E402
from prep.kernel.formats import CAD_SUFFIXES, find_cad_files  # noqa: E402
from prep.config.settings import Settings  # noqa: E402

# The finest tolerance that keeps this module under ~10 minutes on 2 cores (table above).
CORPUS_TOLERANCE_MM = float(os.environ.get("PREP_CORPUS_TOLERANCE_MM", "0.2"))
JOBS = 2
PART_TIMEOUT_S = 420.0  # a file still running then fails cleanly ("timed out"), the rest go on
STOPPED = ("budget_triangles", "budget_time", "rounds", "stalled")

RUSSIAN = "occt/bug31670_russian.stp"
RUSSIAN_NAMES = {"Сборка1", "Дет1", "Дет2", "Дет3", "Дет4", "Дет5", "Дет6", "Дет7", "Дет8"}
VALVE = "occt/bug33398.step"
VALVE_NAME = "Вентиль 3_4 М-М"
TESSELLATED = "occt/nist_ftc_08_asme1_ap242-2.stp"
CLOSED_SOLIDS = ("occt/screw.step", "occt/linkrods.step", "gmsh/wrenchnut.stp")


def _sources_geometry() -> dict[str, dict]:
    """Per file, what SOURCES.md measured: {"valid": BRepCheck valid, "free_edges": int,
    "solids": int}."""
    out = {}
    text = (CORPUS / "SOURCES.md").read_text(encoding="utf-8")
    for line in text.splitlines():
        cells = [c.strip() for c in line.split("|")]
        geometry = next((c for c in cells if "BRepCheck" in c), None)
        if len(cells) < 3 or geometry is None or not (CORPUS / cells[1]).is_file():
            continue
        free = re.search(r"free edges (\d+)", geometry)
        solids = re.match(r"(\d+) solid", geometry)
        out[cells[1]] = {"valid": "BRepCheck valid" in geometry,
                         "free_edges": int(free.group(1)) if free else None,
                         "solids": int(solids.group(1)) if solids else 0}
    return out


SOURCES = _sources_geometry()
# B-reps OCCT itself finds valid: every face has a surface and a boundary to mesh.
VALID = sorted(f for f, g in SOURCES.items() if g["valid"])
# ... and closed (no free B-rep edge, solids only): their meshes must be closed too.
WATERTIGHT = sorted(f for f, g in SOURCES.items()
                    if g["valid"] and g["free_edges"] == 0 and g["solids"] > 0)


# --------------------------------------------------------------------------- fixtures


def _rel(source: str) -> str:
    return Path(source).resolve().relative_to(CORPUS.resolve()).as_posix()


@pytest.fixture(scope="session")
def corpus(tmp_path_factory):
    """The corpus converted once: {"report", "entries" (by path relative to the corpus),
    "out", "seconds"}."""
    files = find_cad_files([CORPUS])
    out = tmp_path_factory.mktemp("corpus_out")
    # Brushed aluminium on every part: surface UVs and exact-surface tangents for the
    # whole corpus (the atlas and MikkTSpace paths are tested on shapes and the rim; an
    # atlas of every corpus part would cost minutes).
    settings = Settings.from_options(chord_tolerance_mm=CORPUS_TOLERANCE_MM, jobs=JOBS,
                                     part_timeout_s=PART_TIMEOUT_S, material="brushed_aluminium")
    t0 = time.perf_counter()
    report = run_batch(files, out, settings, jobs=JOBS)
    seconds = time.perf_counter() - t0
    entries = {_rel(p["source"]): p for p in report["parts"]}
    return {"files": files, "report": report, "entries": entries, "out": out, "seconds": seconds}


def ok_entry(corpus, rel: str) -> dict:
    p = corpus["entries"][rel]
    assert p["status"] == "ok", f"{rel}: {p['error']}"
    return p


def bound_mm(p: dict) -> float:
    return max(p["tolerance_mm"], p["model_tolerance_mm"])


# --------------------------------------------------------------------------- tests


def test_summary_table(corpus, capsys):
    """Prints the per-file table (shown also without -s)."""
    rows = [f"corpus at {CORPUS_TOLERANCE_MM:g} mm, jobs={JOBS}: {corpus['seconds']:.1f} s wall"]
    rows.append(f"{'file':38s} {'status':6s} {'guarantee':16s} {'triangles':>10s} "
                f"{'max dev':>8s} {'bound':>7s} {'open':>6s} {'s':>6s}")
    for rel, p in sorted(corpus["entries"].items()):
        if p["status"] == "ok":
            rows.append(f"{rel:38s} {'ok':6s} {p['guarantee']:16s} {p['triangles']:10,d} "
                        f"{p['max_deviation_mm']:8.4f} {bound_mm(p):7.4f} {p['open_edges']:6d} "
                        f"{p['seconds']:6.1f}")
        else:
            rows.append(f"{rel:38s} FAILED {p['error']}")
    t = corpus["report"]["totals"]
    rows.append(f"total: {t['ok']} ok, {t['failed']} failed, {t['triangles']:,} triangles")
    with capsys.disabled():
        print("\n" + "\n".join(rows))
    assert len(rows) == len(corpus["entries"]) + 3


def test_every_file_has_an_entry(corpus):
    on_disk = sorted(p.relative_to(CORPUS).as_posix() for p in CORPUS.rglob("*")
                     if p.is_file() and p.suffix.lower() in CAD_SUFFIXES)
    assert len(on_disk) >= 40, on_disk  # SOURCES.md lists 40
    assert sorted(corpus["entries"]) == on_disk
    report = corpus["report"]
    assert report["totals"]["files"] == len(on_disk)
    assert report["totals"]["ok"] + report["totals"]["failed"] == len(on_disk)
    assert (corpus["out"] / "report.json").is_file()


def test_no_crash_and_failures_are_clean(corpus):
    """A file either converts or fails with one line naming it; never a crashed worker
    or an internal error (a bug in prep, not bad data)."""
    problems = []
    for rel, p in sorted(corpus["entries"].items()):
        if p["status"] == "ok":
            continue
        err = p["error"] or ""
        assert p["status"] == "failed" and p["output"] is None, p
        if "\n" in err or "\r" in err or p["source"] not in err:
            problems.append(f"{rel}: not one line naming the file: {err!r}")
        if "internal error" in err or "worker process crashed" in err:
            problems.append(f"{rel}: {err}")
    assert not problems, "\n".join(problems)


def test_outputs_validate_clean(corpus, validator):
    glbs = [p["output"] for p in corpus["entries"].values() if p["status"] == "ok"]
    assert glbs
    for g in glbs:
        assert Path(g).is_file(), g
    reports = validator(glbs)
    bad = {Path(g).name: (reports[g]["numErrors"], reports[g]["numWarnings"],
                          sorted({m.get("code") for m in reports[g]["messages"]
                                  if m.get("severity", 0) <= 1}))
           for g in glbs if reports[g]["numErrors"] or reports[g]["numWarnings"]}
    assert not bad, f"validator errors/warnings (errors, warnings, codes): {bad}"
    leftovers = [p.name for p in corpus["out"].iterdir()
                 if (p.name.startswith(".") and p.name != ".prep-cache") or p.name.endswith(".tmp")]
    assert not leftovers, leftovers


def test_deviation_guarantee(corpus):
    """max_deviation_mm <= max(tolerance, the file's model tolerance), unless refinement
    stopped (budget / rounds / stall), in which case the report's message says so."""
    problems = []
    for rel, p in sorted(corpus["entries"].items()):
        if p["status"] != "ok":
            continue
        if p["guarantee"] in STOPPED:
            stopped = [m for m in p["meshes"] if m["guarantee"] in STOPPED]
            if not stopped or not all(m["guarantee"] in (m["message"] or "") for m in stopped):
                problems.append(f"{rel}: guarantee {p['guarantee']} but the messages are "
                                f"{[m['message'] for m in p['meshes']]}")
            continue
        assert p["guarantee"] in ("met", "model_tolerance"), (rel, p["guarantee"])
        if p["max_deviation_mm"] > bound_mm(p):
            problems.append(f"{rel}: max deviation {p['max_deviation_mm']:.4g} mm > "
                            f"{bound_mm(p):.4g} mm with guarantee {p['guarantee']!r}")
    assert not problems, "\n".join(problems)


def test_cyrillic_names(corpus):
    for rel, wanted in ((RUSSIAN, RUSSIAN_NAMES), (VALVE, {VALVE_NAME})):
        doc, _ = read_glb(ok_entry(corpus, rel)["output"])
        names = {n.get("name", "") for n in doc.get("nodes", [])}
        cyrillic = {n for n in names if any("\u0400" <= c <= "\u04ff" for c in n)}
        assert cyrillic, f"{rel}: no Cyrillic node names in {sorted(names)}"
        # and no mojibake (cp1251 / UTF-8 bytes shown as Latin-1 letters)
        assert not any("\u00c0" <= c <= "\u00ff" for n in names for c in n), sorted(names)
        assert wanted <= names, f"{rel}: {sorted(wanted - names)} missing from {sorted(names)}"


def test_tessellated_only_file(corpus):
    """AP242 with COMPLEX_TRIANGULATED_FACE only: the file's own triangles come through;
    there is no exact surface to measure against."""
    p = ok_entry(corpus, TESSELLATED)
    assert p["triangles"] > 0
    unmeasured = sum(m["faces_unmeasured"] for m in p["meshes"])
    assert unmeasured > 0, p["meshes"]


@pytest.mark.parametrize("rel", CLOSED_SOLIDS)
def test_closed_solids_stay_closed(corpus, rel):
    p = ok_entry(corpus, rel)
    assert p["open_edges"] == 0, (p["open_edges"], p["open_edge_length_mm"])
    assert p["non_manifold_edges"] == 0
    assert p["guarantee"] in ("met", "model_tolerance")


def test_sources_parsed():
    assert len(SOURCES) >= 40, sorted(SOURCES)
    assert set(CLOSED_SOLIDS) <= set(WATERTIGHT)
    assert TESSELLATED not in VALID  # SOURCES.md: BRepCheck INVALID


@pytest.mark.parametrize("rel", VALID)
def test_valid_breps_mesh_every_face(corpus, rel):
    """Every face of a valid B-rep gets triangles: none is silently left out (a hole)."""
    p = ok_entry(corpus, rel)
    unmeshed = [m["message"] for m in p["meshes"] if "could not be meshed" in (m["message"] or "")]
    assert not unmeshed, f"{rel}: {unmeshed}"


# OCCT's own mesh of this file (guarantee off, either mesher) has face 13 overlap face 8
# (2 non-manifold edges) and discretise an edge it shares with face 2 as one 2.05 mm chord
# against face 2's 8-segment arc that crosses it (0.09 mm either side); re-fanning face
# 13's sliver triangle over the arc would flip children, so prep leaves 9 edges (4.1 mm)
# open rather than fold the surface. strict: a fix shows up as XPASS.
_OCCT_MESH_DEFECT = {"occt/bug32596_abc_0_13.step": "OCCT meshes face 13 over face 8; "
                     "an S-shaped sliver of 9 edges stays open (see comment)"}


@pytest.mark.parametrize("rel", [pytest.param(r, marks=pytest.mark.xfail(reason=_OCCT_MESH_DEFECT[r], strict=True))
                                 if r in _OCCT_MESH_DEFECT else r for r in WATERTIGHT])
def test_watertight_breps_give_closed_meshes(corpus, rel):
    """No free B-rep edge in the file: no open edge in the mesh (no crack, no hole)."""
    p = ok_entry(corpus, rel)
    assert p["open_edges"] == 0, (p["open_edges"], round(p["open_edge_length_mm"], 3))


# --------------------------------------------------------------------------- healing (issue 3)

CRACK_SUBSET = ("occt/bearing.iges", "occt/hammer.iges", "occt/BIGES.igs", "gmsh/model1.igs",
                "gmsh/cube1000.igs", "gmsh/sewfaces.step", "occt/trj7_k1-al-214.stp",
                "occt/ec_turbine-A.stp", "gmsh/component4.step", "occt/trj3_s1-al-214.stp")


def _healing(p: dict, key: str) -> float:
    return float(sum(m["healing"][key] or 0.0 for m in p["meshes"]))


@pytest.fixture(scope="session")
def crack_plain(tmp_path_factory):
    """The crack subset converted with sewing and welding off: OCCT's plain per-face
    meshing, vertices merged only where they coincide. {relative path: report entry}."""
    files = [CORPUS / rel for rel in CRACK_SUBSET]
    out = tmp_path_factory.mktemp("crack_plain")
    settings = Settings.from_options(chord_tolerance_mm=CORPUS_TOLERANCE_MM, jobs=JOBS,
                                     part_timeout_s=PART_TIMEOUT_S, sew=False, weld=False)
    report = run_batch(files, out, settings, jobs=JOBS)
    return {_rel(p["source"]): p for p in report["parts"]}


def test_crack_subset_open_length_falls_95_percent(corpus, crack_plain, capsys):
    """SOURCES.md's crack subset: the open-edge length prep leaves (sewn, healed) against
    OCCT's plain meshing of the same files at the same tolerance, in total over the
    subset as the acceptance asks. True boundaries of open shells stay open, so a file
    that is all true boundary (sewfaces, ec_turbine, component4) does not fall itself."""
    before = after = 0.0
    rows = []
    for rel in CRACK_SUBSET:
        p, q = ok_entry(corpus, rel), crack_plain[rel]
        assert q["status"] == "ok", q["error"]
        before += q["open_edge_length_mm"]
        after += p["open_edge_length_mm"]
        rows.append(f"{rel:30s} plain {q['open_edge_length_mm']:10.1f} mm  prep {p['open_edge_length_mm']:8.1f} mm"
                    f"  true boundary {_healing(p, 'brep_free_length_mm'):8.1f} mm")
    rows.append(f"{'total':30s} plain {before:10.1f} mm  prep {after:8.1f} mm  "
                f"({1 - after / before:.1%} less)")
    with capsys.disabled():
        print("\n" + "\n".join(rows))
    assert before > 0
    assert after <= 0.05 * before, "\n".join(rows)


# ec_turbine-A's plane face 11 (its round inner wire touches the outer one at a vertex)
# was meshed over its hole by both of OCCT's meshers, and 105.8 mm of the blade standing
# on the hole's edge (face 10) bordered no triangles: a strict xfail here until prep gave
# BRepMesh its edges at the tolerance (tessellate._params), which meshes the face right;
# its crack length is now 0.
@pytest.mark.parametrize("rel", CRACK_SUBSET)
def test_crack_subset_cracks_left_are_small(corpus, crack_plain, rel):
    """Per file, what stays open off the sewn B-rep's true free boundary (cracks) is at
    most 5% of what plain meshing left open, and the measured deviation still holds."""
    p, q = ok_entry(corpus, rel), crack_plain[rel]
    assert p["crack_length_mm"] is not None
    assert p["crack_length_mm"] <= 0.05 * q["open_edge_length_mm"] + 1e-6, \
        (p["crack_length_mm"], q["open_edge_length_mm"])
    if p["guarantee"] in ("met", "model_tolerance"):
        assert p["max_deviation_mm"] <= bound_mm(p), (p["max_deviation_mm"], bound_mm(p))


def test_healing_never_flips(corpus):
    flipped = {rel: sum(m["healing"]["flipped_triangles"] for m in p["meshes"])
               for rel, p in corpus["entries"].items() if p["status"] == "ok"}
    assert not {k: v for k, v in flipped.items() if v}, flipped


def test_meshes_over_untrimmed_regions_are_reported(corpus):
    """A face whose mesh covers another region than its trimmed face measures perfect
    against its surface; prep compares areas and says so (the detector's own test:
    tests/test_tessellate.py, a plate meshed over its hole). No valid B-rep of the corpus
    is flagged falsely. The one corpus case, ec_turbine-A's face 11 (a plane whose round
    inner wire touches the outer one), was meshed over its hole by BRepMesh (1516 mm2
    against 629) until prep gave it edges at the tolerance; it is meshed right now (its
    faces within 7% of their areas, measured) and so not flagged."""
    flagged = {rel: sum(m["faces_area_mismatch"] for m in p["meshes"])
               for rel, p in corpus["entries"].items() if p["status"] == "ok"}
    assert flagged["occt/ec_turbine-A.stp"] == 0
    false = {rel: n for rel, n in flagged.items() if n and rel in VALID}
    assert not false, false


# --------------------------------------------------------------------------- UVs and tangents (issue 4)

def test_tangent_frames_meet_gltf_on_every_part(corpus):
    """The acceptance maxima, on every corpus part (sphere poles and cone apexes among
    them): | |T| - 1 |, |T.N| and | |w| - 1 | at most 1e-3, every value finite."""
    worst, bad = {}, []
    for rel, p in sorted(corpus["entries"].items()):
        if p["status"] != "ok":
            continue
        for m in p["meshes"]:
            e = m["uv"]["frame_errors"]
            if e is None:
                continue  # a part without triangles
            worst[rel] = max(worst.get(rel, 0.0), e["max_length_error"], e["max_normal_dot"], e["max_w_error"])
            if not e["finite"] or worst[rel] > 1e-3:
                bad.append((rel, m["name"], e))
        assert p["uv_fallbacks"] == 0, (rel, [m["uv"]["fallback_reason"] for m in p["meshes"]])
    assert worst and not bad, bad[:5]
