"""Delivery: quantized attributes (KHR_mesh_quantization) and meshopt compression
(EXT_meshopt_compression) keep the deviation guarantee, as measured on the file.

Each sample is converted once (prep.convert, real OpenCASCADE) and written four ways: float
(quantize off), quantized, compressed, compressed with fallback data. The written files are
read back through prep's own reader (which decodes both extensions), and the triangles as
a viewer gets them are measured against the exact B-rep surfaces (prep.kernel.tessellate's
distances): within the tolerance, and each vertex moved by no more than the report says.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from conftest import SAMPLES, assert_valid

from prep.gltf import codes
from prep.gltf.read import read_gltf
from prep.gltf.write import MeshLayout, write_glb

CASES = {
    "rim": ("rim.step", 0.1),
    "body_panel": ("body_panel.step", 0.1),
    "patches": ("patches.igs", 0.05),
}
VARIANTS = {
    "float": dict(quantize=False),
    "quantized": dict(quantize=True),
    "meshopt": dict(quantize=True, compress="meshopt"),
    "fallback": dict(quantize=True, compress="meshopt", compress_fallback=True),
}


@pytest.fixture(scope="module")
def converted():
    """name -> (Conversion, prototype faces); one conversion per sample."""
    import prep
    from prep.kernel.read import read_cad

    out = {}
    for name, (file, tol) in CASES.items():
        conversion = prep.convert(str(SAMPLES / file), chord_tolerance_mm=tol)
        model = read_cad(SAMPLES / file)
        assert len(model.prototypes) == 1
        out[name] = (conversion, model.prototypes[0].faces)
    return out


@pytest.fixture(scope="module")
def written(converted, tmp_path_factory):
    """(name, variant) -> (scene, path, [MeshLayout], byte counts)."""
    folder = tmp_path_factory.mktemp("delivery")
    out = {}
    for name, (conversion, _) in converted.items():
        for variant, fields in VARIANTS.items():
            scene = dataclasses.replace(conversion.scene, **fields)
            layout: list[MeshLayout] = []
            path = folder / f"{name}-{variant}.glb"
            counts = write_glb(scene, path, layout=layout)
            out[name, variant] = (scene, path, layout, counts)
    return out


def _file_triangles(path, layout: MeshLayout) -> np.ndarray:
    """(T, 3, 3) float64 mm, part frame: the corners of the mesh's triangles as decoded from
    the file, in its written order (`layout.triangles`)."""
    g = read_gltf(path)
    mesh = g.document["meshes"][layout.mesh]
    corners = []
    for prim in mesh["primitives"]:
        pos = np.asarray(g.accessors[prim["attributes"]["POSITION"]], dtype=np.float64)
        idx = np.asarray(g.accessors[prim["indices"]], dtype=np.int64).reshape(-1, 3)
        corners.append(pos[idx])
    # The nodes' scale turns POSITION units into metres: layout.position_unit_m of them.
    return np.concatenate(corners) * (layout.position_unit_m / codes.MM_TO_M) + layout.origin_mm


def _aligned(tris: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """`tris` (T, 3, 3) with each triangle's corners rotated (winding kept) to best match
    `reference`'s: meshoptimizer's index codec may start a triangle at another corner."""
    options = [np.roll(tris, -k, axis=1) for k in range(3)]
    err = np.stack([np.abs(o - reference).max(axis=(1, 2)) for o in options])
    best = err.argmin(axis=0)
    return np.stack(options)[best, np.arange(len(tris))]


def _measured(faces, part, layout: MeshLayout, tris_mm: np.ndarray) -> float:
    """Largest distance from the exact surfaces of the file's triangles at their corners,
    centroids and edge midpoints, mm; each sample's (u, v) guess its own corner's (as the
    healing remeasure does, so that a seam does not send it to the far side)."""
    from prep.kernel.tessellate import distances

    part_tris = np.asarray(part.triangles)[layout.triangles]
    face_of = np.asarray(part.triangle_face)[layout.triangles]
    uv = np.asarray(part.surface_uv)
    worst = 0.0
    for f in np.unique(face_of).tolist():
        sel = face_of == f
        t = tris_mm[sel]
        guess = uv[part_tris[sel]]  # (k, 3, 2)
        pts = np.concatenate([t.reshape(-1, 3), t.mean(axis=1),
                              0.5 * (t + t[:, [1, 2, 0]]).reshape(-1, 3)])
        uvs = np.concatenate([guess.reshape(-1, 2), guess[:, 0], guess.reshape(-1, 2)])
        d = distances(faces[f], pts, uvs)
        if d is not None and len(d):
            worst = max(worst, float(np.nanmax(d)))
    return worst


@pytest.mark.parametrize("variant", ["quantized", "meshopt", "fallback"])
@pytest.mark.parametrize("name", list(CASES))
def test_the_file_as_written_keeps_the_tolerance(converted, written, name, variant):
    conversion, faces = converted[name]
    scene, path, layout, _ = written[name, variant]
    _, tol = CASES[name]
    record = conversion.report.meshes[0]
    (lay,) = layout
    part = scene.parts[lay.part]
    # Every vertex moved by exactly what the layout (and so the report) says, never more.
    exact = np.asarray(part.positions, dtype=np.float64)[np.asarray(part.triangles)[lay.triangles]]
    tris = _aligned(_file_triangles(path, lay), exact)
    moved = float(np.sqrt(((tris - exact) ** 2).sum(axis=2)).max())
    # float32 dequantization (q / 32767 as a reader computes it) adds up to 2^-24 of the reach
    reach = float(np.abs(exact - lay.origin_mm).max())
    assert moved == pytest.approx(lay.position_error_mm, abs=1e-7 * reach + 1e-9)
    budget = tol - record.max_deviation_mm
    assert moved <= max(budget, 0.0) + 1e-4 * tol or lay.position_step_mm is None
    # The triangles a viewer draws, measured against the exact surfaces.
    measured = _measured(faces, part, lay, tris)
    assert measured <= tol * (1 + 1e-9), f"{name} {variant}: {measured:.5f} mm over {tol} mm"
    # The mesh's extras (and so report.json) carry the deviation of the file as written.
    extras = read_gltf(path).document["meshes"][lay.mesh]["extras"]["prep"]
    if lay.position_step_mm is not None:
        assert extras["max_deviation_mm"] == pytest.approx(record.max_deviation_mm + lay.position_error_mm)
        assert extras["position_quantization_mm"] == pytest.approx(lay.position_error_mm)
        assert extras["max_deviation_mm"] <= tol
    else:
        assert extras["max_deviation_mm"] == pytest.approx(record.max_deviation_mm)


def test_variants_decode_to_the_same_mesh(written):
    for name in CASES:
        float_tris = None
        for variant in VARIANTS:
            _, path, (lay,), _ = written[name, variant]
            tris = _file_triangles(path, lay)
            if float_tris is not None:
                tris = _aligned(tris, float_tris)
            if float_tris is None:
                float_tris = tris
                continue
            # Same triangles in the same order; corners within the grid's rounding.
            assert tris.shape == float_tris.shape
            assert np.abs(tris - float_tris).max() <= lay.position_error_mm + 1e-6
        # The fallback copy holds the very data that the compressed streams decode to.
        _, p_meshopt, (a,), _ = written[name, "meshopt"]
        _, p_fallback, (b,), _ = written[name, "fallback"]
        assert np.array_equal(_file_triangles(p_meshopt, a), _file_triangles(p_fallback, b))


def test_compression_and_quantization_save_bytes(written):
    for name in CASES:
        sizes = {v: written[name, v][3]["total"] for v in VARIANTS}
        print(f"\n{name}: {sizes}, meshopt / quantized {sizes['meshopt'] / sizes['quantized']:.2f}")
        assert sizes["quantized"] < 0.8 * sizes["float"], (name, sizes)
        # Measured 0.43, 0.64, 0.43 (rim, body_panel, patches): the body panel's mesh,
        # leaner since the optimize stage is on by default, codes less well (under 0.6
        # before).
        assert sizes["meshopt"] < 0.7 * sizes["quantized"], (name, sizes)
        # The fallback carries the plain data as well as the compressed streams.
        assert sizes["fallback"] > sizes["quantized"]


def test_extensions_are_declared(written):
    for (name, variant), (_, path, _, _) in written.items():
        doc = read_gltf(path).document
        used, required = set(doc.get("extensionsUsed", ())), set(doc.get("extensionsRequired", ()))
        accessors = doc["accessors"]
        integer_attrs = any(
            accessors[a]["componentType"] != codes.FLOAT
            for m in doc["meshes"] for p in m["primitives"]
            for k, a in p["attributes"].items() if k in ("POSITION", "NORMAL", "TANGENT"))
        assert (codes.KHR_MESH_QUANTIZATION in required) == integer_attrs == (variant != "float")
        compressed = any(codes.EXT_MESHOPT_COMPRESSION in v.get("extensions", {}) for v in doc["bufferViews"])
        assert compressed == (variant in ("meshopt", "fallback"))
        assert (codes.EXT_MESHOPT_COMPRESSION in used) == compressed
        # Without fallback data the file cannot be read without the extension.
        assert (codes.EXT_MESHOPT_COMPRESSION in required) == (variant == "meshopt")
        if variant == "meshopt":
            fallback = [b for b in doc["buffers"] if "uri" not in b and
                        b.get("extensions", {}).get(codes.EXT_MESHOPT_COMPRESSION, {}).get("fallback")]
            assert len(fallback) == 1


def test_normals_tangents_and_texcoords_stay_close(written):
    for name in CASES:
        fg = read_gltf(written[name, "float"][1])
        qg = read_gltf(written[name, "quantized"][1])
        for fm, qm in zip(fg.document["meshes"], qg.document["meshes"]):
            for fp, qp in zip(fm["primitives"], qm["primitives"]):
                for key in ("NORMAL", "TANGENT"):
                    if key not in fp["attributes"]:
                        continue
                    a = np.asarray(fg.accessors[fp["attributes"][key]], dtype=np.float64)
                    b = np.asarray(qg.accessors[qp["attributes"][key]], dtype=np.float64)
                    # unit to within 1% (8-bit), direction within 1 degree
                    assert np.abs(np.linalg.norm(b[:, :3], axis=1) - 1).max() < 0.01
                    cos = (a[:, :3] * b[:, :3]).sum(axis=1) / np.linalg.norm(b[:, :3], axis=1)
                    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 1.0, (name, key)
                    if key == "TANGENT":
                        assert np.array_equal(a[:, 3], b[:, 3])
                if "TEXCOORD_0" in fp["attributes"]:
                    a = np.asarray(fg.accessors[fp["attributes"]["TEXCOORD_0"]], dtype=np.float64)
                    b = np.asarray(qg.accessors[qp["attributes"]["TEXCOORD_0"]], dtype=np.float64)
                    r = 2.0 ** np.ceil(np.log2(max(np.abs(a).max(), 1e-30)))
                    assert np.abs(b * r - a).max() <= r / 65535 + 1e-7
        # The tilings grow by what the coordinates shrank, so textures land where they did.
        for fmat, qmat in zip(fg.document.get("materials", ()), qg.document.get("materials", ())):
            fpaint = fmat.get("extensions", {}).get(codes.PREP_MATERIALS_SHADING, {}).get("paint")
            if fpaint:
                qpaint = qmat["extensions"][codes.PREP_MATERIALS_SHADING]["paint"]
                ratio = qpaint["flakeTiling"] / fpaint["flakeTiling"]
                assert ratio >= 1 and np.log2(ratio) == int(np.log2(ratio))
                assert qpaint["orangePeelTiling"] == pytest.approx(fpaint["orangePeelTiling"] * ratio)


def test_a_spent_budget_keeps_float_positions(converted, tmp_path):
    conversion, _ = converted["rim"]
    scene = conversion.scene
    record = conversion.report.meshes[0]
    # The part's extras as if the mesh had used the whole tolerance.
    extras = [dict(e, prep=dict(e["prep"], max_deviation_mm=record.tolerance_mm)) for e in scene.part_extras]
    for compress in ("none", "meshopt"):
        layout: list = []
        write_glb(dataclasses.replace(scene, part_extras=tuple(extras), quantize=True, compress=compress),
                  tmp_path / f"spent-{compress}.glb", layout=layout)
        (lay,) = layout
        assert lay.position_step_mm is None and lay.position_unit_m == 1.0
        doc = read_gltf(tmp_path / f"spent-{compress}.glb").document
        pos = doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]
        assert doc["accessors"][pos]["componentType"] == codes.FLOAT
        assert doc["meshes"][0]["extras"]["prep"]["max_deviation_mm"] == record.tolerance_mm


@pytest.mark.parametrize("compress", ["none", "meshopt"])
def test_integer_positions_where_the_budget_allows(converted, tmp_path, validator, compress):
    """Given room (the extras as if the mesh had been exact), positions become SHORT on a
    power-of-two grid placed by the node's scale; the file still measures within tolerance."""
    conversion, faces = converted["rim"]
    scene = conversion.scene
    record = conversion.report.meshes[0]
    extras = [dict(e, prep=dict(e["prep"], max_deviation_mm=0.0)) for e in scene.part_extras]
    path = tmp_path / f"room-{compress}.glb"
    layout: list = []
    write_glb(dataclasses.replace(scene, part_extras=tuple(extras), quantize=True, compress=compress),
              path, layout=layout)
    (lay,) = layout
    g = read_gltf(path)
    pos = g.document["meshes"][0]["primitives"][0]["attributes"]["POSITION"]
    assert g.document["accessors"][pos]["componentType"] == codes.SHORT
    step = lay.position_step_mm
    assert g.document["accessors"][pos]["normalized"] is True
    assert np.log2(step) == int(np.log2(step)) and lay.position_unit_m == pytest.approx(step * codes.MM_TO_M * 32767)
    # Uncompressed, the finest step SHORT holds (same bytes, least error); compressed, the
    # coarsest the budget allows.
    reach = np.abs(np.asarray(scene.parts[0].positions) - lay.origin_mm).max()
    if compress == "none":
        assert reach / 32767 <= step < 2 * reach / 32767
    else:
        assert np.sqrt(3) / 2 * step <= record.tolerance_mm < np.sqrt(3) * step
    assert lay.position_error_mm <= np.sqrt(3) / 2 * step
    node = next(n for n in g.document["nodes"] if n.get("mesh") == lay.mesh)
    assert node["scale"] == [pytest.approx(step * codes.MM_TO_M * 32767)] * 3
    part = scene.parts[lay.part]
    exact = np.asarray(part.positions, dtype=np.float64)[np.asarray(part.triangles)[lay.triangles]]
    tris = _aligned(_file_triangles(path, lay), exact)
    assert np.sqrt(((tris - exact) ** 2).sum(axis=2)).max() == pytest.approx(lay.position_error_mm, abs=1e-7 * reach)
    measured = _measured(faces, part, lay, tris)
    assert measured <= record.max_deviation_mm + lay.position_error_mm + 1e-6
    assert_valid(validator, [str(path)])


