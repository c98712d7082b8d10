"""End-to-end tests of `prep batch` (prep.cli.main -> prep.jobs.batch.run_batch -> GLB + report).

In:  the committed sample_cad/ files (and broken files made in tmp_path), converted by the
     real pipeline (OCCT, worker processes) through `prep.cli.main` in-process, or through
     `python -m prep.cli` where the process exit itself is the point.
Out: assertions on exit codes, the GLB files (read back by conftest.read_glb and
     checked by the real Khronos glTF-Validator) and report.json (against
     prep/schema/report.schema.json).
Units: glTF in metres, report.json in mm; tolerances asserted as the report states them.

A coarse tolerance (0.5 mm) keeps these fast: the car body is a 4 m B-spline loft.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from conftest import (BATCH_TOLERANCE, REPO, SAMPLES, assert_valid, node_matrix, read_glb,
                      read_report)

from prep import __version__
from prep.report.records import SCHEMA_PATH
from prep.cli import main
from prep.errors import EXIT_OK, EXIT_PART_FAILED, EXIT_USAGE

COARSE = BATCH_TOLERANCE  # mm, as `batch_wheels` converts the wheel assembly
CORNERS = ("FL", "FR", "RL", "RR")
RED = (0.50, 0.02, 0.03)
TYRE_BLACK = (0.04, 0.04, 0.045)
REPORT_SCHEMA = json.loads(SCHEMA_PATH.read_text(encoding="utf-8"))


# --------------------------------------------------------------------------- helpers


def world_nodes(doc: dict):
    """(node index, world matrix) for every node reachable from the default scene."""
    nodes = doc.get("nodes", [])
    stack = [(i, np.eye(4)) for i in doc["scenes"][doc.get("scene", 0)].get("nodes", [])]
    while stack:
        i, parent = stack.pop()
        world = parent @ node_matrix(nodes[i])
        yield i, world
        stack.extend((c, world) for c in nodes[i].get("children", []))


def world_bbox_m(doc: dict) -> tuple[np.ndarray, np.ndarray]:
    """World-space bounding box (metres) from the POSITION accessors' min/max."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for i, world in world_nodes(doc):
        node = doc["nodes"][i]
        if "mesh" not in node:
            continue
        for prim in doc["meshes"][node["mesh"]]["primitives"]:
            acc = doc["accessors"][prim["attributes"]["POSITION"]]
            a, b = acc["min"], acc["max"]
            if acc.get("normalized"):  # quantized: min / max are the stored integers
                top = {5120: 127, 5122: 32767}[acc["componentType"]]
                a, b = [v / top for v in a], [v / top for v in b]
            corners = np.array([[x, y, z] for x in (a[0], b[0]) for y in (a[1], b[1])
                                for z in (a[2], b[2])])
            w = corners @ world[:3, :3].T + world[:3, 3]
            lo, hi = np.minimum(lo, w.min(axis=0)), np.maximum(hi, w.max(axis=0))
    return lo, hi


