"""The library (`prep.convert`, `prep.Conversion`) and the typed report records.

In:  sample_cad/ parts (and a broken file made in tmp_path), converted by the real
     pipeline: in this process through `prep.convert`, and through `prep batch`
     (`prep.cli.main`, worker processes) for comparison.
Out: assertions that the library writes the batch's bytes and its report entry, takes its
     settings as YAML, as `prep.Settings` or as keywords, raises one-line errors naming
     the cause, and that `import prep` alone loads no OCCT; that the shipped report schema
     is the one the records generate.
Units: mm in the reports; sizes in bytes.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import pytest
from conftest import PANEL, REPO, RIM, read_report

import prep
from prep.cli import main
from prep.errors import EXIT_OK, EXIT_PART_FAILED, CadReadError, ConfigError, PrepError
from prep.report import records

TOLERANCE = 0.1  # mm: the acceptance example, `prep batch sample_cad/rim.step --tolerance 0.1`


def _untimed(obj):
    """`obj` (report data) without its timings, which no two runs share."""
    if isinstance(obj, dict):
        return {k: _untimed(v) for k, v in obj.items() if not (k.endswith("seconds") or k == "seconds_by_stage")}
    if isinstance(obj, list):
        return [_untimed(v) for v in obj]
    return obj


@pytest.fixture(scope="module")
def rim(tmp_path_factory):
    """The rim at 0.1 mm, once through `prep batch` and once through `prep.convert`
    (its report kept from before and after save)."""
    out = tmp_path_factory.mktemp("api_batch")
    code = main(["batch", str(RIM), "-o", str(out), "--tolerance", str(TOLERANCE), "-q"])
    conversion = prep.convert(str(RIM), chord_tolerance_mm=TOLERANCE)
    unsaved = conversion.report
    glb = tmp_path_factory.mktemp("api_save") / "a.glb"
    saved = conversion.save(glb)
    return {"code": code, "batch_glb": out / "rim.glb", "entry": read_report(out)["parts"][0],
            "conversion": conversion, "unsaved": unsaved, "saved": saved, "glb": glb}


def test_save_writes_the_batch_bytes(rim):
    """The acceptance test: `prep.convert(rim, chord_tolerance_mm=0.1).save("a.glb")` writes
    the very bytes `prep batch rim.step --tolerance 0.1` writes."""
    assert rim["code"] == EXIT_OK
    assert rim["glb"].read_bytes() == rim["batch_glb"].read_bytes()


def test_report_is_the_batch_entry(rim):
    """report.to_dict() is the part's report.json entry: timings aside, equal key for key
    and in the same order; only the output path differs, and each names its own file."""
    mine, theirs = rim["saved"].to_dict(), rim["entry"]
    assert list(mine) == list(theirs)
    assert _untimed(dict(mine, output=None)) == _untimed(dict(theirs, output=None))
    assert mine["output"] == str(rim["glb"]) and theirs["output"] == str(rim["batch_glb"])
    assert mine["cached"] is theirs["cached"] is False
    assert mine["bytes"]["total"] == rim["glb"].stat().st_size
    stages = mine["seconds_by_stage"]
    assert set(stages) == set(theirs["seconds_by_stage"]) and all(v >= 0 for v in stages.values())


def test_report_before_and_after_save(rim):
    """Before save() the report knows everything but what writing tells: no output, no
    byte counts, no write time; save() adds them (and the write to the total time)."""
    before, after = rim["unsaved"], rim["saved"]
    assert before.output is None and before.bytes is None and before.seconds_by_stage.write is None
    assert after.output == str(rim["glb"]) and after.seconds_by_stage.write > 0
    assert after.seconds == pytest.approx(before.seconds + after.seconds_by_stage.write)
    assert rim["conversion"].report is after
    assert dataclasses.replace(after, output=None, bytes=None, seconds=before.seconds,
                               seconds_by_stage=before.seconds_by_stage, meshes=before.meshes,
                               max_deviation_mm=before.max_deviation_mm) == before
    # Writing tells each mesh's position grid; a grid's rounding joins its deviation.
    for b, a in zip(before.meshes, after.meshes):
        added = a.position_error_mm if a.position_step_mm is not None else 0.0
        assert a.max_deviation_mm == pytest.approx(b.max_deviation_mm + added)
        assert dataclasses.replace(a, position_step_mm=None, position_error_mm=0.0,
                                   max_deviation_mm=b.max_deviation_mm) == b
    assert after.max_deviation_mm == max(m.max_deviation_mm for m in after.meshes)
    # The scene is what was written: its parts' triangles are the report's.
    assert sum(p.n_triangles for p in rim["conversion"].scene.parts) == after.triangles


def test_records_read_back_what_they_write(rim):
    """from_dict(to_dict()) is the identity, also from the cache's JSON (keys sorted)."""
    entry = rim["entry"]
    assert records.entry_from_dict(entry).to_dict() == entry
    stored = json.loads(json.dumps(entry, sort_keys=True))
    assert json.dumps(records.entry_from_dict(stored).to_dict()) == json.dumps(entry)
    assert records.entry_from_dict(rim["saved"].to_dict()) == rim["saved"]


def test_config_as_yaml_as_settings_and_as_keywords(tmp_path):
    """The same settings given three ways write the same bytes; keywords go over a config."""
    cfg = tmp_path / "coarse.yaml"
    cfg.write_text("tessellation: {chord_tolerance_mm: 1.0}\nmaterial: plain\n", encoding="utf-8")
    ways = {"yaml": prep.convert(PANEL, cfg),
            "settings": prep.convert(PANEL, prep.Settings.from_options(chord_tolerance_mm=1.0, material="plain")),
            "keywords": prep.convert(PANEL, chord_tolerance_mm=1.0, material="plain")}
    data = {}
    for how, conversion in ways.items():
        assert conversion.report.tolerance_mm == 1.0 and conversion.report.materials == ("plain",), how
        conversion.save(tmp_path / f"{how}.glb")
        data[how] = (tmp_path / f"{how}.glb").read_bytes()
    assert data["yaml"] == data["settings"] == data["keywords"]
    over = prep.convert(PANEL, cfg, material="rubber")
    assert over.report.materials == ("rubber",) and over.report.tolerance_mm == 1.0