def test_validator_is_clean(written, validator):
    assert_valid(validator, [str(p) for _, p, _, _ in written.values()])


def test_batch_reports_the_file_as_written(tmp_path):
    """Through `prep batch`: report.json's deviation includes the grid's, within tolerance."""
    import json
    import subprocess
    import sys

    out = tmp_path / "out"
    cmd = [str(Path(sys.executable).with_name("prep")), "batch", str(SAMPLES / "rim.step"), "-o", str(out),
           "--tolerance", "0.1", "--compress", "meshopt", "--no-report-3d"]
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    report = json.loads((out / "report.json").read_text())
    (entry,) = report["parts"]
    (mesh,) = entry["meshes"]
    assert mesh["guarantee"] == "met"
    assert mesh["position_step_mm"] is not None
    assert mesh["max_deviation_mm"] == pytest.approx(mesh["mesh_max_deviation_mm"] + mesh["position_error_mm"],
                                                     abs=1e-12) or mesh["healing"]["changed_max_deviation_mm"] > 0
    assert mesh["max_deviation_mm"] <= mesh["tolerance_mm"]
    assert entry["max_deviation_mm"] == mesh["max_deviation_mm"]


def test_prep_renders_the_compressed_file_like_the_float_one(written):
    """prep's renderer (llvmpipe) reads the quantized and compressed files; pictures match
    the float file's but where 8-bit normals move a highlight: at most 1% of pixels off by
    more than 8/255 (measured at 320x240: rim 0.38%, body panel 0.18%, highlights only)."""
    from prep.render import render_file

    for name in ("rim", "body_panel"):
        base = render_file(written[name, "float"][1], (320, 240), samples=0).astype(int)
        assert (np.abs(base - base[0, 0]).max(axis=-1) > 8).mean() > 0.05  # the part is in view
        for variant in ("quantized", "meshopt"):
            img = render_file(written[name, variant][1], (320, 240), samples=0).astype(int)
            off = (np.abs(img - base).max(axis=-1) > 8).mean()
            assert off <= 0.01, (name, variant, off)
