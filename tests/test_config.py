"""Tests for prep.config: the settings table, Settings, YAML files and command-line flags,
validated before any work.

In:  real YAML files written into tmp_path (and the shipped configs/*.yaml).
Out: Settings / Job objects, or ConfigError messages checked piece by piece: the file, the
     1-based line, the key path and the cause, all on one line.
Units: mm and degrees, as in the config files.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # lets `pytest tests/test_config.py` run from anywhere
    sys.path.insert(0, str(REPO))

from prep.config import table  # noqa: E402
from prep.config.cli_flags import apply_cli  # noqa: E402
from prep.config.settings import Override, Settings  # noqa: E402
from prep.config.table import MESH_ALGOS  # noqa: E402
from prep.config.yaml_file import Job, expand_inputs, load_job, load_settings  # noqa: E402
from prep.errors import ConfigError, TessellationError  # noqa: E402


def write(tmp_path: Path, text: str, name: str = "job.yaml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text).lstrip("\n"), encoding="utf-8")
    return p


@pytest.fixture
def cad_dir(tmp_path: Path) -> Path:
    d = tmp_path / "cad"
    d.mkdir()
    (d / "a.step").write_text("x")
    (d / "b.igs").write_text("x")
    return d


def job_text(body: str) -> str:
    """A valid job file's head (lines 1-2) followed by body, so body starts at line 3."""
    return "inputs: [cad]\noutput: out\n" + textwrap.dedent(body).lstrip("\n")


def error(loader, path: Path, **kw) -> str:
    with pytest.raises(ConfigError) as info:
        loader(path, **kw)
    msg = str(info.value)
    assert "\n" not in msg
    return msg


# --------------------------------------------------------------------------- bad files

@pytest.mark.parametrize("body, line, message", [
    ("tessellation:\n  angle_deg: 120\n", 4, "tessellation.angle_deg: 120 is out of range (0, 90]"),
    ("tessellation:\n  angle_deg: 0\n", 4, "tessellation.angle_deg: 0 is out of range (0, 90]"),
    ("tessellation:\n  angle_deg: -5.5\n", 4, "tessellation.angle_deg: -5.5 is out of range (0, 90]"),
    ("tessellation:\n  angle_interior_deg: 200\n", 4,
     "tessellation.angle_interior_deg: 200 is out of range (0, 180]"),
    ("tessellation:\n  chord_tolerance_mm: 0\n", 4,
     "tessellation.chord_tolerance_mm: 0 is out of range (0, inf)"),
    ("tessellation:\n  chord_tolerance_mm: -0.1\n", 4,
     "tessellation.chord_tolerance_mm: -0.1 is out of range (0, inf)"),
    ("tessellation:\n  chord_tolerance_mm: .nan\n", 4,
     "tessellation.chord_tolerance_mm: nan is out of range (0, inf)"),
    ("tessellation:\n  chord_tolerance_rel: 1.5\n", 4,
     "tessellation.chord_tolerance_rel: 1.5 is out of range (0, 1)"),
    ("tessellation:\n  max_edge_length_mm: 0\n", 4,
     "tessellation.max_edge_length_mm: 0 is out of range (0, inf)"),
    ("tessellation:\n  max_triangles: 0\n", 4, "tessellation.max_triangles: 0 is out of range [1, inf)"),
    ("tessellation:\n  max_seconds: 0\n", 4, "tessellation.max_seconds: 0 is out of range (0, inf)"),
    ("jobs: 0\n", 3, "jobs: 0 is out of range [1, inf)"),
    # bool is not a number, a number is not a bool, a string is not a number
    ("tessellation:\n  angle_deg: true\n", 4, "tessellation.angle_deg: expected a number, got true (a boolean)"),
    ("jobs: true\n", 3, "jobs: expected an integer, got true (a boolean)"),
    ("tessellation:\n  guarantee: 1\n", 4, "tessellation.guarantee: expected true or false, got 1"),
    ("validate_gltf: 'no'\n", 3, "validate_gltf: expected true or false, got the string 'no'"),
    ("tessellation:\n  chord_tolerance_mm: '0.1'\n", 4,
     "tessellation.chord_tolerance_mm: expected a number, got the string '0.1'"),
    ("tessellation:\n  max_triangles: 5.0e+6\n", 4,
     "tessellation.max_triangles: expected an integer, got 5000000.0"),
    ("tessellation:\n  max_triangles: 5e6\n", 4,
     "tessellation.max_triangles: expected an integer, got 5e6 (write the digits out, e.g. 5_000_000)"),
    ("tessellation:\n  max_triangles: 5_000_000\n  angle_deg: [20]\n", 5,
     "tessellation.angle_deg: expected a number, got a list"),
    ("tessellation:\n  angle_deg: [20]\n", 4, "tessellation.angle_deg: expected a number, got a list"),
    ("tessellation:\n  chord_tolerance_mm: null\n", 4,
     "tessellation.chord_tolerance_mm: expected a number, got null"),
    ("tessellation: 0.1\n", 3, "tessellation: expected a mapping, got 0.1"),
    ("tessellation:\n  mesh_algo: delabela\n", 4,
     "tessellation.mesh_algo: 'delabela' is not a mesher; use 'delabella' or 'watson' "
     "(did you mean 'delabella'?)"),
    ("material: 3\n", 3, "material: expected a preset name or null, got 3"),
    ("name_codepage: klingon\n", 3, "name_codepage: 'klingon' is not a known text codec"),
    ("name_codepage: base64\n", 3, "name_codepage: 'base64' is not a known text codec"),
    ("name_codepage: 1252\n", 3, "name_codepage: expected a codec name, got 1252 (write 'cp1252')"),
])
def test_bad_value_names_file_line_and_key(tmp_path, cad_dir, body, line, message):
    p = write(tmp_path, job_text(body))
    msg = error(load_job, p)
    assert msg.startswith(f"{p}:{line}: {message}"), msg


def test_error_text_matches_the_documented_example(tmp_path, cad_dir):
    p = write(tmp_path, job_text("""
        profile: review
        profiles:
          review: {chord_tolerance_mm: 0.1}
        tessellation:
          max_triangles: 5000000
          angle_deg: 120
        """))
    with pytest.raises(ConfigError) as info:
        load_job(p)
    assert str(info.value) == f"{p}:8: tessellation.angle_deg: 120 is out of range (0, 90]"
    err = info.value
    assert (err.path, err.line, err.key) == (str(p), 8, "tessellation.angle_deg")