def mesh_triangles(doc: dict, mesh: int) -> int:
    return sum(doc["accessors"][p["indices"]]["count"] // 3 for p in doc["meshes"][mesh]["primitives"])


def mesh_colors(doc: dict, mesh: int) -> list[tuple[float, ...]]:
    out = []
    for p in doc["meshes"][mesh]["primitives"]:
        mat = doc["materials"][p["material"]]
        out.append(tuple(mat["pbrMetallicRoughness"]["baseColorFactor"]))
    return out


def check_report_schema(report: dict) -> None:
    """report.json against prep/schema/report.schema.json (every key written is one the
    schema names, with its type; ok entries have all of theirs), and the facts a schema
    cannot state: totals that add up, sizes that are the files' own, sums over meshes."""
    jsonschema.Draft202012Validator(REPORT_SCHEMA).validate(report)
    assert report["prep_version"] == __version__
    t = report["totals"]
    assert t["files"] == len(report["parts"])
    assert t["ok"] + t["failed"] == t["files"]
    assert t["ok"] == sum(p["status"] == "ok" for p in report["parts"])
    assert t["triangles"] == sum(p.get("triangles") or 0 for p in report["parts"])
    for p in report["parts"]:
        if p["status"] != "ok":
            assert p["error"], p["source"]
            continue
        assert p["triangles_drawn"] >= p["triangles"] > 0
        for k in ("max_deviation_mm", "p99_deviation_mm", "tolerance_mm", "model_tolerance_mm",
                  "open_edge_length_mm", "seconds"):
            assert isinstance(p[k], float) and math.isfinite(p[k]) and p[k] >= 0, (k, p[k])
        assert p["p99_deviation_mm"] <= p["max_deviation_mm"]
        assert os.path.getsize(p["output"]) == p["bytes"]["total"]
        assert p["meshes"], p["source"]
        assert all(m["instances"] >= 1 for m in p["meshes"])
        assert sum(m["triangles"] for m in p["meshes"]) == p["triangles"]
        assert sum(m["triangles"] * m["instances"] for m in p["meshes"]) == p["triangles_drawn"]


def check_deviation(p: dict) -> None:
    """The guarantee: measured deviation within the requested tolerance or the file's own
    model tolerance, whichever is larger, unless the report says refinement stopped."""
    bound = max(p["tolerance_mm"], p["model_tolerance_mm"])
    if p["guarantee"] in ("met", "model_tolerance"):
        assert p["max_deviation_mm"] <= bound, (p["source"], p["max_deviation_mm"], bound)
    else:
        assert any(m["message"] for m in p["meshes"]), p


def one_error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.startswith("prep: error:")]
    assert len(lines) == 1, f"expected one 'prep: error:' line in stderr, got {stderr!r}"
    return lines[0]


def leftovers(out_dir: Path) -> list[str]:
    return [p.name for p in out_dir.rglob("*")
            if (p.name.startswith(".") and p.name != ".prep-cache") or p.name.endswith(".tmp")]


# --------------------------------------------------------------------------- (a) wheel assembly


# conftest.batch_wheels: `prep batch wheel_assembly.step --tolerance 0.5 -q`, once per session.


def test_wheels_exit_and_files(batch_wheels):
    assert batch_wheels["code"] == EXIT_OK, batch_wheels["report"]
    assert batch_wheels["glb"].is_file()
    assert sorted(p.name for p in batch_wheels["out"].iterdir()) == \
        [".prep-cache", "report-assets", "report.html", "report.json", "wheel_assembly.glb",
         "wheel_assembly.inspect.json"]


def test_wheels_validate_clean(batch_wheels, validator):
    assert_valid(validator, [batch_wheels["glb"]])


def test_wheels_instances_share_meshes(batch_wheels):
    doc = batch_wheels["doc"]
    by_name: dict[str, list[dict]] = {}
    for node in doc["nodes"]:
        by_name.setdefault(node.get("name", ""), []).append(node)
    meshes = {}
    for kind in ("rim", "tyre"):
        idx = set()
        for c in CORNERS:
            nodes = by_name.get(f"{kind}_{c}")
            assert nodes and len(nodes) == 1, f"node {kind}_{c}: {nodes}"
            assert "mesh" in nodes[0], f"{kind}_{c} carries no mesh"
            idx.add(nodes[0]["mesh"])
        assert len(idx) == 1, f"{kind} nodes reference meshes {idx}, not one shared mesh"
        meshes[kind] = idx.pop()
        assert doc["meshes"][meshes[kind]].get("name") == kind
    body = [n for n in doc["nodes"] if n.get("name") == "body"]
    assert len(body) == 1 and "mesh" in body[0]
    meshes["body"] = body[0]["mesh"]
    assert len(set(meshes.values())) == 3
    assert len(doc["meshes"]) == 3  # each prototype stored once
    # Placements differ: four wheels at four corners.
    translations = {tuple(np.round(n.get("translation", (0, 0, 0)), 3))
                    for n in doc["nodes"] if n.get("name", "").startswith("rim_")}
    assert len(translations) == 4


def test_wheels_colours(batch_wheels):
    doc = batch_wheels["doc"]
    mesh_of = {doc["meshes"][n["mesh"]]["name"]: n["mesh"] for n in doc["nodes"] if "mesh" in n}
    # The default material rules make the rim brushed aluminium, which has its own colour
    # (aluminium's reflectance); paint and the plain tyre keep the CAD colour.
    from prep.materials.presets import PRESETS

    for name, want in (("rim", PRESETS["brushed_aluminium"].color), ("body", RED), ("tyre", TYRE_BLACK)):
        colors = mesh_colors(doc, mesh_of[name])
        assert colors, name
        for c in colors:
            assert len(c) == 4 and c[3] == 1.0, (name, c)
            assert np.allclose(c[:3], want, atol=0.01), (name, c, want)


