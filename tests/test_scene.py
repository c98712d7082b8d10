"""The scene stage (prep.scene): rendered visibility, hidden removal, tiny parts, the merged
scene of a batch and its cache, the scene settings. The gearbox assembly's acceptance
tests are in tests/test_scene_gearbox.py."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from prep.config.settings import Settings
from prep.errors import ConfigError
from prep.scene import visibility as vis

from conftest import assert_valid, read_glb

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT / "sample_cad"


def _box(size, centre=(0.0, 0.0, 0.0), inward=False, glass=False) -> vis.Mesh:
    """An axis-aligned box as 12 triangles (outward, or inward: the inside of a void)."""
    import trimesh

    t = trimesh.creation.box(extents=size)
    tri = np.asarray(t.faces)
    if inward:
        tri = tri[:, ::-1]
    return vis.Mesh(np.asarray(t.vertices, dtype=np.float64) + centre, tri, np.full(len(tri), glass))


def _seen(meshes, offset=(0.0, 0.0, 0.0), viewpoints=(), views=48, resolution=128):
    world = np.eye(4)
    world[:3, 3] = offset
    placements = [(k, world) for k in range(len(meshes))]
    centre, radius = vis.scene_sphere(meshes, placements)
    cams = vis.exterior_cameras(centre, radius, vis.sphere_directions(views), 30.0)
    cams += vis.interior_cameras(viewpoints, centre, radius)
    return [s.sum() for s in vis.visible_triangles(meshes, placements, cams, resolution)]


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (4.0e6, -2.5e6, 1.0e6)])
def test_what_a_closed_box_holds_is_not_seen_even_far_from_the_origin(offset):
    # A casing (outer walls, inner walls of its void), and a small block inside the void.
    meshes = [_box((100, 100, 100)), _box((80, 80, 80), inward=True), _box((10, 10, 10), centre=(5, -3, 2))]
    outer, inner, block = _seen(meshes, offset)
    assert outer == 12 and inner == 0 and block == 0


def test_glass_is_seen_through_in_every_layer():
    # Two nested glass boxes around an opaque block: every layer and the block are seen.
    meshes = [_box((100, 100, 100), glass=True), _box((60, 60, 60), glass=True), _box((10, 10, 10))]
    assert _seen(meshes) == [12, 12, 12]


def test_a_viewpoint_inside_keeps_what_it_sees():
    meshes = [_box((100, 100, 100)), _box((80, 80, 80), inward=True), _box((10, 10, 10), centre=(20, 0, 0))]
    # All round from inside the void: the void's walls and the block, not the outer walls.
    outer, inner, block = _seen(meshes, viewpoints=[((-20.0, 0.0, 0.0), None, 90.0)], views=1)
    assert inner == 12 and block > 0
    # Looking along -x from the same point: the block (behind the eye) is not seen.
    _, _, block = _seen(meshes, viewpoints=[((-20.0, 0.0, 0.0), (-1.0, 0.0, 0.0), 60.0)], views=1)
    assert block == 0


def test_the_scene_settings_are_checked(tmp_path):
    s = Settings.from_options(hidden_removal="faces", viewpoints=[{"position": [1, 2, 3], "direction": [0, 0, 1]}])
    assert s.scene.viewpoints == (((1.0, 2.0, 3.0), (0.0, 0.0, 1.0), 90.0),)
    assert s.key() != Settings().key()
    for bad, words in ((dict(hidden_removal="everything"), "hidden-removal mode"),
                       (dict(viewpoints=[{"position": [1, 2]}]), "viewpoint 1: position"),
                       (dict(viewpoints=[{"position": [1, 2, 3], "fov_deg": 170}]), "viewpoint 1: fov_deg"),
                       (dict(viewpoints=[{"position": [0, 0, 0], "looking": [1, 0, 0]}]), "unknown key 'looking'"),
                       (dict(min_screen_fraction=1.5), "min_screen_fraction"),
                       (dict(views=0), "views")):
        with pytest.raises(ConfigError, match=words):
            Settings.from_options(**bad)
    cfg = tmp_path / "scene.yaml"
    cfg.write_text("tessellation: {chord_tolerance_mm: 0.1}\n"
                   "scene:\n  hidden_removal: parts\n  viewpoints:\n    - {position: [0, 0, 900]}\n"
                   "    - {position: [1, 2]}\n")
    from prep.config.yaml_file import load_settings

    with pytest.raises(ConfigError, match=r"scene\.yaml:6: scene\.viewpoints: viewpoint 2: position"):
        load_settings(cfg)


def test_hidden_removal_keeps_every_part_of_the_wheel_assembly_and_pictures_unchanged(tmp_path):
    """The samples' assembly: every part is visible from outside, so `parts` removes none;
    `triangles` removes the rim's flanges inside the tyres, and 64 views that removal
    did not use show the same picture in all but 0.1% of pixels."""
    import prep
    from prep.scene.compare import view_differences

    from prep.gltf.write import write_scene
    from prep.scene import stage

    full = prep.convert(SAMPLES / "wheel_assembly.step", chord_tolerance_mm=0.5, lods=[])
    full.save(tmp_path / "full.glb")
    tolerances = [m.tolerance_mm for m in full.report.meshes]
    rows = {}
    for mode in ("parts", "triangles"):
        # The stage alone, over the converted scene (what convert runs with the option).
        settings = full.settings.with_options(hidden_removal=mode, views=64, resolution=256)
        scene, rows[mode] = stage.run(full.scene, settings, tolerances)
        write_scene(scene, tmp_path / f"{mode}.glb")
    assert rows["parts"].parts_removed == 0 and rows["parts"].triangles_after == rows["parts"].triangles_before
    tri = rows["triangles"]
    assert tri.triangles_after < tri.triangles_before
    assert {p.name: p.instances_after for p in tri.parts} == {"body": 1, "rim": 4, "tyre": 4}
    by = {p.name: p for p in tri.parts}
    assert by["rim"].triangles_after < by["rim"].triangles_before  # its flanges inside the tyres
    diff = view_differences(tmp_path / "full.glb", tmp_path / "triangles.glb", views=64, size=160)
    assert diff.max() <= 0.001, diff.max()


def test_tiny_parts_get_their_coarsest_level_or_go(tmp_path):
    import prep

    # From 5 m with 30 degrees the view is 2.68 m high: the rim (a 640 mm box diagonal) is
    # 24% of it, the 4 m body 150%. At 0.3 the rims are tiny.
    c = prep.convert(SAMPLES / "wheel_assembly.step", chord_tolerance_mm=0.5, lods=[], min_screen_fraction=0.3)
    by = {p.name: p for p in c.report.scene.parts}
    assert by["rim"].tiny == "coarsest" and by["body"].tiny is None
    assert 0.23 < by["rim"].screen_fraction < 0.25
    assert by["rim"].triangles_after <= 0.12 * by["rim"].triangles_before
    d = prep.convert(SAMPLES / "wheel_assembly.step", chord_tolerance_mm=0.5, lods=[], min_screen_fraction=0.3,
                     tiny_parts="drop")
    by = {p.name: p for p in d.report.scene.parts}
    assert by["rim"].instances_after == 0 and by["tyre"].instances_after == 4
    assert d.report.scene.placements_removed == 4
    d.save(tmp_path / "dropped.glb")
    doc = _gltf_json(tmp_path / "dropped.glb")
    assert "rim" not in {m["name"] for m in doc["meshes"]}
    assert not any("rim" in (n.get("name") or "").lower() for n in doc["nodes"])


def _gltf_json(path: Path) -> dict:
    return read_glb(path)[0]


def test_a_merged_scene_is_cached_and_rebuilt_alone_when_its_settings_change(tmp_path, validator):
    out = tmp_path / "out"
    files = [str(SAMPLES / n) for n in ("rim.step", "body_panel.step", "patches.igs")]

    from prep.cli import main

    def batch(*flags):
        assert main(["batch", *files, "-o", str(out), "--tolerance", "0.5", "--merge", "-q", *flags]) == 0
        return json.loads((out / "report.json").read_text())

    first = batch("--hidden-removal", "parts")
    scene = first["scene"]
    assert scene["status"] == "ok" and not scene["cached"] and len(scene["sources"]) == 3
    assert scene["triangles"] == sum(p["triangles"] for p in first["parts"])
    doc = _gltf_json(out / "scene.glb")
    roots = [doc["nodes"][i]["name"] for i in doc["scenes"][0]["nodes"]]
    assert sorted(roots) == ["body_panel", "patches", "rim"]
    again = batch("--hidden-removal", "parts")
    assert again["scene"]["cached"] and all(p["cached"] for p in again["parts"])
    changed = batch("--hidden-removal", "faces")
    assert not changed["scene"]["cached"] and changed["scene"]["scene"]["hidden_removal"] == "faces"
    assert all(p["cached"] for p in changed["parts"])  # the files stand; only the scene reran
    assert_valid(validator, [out / "scene.glb"])


CORPUS_ASSEMBLIES = ("occt/as1-oc-214-mat.stp", "occt/as1_motor.step", "occt/trj5_s1-in-214.stp",
                     "gmsh/presse_asm.step", "trimesh/box_sides.STEP")


@pytest.mark.parametrize("name", CORPUS_ASSEMBLIES)
def test_corpus_assemblies_keep_every_visible_part(name, tmp_path, validator):
    """Hidden removal by parts at the default views and resolution, on assemblies it was
    never tuned on, through `prep batch` (each file in a worker, as users run it: an
    OCCT crash on one corpus file must not take the test process): what it removes
    changes no picture from 64 other views by more than 0.1% of pixels, and the file
    still validates."""
    from conftest import CORPUS, corpus_missing

    if corpus_missing():
        pytest.skip(corpus_missing())
    from prep.cli import main
    from prep.scene.compare import view_differences

    src = CORPUS / name
    for out, flags in (("full", []), ("parts", ["--hidden-removal", "parts"])):
        assert main(["batch", str(src), "-o", str(tmp_path / out), "--tolerance-rel", "0.002", "-q", *flags]) == 0
    glb = f"{src.stem}.glb"
    report = json.loads((tmp_path / "parts" / "report.json").read_text())["parts"][0]
    record = report["scene"]
    assert record["hidden_removal"] == "parts" and record["views"] == 128
    assert report["triangles_drawn"] == record["triangles_drawn_after"] <= record["triangles_drawn_before"]
    diff = view_differences(tmp_path / "full" / glb, tmp_path / "parts" / glb, views=64, size=160)
    assert diff.max() <= 0.001, (diff.max(), record["placements_removed"])
    assert_valid(validator, [tmp_path / "parts" / glb])