@pytest.mark.parametrize("body, line, message", [
    ("tessellation:\n  chord_tolerence_mm: 0.1\n", 4,
     "tessellation: unknown key 'chord_tolerence_mm' (did you mean 'chord_tolerance_mm'?)"),
    ("jbos: 2\n", 3, "unknown key 'jbos' (did you mean 'jobs'?)"),
    ("zzz: 2\n", 3, "unknown key 'zzz' (known keys: inputs, output, materials, tessellation"),
    ("angle_deg: 20\n", 3, "'angle_deg' goes under 'tessellation:' (or in a profile)"),
    ("tessellation:\n  jobs: 2\n", 4, "tessellation: 'jobs' is a top-level key, not a tessellation one"),
    ("profiles:\n  draft:\n    angle_dge: 30\n", 5,
     "profiles.draft: unknown key 'angle_dge' (did you mean 'angle_deg'?)"),
    ("overrides:\n  - match: rim*\n    chord_tol_mm: 0.05\n", 5,
     "overrides[0]: unknown key 'chord_tol_mm' (did you mean 'chord_tolerance_mm'?)"),
    ("overrides:\n  - match: rim*\n    mesh_algo: watson\n", 5,
     "overrides[0]: 'mesh_algo' cannot be overridden per part"),
])
def test_unknown_keys_at_every_level(tmp_path, cad_dir, body, line, message):
    p = write(tmp_path, job_text(body))
    msg = error(load_job, p)
    assert msg.startswith(f"{p}:{line}: {message}"), msg


def test_both_tolerances_in_one_mapping_points_at_the_second(tmp_path, cad_dir):
    p = write(tmp_path, job_text("""
        tessellation:
          chord_tolerance_mm: 0.1
          angle_deg: 20
          chord_tolerance_rel: 0.001
        """))
    assert error(load_job, p) == (
        f"{p}:6: tessellation.chord_tolerance_rel: cannot be given together with "
        "chord_tolerance_mm (line 4); give one chord tolerance")


def test_both_tolerances_in_an_override(tmp_path, cad_dir):
    p = write(tmp_path, job_text("""
        overrides:
          - match: rim*
            chord_tolerance_rel: 0.001
            chord_tolerance_mm: 0.05
        """))
    assert error(load_job, p).startswith(
        f"{p}:6: overrides[0].chord_tolerance_mm: cannot be given together with chord_tolerance_rel (line 5)")


def test_duplicate_key(tmp_path, cad_dir):
    p = write(tmp_path, job_text("""
        tessellation:
          angle_deg: 20
          angle_deg: 30
        """))
    assert error(load_job, p) == f"{p}:5: tessellation.angle_deg: duplicate key (first given on line 4)"


def test_non_string_key(tmp_path, cad_dir):
    p = write(tmp_path, job_text("""
        profiles:
          yes: {angle_deg: 30}
        """))
    assert error(load_job, p) == f"{p}:4: profiles: keys must be strings, got true (a boolean) (quote it)"


@pytest.mark.parametrize("body, line, message", [
    ("overrides:\n  - chord_tolerance_mm: 0.05\n", 4, "overrides[0]: missing 'match'"),
    ("overrides:\n  - match: rim*\n", 4, "overrides[0]: sets nothing"),
    ("overrides:\n  match: rim*\n", 4, "overrides: expected a list of overrides, got a mapping"),
    ("overrides:\n  - match: rim*\n    angle_deg: 10\n  - match: 7\n    angle_deg: 10\n", 6,
     "overrides[1].match: expected a part-name glob, got 7"),
    ("overrides:\n  - match: [rim*, '']\n    angle_deg: 10\n", 4,
     "overrides[0].match[1]: expected a part-name glob, got the string ''"),
    ("overrides:\n  - match: rim*\n    angle_deg: 10\n  - match: body*\n    angle_deg: 100\n", 7,
     "overrides[1].angle_deg: 100 is out of range (0, 90]"),
    ("overrides: [rim*]\n", 3, "overrides[0]: expected a mapping (match: glob"),
])
def test_bad_overrides(tmp_path, cad_dir, body, line, message):
    p = write(tmp_path, job_text(body))
    msg = error(load_job, p)
    assert msg.startswith(f"{p}:{line}: {message}"), msg


def test_profile_errors(tmp_path, cad_dir):
    text = job_text("""
        profile: fnal
        profiles:
          draft: {chord_tolerance_mm: 0.5}
          final: {chord_tolerance_mm: 0.02}
        """)
    p = write(tmp_path, text)
    assert error(load_job, p) == (
        f"{p}:3: profile: no profile 'fnal' (did you mean 'final'?); known: draft, final")
    p = write(tmp_path, text.replace("fnal", "draft"))
    assert error(load_job, p, profile="review") == (
        f"{p}:4: profiles: no profile 'review'; known: draft, final (asked for by the caller)")
    p = write(tmp_path, job_text("jobs: 1\n"))
    assert error(load_job, p, profile="draft") == (
        f"{p}: no profile 'draft': the file defines no profiles (asked for by the caller)")
    p = write(tmp_path, job_text("profile: 3\nprofiles: {}\n"))
    assert error(load_job, p) == f"{p}:3: profile: expected a profile name or null, got 3"


def test_every_profile_is_checked_not_only_the_chosen_one(tmp_path, cad_dir):
    p = write(tmp_path, job_text("""
        profile: review
        profiles:
          review: {angle_deg: 20}
          final:
            angle_deg: 95
        """))
    assert error(load_job, p) == f"{p}:7: profiles.final.angle_deg: 95 is out of range (0, 90]"