@pytest.mark.parametrize("options, words", [
    ({"chord_tolerance_mm": -1.0}, "chord_tolerance_mm"),
    ({"chord_tolerance": 0.1}, "chord_tolerance_mm"),  # unknown: the message suggests the key
    ({"material": "chrom"}, "chrome"),
])
def test_bad_option_is_one_config_error_line(options, words):
    with pytest.raises(ConfigError) as err:
        prep.convert(RIM, **options)
    assert "\n" not in str(err.value) and words in str(err.value), str(err.value)


def test_bad_config_argument_is_a_config_error():
    with pytest.raises(ConfigError, match="config"):
        prep.convert(RIM, config=42)


def test_corrupt_file_raises_where_the_batch_records(tmp_path):
    """The library raises a PrepError naming the file; the batch records the same message
    as a failed entry and goes on."""
    bad = tmp_path / "broken.step"
    bad.write_bytes(b"ISO-10303-21;\nHEADER;\nthis is not STEP at all\n")
    with pytest.raises(PrepError) as err:
        prep.convert(bad)
    assert isinstance(err.value, CadReadError)
    assert str(bad) in str(err.value) and "\n" not in str(err.value)
    out = tmp_path / "out"
    assert main(["batch", str(bad), "-o", str(out), "-q"]) == EXIT_PART_FAILED
    (entry,) = read_report(out)["parts"]
    assert entry["status"] == "failed" and entry["error"] == str(err.value)
    assert not list(out.glob("*.glb"))


def test_stages_one_by_one_write_the_same_bytes(tmp_path):
    """The stages as a caller runs them one at a time (prep.pipeline's docstring recipe,
    bench/tradeoff.py's path) write what convert_file writes."""
    from prep import pipeline

    settings = prep.Settings.from_options(chord_tolerance_mm=1.0)
    read = pipeline.read_model(str(PANEL), settings)
    meshed = []
    for k, (proto, ps) in enumerate(zip(read.model.prototypes, read.part_settings)):
        sewn = pipeline.sew_prototype(proto, ps, read.model.max_edge_tolerance_mm)
        presets = pipeline.face_presets(sewn.proto, read.names[k], ps)
        part, mesh = pipeline.mesh_part(sewn, ps)
        part, healing = pipeline.heal_part(part, sewn, ps, mesh)
        part, uv = pipeline.surface_data(part, sewn.proto, ps, presets)
        meshed.append(pipeline.MeshedPrototype(name=sewn.proto.name, part=part, presets=tuple(presets),
                                               mesh=mesh, healing=healing, uv=uv))
    scene, report = pipeline.assemble_scene(read, settings, meshed, sew_seconds=0.0)
    report = pipeline.write_output(scene, report, str(tmp_path / "stages.glb"), "glb")
    entry = pipeline.convert_file(str(PANEL), str(tmp_path / "file.glb"), settings)
    assert (tmp_path / "stages.glb").read_bytes() == (tmp_path / "file.glb").read_bytes()
    entry.pop("resolved_key")
    assert _untimed(dict(report.to_dict(), output=None)) == _untimed(dict(entry, output=None))


def test_import_prep_loads_no_kernel():
    """`import prep` (and reaching prep.convert) loads neither OCCT nor numpy: a script
    that only asks for the version or the settings pays for neither."""
    code = ("import sys, prep; prep.convert; prep.Conversion; v = prep.__version__; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'OCP', 'cadquery', 'numpy', 'scipy'}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
    assert prep.Settings is __import__("prep.config.settings", fromlist=["Settings"]).Settings
    with pytest.raises(AttributeError):
        prep.no_such_name  # noqa: B018


def test_report_schema_file_is_generated():
    """prep/schema/report.schema.json is what prep.report.records generates."""
    shipped = records.SCHEMA_PATH.read_text(encoding="utf-8")
    assert shipped == records.schema_text(), (
        f"{records.SCHEMA_PATH.relative_to(REPO)} is stale; regenerate it, from {REPO}: {records.REGENERATE}")


def test_report_schema_closes_every_object():
    """Every object in the schema lists its keys and allows no others (settings aside: a
    free mapping of the settings' keys), so no key written can be missing from it."""
    schema = records.report_schema()
    for name, d in schema["$defs"].items():
        assert d["additionalProperties"] is False, name
        assert set(d["required"]) <= set(d["properties"]), name
        assert all(p.get("description") for p in d["properties"].values()), name
    assert schema["$defs"]["Report"]["properties"]["settings"]["type"] == "object"


def test_failed_entries_keep_their_shapes():
    """A failed conversion and a lost worker each write only the keys they always have."""
    failed = records.FailedFile(source="x.step", error="x.step: bad", seconds=0.5).to_dict()
    assert list(failed) == ["source", "output", "status", "error", "material", "validation", "preview",
                            "seconds", "cached"]
    lost = records.WorkerFailure(source="x.step", error="x.step: the worker crashed").to_dict()
    assert list(lost) == ["source", "output", "status", "error", "seconds", "cached"]
    for entry, kind in ((failed, records.FailedFile), (lost, records.WorkerFailure)):
        assert type(records.entry_from_dict(entry)) is kind
    with pytest.raises(ValueError, match="none of"):
        records.entry_from_dict(dict(lost, extra=1))
