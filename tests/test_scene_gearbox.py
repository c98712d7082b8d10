"""The scene stage's acceptance, on sample_cad/gearbox.step: a closed housing with gears
and shafts inside and eight identical bolts outside, each bolt its own solid, moved and
turned in its own coordinates (sample_cad/make_samples.py). Hidden removal by parts takes
every interior part, by faces the housing's inner walls too, instancing gives the bolts one
mesh; pictures from 64 exterior views that removal did not use stay the same in all but
0.1% of pixels. Also the directory of the gearbox's single-part files, merged by a batch."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import SAMPLES, assert_valid, make_samples_module, read_glb

GEARBOX = SAMPLES / "gearbox.step"
INTERIOR = {"gear_1", "gear_2", "gear_3", "shaft_1", "shaft_2", "shaft_3"}
BOLTS = {f"bolt_{k}" for k in range(1, 9)}
TOLERANCE = 0.1  # mm
MAX_CHANGED = 0.001  # of the pixels of any view


@pytest.fixture(scope="module")
def gearbox(tmp_path_factory):
    """(the full conversion, its GLB, {mode: (Scene, SceneRecord, GLB)}) for parts, faces,
    and triangles with instancing, each the stage over the same converted scene."""
    import prep
    from prep.gltf.write import write_scene
    from prep.scene import stage

    out = tmp_path_factory.mktemp("gearbox")
    full = prep.convert(GEARBOX, chord_tolerance_mm=TOLERANCE)
    full.save(out / "full.glb")
    tolerances = [m.tolerance_mm for m in full.report.meshes]
    runs = {}
    for name, options in (("parts", dict(hidden_removal="parts")), ("faces", dict(hidden_removal="faces")),
                          ("instanced", dict(hidden_removal="triangles", instance_shapes=True))):
        scene, record = stage.run(full.scene, full.settings.with_options(**options), tolerances)
        write_scene(scene, out / f"{name}.glb")
        runs[name] = (scene, record, out / f"{name}.glb")
    return full, out / "full.glb", runs


def _rows(record):
    return {p.name: p for p in record.parts}


def test_parts_removes_every_interior_part_and_nothing_else(gearbox):
    _, _, runs = gearbox
    rows = _rows(runs["parts"][1])
    assert {n for n, p in rows.items() if p.instances_after == 0} == INTERIOR
    assert all(rows[n].instances_after == 1 and rows[n].triangles_after == rows[n].triangles_before
               for n in BOLTS | {"housing"})
    doc, _ = read_glb(runs["parts"][2])
    assert {m["name"] for m in doc["meshes"]} == BOLTS | {"housing"}


def test_faces_removes_the_housings_inner_walls(gearbox):
    full, _, runs = gearbox
    scene, record, _ = runs["faces"]
    rows = _rows(record)
    assert {n for n, p in rows.items() if p.instances_after == 0} == INTERIOR
    housing = next(p for p in scene.parts if p.name == "housing")
    before = next(p for p in full.scene.parts if p.name == "housing")
    # What is left lies on the outer walls: a vertex of the void's walls (10 mm in from
    # them) would stand 10 mm inside the outer box (-150..150, -100..100, 0..160).
    used = np.asarray(housing.positions)[np.unique(np.asarray(housing.triangles))]
    lo, hi = np.array([-150.0, -100.0, 0.0]), np.array([150.0, 100.0, 160.0])
    to_wall = np.minimum(used - lo, hi - used).min(axis=1)
    assert to_wall.max() < 1.0, to_wall.max()
    assert rows["housing"].faces_after < rows["housing"].faces_before
    # and the outer walls are all there: the same triangles as before on them.
    outer = np.minimum(np.asarray(before.positions) - lo, hi - np.asarray(before.positions)).min(axis=1) < 1.0
    kept_before = outer[np.asarray(before.triangles)].all(axis=1).sum()
    assert housing.n_triangles == kept_before


def test_instancing_gives_the_bolts_one_mesh_within_the_tolerance(gearbox):
    _, _, runs = gearbox
    scene, record, path = runs["instanced"]
    rows = _rows(record)
    meant = sorted(BOLTS)[0]
    assert {n for n, p in rows.items() if p.instance_of is not None} == BOLTS - {meant}
    assert all(rows[n].instance_of == meant and rows[n].instance_distance_mm <= TOLERANCE for n in BOLTS - {meant})
    assert rows[meant].instances_after == 8
    doc, _ = read_glb(path)
    bolt_meshes = [i for i, m in enumerate(doc["meshes"]) if m["name"] in BOLTS]
    assert len(bolt_meshes) == 1
    placed = [n for n in doc["nodes"] if n.get("mesh") == bolt_meshes[0]]
    assert len(placed) == 8


@pytest.mark.parametrize("name", ["parts", "faces", "instanced"])
def test_pictures_from_64_unused_views_are_unchanged(gearbox, name):
    from prep.scene.compare import view_differences

    _, full_glb, runs = gearbox
    diff = view_differences(full_glb, runs[name][2], views=64, size=160)
    assert diff.max() <= MAX_CHANGED, (name, diff.max(), int(np.argmax(diff)))


def test_every_output_validates(gearbox, validator):
    _, full_glb, runs = gearbox
    assert_valid(validator, [full_glb] + [r[2] for r in runs.values()])


def test_a_directory_of_part_files_merges_into_one_scene(tmp_path, validator):
    parts = tmp_path / "parts"
    make_samples_module().write_gearbox_parts(parts)
    out = tmp_path / "out"
    from prep.cli import main

    assert main(["batch", str(parts), "-o", str(out), "--tolerance", str(TOLERANCE), "--merge", "-q",
                 "--hidden-removal", "parts", "--instance-shapes"]) == 0
    report = json.loads((out / "report.json").read_text())
    scene = report["scene"]["scene"]
    rows = {p["name"]: p for p in scene["parts"]}
    assert {n for n, p in rows.items() if p["instances_after"] == 0 and p["instance_of"] is None} == INTERIOR
    assert sum(p["instance_of"] is not None for p in rows.values()) == 7
    doc, _ = read_glb(out / "scene.glb")
    # A root per file, but for the files whose parts are all hidden.
    assert sorted(doc["nodes"][i]["name"] for i in doc["scenes"][0]["nodes"]) == sorted(
        p.stem for p in parts.glob("*.step") if p.stem not in INTERIOR)
    assert len([m for m in doc["meshes"] if m["name"] in BOLTS]) == 1
    # Each file's own output is the whole part, as without merging.
    assert (out / "gear_1.glb").is_file()
    assert_valid(validator, [out / "scene.glb"])
    # A part changed: that file converts again, the others stand, the scene runs again.
    shaft = (parts / "shaft_1.step").read_bytes()
    (parts / "shaft_1.step").write_bytes(shaft.replace(b"'shaft_1'", b"'shaft_x'"))
    assert main(["batch", str(parts), "-o", str(out), "--tolerance", str(TOLERANCE), "--merge", "-q",
                 "--hidden-removal", "parts", "--instance-shapes"]) == 0
    again = json.loads((out / "report.json").read_text())
    assert [p["source"] for p in again["parts"] if not p["cached"]] == [str(parts / "shaft_1.step")]
    assert not again["scene"]["cached"]
    assert "shaft_x" in {p["name"] for p in again["scene"]["scene"]["parts"]}


def test_many_copies_are_written_with_gpu_instancing(gearbox, tmp_path, validator):
    from prep.gltf.read import mesh_instances, read_gltf
    from prep.gltf.write import write_scene
    from prep.scene import stage

    full, _, _ = gearbox
    scene, record = stage.run(full.scene, full.settings.with_options(instance_shapes=True, gpu_instancing_min=4),
                              [m.tolerance_mm for m in full.report.meshes])
    write_scene(scene, tmp_path / "gpu.glb")
    doc, _ = read_glb(tmp_path / "gpu.glb")
    assert "EXT_mesh_gpu_instancing" in doc["extensionsRequired"]
    carriers = [n for n in doc["nodes"] if "EXT_mesh_gpu_instancing" in n.get("extensions", {})]
    assert len(carriers) == 1 and doc["meshes"][carriers[0]["mesh"]]["name"] in BOLTS
    # Eight bolts drawn from one node, where they stood.
    g = read_gltf(tmp_path / "gpu.glb")
    bolt_mesh = carriers[0]["mesh"]
    assert sum(1 for _, m, _ in mesh_instances(g) if m == bolt_mesh) == 8
    assert record.instanced_parts == 7
    assert_valid(validator, [tmp_path / "gpu.glb"])