@pytest.mark.parametrize("text, message", [
    ("inputs: [cad\noutput: out\n", ":2: invalid YAML: "),
    ("inputs: [cad]\n  output: out\n",
     ":2: invalid YAML: expected <block end>, but found '<block mapping start>' (column 3; "
     "while parsing a block mapping from line 1)"),
    ("inputs: [cad]\noutput: out: x\n", ":2: invalid YAML: mapping values are not allowed here (column 12)"),
    ("inputs: [cad]\noutput: out\ntessellation: {angle_deg: 20\n", ":4: invalid YAML: "),
    ("a: 1\n---\nb: 2\n", ":2: invalid YAML: expected a single document in the stream, but found "
     "another document (column 1)"),
    ("inputs: [cad]\n\tjobs: 2\n", ":2: invalid YAML: "),
    ("jobs: 1\nmaterial: \x07\n", ":2: invalid YAML: control character U+0007 is not allowed"),
])
def test_malformed_yaml_names_file_and_line(tmp_path, cad_dir, text, message):
    p = tmp_path / "bad.yaml"
    p.write_text(text, encoding="utf-8")
    msg = error(load_job, p)
    assert msg.startswith(f"{p}{message}"), msg


def test_not_utf8(tmp_path):
    p = tmp_path / "latin.yaml"
    p.write_bytes(b"jobs: 1\nmaterial: M\xe4rklin\n")
    assert error(load_settings, p) == f"{p}:2: not UTF-8 text (byte 0xe4)"


@pytest.mark.parametrize("text, message", [
    ("", "the config file is empty"),
    ("# only a comment\n\n", "the config file is empty"),
    ("- a\n- b\n", "1: expected a mapping of settings at the top level, got a list"),
    ("just text\n", "1: expected a mapping of settings at the top level, got the string 'just text'"),
])
def test_empty_and_non_mapping_files(tmp_path, text, message):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    for loader in (load_job, load_settings):
        msg = error(loader, p)
        assert msg.startswith(f"{p}:{message}" if message[0].isdigit() else f"{p}: {message}"), msg


def test_missing_file_and_directory(tmp_path):
    missing = tmp_path / "nope.yaml"
    assert error(load_job, missing) == f"{missing}: no such config file"
    assert error(load_settings, tmp_path) == f"{tmp_path}: is a directory, not a YAML config file"


def test_no_arbitrary_tags(tmp_path, cad_dir):
    marker = tmp_path / "pwned"
    p = write(tmp_path, job_text(f"material: !!python/object/apply:os.system ['touch {marker}']\n"))
    msg = error(load_job, p)
    assert msg.startswith(f"{p}:3: material: unsupported YAML tag 'tag:yaml.org,2002:python/object/apply:os.system'")
    p = write(tmp_path, job_text("material: !!python/name:os.system\n"))
    assert error(load_job, p).startswith(f"{p}:3: material: unsupported YAML tag")
    p = write(tmp_path, job_text("material: !custom paint\n"))
    assert error(load_job, p).startswith(f"{p}:3: material: unsupported YAML tag '!custom'")
    p = write(tmp_path, job_text("profiles: !!set {a, b}\n"))
    assert error(load_job, p).startswith(f"{p}:3: profiles: unsupported YAML tag 'tag:yaml.org,2002:set'")
    assert not marker.exists()


def test_job_paths(tmp_path, cad_dir):
    p = write(tmp_path, "inputs: ../sample_cad\noutput: out\n")
    assert error(load_job, p) == f"{p}:1: inputs: expected a list of paths, got the string '../sample_cad'"
    p = write(tmp_path, "inputs: []\noutput: out\n")
    assert error(load_job, p).startswith(f"{p}:1: inputs: the list is empty")
    p = write(tmp_path, "inputs:\n  - cad\n  - nothing_here\noutput: out\n")
    assert error(load_job, p) == (
        f"{p}:3: inputs[1]: 'nothing_here' does not exist (resolved to {tmp_path / 'nothing_here'})")
    p = write(tmp_path, "inputs: ['cad/*.stl']\noutput: out\n")
    assert error(load_job, p).startswith(f"{p}:1: inputs[0]: 'cad/*.stl' matches nothing")
    p = write(tmp_path, "inputs: [cad]\noutput: cad/a.step\n")
    assert error(load_job, p) == f"{p}:2: output: {cad_dir / 'a.step'} exists and is not a directory"
    p = write(tmp_path, "inputs: [cad]\noutput: [out]\n")
    assert error(load_job, p) == f"{p}:2: output: expected a path, got a list"
    p = write(tmp_path, "inputs: [cad]\n")
    assert error(load_job, p) == f"{p}: missing 'output' (a job file names its inputs and its output)"


def test_settings_file_refuses_job_keys(tmp_path):
    p = write(tmp_path, "tessellation: {angle_deg: 20}\ninputs: [x]\n", "s.yaml")
    assert error(load_settings, p) == (
        f"{p}:2: 'inputs' belongs in a job file (load_job); this file is read as settings only")


# --------------------------------------------------------------------------- good files

def test_paths_resolve_relative_to_the_yaml_file(tmp_path, cad_dir, monkeypatch):
    sub = tmp_path / "configs"
    sub.mkdir()
    p = write(sub, """
        inputs: [../cad, '../cad/*.step', ../cad/b.igs]
        output: ../out
        """)
    monkeypatch.chdir(cad_dir)  # the working directory must not matter
    job = load_job(os.path.relpath(p))
    assert job.inputs == (str(cad_dir), str(cad_dir / "*.step"), str(cad_dir / "b.igs"))
    assert job.output == str(tmp_path / "out")
    assert job.source == os.path.relpath(p)
    assert job.profile is None and job.settings == Settings()
    assert expand_inputs(job.inputs) == [str(cad_dir), str(cad_dir / "a.step"), str(cad_dir / "b.igs")]


def test_precedence_defaults_tessellation_profile_cli(tmp_path, cad_dir):
    p = write(tmp_path, job_text("""
        profile: review
        profiles:
          review: {angle_deg: 25, jobs: 3}
          final: {chord_tolerance_rel: 0.0005, angle_deg: 10}
        tessellation:
          chord_tolerance_mm: 0.2
          angle_deg: 30
          max_seconds: 60
        jobs: 2
        material: brushed_aluminium
        """))
    s = load_job(p).settings
    t = s.tessellation
    assert (t.chord_tolerance_mm, t.angle_deg, t.max_seconds, s.jobs.jobs) == (0.2, 25.0, 60.0, 3)
    assert (t.max_triangles, t.guarantee, s.materials.material) == (5_000_000, True, "brushed_aluminium")
    assert isinstance(t.max_seconds, float)

    final = load_job(p, profile="final")
    assert final.profile == "final"
    s = final.settings
    t = s.tessellation
    assert (t.chord_tolerance_mm, t.chord_tolerance_rel, t.angle_deg, s.jobs.jobs) == (None, 0.0005, 10.0, 2)

    s = apply_cli(s, chord_tolerance_mm=0.05, angle_deg=None, jobs=4)
    t = s.tessellation
    assert (t.chord_tolerance_mm, t.chord_tolerance_rel, t.angle_deg, s.jobs.jobs) == (0.05, None, 10.0, 4)
    s = apply_cli(s, chord_tolerance_rel=0.001)
    assert (s.tessellation.chord_tolerance_mm, s.tessellation.chord_tolerance_rel) == (None, 0.001)