def test_wheels_in_metres(batch_wheels):
    lo, hi = world_bbox_m(batch_wheels["doc"])
    size = hi - lo
    # glTF is Y-up: the CAD's Z (up) becomes +Y, its Y becomes -Z.
    assert abs(size[0] - 4.0) < 0.002, size  # 4 m long, X along the car
    assert 1.0 < size[1] < 1.5 and 1.5 < size[2] < 2.5, size
    assert abs(lo[1]) < 0.002, lo  # ground at y = 0 (the tyres touch it)
    extras = batch_wheels["doc"]["asset"].get("extras", {})
    assert extras.get("unit") in ("m", "metre", "meter"), extras


def test_wheels_report(batch_wheels):
    report = batch_wheels["report"]
    check_report_schema(report)
    assert report["totals"] == {**report["totals"], "files": 1, "ok": 1, "failed": 0}
    assert report["settings"]["chord_tolerance_mm"] == float(COARSE)
    (p,) = report["parts"]
    assert p["status"] == "ok" and p["unit"] in ("m", "metre", "meter") and p["format"] == "step"
    assert Path(p["output"]).resolve() == batch_wheels["glb"].resolve()
    assert p["tolerance_mm"] == float(COARSE)
    check_deviation(p)
    assert p["max_deviation_mm"] > 0  # it was measured
    names = {m["name"]: m for m in p["meshes"]}
    assert set(names) == {"body", "rim", "tyre"}
    assert names["rim"]["instances"] == names["tyre"]["instances"] == 4
    assert names["body"]["instances"] == 1
    for m in p["meshes"]:
        assert m["max_deviation_mm"] <= max(m["tolerance_mm"], p["model_tolerance_mm"]), m
    # Closed solids: no open edges in any prototype mesh.
    assert p["open_edges"] == 0 and p["non_manifold_edges"] == 0


def test_wheels_report_matches_glb(batch_wheels):
    """Triangle counts in the report are the ones in the file."""
    doc, p = batch_wheels["doc"], batch_wheels["report"]["parts"][0]
    stored = sum(mesh_triangles(doc, i) for i in range(len(doc["meshes"])))
    drawn = sum(mesh_triangles(doc, doc["nodes"][i]["mesh"]) for i, _ in world_nodes(doc)
                if "mesh" in doc["nodes"][i])
    assert stored == p["triangles"]
    assert drawn == p["triangles_drawn"]
    by_name = {m["name"]: m["triangles"] for m in p["meshes"]}
    for mesh in doc["meshes"]:
        assert mesh_triangles(doc, doc["meshes"].index(mesh)) == by_name[mesh["name"]]


def test_report_file_mode_like_glb(batch_wheels):
    """report.json is written atomically like the GLB, and gets the same permissions
    (0666 less the umask), not the 0600 of a private temp file."""
    glb_mode = stat.S_IMODE(batch_wheels["glb"].stat().st_mode)
    report_mode = stat.S_IMODE((batch_wheels["out"] / "report.json").stat().st_mode)
    assert report_mode == glb_mode, f"report.json {report_mode:o}, GLB {glb_mode:o}"


# --------------------------------------------------------------------------- (b) mixed batch


