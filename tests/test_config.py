"""Tests for prep.config.settings: YAML and command-line settings, validated before any work.

In:  real YAML files written into tmp_path (and the shipped configs/*.yaml).
Out: Settings / Job objects, or ConfigError messages checked piece by piece: the file, the
     1-based line, the key path and the cause, all on one line.
Units: mm and degrees, as in the config files.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # lets `pytest tests/test_config.py` run from anywhere
    sys.path.insert(0, str(REPO))

from prep.config.settings import (MESH_ALGOS, Job, Override, Settings, apply_cli,  # noqa: E402
                         expand_inputs, load_job, load_settings)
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
    assert (s.chord_tolerance_mm, s.angle_deg, s.max_seconds, s.jobs) == (0.2, 25.0, 60.0, 3)
    assert (s.max_triangles, s.guarantee, s.material) == (5_000_000, True, "brushed_aluminium")
    assert isinstance(s.max_seconds, float)

    final = load_job(p, profile="final")
    assert final.profile == "final"
    s = final.settings
    assert (s.chord_tolerance_mm, s.chord_tolerance_rel, s.angle_deg, s.jobs) == (None, 0.0005, 10.0, 2)

    s = apply_cli(s, chord_tolerance_mm=0.05, angle_deg=None, jobs=4)
    assert (s.chord_tolerance_mm, s.chord_tolerance_rel, s.angle_deg, s.jobs) == (0.05, None, 10.0, 4)
    s = apply_cli(s, chord_tolerance_rel=0.001)
    assert (s.chord_tolerance_mm, s.chord_tolerance_rel) == (None, 0.001)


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
    assert (s.chord_tolerance_mm, s.chord_tolerance_rel, s.angle_deg) == (None, 1e-4, 20.0)
    assert (s.max_seconds, s.max_edge_length_mm) == (100.0, 50.0)
    # A merged tolerance gives way to the other kind set explicitly, not an error.
    p = write(tmp_path, job_text("""
        profiles:
          a: &a {chord_tolerance_mm: 0.1}
          b: {<<: *a, chord_tolerance_rel: 0.01}
        """))
    assert load_job(p, profile="b").settings.chord_tolerance_rel == 0.01


def test_null_overrides_and_material(tmp_path, cad_dir):
    p = write(tmp_path, job_text("overrides: null\nmaterial: null\nprofile: null\n"))
    s = load_job(p).settings
    assert s.overrides == () and s.material is None


def test_codepage_is_canonical(tmp_path):
    p = write(tmp_path, "name_codepage: latin-1\n", "s.yaml")
    assert load_settings(p).name_codepage == "iso8859-1"
    assert load_settings(p).key() == Settings(name_codepage="ISO-8859-1").key()
    assert Settings(name_codepage="cp1251").name_codepage == "cp1251"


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
    assert (rim.chord_tolerance_mm, rim.angle_deg, rim.overrides) == (0.05, 20.0, ())
    assert s.for_part("Felge_vorne").chord_tolerance_mm == 0.05
    assert s.for_part("tyre_fl").chord_tolerance_mm == 0.01
    assert s.for_part("tyre_fl").angle_deg == 5.0
    body = s.for_part("Body1")
    assert (body.chord_tolerance_mm, body.chord_tolerance_rel, body.max_edge_length_mm) == (None, 0.001, None)
    assert s.for_part("body").chord_tolerance_mm == 0.1  # ? needs one character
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
    assert load_job(p).settings.for_part("rim").chord_tolerance_mm == 0.05
    final = load_job(p, profile="final").settings
    assert final.for_part("rim").chord_tolerance_mm == 0.01
    assert final.for_part("body").chord_tolerance_mm == 0.1


def test_cli_flag_wins_over_overrides_for_its_fields():
    s = Settings(overrides=(Override("rim*", (("chord_tolerance_mm", 0.05), ("angle_deg", 10))),
                            Override("body*", (("chord_tolerance_rel", 0.001),))))
    cli = apply_cli(s, chord_tolerance_mm=0.2)
    assert cli.overrides == (Override("rim*", (("angle_deg", 10.0),)),)
    assert (cli.for_part("rim").chord_tolerance_mm, cli.for_part("rim").angle_deg) == (0.2, 10.0)
    assert cli.for_part("body").chord_tolerance_mm == 0.2
    assert apply_cli(s) is s and apply_cli(s, jobs=None) is s


def test_apply_cli_validates_like_yaml():
    s = Settings()
    with pytest.raises(ConfigError) as info:
        apply_cli(s, angle_deg=120)
    assert str(info.value) == "--angle-deg: 120 is out of range (0, 90]"
    with pytest.raises(ConfigError, match=r"^--jobs: 0 is out of range \[1, inf\)$"):
        apply_cli(s, jobs=0)
    with pytest.raises(ConfigError, match="^--mesh-algo: 'fast' is not a mesher"):
        apply_cli(s, mesh_algo="fast")
    with pytest.raises(ConfigError, match="^--max-triangles: expected an integer, got true"):
        apply_cli(s, max_triangles=True)
    with pytest.raises(ConfigError, match="give only one"):
        apply_cli(s, chord_tolerance_mm=0.1, chord_tolerance_rel=0.001)
    with pytest.raises(TypeError):
        apply_cli(s, tolerance=0.1)
    with pytest.raises(TypeError):
        apply_cli(s, overrides=())
    assert apply_cli(s, name_codepage="latin1", guarantee=False).name_codepage == "iso8859-1"


def test_settings_check_themselves():
    with pytest.raises(ConfigError, match="give only one of chord_tolerance_mm and chord_tolerance_rel"):
        Settings(chord_tolerance_rel=0.001)
    with pytest.raises(ConfigError, match="no chord tolerance"):
        Settings(chord_tolerance_mm=None)
    with pytest.raises(ConfigError, match=r"^angle_deg: 91 is out of range \(0, 90\]$"):
        Settings(angle_deg=91)
    with pytest.raises(ConfigError, match="override 'rim': cannot set 'mesh_algo'"):
        Override("rim", (("mesh_algo", "watson"),))
    assert Settings(chord_tolerance_mm=None, chord_tolerance_rel=0.001).chord_tolerance_rel == 0.001
    assert Settings(max_seconds=300, angle_deg=20) == Settings()


# --------------------------------------------------------------------------- mesh settings

def test_mesh_settings_resolve_relative_tolerance():
    s = Settings(chord_tolerance_mm=None, chord_tolerance_rel=0.001, angle_deg=12,
                 max_edge_length_mm=40, guarantee=False, max_triangles=1000, max_seconds=9,
                 mesh_algo="watson")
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
    s = Settings(chord_tolerance_mm=None, chord_tolerance_rel=0.001, material="metallic_paint",
                 overrides=(Override("rim*", (("chord_tolerance_mm", 0.05),)),))
    code = ("from prep.config.settings import Settings, Override; print(Settings(chord_tolerance_mm=None, "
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
    base = Settings()
    assert base.key() == Settings().key()
    assert base.key() == Settings(max_seconds=300, angle_deg=20).key()  # int and float alike
    assert base.key() == Settings(jobs=8).key()  # parallelism writes the same bytes
    # and neither do the validator, the executor, the cache or the previews
    assert base.key() == Settings(validate_gltf=True, executor="dask", cache=False,
                                  preview_images=True, memory_limit_mb=2000).key()
    variants = [Settings(chord_tolerance_mm=0.1000001), Settings(angle_deg=21),
                Settings(chord_tolerance_mm=None, chord_tolerance_rel=0.1),
                Settings(max_edge_length_mm=10), Settings(guarantee=False),
                Settings(max_triangles=10), Settings(max_seconds=1), Settings(mesh_algo="watson"),
                Settings(material="chrome"), Settings(name_codepage="cp1252"),
                Settings(overrides=(Override("rim*", (("angle_deg", 10),)),)),
                Settings(overrides=(Override("rim*", (("angle_deg", 10),)),
                                    Override("r*", (("angle_deg", 5),)))),
                Settings(overrides=(Override("r*", (("angle_deg", 5),)),
                                    Override("rim*", (("angle_deg", 10),))))]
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
    assert (s.chord_tolerance_mm, s.angle_deg, s.jobs, s.guarantee, s.mesh_algo) == (0.1, 20.0, 1, True, "delabella")
    assert (s.max_triangles, s.max_seconds, s.validate_gltf, s.material) == (5_000_000, 300.0, True, None)
    assert (s.lods, s.preview_images, s.report_html, s.cache, s.executor) == ((0.5, 0.1), True, True, True, "local")
    for name in ("rim", "Rim_FL", "felge_hinten", "Wheel_1"):
        assert s.for_part(name).chord_tolerance_mm == 0.05, name
    for name in ("body", "body_panel", "Karosserie", "Lackteil", "paint_shop"):
        assert s.for_part(name).chord_tolerance_mm == 0.2, name
        assert s.for_part(name).max_edge_length_mm is None
    assert s.for_part("tyre").chord_tolerance_mm == 0.1

    tols = {p: load_job(REPO / "configs" / "nightly.yaml", profile=p).settings
            for p in ("draft", "review", "final")}
    assert [(t.chord_tolerance_mm, t.angle_deg) for t in tols.values()] == [(0.5, 30.0), (0.1, 20.0), (0.02, 10.0)]
    for t in tols.values():  # rims are meshed tighter than the rest in every profile
        assert t.for_part("rim").chord_tolerance_mm < t.chord_tolerance_mm


def test_shipped_draft_settings():
    s = load_settings(REPO / "configs" / "draft.yaml")
    assert (s.chord_tolerance_mm, s.chord_tolerance_rel, s.guarantee) == (None, 1e-3, False)
    assert load_settings(REPO / "configs" / "draft.yaml", profile="checked").guarantee is True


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
    assert (s.sew, s.sewing_tolerance_mm, s.sew_max_faces, s.sew_max_seconds, s.weld, s.crease_deg) == \
        (False, 0.01, 500, 30.0, True, 45.0)
    q = s.for_part("Quilt_7")
    assert (q.sew, q.sewing_tolerance_mm, q.crease_deg, q.sew_max_faces) == (True, 0.05, 20.0, 500)
    assert s.for_part("other").sewing_tolerance_mm == 0.01
    assert Settings().sew and Settings().weld and Settings().sewing_tolerance_mm is None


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
    assert (s.sew, s.weld, s.sewing_tolerance_mm, s.crease_deg) == (False, False, 0.02, 60.0)
    with pytest.raises(ConfigError, match="--crease-deg: -1 is out of range"):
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
    assert (s.material, s.uv_mode, s.mm_per_repeat, s.atlas_resolution, s.atlas_padding, s.uv_max_seconds) == \
        ("metallic_paint", "surface", 25.0, 2048, 4, 5.0)
    assert (s.atlas_max_cost, s.atlas_max_chart_area_mm2) == (1.5, 2500.0)
    rim = s.for_part("Rim_FL")
    assert (rim.material, rim.tangent_source, rim.mm_per_repeat) == ("brushed_aluminium", "surface_v", 25.0)
    assert s.for_part("door").material == "metallic_paint"
    # --material is the last word: it replaces the per-part material too
    assert apply_cli(s, material="plain").for_part("Rim_FL").material == "plain"