def test_yaml_1_2_numbers_and_merge_keys(tmp_path, cad_dir):
    p = write(tmp_path, job_text("""
        profile: final
        profiles:
          review: &review {angle_deg: 20, max_seconds: 1e+2}
          final:
            <<: *review
            chord_tolerance_rel: 1e-4
        tessellation:
          chord_tolerance_mm: 0.1
          max_edge_length_mm: 5E1
        """))
    s = load_job(p).settings
    t = s.tessellation
    assert (t.chord_tolerance_mm, t.chord_tolerance_rel, t.angle_deg) == (None, 1e-4, 20.0)
    assert (t.max_seconds, t.max_edge_length_mm) == (100.0, 50.0)
    # A merged tolerance gives way to the other kind set explicitly, not an error.
    p = write(tmp_path, job_text("""
        profiles:
          a: &a {chord_tolerance_mm: 0.1}
          b: {<<: *a, chord_tolerance_rel: 0.01}
        """))
    assert load_job(p, profile="b").settings.tessellation.chord_tolerance_rel == 0.01


def test_null_overrides_and_material(tmp_path, cad_dir):
    p = write(tmp_path, job_text("overrides: null\nmaterial: null\nprofile: null\n"))
    s = load_job(p).settings
    assert s.overrides == () and s.materials.material is None


def test_codepage_is_canonical(tmp_path):
    p = write(tmp_path, "name_codepage: latin-1\n", "s.yaml")
    assert load_settings(p).output.name_codepage == "iso8859-1"
    assert load_settings(p).key() == Settings.from_options(name_codepage="ISO-8859-1").key()
    assert Settings.from_options(name_codepage="cp1251").output.name_codepage == "cp1251"


# --------------------------------------------------------------------------- overrides

def test_for_part_case_insensitive_first_match_wins(tmp_path, cad_dir):
    p = write(tmp_path, job_text("""
        tessellation: {chord_tolerance_mm: 0.1, max_edge_length_mm: 50}
        overrides:
          - match: [rim*, felge*]
            chord_tolerance_mm: 0.05
          - match: "*_FL"
            chord_tolerance_mm: 0.01
            angle_deg: 5
          - match: body?
            chord_tolerance_rel: 0.001
            max_edge_length_mm: null
        """))
    s = load_job(p).settings
    assert [o.match for o in s.overrides] == ["rim*", "felge*", "*_FL", "body?"]
    rim = s.for_part("RIM_FL")  # also matches *_FL, but rim* comes first
    assert (rim.tessellation.chord_tolerance_mm, rim.tessellation.angle_deg, rim.overrides) == (0.05, 20.0, ())
    assert s.for_part("Felge_vorne").tessellation.chord_tolerance_mm == 0.05
    assert s.for_part("tyre_fl").tessellation.chord_tolerance_mm == 0.01
    assert s.for_part("tyre_fl").tessellation.angle_deg == 5.0
    body = s.for_part("Body1")
    t = body.tessellation
    assert (t.chord_tolerance_mm, t.chord_tolerance_rel, t.max_edge_length_mm) == (None, 0.001, None)
    assert s.for_part("body").tessellation.chord_tolerance_mm == 0.1  # ? needs one character
    assert s.for_part("front_rim") == dataclasses.replace(s, overrides=())
    # Resolved settings depend only on what applies to the part.
    assert s.for_part("rim").key() == s.for_part("felge").key()
    assert s.for_part("rim").key() != s.for_part("tyre_fl").key()


def test_profile_overrides_replace_the_top_level_list(tmp_path, cad_dir):
    p = write(tmp_path, job_text("""
        profiles:
          final:
            overrides: [{match: rim*, chord_tolerance_mm: 0.01}]
        overrides:
          - {match: rim*, chord_tolerance_mm: 0.05}
          - {match: body*, chord_tolerance_mm: 0.2}
        """))
    assert load_job(p).settings.for_part("rim").tessellation.chord_tolerance_mm == 0.05
    final = load_job(p, profile="final").settings
    assert final.for_part("rim").tessellation.chord_tolerance_mm == 0.01
    assert final.for_part("body").tessellation.chord_tolerance_mm == 0.1


def test_cli_flag_wins_over_overrides_for_its_fields():
    s = Settings.from_options(overrides=(Override("rim*", (("chord_tolerance_mm", 0.05), ("angle_deg", 10))),
                                         Override("body*", (("chord_tolerance_rel", 0.001),))))
    cli = apply_cli(s, chord_tolerance_mm=0.2)
    assert cli.overrides == (Override("rim*", (("angle_deg", 10.0),)),)
    rim = cli.for_part("rim").tessellation
    assert (rim.chord_tolerance_mm, rim.angle_deg) == (0.2, 10.0)
    assert cli.for_part("body").tessellation.chord_tolerance_mm == 0.2
    assert apply_cli(s) is s and apply_cli(s, jobs=None) is s


def test_apply_cli_validates_like_yaml():
    s = Settings()
    with pytest.raises(ConfigError) as info:
        apply_cli(s, angle_deg=120)
    assert str(info.value) == "--angle: 120 is out of range (0, 90]"
    with pytest.raises(ConfigError, match=r"^--jobs: 0 is out of range \[1, inf\)$"):
        apply_cli(s, jobs=0)
    with pytest.raises(ConfigError, match="^mesh_algo: 'fast' is not a mesher"):  # no flag sets it
        apply_cli(s, mesh_algo="fast")
    with pytest.raises(ConfigError, match="^--max-triangles: expected an integer, got true"):
        apply_cli(s, max_triangles=True)
    with pytest.raises(ConfigError, match="^--tolerance and --tolerance-rel: give only one$"):
        apply_cli(s, chord_tolerance_mm=0.1, chord_tolerance_rel=0.001)
    with pytest.raises(TypeError):
        apply_cli(s, tolerance=0.1)
    with pytest.raises(TypeError):
        apply_cli(s, overrides=())
    assert apply_cli(s, name_codepage="latin1", guarantee=False).output.name_codepage == "iso8859-1"