GOOD = {  # relative path in the input tree -> sample
    "rim.step": "rim.step",
    "nested/deeper/rim.step": "rim.step",  # same stem twice: names must not collide
    "nested/PANEL.STEP": "body_panel.step",
    "nested/deeper/quilt.igs": "patches.igs",
}
BROKEN = ("empty.stp", "nested/half.step", "nested/deeper/notes.igs")


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    src = tmp_path_factory.mktemp("mixed_in")
    for rel, sample in GOOD.items():
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(SAMPLES / sample, src / rel)
    (src / "empty.stp").write_bytes(b"")
    data = (SAMPLES / "rim.step").read_bytes()
    (src / "nested/half.step").write_bytes(data[: len(data) // 2])
    (src / "nested/deeper/notes.igs").write_text("meeting notes, not IGES\n", encoding="utf-8")
    (src / "nested/readme.txt").write_text("not picked up\n", encoding="utf-8")
    out = tmp_path_factory.mktemp("mixed_out")
    return {"src": src, "out": out}


def test_mixed_batch(mixed, validator, capsys):
    src, out = mixed["src"], mixed["out"]
    code = main(["batch", str(src), "-o", str(out), "--tolerance", COARSE, "--jobs", "2"])
    captured = capsys.readouterr()
    assert code == EXIT_PART_FAILED, captured.err

    report = json.loads((out / "report.json").read_text(encoding="utf-8"))
    check_report_schema(report)
    entries = {str(Path(p["source"]).relative_to(src)): p for p in report["parts"]}
    assert set(entries) == set(GOOD) | set(BROKEN)  # readme.txt is not a CAD file
    assert report["totals"]["ok"] == len(GOOD) and report["totals"]["failed"] == len(BROKEN)

    glbs = []
    for rel in GOOD:
        p = entries[rel]
        assert p["status"] == "ok", p["error"]
        glb = Path(p["output"])
        assert glb.parent == out and glb.suffix == ".glb" and glb.is_file()
        check_deviation(p)
        glbs.append(glb)
    assert len(set(glbs)) == len(GOOD), "two inputs were written to one GLB"

    for rel in BROKEN:
        p = entries[rel]
        assert p["status"] == "failed"
        assert p["output"] is None
        err = p["error"]
        assert "\n" not in err and "\r" not in err, err
        assert p["source"] in err, f"error does not name its file: {err!r}"
        assert "internal error" not in err, err
        # and the CLI said so on stderr, one line per failed file
        assert sum(1 for ln in captured.err.splitlines()
                   if ln.startswith("prep: failed:") and p["source"] in ln) == 1, captured.err
        assert not (out / (Path(rel).stem + ".glb")).exists()

    assert not leftovers(out), leftovers(out)
    assert sorted(p.name for p in out.iterdir()) == \
        sorted([g.name for g in glbs] + [g.stem + ".inspect.json" for g in glbs]
               + [".prep-cache", "report-assets", "report.html", "report.json"])
    # Only the converted files have cache records: a broken file is tried again next time.
    assert sorted(p.name for p in (out / ".prep-cache").iterdir()) == sorted(g.name + ".json" for g in glbs)
    assert_valid(validator, glbs)
    # the summary table lists every file, the broken ones as FAILED
    assert captured.out.count("FAILED") == len(BROKEN), captured.out


def test_same_stem_outputs_hold_the_same_part(mixed):
    """Both rim.step copies went to distinct GLBs that hold the same mesh."""
    report = json.loads((mixed["out"] / "report.json").read_text(encoding="utf-8"))
    rims = [p for p in report["parts"] if Path(p["source"]).name == "rim.step"]
    assert len(rims) == 2 and rims[0]["output"] != rims[1]["output"]
    assert rims[0]["triangles"] == rims[1]["triangles"]


def test_part_timeout_fails_only_that_file(tmp_path, capsys):
    """A file that runs past --part-timeout is killed and reported failed, one line naming
    it; the batch still ends with a report and exit code 1, and leaves no temp files."""
    out = tmp_path / "out"
    src = SAMPLES / "wheel_assembly.step"  # several seconds of work: cannot finish in 0.5 s
    code = main(["batch", str(src), "-o", str(out), "--tolerance", COARSE, "--part-timeout", "0.5", "-q"])
    captured = capsys.readouterr()
    assert code == EXIT_PART_FAILED, captured.err
    report = json.loads((out / "report.json").read_text(encoding="utf-8"))
    check_report_schema(report)
    (p,) = report["parts"]
    assert p["status"] == "failed" and p["output"] is None
    assert str(src) in p["error"] and "timed out" in p["error"] and "\n" not in p["error"], p["error"]
    # A timed-out file leaves no output and no cache record, so it is tried again.
    assert sorted(q.name for q in out.iterdir()) == ["report.html", "report.json"]


# --------------------------------------------------------------------------- (c) usage errors


def _usage(tmp_path, argv, capsys):
    """Run main() in-process; (exit code, captured output, the output dir it was given)."""
    out = tmp_path / "out"
    argv = [a.replace("{OUT}", str(out)) for a in argv]
    try:
        code = main(argv)
    except SystemExit as e:  # argparse errors leave through SystemExit
        code = e.code
    return code, capsys.readouterr(), out


USAGE_CASES = {
    "missing-input": (["batch", "{MISSING}", "-o", "{OUT}"], r"not found|no such|does not exist"),
    "no-cad-files": (["batch", "{EMPTYDIR}", "-o", "{OUT}"], r"no .*files found"),
    "unknown-flag": (["batch", "{RIM}", "-o", "{OUT}", "--frobnicate"], r"unrecognized|unknown"),
    "negative-tolerance": (["batch", "{RIM}", "-o", "{OUT}", "--tolerance", "-1"], r"out of range|> 0|positive"),
    "zero-tolerance": (["batch", "{RIM}", "-o", "{OUT}", "--tolerance", "0"], r"out of range|> 0|positive"),
    "angle-too-big": (["batch", "{RIM}", "-o", "{OUT}", "--angle", "120"], r"out of range"),
    "zero-jobs": (["batch", "{RIM}", "-o", "{OUT}", "--jobs", "0"], r"out of range"),
    "not-a-number": (["batch", "{RIM}", "-o", "{OUT}", "--tolerance", "fine"], r"invalid float|invalid"),
    "no-output": (["batch", "{RIM}"], r"required"),
    "bad-config-key": (["batch", "{RIM}", "-o", "{OUT}", "-c", "{BADCFG}"], r"unknown key"),
}


@pytest.mark.parametrize("case", list(USAGE_CASES), ids=list(USAGE_CASES))
def test_usage_errors_exit_2(tmp_path, capsys, case):
    argv, cause = USAGE_CASES[case]
    empty = tmp_path / "nothing_here"
    empty.mkdir()
    (empty / "notes.txt").write_text("no CAD\n", encoding="utf-8")
    badcfg = tmp_path / "bad.yaml"
    badcfg.write_text("tessellation:\n  chord_tolerance_mm: 0.2\n  wobble: 3\n", encoding="utf-8")
    subst = {"{MISSING}": str(tmp_path / "no_such.step"), "{EMPTYDIR}": str(empty),
             "{RIM}": str(SAMPLES / "rim.step"), "{BADCFG}": str(badcfg)}
    argv = [subst.get(a, a) for a in argv]
    code, captured, out = _usage(tmp_path, argv, capsys)
    assert code == EXIT_USAGE, (code, captured.err)
    line = one_error_line(captured.err)
    assert re.search(cause, line, flags=re.I), line
    assert not out.exists(), "a usage error must not start converting"
    if case == "bad-config-key":
        assert f"{badcfg}:3:" in line, line  # file and line of the mistake
        assert "wobble" in line


def test_negative_tolerance_names_the_flag_given(tmp_path, capsys):
    """The message names the flag the user typed (--tolerance), not a field name that is
    no flag of this command."""
    code, captured, _ = _usage(tmp_path, ["batch", str(SAMPLES / "rim.step"), "-o", "{OUT}",
                                             "--tolerance", "-1"], capsys)
    assert code == EXIT_USAGE
    line = one_error_line(captured.err)
    assert re.search(r"(^|[\s:'\"])--tolerance\b", line), line
    flags = set(re.findall(r"--[a-z][a-z-]*", line))
    help_text = subprocess.run([sys.executable, "-m", "prep.cli", "batch", "--help"], cwd=REPO,
                               capture_output=True, text=True, timeout=120).stdout
    for flag in flags:
        assert re.search(rf"{re.escape(flag)}\b", help_text), f"{flag} is not a flag of prep batch"


def test_usage_error_exit_code_of_the_process(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "prep.cli", "batch", str(tmp_path / "missing.step"),
                           "-o", str(tmp_path / "out")], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == EXIT_USAGE, proc.stderr
    line = one_error_line(proc.stderr)
    assert "missing.step" in line
    proc = subprocess.run([sys.executable, "-m", "prep.cli"], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == EXIT_USAGE


# --------------------------------------------------------------------------- (d) version


def test_version():
    proc = subprocess.run([sys.executable, "-m", "prep.cli", "--version"], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"prep {__version__}"
    assert re.fullmatch(r"\d+\.\d+\.\d+([.-]?\w+)*", __version__)


def test_version_in_process(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code in (0, None)
    assert capsys.readouterr().out.strip() == f"prep {__version__}"


# --------------------------------------------------------------------------- (e) determinism


def test_jobs_do_not_change_a_byte(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    shutil.copyfile(SAMPLES / "rim.step", src / "rim.step")
    shutil.copyfile(SAMPLES / "patches.igs", src / "patches.igs")
    outs = {}
    for jobs in ("1", "2"):
        out = tmp_path / f"out{jobs}"
        assert main(["batch", str(src), "-o", str(out), "--tolerance", COARSE, "--jobs", jobs, "-q"]) == 0
        outs[jobs] = out
    names = sorted(p.name for p in outs["1"].glob("*.glb"))
    assert names == ["patches.glb", "rim.glb"]
    assert names == sorted(p.name for p in outs["2"].glob("*.glb"))
    for name in names:
        a, b = (outs["1"] / name).read_bytes(), (outs["2"] / name).read_bytes()
        assert a == b, f"{name}: --jobs 1 and --jobs 2 differ"
    # The reports agree on everything but timings and the jobs setting.
    def stable(report_dir):
        r = json.loads((report_dir / "report.json").read_text(encoding="utf-8"))
        r["settings"].pop("jobs")
        r["totals"].pop("seconds"), r["totals"].pop("xatlas_seconds")
        for p in r["parts"]:
            p.pop("seconds"), p.pop("seconds_by_stage")
            p["output"] = Path(p["output"]).name
            for m in p["meshes"]:
                for k in ("sew_seconds", "weld_seconds", "remeasure_seconds"):
                    m["healing"].pop(k)
                m["uv"].pop("seconds"), m["uv"].pop("xatlas_seconds")
            p.pop("xatlas_seconds")
        return r
    assert stable(outs["1"]) == stable(outs["2"])


# --------------------------------------------------------------------------- (f) healing


def test_unsewn_patches_heal_to_their_true_boundary(tmp_path):
    """sample_cad/patches.igs: 9 loose patches. Plain (--no-sew --no-weld) every patch
    edge stays open; healed, only the quilt's outer boundary does, within 2% of the free
    boundary OCCT's sewing reports, and the crack length left is ~0."""
    src = SAMPLES / "patches.igs"
    plain, healed = tmp_path / "plain", tmp_path / "healed"
    assert main(["batch", str(src), "-o", str(plain), "--tolerance", COARSE, "--no-sew", "--no-weld", "-q"]) == 0
    assert main(["batch", str(src), "-o", str(healed), "--tolerance", COARSE, "-q"]) == 0
    (a,), (b,) = read_report(plain)["parts"], read_report(healed)["parts"]
    check_report_schema(read_report(healed))
    h = b["meshes"][0]["healing"]
    assert h["sewn"] and not h["sew_bound_hit"] and b["sew_bound_hit"] is None
    boundary = h["brep_free_length_mm"]
    assert h["brep_free_length_before_mm"] > 3 * boundary  # every unsewn patch edge
    # Plain meshing leaves less open than the unsewn B-rep has free edges: where two
    # patches' edges are discretised alike their nodes coincide and merge.
    assert a["open_edge_length_mm"] > 1.5 * boundary
    assert abs(b["open_edge_length_mm"] - boundary) <= 0.02 * boundary, (b["open_edge_length_mm"], boundary)
    assert b["crack_length_mm"] <= 1e-3 * boundary
    assert b["non_manifold_edges"] == 0
    check_deviation(b)


def test_sewing_face_bound_is_reported(tmp_path):
    """A part over sew_max_faces is meshed unsewn, and the report says which bound hit."""
    cfg = tmp_path / "c.yaml"
    cfg.write_text("healing:\n  sew_max_faces: 3\n", encoding="utf-8")
    out = tmp_path / "out"
    assert main(["batch", str(SAMPLES / "patches.igs"), "-o", str(out), "-c", str(cfg),
                 "--tolerance", COARSE, "-q"]) == 0
    (p,) = read_report(out)["parts"]
    h = p["meshes"][0]["healing"]
    assert h["sew_bound_hit"] and not h["sewn"]
    assert p["sew_bound_hit"] and "max_faces" in p["sew_bound_hit"][0], p["sew_bound_hit"]
    assert h["brep_free_length_mm"] == h["brep_free_length_before_mm"]
    # The summary under the table says so too, one line.
    from prep.report.summary import summary_table

    notes = [ln for ln in summary_table(read_report(out)).splitlines() if ln.startswith("note:")]
    assert notes == ["note: patches.igs: not sewn: face count over max_faces (9 > 3)"], notes


def test_closed_parts_weld_closed_with_hard_edges(tmp_path):
    """The rim is a closed solid: 0 open, 0 non-manifold edges after healing, nothing
    moved, and its sharp edges keep split normals (crease splits > 0)."""
    out = tmp_path / "out"
    assert main(["batch", str(SAMPLES / "rim.step"), "-o", str(out), "--tolerance", COARSE, "-q"]) == 0
    (p,) = read_report(out)["parts"]
    assert p["open_edges"] == 0 and p["non_manifold_edges"] == 0
    h = p["meshes"][0]["healing"]
    assert h["sew_skipped"] == "no free edges" and not h["sew_bound_hit"]
    assert h["crease_splits"] > 0 and h["flipped_triangles"] == 0
    assert h["max_moved_mm"] <= 1e-6


# --------------------------------------------------------------------------- (g) UVs and tangents


def _primitives(path):
    doc, _ = read_glb(path)
    return [p for m in doc.get("meshes", []) for p in m["primitives"]]


def test_materials_decide_texcoords_and_tangents(tmp_path, validator):
    """A part whose material needs a tangent frame gets TANGENT (brushed aluminium: the
    surface u direction, and no TEXCOORD_0: its NDF is indexed by the half vector), one
    whose material samples a texture by UV gets both (metallic paint: MikkTSpace from the
    atlas); a part without such a material gets neither. The frames meet glTF's definition within 1e-3, and the
    report gives the xatlas time and the fallbacks."""
    cfg = tmp_path / "c.yaml"
    cfg.write_text(
        "overrides:\n"
        "  - match: rim*\n    material: brushed_aluminium\n"
        "  - match: body*\n    material: metallic_paint\n", encoding="utf-8")
    out = tmp_path / "out"
    srcs = [str(SAMPLES / n) for n in ("rim.step", "body_panel.step", "patches.igs")]
    assert main(["batch", *srcs, "-o", str(out), "-c", str(cfg), "--tolerance", COARSE, "-q"]) == 0
    report = read_report(out)
    check_report_schema(report)
    by = {Path(p["source"]).name: p for p in report["parts"]}
    expect = {"rim.step": "surface_u", "body_panel.step": "atlas", "patches.igs": None}
    texcoord = {"rim.step": False, "body_panel.step": True, "patches.igs": False}
    for name, source in expect.items():
        p = by[name]
        (m,) = p["meshes"]
        assert m["uv"]["tangent_source"] == source, (name, m["uv"])
        prims = _primitives(p["output"])
        for prim in prims:
            assert ("TANGENT" in prim["attributes"]) == (source is not None), name
            assert ("TEXCOORD_0" in prim["attributes"]) == texcoord[name], name
        if source is None:
            assert p["bytes"]["TANGENT"] == p["bytes"]["TEXCOORD_0"] == 0
            continue
        errs = m["uv"]["frame_errors"]
        assert errs["finite"] and errs["count"] == m["uv"]["vertices_after"], (name, errs)
        assert max(errs["max_length_error"], errs["max_normal_dot"], errs["max_w_error"]) <= 1e-3, (name, errs)
        assert m["uv"]["mode_used"] in (("atlas", "surface") if texcoord[name] else (None,)), m["uv"]
        assert not m["uv"]["fallback"], m["uv"]
        assert p["uv_fallbacks"] == 0 and p["xatlas_seconds"] >= 0
    assert by["body_panel.step"]["xatlas_seconds"] > 0  # paint: atlas mode by default
    reports = validator([by[n]["output"] for n in expect])
    for path, r in reports.items():
        assert r["numErrors"] == 0 and r["numWarnings"] == 0, (path, r["messages"][:5])
