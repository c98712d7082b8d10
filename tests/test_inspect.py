"""The inspection sidecar (OUT/<stem>.inspect.json) and the _DEVIATION attribute.

In:  sample_cad/rim.step (closed, analytic faces only) run through the pipeline's stages one
     by one, so the sewn prototype's exact faces are at hand; sample_cad/body_panel.step
     (an open shell) through `prep.convert`; the wheel assembly through `prep batch`
     (`batch_wheels`); sample_cad/patches.igs through `prep batch` for the cache.
Out: assertions that the sidecar's per-triangle deviations are what the exact surfaces say
     of the written triangles, measured again here from the glTF's own float32 positions;
     that its counts, maxima and worst point agree with the glTF and report.json; that its
     open edges are the glTF's; that the _DEVIATION GLB validates and holds the per-vertex
     maxima; that the sidecar matches its schema and never outlives its glTF.
Units: mm for deviations and the part frame, metres in the glTF and the sidecar's positions.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import PANEL, PATCHES, RIM, assert_valid, read_glb, read_report
from scipy.spatial import cKDTree

from prep.report.inspect import SCHEMA_PATH, read_array, sidecar_path

TOLERANCE = 0.1  # mm
_COMPONENTS = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def _accessor(doc: dict, binary: bytes, index: int) -> np.ndarray:
    """The accessor's values as stored (integers for quantized positions: the sidecar's
    POSITION frame is theirs), through the view's byteStride where it has one."""
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    width = _WIDTH[acc["type"]]
    dtype = np.dtype(_COMPONENTS[acc["componentType"]])
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    stride = view.get("byteStride", dtype.itemsize * width)
    rows = np.frombuffer(binary, dtype=np.uint8, count=stride * acc["count"], offset=start).reshape(acc["count"], stride)
    data = np.ascontiguousarray(rows[:, :dtype.itemsize * width]).view(dtype).reshape(acc["count"], width)
    return data if width > 1 else data.reshape(-1)


def _mesh_triangles(doc: dict, binary: bytes, mesh: int) -> list[tuple[np.ndarray, np.ndarray, dict]]:
    """Per primitive of glTF mesh `mesh`: (POSITION (n, 3) float32 m, triangles (t, 3), the
    primitive), in primitive order: the order the sidecar's values follow."""
    out = []
    for prim in doc["meshes"][mesh]["primitives"]:
        pos = _accessor(doc, binary, prim["attributes"]["POSITION"])
        tri = _accessor(doc, binary, prim["indices"]).astype(np.int64).reshape(-1, 3)
        out.append((pos, tri, prim))
    return out


def _corners_m(prims) -> np.ndarray:
    """(T, 3, 3) float64: every triangle's corners in the POSITION frame, sidecar order."""
    return np.concatenate([pos[tri].astype(np.float64) for pos, tri, _ in prims])