def test_settings_check_themselves():
    with pytest.raises(ConfigError, match="give only one of chord_tolerance_mm and chord_tolerance_rel"):
        Settings.from_options(chord_tolerance_mm=0.1, chord_tolerance_rel=0.001)
    with pytest.raises(ConfigError, match="no chord tolerance"):
        Settings.from_options(chord_tolerance_mm=None)
    # One tolerance clears the other, as in YAML and on the command line.
    rel = Settings.from_options(chord_tolerance_rel=0.001)
    assert (rel.tessellation.chord_tolerance_mm, rel.tessellation.chord_tolerance_rel) == (None, 0.001)
    assert rel.with_options(chord_tolerance_mm=0.2).tessellation.chord_tolerance_rel is None
    with pytest.raises(ConfigError, match=r"^angle_deg: 91 is out of range \(0, 90\]$"):
        Settings.from_options(angle_deg=91)
    with pytest.raises(ConfigError, match="override 'rim': cannot set 'mesh_algo'"):
        Override("rim", (("mesh_algo", "watson"),))
    both = Settings.from_options(chord_tolerance_mm=None, chord_tolerance_rel=0.001)
    assert both.tessellation.chord_tolerance_rel == 0.001
    assert Settings.from_options(max_seconds=300, angle_deg=20) == Settings()


# --------------------------------------------------------------------------- mesh settings

def test_mesh_settings_resolve_relative_tolerance():
    s = Settings.from_options(chord_tolerance_rel=0.001, angle_deg=12, max_edge_length_mm=40,
                              guarantee=False, max_triangles=1000, max_seconds=9, mesh_algo="watson")
    m = s.mesh_settings(4000.0)
    assert m.chord_tolerance_mm == pytest.approx(4.0)
    assert (m.angle_deg, m.max_edge_length_mm, m.guarantee) == (12.0, 40.0, False)
    assert (m.max_triangles, m.max_seconds, m.algo) == (1000, 9.0, "watson")
    for diag in (0.0, -1.0, float("nan")):
        with pytest.raises(TessellationError, match="part has zero size"):
            s.mesh_settings(diag)
    # An absolute tolerance needs no size, so a degenerate part is the mesher's business.
    assert Settings().mesh_settings(0.0).chord_tolerance_mm == 0.1


def test_mesh_algos_are_the_tessellators():
    pytest.importorskip("OCP")
    from prep.kernel import tessellate
    assert set(MESH_ALGOS) == set(tessellate._ALGOS)


# --------------------------------------------------------------------------- key

def test_key_is_stable_across_processes():
    s = Settings.from_options(chord_tolerance_rel=0.001, material="metallic_paint",
                              overrides=(Override("rim*", (("chord_tolerance_mm", 0.05),)),))
    code = ("from prep.config.settings import Settings, Override; print(Settings.from_options("
            "chord_tolerance_rel=0.001, material='metallic_paint', "
            "overrides=(Override('rim*', (('chord_tolerance_mm', 0.05),)),)).key())")
    keys = set()
    for seed in ("0", "12345"):
        out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                             env={**os.environ, "PYTHONHASHSEED": seed}, check=True)
        keys.add(out.stdout.strip())
    assert keys == {s.key()}
    assert len(s.key()) == 64 and int(s.key(), 16) >= 0


def test_key_changes_with_what_is_written():
    opt = Settings.from_options
    base = Settings()
    assert base.key() == Settings().key()
    assert base.key() == opt(max_seconds=300, angle_deg=20).key()  # int and float alike
    # Every run-only key (parallelism, the executor, the cache, the validator, previews)
    # writes the same bytes: each set away from its default leaves the key alone.
    changed = {"jobs": 8, "part_timeout_s": 5, "executor": "dask", "scheduler": "tcp://h:1",
               "memory_limit_mb": 2000, "cache": False, "validate_gltf": True, "preview_images": True,
               "preview_width": 32, "preview_height": 32, "preview_stereo": True, "stereo_ipd_mm": 70.0,
               "stereo_convergence_mm": 3000.0, "report_html": False}
    assert set(changed) == {s.key for s in table.TABLE if s.run_only}
    assert base.key() == opt(**changed).key()
    variants = [opt(chord_tolerance_mm=0.1000001), opt(angle_deg=21), opt(chord_tolerance_rel=0.1),
                opt(max_edge_length_mm=10), opt(guarantee=False), opt(max_triangles=10), opt(max_seconds=1),
                opt(mesh_algo="watson"), opt(material="chrome"), opt(name_codepage="cp1252"),
                # accepting partly transferred files changes what counts as a failure
                opt(allow_partial=True),
                opt(overrides=(Override("rim*", (("angle_deg", 10),)),)),
                opt(overrides=(Override("rim*", (("angle_deg", 10),)), Override("r*", (("angle_deg", 5),)))),
                opt(overrides=(Override("r*", (("angle_deg", 5),)), Override("rim*", (("angle_deg", 10),))))]
    keys = {v.key() for v in variants} | {base.key()}
    assert len(keys) == len(variants) + 1


# --------------------------------------------------------------------------- shipped files

def test_shipped_nightly_config():
    job = load_job(REPO / "configs" / "nightly.yaml")
    assert isinstance(job, Job)
    assert job.inputs == (str(REPO / "sample_cad"),)
    assert Path(job.inputs[0]).is_dir()
    assert job.output == str(REPO / "out")
    assert job.profile == "review"
    s = job.settings
    t, o, j = s.tessellation, s.output, s.jobs
    assert (t.chord_tolerance_mm, t.angle_deg, j.jobs, t.guarantee, t.mesh_algo) == (0.1, 20.0, 1, True, "delabella")
    assert (t.max_triangles, t.max_seconds, o.validate_gltf, s.materials.material) == (5_000_000, 300.0, True, None)
    assert (o.lods, o.preview_images, o.report_html, j.cache, j.executor) == ((0.5, 0.1), True, True, True, "local")
    assert j.allow_partial is False
    for name in ("rim", "Rim_FL", "felge_hinten", "Wheel_1"):
        assert s.for_part(name).tessellation.chord_tolerance_mm == 0.05, name
    for name in ("body", "body_panel", "Karosserie", "Lackteil", "paint_shop"):
        assert s.for_part(name).tessellation.chord_tolerance_mm == 0.2, name
        assert s.for_part(name).tessellation.max_edge_length_mm is None
    assert s.for_part("tyre").tessellation.chord_tolerance_mm == 0.1

    tols = {p: load_job(REPO / "configs" / "nightly.yaml", profile=p).settings
            for p in ("draft", "review", "final")}
    assert [(t.tessellation.chord_tolerance_mm, t.tessellation.angle_deg) for t in tols.values()] == \
        [(0.5, 30.0), (0.1, 20.0), (0.02, 10.0)]
    for t in tols.values():  # rims are meshed tighter than the rest in every profile
        assert t.for_part("rim").tessellation.chord_tolerance_mm < t.tessellation.chord_tolerance_mm


def test_shipped_draft_settings():
    s = load_settings(REPO / "configs" / "draft.yaml")
    t = s.tessellation
    assert (t.chord_tolerance_mm, t.chord_tolerance_rel, t.guarantee) == (None, 1e-3, False)
    assert load_settings(REPO / "configs" / "draft.yaml", profile="checked").tessellation.guarantee is True


# --------------------------------------------------------------------------- healing keys

def test_healing_section_and_overrides(tmp_path, cad_dir):
    p = write(tmp_path, job_text("""
        healing:
          sew: false
          sewing_tolerance_mm: 1e-2
          sew_max_faces: 500
          sew_max_seconds: 30
          weld: true
          crease_deg: 45
        overrides:
          - match: "quilt*"
            sew: true
            sewing_tolerance_mm: 0.05
            crease_deg: 20
        """))
    s = load_job(p).settings
    h = s.healing
    assert (h.sew, h.sewing_tolerance_mm, h.sew_max_faces, h.sew_max_seconds, h.weld, h.crease_deg) == \
        (False, 0.01, 500, 30.0, True, 45.0)
    q = s.for_part("Quilt_7")
    h = q.healing
    assert (h.sew, h.sewing_tolerance_mm, h.crease_deg, h.sew_max_faces) == (True, 0.05, 20.0, 500)
    assert s.for_part("other").healing.sewing_tolerance_mm == 0.01
    assert Settings().healing.sew and Settings().healing.weld and Settings().healing.sewing_tolerance_mm is None


@pytest.mark.parametrize("body, line, message", [
    ("healing:\n  crease_deg: 200\n", 4, "healing.crease_deg: 200 is out of range [0, 180]"),
    ("healing:\n  sewing_tolerance_mm: 0\n", 4, "healing.sewing_tolerance_mm: 0 is out of range (0, inf)"),
    ("healing:\n  sew: yes please\n", 4, "healing.sew: expected true or false"),
    ("healing:\n  sew_max_faces: 0\n", 4, "healing.sew_max_faces: 0 is out of range [1, inf)"),
    ("healing:\n  sew_max_faces: 2e4\n", 4, "healing.sew_max_faces: expected an integer, got 2e4 (write the digits out"),
    ("tessellation:\n  crease_deg: 30\n", 4, "goes under 'healing:'"),
    ("crease_deg: 30\n", 3, "goes under 'healing:'"),
    ("healing:\n  angle_deg: 30\n", 4, "goes under 'tessellation:'"),
    ("healing:\n  jobs: 2\n", 4, "is a top-level key, not a healing one"),
    ("overrides:\n  - match: a*\n    sew_max_seconds: 3\n", 5, "sew_max_seconds"),
    ("uv:\n  uv_mode: cubic\n", 4, "uv.uv_mode: 'cubic' is not a UV mode"),
    ("uv:\n  tangent_source: z\n", 4, "uv.tangent_source: 'z' is not a tangent source"),
    ("uv:\n  mm_per_repeat: 0\n", 4, "uv.mm_per_repeat: 0 is out of range (0, inf)"),
    ("uv:\n  atlas_resolution: 8\n", 4, "uv.atlas_resolution: 8 is out of range [16, inf)"),
    ("mm_per_repeat: 10\n", 3, "goes under 'uv:'"),
    ("uv:\n  crease_deg: 10\n", 4, "goes under 'healing:'"),
    ("uv:\n  material: metallic_paint\n", 4, "is a top-level key, not a uv one"),
    ("overrides:\n  - match: a*\n    mm_per_repeat: 3\n", 5, "mm_per_repeat"),
])
def test_bad_healing_and_uv_values(tmp_path, cad_dir, body, line, message):
    p = write(tmp_path, job_text(body))
    msg = error(load_job, p)
    assert msg.startswith(f"{p}:{line}:"), msg
    assert message in msg, msg


def test_healing_cli_flags():
    s = apply_cli(Settings(), sew=False, weld=False, sewing_tolerance_mm=0.02, crease_deg=60)
    h = s.healing
    assert (h.sew, h.weld, h.sewing_tolerance_mm, h.crease_deg) == (False, False, 0.02, 60.0)
    with pytest.raises(ConfigError, match="^--crease: -1 is out of range"):
        apply_cli(Settings(), crease_deg=-1)


# --------------------------------------------------------------------------- uv keys and materials

def test_uv_section_and_material_overrides(tmp_path, cad_dir):
    p = write(tmp_path, job_text("""
        material: metallic_paint
        uv:
          uv_mode: surface
          mm_per_repeat: 25
          atlas_resolution: 2048
          atlas_padding: 4
          atlas_max_cost: 1.5
          atlas_max_chart_area_mm2: 2500
          uv_max_seconds: 5
        overrides:
          - match: "rim*"
            material: brushed_aluminium
            tangent_source: surface_v
        """))
    s = load_job(p).settings
    uv = s.uv
    assert (s.materials.material, uv.uv_mode, uv.mm_per_repeat, uv.atlas_resolution, uv.atlas_padding, uv.uv_max_seconds) == \
        ("metallic_paint", "surface", 25.0, 2048, 4, 5.0)
    assert (s.uv.atlas_max_cost, s.uv.atlas_max_chart_area_mm2) == (1.5, 2500.0)
    rim = s.for_part("Rim_FL")
    assert (rim.materials.material, rim.uv.tangent_source, rim.uv.mm_per_repeat) == \
        ("brushed_aluminium", "surface_v", 25.0)
    assert s.for_part("door").materials.material == "metallic_paint"
    # --material is the last word: it replaces the per-part material too
    assert apply_cli(s, material="plain").for_part("Rim_FL").materials.material == "plain"