def _sidecar(glb: Path) -> dict:
    return json.loads(sidecar_path(glb).read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def rim(tmp_path_factory):
    """The rim through every stage at 0.1 mm, written twice: plain (out/rim.glb) and with
    the _DEVIATION attribute (dev/rim.glb), each with its sidecar; plus the sewn prototype
    whose faces the triangles were measured against."""
    from prep import pipeline
    from prep.config.settings import Settings

    settings = Settings.from_options(chord_tolerance_mm=TOLERANCE, deviation_attribute=True)
    read = pipeline.read_model(str(RIM), settings)
    (proto,), (ps,) = read.model.prototypes, read.part_settings
    sewn = pipeline.sew_prototype(proto, ps, read.model.max_edge_tolerance_mm)
    meshed = pipeline.mesh_and_heal(sewn, ps, pipeline.face_presets(sewn.proto, read.names[0], ps))
    scene, report = pipeline.assemble_scene(read, settings, [meshed], sew_seconds=0.0)
    base = tmp_path_factory.mktemp("inspect_rim")
    (base / "out").mkdir()
    (base / "dev").mkdir()
    plain = pipeline.write_output(dataclasses.replace(scene, deviation_attribute=False), report,
                                  str(base / "out" / "rim.glb"), "glb", report_3d=True)
    dev = pipeline.write_output(scene, report, str(base / "dev" / "rim.glb"), "glb", report_3d=True)
    return {"faces": sewn.proto.faces, "part": scene.parts[0], "report": plain, "dev_report": dev,
            "glb": base / "out" / "rim.glb", "dev_glb": base / "dev" / "rim.glb"}


def test_rim_deviation_is_what_the_surfaces_say_of_the_written_triangles(rim):
    """Every written triangle of the rim measured again here: corners from the GLB's float32
    POSITION (back to mm in the part frame), distances from the exact face at the centroid
    and the three edge midpoints. The healed triangles (welded, zipped) must carry their
    fresh samples, the others the tessellation's."""
    from prep.kernel.tessellate import distances

    doc, binary = read_glb(rim["glb"])
    side = _sidecar(rim["glb"])
    (entry,) = side["meshes"]
    values = read_array(entry["triangle_deviation_mm"]).astype(np.float64)
    corners = _corners_m(_mesh_triangles(doc, binary, entry["mesh"]))
    assert values.shape == (len(corners),)
    part = rim["part"]
    # The part's origin from the accessors' bounds (POSITION = (p - origin) m), whole mm.
    lo_m = np.min(corners.reshape(-1, 3), axis=0)
    origin = np.round(part.positions[np.unique(part.triangles)].min(axis=0) - lo_m * 1000.0)
    corners_mm = corners * 1000.0 + origin
    # Which B-rep face each written triangle lies on: the part's triangle with that centroid.
    p = np.asarray(part.positions)
    dist, which = cKDTree(p[part.triangles].mean(axis=1)).query(corners_mm.mean(axis=1))
    assert dist.max() < 1e-4, "a written triangle that the part does not have"
    face_of = np.asarray(part.triangle_face)[which]
    again = np.full(len(corners), np.nan)
    for f in np.unique(face_of).tolist():
        sel = np.flatnonzero(face_of == f)
        c = corners_mm[sel]
        pts = np.concatenate([c.mean(axis=1), 0.5 * (c + c[:, [1, 2, 0]]).reshape(-1, 3)])
        uvs = np.repeat(part.surface_uv[part.triangles[which[sel], 0]], 4, axis=0)  # analytic: unused
        d = distances(rim["faces"][f], pts, uvs)
        again[sel] = np.maximum(d[:len(sel)], d[len(sel):].reshape(-1, 3).max(axis=1))
    assert not np.isnan(values).any(), "the rim's faces are all analytic: every triangle measured"
    # float32 positions in metres keep about 3e-5 mm at the rim's 250 mm.
    np.testing.assert_allclose(values, again, rtol=0, atol=2e-4)
    assert rim["report"].meshes[0].healing.triangles_changed > 0, "healing changed nothing to check"


def test_rim_sidecar_agrees_with_the_gltf_and_the_report(rim):
    """Triangle count, maximum and the worst point: the glTF's and report's figures."""
    doc, binary = read_glb(rim["glb"])
    side = _sidecar(rim["glb"])
    assert side["format"] == "prep-inspect" and side["version"] == 1 and side["output"] == "rim.glb"
    (entry,) = side["meshes"]
    rec = rim["report"].meshes[0]
    prims = _mesh_triangles(doc, binary, entry["mesh"])
    assert entry["triangles"] == sum(len(t) for _, t, _ in prims) == rec.triangles
    assert entry["name"] == doc["meshes"][entry["mesh"]]["name"] == "rim"
    assert doc["meshes"][entry["mesh"]]["extras"]["prep"]["part"] == entry["part"] == 0
    values = read_array(entry["triangle_deviation_mm"])
    assert entry["max_deviation_mm"] == rec.max_deviation_mm
    assert float(np.nanmax(values)) == pytest.approx(rec.max_deviation_mm, rel=1e-6)
    assert entry["tolerance_mm"] == rec.tolerance_mm == TOLERANCE
    assert float(np.nanmax(values)) <= TOLERANCE
    # worst_m: the centroid of a triangle holding the maximum, in the POSITION frame.
    corners = _corners_m(prims)
    worst = np.flatnonzero(values == np.nanmax(values))
    centroids = corners[worst].mean(axis=1)
    assert np.min(np.linalg.norm(centroids - np.asarray(entry["worst_m"]), axis=1)) < 1e-7
    # report.json's point is the same one, in the part frame, mm: a pure shift away.
    at_mm = np.asarray(rec.worst_deviation_at_mm)
    shift = at_mm - np.asarray(entry["worst_m"]) * 1000.0
    np.testing.assert_allclose(shift, np.round(shift), atol=1e-4)


def test_rim_has_no_open_or_non_manifold_edges(rim):
    (entry,) = _sidecar(rim["glb"])["meshes"]
    assert read_array(entry["open_edges_m"]).shape == (0, 2, 3)
    assert read_array(entry["non_manifold_edges_m"]).shape == (0, 2, 3)
    assert rim["report"].meshes[0].open_edges == 0


def test_deviation_attribute_validates_and_holds_the_vertex_maxima(rim, validator):
    """_DEVIATION (FLOAT SCALAR, mm) on every full-resolution primitive: per glTF vertex the
    largest sidecar value of the primitive's triangles there. The plain GLB has none, and
    the two files agree on everything else they hold."""
    assert_valid(validator, [rim["dev_glb"]])
    doc, binary = read_glb(rim["dev_glb"])
    (entry,) = _sidecar(rim["dev_glb"])["meshes"]
    values = read_array(entry["triangle_deviation_mm"])
    start = 0
    for pos, tri, prim in _mesh_triangles(doc, binary, entry["mesh"]):
        acc = doc["accessors"][prim["attributes"]["_DEVIATION"]]
        assert (acc["componentType"], acc["type"], acc["count"]) == (5126, "SCALAR", len(pos))
        dev = _accessor(doc, binary, prim["attributes"]["_DEVIATION"])
        mine = values[start:start + len(tri)]
        start += len(tri)
        expect = np.full(len(pos), -np.inf, dtype=np.float32)
        for k in range(3):
            np.maximum.at(expect, tri[:, k], mine)
        np.testing.assert_array_equal(dev, expect)
    assert start == len(values)
    assert rim["dev_report"].bytes._DEVIATION == 4 * sum(
        doc["accessors"][p["attributes"]["_DEVIATION"]]["count"] for p in doc["meshes"][entry["mesh"]]["primitives"])
    plain, _ = read_glb(rim["glb"])
    assert all("_DEVIATION" not in p["attributes"] for m in plain["meshes"] for p in m["primitives"])
    assert rim["report"].bytes._DEVIATION is None and "_DEVIATION" not in rim["report"].to_dict()["bytes"]
    assert _sidecar(rim["glb"])["meshes"] == [dict(entry)]  # the sidecar does not depend on it


def test_vertex_deviation_of_a_literal_quad():
    """Two triangles sharing the edge 1-2: the shared vertices take the larger value; a
    vertex only the unmeasured (NaN) triangle uses gets -1, never NaN (no glTF accessor
    may hold NaN)."""
    from prep.gltf.write import DEVIATION_UNMEASURED, _vertex_deviation

    tri = np.array([[0, 1, 2], [2, 1, 3]])
    got = _vertex_deviation(np.array([0.25, np.nan], dtype=np.float32), tri, 4)
    np.testing.assert_array_equal(got, np.array([0.25, 0.25, 0.25, DEVIATION_UNMEASURED], dtype=np.float32))
    got = _vertex_deviation(np.array([0.25, 0.5], dtype=np.float32), tri, 4)
    np.testing.assert_array_equal(got, np.array([0.25, 0.5, 0.5, 0.5], dtype=np.float32))


def test_deviation_attribute_with_levels_validates(tmp_path, validator):
    """With levels of detail (through the library's save): the levels reuse the full mesh's
    vertex accessors but not _DEVIATION, which describes the full mesh's triangles."""
    import prep

    glb = tmp_path / "panel.glb"
    prep.convert(PANEL, chord_tolerance_mm=1.0, lods=[0.5], deviation_attribute=True).save(glb)
    assert_valid(validator, [glb])
    doc, _ = read_glb(glb)
    full = [m for m in doc["meshes"] if "extras" in m]
    levels = [m for m in doc["meshes"] if "extras" not in m]
    assert full and levels
    assert all("_DEVIATION" in p["attributes"] for m in full for p in m["primitives"])
    assert all("_DEVIATION" not in p["attributes"] for m in levels for p in m["primitives"])


def test_open_panel_sidecar_has_the_glTF_open_edges(tmp_path):
    """The open B-spline panel: its open edges in the sidecar are the edges that one glTF
    triangle alone uses, with the vertices merged where they coincide; the count is the
    report's."""
    import prep
    from prep.mesh.edges import merge_coincident
    from prep.pipeline import write_output

    conv = prep.convert(PANEL, chord_tolerance_mm=TOLERANCE)
    glb = tmp_path / "panel.glb"
    report = write_output(conv.scene, conv.report, str(glb), "glb", report_3d=True)
    doc, binary = read_glb(glb)
    (entry,) = _sidecar(glb)["meshes"]
    open_m = read_array(entry["open_edges_m"])
    assert len(open_m) == report.meshes[0].open_edges > 0
    assert read_array(entry["non_manifold_edges_m"]).shape == (0, 2, 3)
    # The glTF's own open edges: merge coincident float32 positions, count edge uses.
    corners = _corners_m(_mesh_triangles(doc, binary, entry["mesh"]))
    flat = corners.reshape(-1, 3)
    label = merge_coincident(flat, 1e-9)
    tri = label.reshape(-1, 3)
    a, b = tri.reshape(-1), tri[:, [1, 2, 0]].reshape(-1)
    keys, counts = np.unique(np.minimum(a, b) * len(flat) + np.maximum(a, b), return_counts=True)
    boundary = set(keys[counts == 1].tolist())
    ends = cKDTree(flat).query(open_m.reshape(-1, 3).astype(np.float64))
    assert ends[0].max() == 0.0, "an open edge's end is not a written vertex"
    e = label[ends[1]].reshape(-1, 2)
    assert {int(min(x, y) * len(flat) + max(x, y)) for x, y in e} == boundary
    assert report.meshes[0].worst_deviation_at_mm is not None


def test_wheel_batch_sidecar_per_mesh(batch_wheels):
    """`prep batch` writes the sidecar beside the GLB with the defaults: one entry per
    full-resolution glTF mesh, each with the glTF's triangle count and the report's
    maximum and worst point; the file matches prep/schema/inspect.schema.json."""
    import jsonschema

    glb = batch_wheels["glb"]
    doc, binary = read_glb(glb)
    side = _sidecar(glb)
    jsonschema.Draft202012Validator(json.loads(SCHEMA_PATH.read_text(encoding="utf-8"))).validate(side)
    meshes = batch_wheels["report"]["parts"][0]["meshes"]
    assert [m["part"] for m in side["meshes"]] == list(range(len(meshes)))
    assert len({m["mesh"] for m in side["meshes"]}) == len(meshes)
    for entry in side["meshes"]:
        rec = meshes[entry["part"]]
        values = read_array(entry["triangle_deviation_mm"])
        prims = _mesh_triangles(doc, binary, entry["mesh"])
        assert entry["triangles"] == len(values) == sum(len(t) for _, t, _ in prims) == rec["triangles"]
        assert entry["name"] == doc["meshes"][entry["mesh"]]["name"] == rec["name"]
        assert entry["max_deviation_mm"] == rec["max_deviation_mm"]
        assert float(np.nanmax(values)) == pytest.approx(rec["max_deviation_mm"], rel=1e-6)
        centroids = _corners_m(prims).mean(axis=1)
        worst = np.flatnonzero(values == np.nanmax(values))
        # worst_m is the exact centroid; the file's corners are off by the grid's rounding,
        # in POSITION units as stored (grid steps for integers, metres for float32).
        near = 1e-7
        if rec["position_step_mm"] is not None:
            integer = doc["accessors"][prims[0][2]["attributes"]["POSITION"]]["componentType"] != 5126
            near += rec["position_error_mm"] / (rec["position_step_mm"] if integer else 1000.0)
            if integer:  # the sidecar's frame is the normalized one, q / 32767 (127 for BYTE)
                top = 32767 if doc["accessors"][prims[0][2]["attributes"]["POSITION"]]["componentType"] == 5122 else 127
                centroids = centroids / top
                near /= top
        assert np.min(np.linalg.norm(centroids[worst] - entry["worst_m"], axis=1)) < near
        assert len(rec["worst_deviation_at_mm"]) == 3
        assert "_DEVIATION" not in json.dumps(doc["meshes"])  # off by default


def test_sidecar_never_outlives_its_gltf(tmp_path):
    """Cache and stale files: a rerun hits the cache and keeps the sidecar; a sidecar
    changed since is rebuilt; --no-report-3d removes it (and is itself a cache hit next
    time); a stray sidecar next to a glTF made without one forces a rebuild that removes it."""
    from prep.cli import main

    out = tmp_path / "out"
    args = ["batch", str(PATCHES), "-o", str(out), "--tolerance", "1", "-q"]
    glb = out / "patches.glb"
    side = sidecar_path(glb)
    assert main(args) == 0 and side.is_file()
    first = side.read_bytes()
    assert main(args) == 0 and read_report(out)["parts"][0]["cached"]
    assert side.read_bytes() == first
    side.write_text("{}", encoding="utf-8")  # changed since: the cache must not trust it
    assert main(args) == 0 and not read_report(out)["parts"][0]["cached"]
    assert side.read_bytes() == first
    assert main(args + ["--no-report-3d"]) == 0 and not side.exists() and glb.is_file()
    assert main(args + ["--no-report-3d"]) == 0 and read_report(out)["parts"][0]["cached"]
    side.write_bytes(first)  # stray: the last run wrote none
    assert main(args + ["--no-report-3d"]) == 0 and not read_report(out)["parts"][0]["cached"]
    assert not side.exists()