# --------------------------------------------------------------------------- the table

def test_sections_are_the_tables_keys_with_its_defaults():
    """One declaration per setting: each section's dataclass has exactly the table's keys
    of that section, in table order, defaulting to the table's default."""
    keys = [s.key for s in table.TABLE]
    assert len(keys) == len(set(keys))
    s = Settings()
    for section in table.SECTIONS:
        fields = dataclasses.fields(getattr(s, section))
        assert tuple(f.name for f in fields) == table.SECTION_KEYS[section]
        for f in fields:
            assert getattr(getattr(s, section), f.name) == table.BY_KEY[f.name].default, f.name
    for spec in table.TABLE:  # every default passes its own check unchanged
        assert table.check(spec, spec.default) == spec.default, spec.key
        if spec.type == "bool" and spec.flags:  # the flag sets the opposite of the default
            assert spec.flags[0].startswith("--no-") == spec.default, spec.key
    assert set(table.OVERRIDE_KEYS) == {
        "chord_tolerance_mm", "chord_tolerance_rel", "angle_deg", "angle_interior_deg", "max_edge_length_mm", "guarantee",
        "optimize", "max_triangles", "max_seconds", "sew", "sewing_tolerance_mm", "weld", "crease_deg", "uv_mode",
        "tangent_source", "material"}


def test_the_flags_are_the_documented_ones():
    # The names users type today stay; --allow-partial, --no-report-3d,
    # --deviation-attribute, the scene stage's four, delivery's three and --angle-interior
    # are the new flags.
    assert {f for s in table.TABLE for f in s.flags} == {
        "--tolerance", "--tolerance-rel", "--angle", "--angle-interior", "--max-edge", "--max-triangles", "--no-guarantee",
        "--no-optimize", "--ideal",
        "--sewing-tolerance", "--no-sew", "--no-weld", "--crease", "--material", "--format", "--jobs", "-j",
        "--scheduler", "--memory-limit", "--part-timeout", "--allow-partial", "--no-report-3d",
        "--deviation-attribute", "--hidden-removal", "--instance-shapes", "--min-screen-fraction", "--merge",
        "--no-quantize", "--compress", "--compress-fallback"}


@pytest.mark.parametrize("command", [["batch"], ["nightly"]])
def test_help_shows_every_flag_with_its_help(command):
    proc = subprocess.run([sys.executable, "-m", "prep.cli", *command, "--help"], cwd=REPO, text=True,
                          capture_output=True, timeout=120, env={**os.environ, "COLUMNS": "1000"})
    assert proc.returncode == 0, proc.stderr
    # One entry per option; a long option's help starts on the line below it.
    entries = [" ".join(e.split()) for e in re.split(r"\n  (?=-)", proc.stdout)]
    for spec in table.TABLE:
        if not spec.flags:
            continue
        entry = next((e for e in entries if e.startswith(spec.flags[0])), None)
        assert entry is not None, f"{spec.flags[0]} is not in `prep {command[0]} --help`"
        assert spec.help in entry, entry
    assert any(e.startswith("--force ") for e in entries)


def test_readme_settings_table_is_the_tables():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = table.readme_section(text)
    assert section is not None, f"README.md has no {table.BEGIN} ... {table.END} lines"
    assert section == table.markdown(), (
        "README.md's settings table differs from prep.config.table; regenerate it: "
        "python -m prep.config.table --readme README.md")
    for spec in table.TABLE:
        assert f"| `{spec.key}` |" in section


def test_table_command_rewrites_only_the_readme_section(tmp_path):
    p = tmp_path / "README.md"
    p.write_text(f"# x\n\nintro\n{table.BEGIN}\nstale\n{table.END}\nafter\n", encoding="utf-8")
    subprocess.run([sys.executable, "-m", "prep.config.table", "--readme", str(p)], cwd=REPO, check=True,
                   timeout=120)
    text = p.read_text(encoding="utf-8")
    assert table.readme_section(text) == table.markdown()
    assert text.startswith(f"# x\n\nintro\n{table.BEGIN}\n| key |") and text.endswith(f"{table.END}\nafter\n")
    out = subprocess.run([sys.executable, "-m", "prep.config.table", "--markdown"], cwd=REPO, check=True,
                         capture_output=True, text=True, timeout=120).stdout
    assert out == table.markdown()


# --------------------------------------------------------------------------- flat keys

def test_from_options_and_with_options():
    s = Settings.from_options(chord_tolerance_mm=0.05, material="chrome", jobs=2, allow_partial=True,
                              crease_deg=45, mm_per_repeat=25, lods=[0.5, 0.1])
    assert (s.tessellation.chord_tolerance_mm, s.materials.material, s.jobs.jobs) == (0.05, "chrome", 2)
    assert (s.jobs.allow_partial, s.healing.crease_deg, s.uv.mm_per_repeat) == (True, 45.0, 25.0)
    assert s.output.lods == (0.5, 0.1)
    assert Settings.from_options(**s.options()) == s
    assert s.with_options() is s
    assert s.with_options(jobs=4).jobs.jobs == 4 and s.with_options(jobs=4).key() == s.key()
    # The report's settings: flat, as the keys are written, and plain JSON.
    d = s.as_dict()
    assert set(d) == set(table.BY_KEY) | {"overrides"} and d["jobs"] == 2
    assert json.loads(json.dumps(d))["material_rules"][0]["preset"] == "brushed_aluminium"
    # Workers get their settings pickled (spawned processes, Dask).
    assert pickle.loads(pickle.dumps(s)) == s


@pytest.mark.parametrize("options, message", [
    ({"chord_tolerance": 0.1}, r"^unknown key 'chord_tolerance' \(did you mean 'chord_tolerance_mm'\?\)$"),
    ({"jobs": True}, r"^jobs: expected an integer, got true \(a boolean\)$"),
    ({"angle_deg": "20"}, r"^angle_deg: expected a number, got the string '20'$"),
    ({"material": "chrom"}, r"^material: 'chrom' is not a material preset \(did you mean 'chrome'\?\)"),
    ({"allow_partial": "yes"}, r"^allow_partial: expected true or false, got the string 'yes'$"),
    ({"chord_tolerance_mm": 0.1, "chord_tolerance_rel": 0.01}, "give only one of chord_tolerance_mm"),
    ({"lods": [0.1, 0.5]}, r"^lods: \[0.1, 0.5\] must decrease"),
])
def test_from_options_errors_are_yamls(options, message):
    with pytest.raises(ConfigError, match=message):
        Settings.from_options(**options)


def test_sections_are_not_keywords():
    with pytest.raises(TypeError, match="from_options"):
        Settings(jobs=2)
    with pytest.raises(TypeError):
        Settings(chord_tolerance_mm=0.1)


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:8786", "sched:8786", "tls://dask.example.com:8786",
                                     "tcp://[::1]:8786", " tcp://h:1 "])
def test_scheduler_addresses(address):
    assert Settings.from_options(scheduler=address).jobs.scheduler == address.strip()


@pytest.mark.parametrize("address", ["not-an-address", "tcp://host", "tcp://host:0", "tcp://host:65536",
                                     "tcp://a b:1", "", "http//host:1", 8786])
def test_scheduler_addresses_refused(address):
    with pytest.raises(ConfigError, match=r"^scheduler: expected a Dask scheduler address \[scheme://\]host:port"):
        Settings.from_options(scheduler=address)


# --------------------------------------------------------------------------- jobs: and materials:

def test_jobs_section_materials_material_and_allow_partial(tmp_path, cad_dir):
    p = write(tmp_path, job_text("""
        jobs:
          jobs: 2
          part_timeout_s: 60
          allow_partial: true
        materials:
          material: chrome
        gltf_format: gltf
        profiles:
          strict: {allow_partial: false, jobs: 1}
        """))
    s = load_job(p).settings
    assert (s.jobs.jobs, s.jobs.part_timeout_s, s.jobs.allow_partial) == (2, 60.0, True)
    assert (s.materials.material, s.output.gltf_format) == ("chrome", "gltf")
    strict = load_job(p, profile="strict").settings
    assert (strict.jobs.jobs, strict.jobs.allow_partial, strict.jobs.part_timeout_s) == (1, False, 60.0)
    # The layout before the sections: jobs: as the worker count, the jobs keys at the top.
    top = load_job(write(tmp_path, job_text("jobs: 3\nallow_partial: true\nmaterial: plain\n"))).settings
    assert (top.jobs.jobs, top.jobs.allow_partial, top.materials.material) == (3, True, "plain")


@pytest.mark.parametrize("body, line, message", [
    ("jobs:\n  part_timeout_s: 60\npart_timeout_s: 90\n", 5,
     "part_timeout_s: given twice: also under 'jobs:' (line 4); give it once"),
    ("materials:\n  material: chrome\nmaterial: plain\n", 5, "material: given twice: also under 'materials:'"),
    ("jobs:\n  angle_deg: 20\n", 4, "jobs: 'angle_deg' goes under 'tessellation:'"),
    ("jobs:\n  gltf_format: glb\n", 4, "jobs: 'gltf_format' is a top-level key, not a jobs one"),
    ("jobs:\n  allow_partial: 1\n", 4, "jobs.allow_partial: expected true or false, got 1"),
    ("allow_partial: 'yes'\n", 3, "allow_partial: expected true or false, got the string 'yes'"),
    ("jobs: [2]\n", 3, "jobs: expected an integer, got a list"),
    ("jobs:\n  jobs: 0\n", 4, "jobs.jobs: 0 is out of range [1, inf)"),
    ("materials:\n  material: chrom\n", 4, "materials.material: 'chrom' is not a material preset"),
    ("materials:\n  jobs: 2\n", 4, "materials: 'jobs' is a top-level key, not a materials one"),
    ("scheduler: not-an-address\n", 3, "scheduler: expected a Dask scheduler address"),
    ("healing:\n  allow_partial: true\n", 4, "healing: 'allow_partial' is a top-level key, not a healing one"),
])
def test_bad_jobs_and_materials_sections(tmp_path, cad_dir, body, line, message):
    p = write(tmp_path, job_text(body))
    msg = error(load_job, p)
    assert msg.startswith(f"{p}:{line}: {message}"), msg


# --------------------------------------------------------------------------- flags

def _parse(*flags: str):
    from prep.cli import build_parser
    return build_parser().parse_args(["batch", "x.step", "-o", "out", *flags])


def test_flags_set_their_keys():
    from prep.config.cli_flags import from_args

    s = from_args(Settings(), _parse("--allow-partial", "--no-sew", "--no-guarantee", "-j", "3",
                                     "--tolerance-rel", "0.01", "--format", "gltf", "--part-timeout", "30"))
    assert (s.jobs.allow_partial, s.healing.sew, s.healing.weld, s.tessellation.guarantee) == (True, False, True, False)
    assert (s.jobs.jobs, s.jobs.part_timeout_s, s.output.gltf_format) == (3, 30.0, "gltf")
    assert (s.tessellation.chord_tolerance_mm, s.tessellation.chord_tolerance_rel) == (None, 0.01)
    base = Settings.from_options(angle_deg=10)
    assert from_args(base, _parse()) is base  # no flag given: the file's settings as they are


@pytest.mark.parametrize("flags, message", [
    (["--tolerance", "0.1", "--tolerance-rel", "0.01"], "--tolerance and --tolerance-rel: give only one"),
    (["--scheduler", "not-an-address"], "--scheduler: expected a Dask scheduler address [scheme://]host:port"),
    (["--angle", "120"], "--angle: 120.0 is out of range (0, 90]"),
    (["-j", "0"], "--jobs: 0 is out of range [1, inf)"),
    (["--material", "chromee"], "--material: 'chromee' is not a material preset (did you mean 'chrome'?)"),
    (["--memory-limit", "10"], "--memory-limit: 10.0 is out of range [64, inf)"),
])
def test_flag_errors_name_the_flag_typed(tmp_path, capsys, flags, message):
    """One line, exit 2, before any work: the flag as the user typed it (its long name)."""
    from prep.cli import main

    out = tmp_path / "out"
    code = main(["batch", str(REPO / "sample_cad" / "rim.step"), "-o", str(out), "-q", *flags])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith(f"prep: error: {message}"), err
    assert not out.exists()
