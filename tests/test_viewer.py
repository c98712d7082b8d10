"""A real viewer: three.js's GLTFLoader in headless Chromium loads and renders GLB files.

In:  (1) a tiny hand-made GLB written here (a box with a KHR_materials_clearcoat +
     KHR_materials_ior material, and one box mesh with KHR_materials_anisotropy and
     TANGENT placed by four nodes), which checks the harness itself;
     (2) sample_cad/wheel_assembly.step converted by prep's real CLI
     (`prep batch ... --tolerance 0.5`: conftest.batch_wheels, shared with test_batch);
     (3) sample_cad/rim.step converted three ways at the same tolerance:
     `--no-quantize` (float32), the default (KHR_mesh_quantization: SHORT positions under a
     node scale, BYTE normals / tangents) and `--compress meshopt` (EXT_meshopt_compression,
     required; decoded by three's MeshoptDecoder, which page.mjs gives GLTFLoader).
     Each GLB is rendered once by tests/viewer/three_render.mjs (Node + playwright-core +
     Debian's /usr/bin/chromium, three.js from .tools/node_modules).
Out: assertions on the viewer's JSON report: the 256x256 frame is not blank (share of
     non-background pixels, shading spread inside the parts), the materials three.js built
     carry clearcoat / anisotropy, the instanced mesh is one geometry drawn by four nodes,
     and the page logged no errors; for (3), on 128x128 frames, that the quantized and the
     compressed file load cleanly and match the float32 one: the same triangle count, the
     world-space box of the decoded vertices within the file's position-grid error
     (extras.prep.position_quantization_mm), and the same picture within a few levels
     (thresholds and measured values at DELIVERY below). Pixel values 0..255, lengths m
     unless named _mm.

Skips when node or chromium ($PREP_CHROMIUM, default /usr/bin/chromium) is missing
(`make test` installs both); a missing three / playwright-core is installed into .tools
with the same command as the glTF validator.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import BATCH_TOLERANCE, REPO, RIM, read_glb

from prep.gltf import validate
from prep.errors import PrepError

SCRIPT = REPO / "tests" / "viewer" / "three_render.mjs"
# Debian's package by default (what `make test` installs); $PREP_CHROMIUM points elsewhere.
CHROMIUM = Path(os.environ.get("PREP_CHROMIUM", "/usr/bin/chromium"))
TOOLS = REPO / ".tools"
SIZE = 256
# Not blank: at least this share of pixels is not the clear colour ...
MIN_FOREGROUND = 0.03
# ... and the parts are shaded, not a flat silhouette (luma std over part pixels, 0..255).
MIN_FG_LUMA_STD = 3.0


# --------------------------------------------------------------------------- harness


@pytest.fixture(scope="module")
def viewer():
    """run(glb, png, size=SIZE) -> the script's JSON report; skips without node or chromium."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not on PATH; the viewer test drives Chromium from Node.js "
                    "(make test installs it)")
    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"{CHROMIUM} not found; the viewer test needs Debian's chromium "
                    "(apt-get install chromium; make test installs it)")
    wanted = [TOOLS / "node_modules" / p / "package.json" for p in ("three", "playwright-core")]
    if not all(p.is_file() for p in wanted):
        # Same pinned install as the validator's (prep/gltf/validator/package.json lists both).
        try:
            validate.install_validator()
        except PrepError as e:
            pytest.fail(f"{e}\nInstall by hand, from {REPO}: {validate.INSTALL_COMMAND}")
        missing = [str(p.parent) for p in wanted if not p.is_file()]
        if missing:
            pytest.fail(f"still missing after install: {missing}")

    def run(glb: Path, png: Path, size: int = SIZE) -> dict:
        cmd = [node, str(SCRIPT), str(glb), "--size", str(size), "--png", str(png),
               "--timeout", "60", "--tools", str(TOOLS), "--chromium", str(CHROMIUM)]
        # The script enforces its own 60 s; this outer limit only catches a hung node.
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=90)
        lines = proc.stdout.strip().splitlines()
        try:
            report = json.loads(lines[-1])
        except (IndexError, ValueError):
            pytest.fail(f"viewer printed no JSON (exit {proc.returncode}); "
                        f"stderr: {proc.stderr.strip()[-2000:]}")
        if not report.get("ok"):
            pytest.fail(f"viewer failed (exit {proc.returncode}): {report.get('error')}\n"
                        f"page errors: {report.get('page_errors')}\n"
                        f"console: {report.get('console')}\n"
                        f"failed requests: {report.get('failed_requests')}")
        return report

    return run


def material_of(report: dict, mesh_word: str) -> dict:
    """The one material the glTF mesh whose name contains `mesh_word` is drawn with."""
    meshes = [m for m in report["meshes"] if mesh_word in (m["name"] or "").lower()]
    assert len(meshes) == 1, f"meshes named *{mesh_word}*: {[m['name'] for m in report['meshes']]}"
    objs = [o for o in report["objects"] if o["mesh"] == meshes[0]["index"]]
    mats = {i for o in objs for i in o["materials"]}
    assert len(mats) == 1, f"{mesh_word} uses materials {mats}"
    return report["materials"][mats.pop()]


def report_geometry(report: dict, mesh_word: str) -> dict:
    """The geometry three.js built for the first glTF mesh whose name contains `mesh_word`."""
    mesh = next(m for m in report["meshes"] if mesh_word in (m["name"] or "").lower())
    return report["geometries"][mesh["geometries"][0]]


def assert_not_blank(report: dict) -> None:
    img = report["image"]
    where = f"(frame: {report.get('png')}, stats: {img})"
    assert img["foreground_fraction"] > MIN_FOREGROUND, f"picture is (nearly) blank {where}"
    assert img["fg_luma_std"] > MIN_FG_LUMA_STD, f"parts are a flat silhouette {where}"
    assert max(img["std_rgb"]) > MIN_FG_LUMA_STD, f"no contrast in the frame {where}"


def assert_no_page_errors(report: dict) -> None:
    errors = [c["text"] for c in report["console"] if c["type"] == "error"]
    assert not report["page_errors"], report["page_errors"]
    assert not errors, errors
    assert not report["failed_requests"], report["failed_requests"]


def assert_instanced(report: dict, mesh_word: str, count: int) -> None:
    """The mesh named *mesh_word* is placed by `count` nodes sharing one geometry."""
    meshes = [m for m in report["meshes"] if mesh_word in (m["name"] or "").lower()]
    assert len(meshes) == 1, [m["name"] for m in report["meshes"]]
    mesh = meshes[0]
    assert mesh["node_count"] == count, mesh
    assert len(mesh["geometries"]) == 1, f"{mesh_word} copied per node: {mesh}"
    geom = report["geometries"][mesh["geometries"][0]]
    assert geom["users"] == count, geom


# --------------------------------------------------------------------------- (1) hand-made GLB


def _box(half) -> dict[str, np.ndarray]:
    """Axis-aligned box centred at the origin: 6 faces x 4 corners, outward CCW winding,
    per-face normals and a unit tangent in each face (w = +1)."""
    half = np.asarray(half, dtype=np.float64)
    pos, nrm, tan, idx = [], [], [], []
    for a in range(3):
        for s in (1.0, -1.0):
            n = np.zeros(3); n[a] = s
            u_ax, v_ax = (a + 1) % 3, (a + 2) % 3
            if s < 0:  # swap so that u x v still points along the outward normal
                u_ax, v_ax = v_ax, u_ax
            u = np.zeros(3); u[u_ax] = 1.0
            v = np.zeros(3); v[v_ax] = 1.0
            base = len(pos)
            for cu, cv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                pos.append((n + cu * u + cv * v) * half)
                nrm.append(n)
                tan.append([*u, 1.0])
            idx += [base, base + 1, base + 2, base, base + 2, base + 3]
    return {"POSITION": np.array(pos, np.float32), "NORMAL": np.array(nrm, np.float32),
            "TANGENT": np.array(tan, np.float32), "indices": np.array(idx, np.uint16)}


def _glb(doc: dict, blob: bytes) -> bytes:
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)      # JSON chunk pads with spaces, BIN with zeros (spec)
    blob += b"\0" * (-len(blob) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(blob), 0x004E4942) + blob
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def tiny_car_glb() -> bytes:
    """A red clear-coated body box and one brushed-metal wheel box used by four nodes."""
    blob = bytearray()
    views, accessors = [], []

    def add(arr: np.ndarray, target: int, gltf_type: str, with_bounds: bool) -> int:
        blob.extend(b"\0" * (-len(blob) % 4))
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": arr.nbytes, "target": target})
        blob.extend(arr.tobytes())
        acc = {"bufferView": len(views) - 1, "count": len(arr),
               "componentType": 5123 if arr.dtype == np.uint16 else 5126, "type": gltf_type}
        if with_bounds:
            acc["min"] = arr.min(axis=0).tolist()
            acc["max"] = arr.max(axis=0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    def primitive(box: dict, material: int, tangents: bool) -> dict:
        attrs = {"POSITION": add(box["POSITION"], 34962, "VEC3", True),
                 "NORMAL": add(box["NORMAL"], 34962, "VEC3", False)}
        if tangents:  # anisotropy's direction is the tangent; the plain box needs none
            attrs["TANGENT"] = add(box["TANGENT"], 34962, "VEC4", False)
        return {"attributes": attrs, "indices": add(box["indices"], 34963, "SCALAR", False),
                "material": material}

    body = primitive(_box([1.0, 0.3, 0.5]), 0, tangents=False)
    rim = primitive(_box([0.25, 0.25, 0.08]), 1, tangents=True)
    corners = [("FL", 0.7, 0.55), ("FR", 0.7, -0.55), ("RL", -0.7, 0.55), ("RR", -0.7, -0.55)]
    doc = {
        "asset": {"version": "2.0", "generator": "prep tests/test_viewer.py"},
        "extensionsUsed": ["KHR_materials_anisotropy", "KHR_materials_clearcoat", "KHR_materials_ior"],
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "car", "children": [1, 2, 3, 4, 5]},
                  {"name": "body", "mesh": 0}]
                 + [{"name": f"rim_{c}", "mesh": 1, "translation": [x, -0.3, z]} for c, x, z in corners],
        "meshes": [{"name": "body", "primitives": [body]}, {"name": "rim", "primitives": [rim]}],
        "materials": [
            {"name": "metallic_paint",
             "pbrMetallicRoughness": {"baseColorFactor": [0.5, 0.02, 0.03, 1.0],
                                      "metallicFactor": 0.0, "roughnessFactor": 0.4},
             "extensions": {"KHR_materials_clearcoat": {"clearcoatFactor": 1.0,
                                                        "clearcoatRoughnessFactor": 0.05},
                            "KHR_materials_ior": {"ior": 1.4}}},
            {"name": "brushed_aluminium",
             "pbrMetallicRoughness": {"baseColorFactor": [0.9, 0.9, 0.92, 1.0],
                                      "metallicFactor": 1.0, "roughnessFactor": 0.35},
             "extensions": {"KHR_materials_anisotropy": {"anisotropyStrength": 0.6,
                                                         "anisotropyRotation": 0.5}}},
        ],
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": len(blob) + (-len(blob) % 4)}],
    }
    return _glb(doc, bytes(blob))


@pytest.fixture(scope="module")
def tiny_glb(tmp_path_factory) -> Path:
    glb = tmp_path_factory.mktemp("viewer_tiny") / "tiny_car.glb"
    glb.write_bytes(tiny_car_glb())
    return glb


@pytest.fixture(scope="module")
def tiny(tiny_glb, viewer):
    return {"glb": tiny_glb, "report": viewer(tiny_glb, tiny_glb.with_suffix(".png"))}


def test_tiny_glb_is_valid(tiny_glb, validator):
    """The harness's own input is clean glTF, so its failures are the viewer's."""
    r = validator([tiny_glb])[str(tiny_glb)]
    assert r["numErrors"] == 0 and r["numWarnings"] == 0, r["messages"][:5]


def test_tiny_renders_and_reads_extensions(tiny):
    rep = tiny["report"]
    assert_no_page_errors(rep)
    assert_not_blank(rep)
    # The camera fit frames the whole model: the parts span a good part of the frame but
    # do not run off its edges.
    x0, y0, x1, y1 = rep["image"]["fg_bbox"]
    assert max(x1 - x0, y1 - y0) > 0.4 * SIZE, rep["image"]
    assert x0 > 0 and y0 > 0 and x1 < SIZE - 1 and y1 < SIZE - 1, rep["image"]

    body = material_of(rep, "body")
    assert body["type"] == "MeshPhysicalMaterial", body
    assert body["clearcoat"] == pytest.approx(1.0) and body["clearcoatRoughness"] == pytest.approx(0.05)
    assert body["ior"] == pytest.approx(1.4)
    assert body["anisotropy"] == 0

    rim = material_of(rep, "rim")
    assert rim["type"] == "MeshPhysicalMaterial", rim
    assert rim["anisotropy"] == pytest.approx(0.6) and rim["anisotropyRotation"] == pytest.approx(0.5)
    assert rim["metalness"] == pytest.approx(1.0) and rim["clearcoat"] == 0

    assert_instanced(rep, "rim", 4)
    rim_geom = report_geometry(rep, "rim")
    assert "tangent" in rim_geom["attributes"], rim_geom
    assert "tangent" not in report_geometry(rep, "body")["attributes"]


# --------------------------------------------------------------------------- (2) prep's wheel assembly


@pytest.fixture(scope="module")
def wheels(tmp_path_factory, viewer, batch_wheels):
    glb = batch_wheels["glb"]
    assert batch_wheels["code"] == 0 and glb.is_file(), (batch_wheels["code"], batch_wheels["report"])
    # The picture goes beside, not into, the shared output folder (test_batch lists it).
    png = tmp_path_factory.mktemp("viewer_wheels") / "wheel_assembly.png"
    return {"glb": glb, "report": viewer(glb, png)}


def test_wheels_picture_not_blank(wheels):
    assert_not_blank(wheels["report"])


def test_wheels_no_page_errors(wheels):
    assert_no_page_errors(wheels["report"])


def test_wheels_body_has_clearcoat(wheels):
    body = material_of(wheels["report"], "body")
    assert body["type"] == "MeshPhysicalMaterial" and (body["clearcoat"] or 0) > 0, body


def test_wheels_rim_has_anisotropy(wheels):
    rim = material_of(wheels["report"], "rim")
    assert rim["type"] == "MeshPhysicalMaterial" and (rim["anisotropy"] or 0) > 0, rim


def test_wheels_rim_one_geometry_four_nodes(wheels):
    assert_instanced(wheels["report"], "rim", 4)


# --------------------------------------------------------------------------- (3) delivery options

# sample_cad/rim.step at the batch tests' coarse tolerance (0.5 mm): enough deviation budget
# is left that prep writes normalized SHORT positions under a node scale, besides BYTE normals
# and tangents, so three.js has to dequantize all of them; its brushed-aluminium anisotropy
# follows the tangents, which makes the picture sensitive to how they were decoded.
# (body_panel.step was tried first: smooth and gently lit, it rendered nearly the same with
# its normals and tangents deleted, 1.7 levels mean difference, so it could not tell.)
DELIVERY = {"plain": ["--no-quantize"], "quantized": [], "meshopt": ["--compress", "meshopt"]}
# The pictures are compared on a smaller canvas than the other tests': they need no detail,
# only the same pixels from each file.
DELIVERY_SIZE = 128
# A "level" is one step of 0..255 in a channel; two pictures agree at a pixel when no channel
# differs by more than LEVELS. Measured on rim.step, SwiftShader, three r187, 128 px (the
# part covers 28 % of the frame), against the plain file's picture (a second render of which
# is identical, 0 levels everywhere):
#                         quantized  meshopt   quantized file with TANGENT deleted
#   frame within 8        99.62 %    99.46 %   86.1 %
#   part within 8         98.6 %     98.1 %    50.1 %
#   part mean             1.01       1.24      16.7 levels
#   silhouette changed    0          1 pixel   0
# The residue is the 8-bit normals and tangents (a direction step of up to ~0.5 degrees)
# under the sharp anisotropic highlight, and with meshopt a coarser position grid (prep picks
# 0.125 mm steps there, 7.8 um without compression): a few pixels where a spoke's edge moves
# change a lot (largest 124 and 244 levels), so the checks are shares and a mean, not a
# maximum. Each threshold sits between the good files and the broken one with room on both
# sides.
LEVELS = 8
MIN_SHARE_WITHIN = 0.99        # of all pixels, within LEVELS
MIN_PART_SHARE_WITHIN = 0.95   # of the part's pixels (part in either picture), within LEVELS
MAX_PART_MEAN_LEVELS = 3.0     # mean of the largest channel difference over the part's pixels
MAX_SILHOUETTE_CHANGE = 0.005  # pixels part in one picture, background in the other, / part pixels
# Float32 metres of the plain file and three's float arithmetic, on top of the grid's error.
FLOAT_SLACK_M = 1e-6
# Where a file does not say its grid's error: the 0.1 mm.
DEFAULT_QUANTIZATION_MM = 0.1


def file_triangles(doc: dict) -> int:
    """Triangles the default scene of a glTF document draws: its nodes' meshes' triangle
    primitives (index counts / 3; MSFT_lod's coarser levels are not in the scene)."""
    count = 0
    stack = list(doc["scenes"][doc.get("scene", 0)]["nodes"])
    while stack:
        node = doc["nodes"][stack.pop()]
        stack.extend(node.get("children", []))
        if "mesh" not in node:
            continue
        for prim in doc["meshes"][node["mesh"]]["primitives"]:
            assert prim.get("mode", 4) == 4, prim
            n = doc["accessors"][prim["indices"]]["count"] if "indices" in prim else \
                doc["accessors"][prim["attributes"]["POSITION"]]["count"]
            count += n // 3
    return count


def quantization_mm(doc: dict) -> float:
    """The largest position-grid error the file's meshes state (extras.prep), mm; 0 where
    every mesh says none (float32 positions), DEFAULT_QUANTIZATION_MM where one says nothing."""
    worst = 0.0
    for mesh in doc["meshes"]:
        prep_extras = (mesh.get("extras") or {}).get("prep")
        if not isinstance(prep_extras, dict):
            return DEFAULT_QUANTIZATION_MM
        worst = max(worst, float(prep_extras.get("position_quantization_mm", 0.0)))
    return worst


@pytest.fixture(scope="module")
def delivered(tmp_path_factory, viewer):
    """rim.step converted three ways and rendered: {way: {"doc", "report", "pixels", "png"}}."""
    from prep.cli import main
    from prep.materials.textures import decode_png

    root = tmp_path_factory.mktemp("viewer_delivery")
    out = {}
    for way, flags in DELIVERY.items():
        folder = root / way
        code = main(["batch", str(RIM), "-o", str(folder), "--tolerance", BATCH_TOLERANCE, "-q", *flags])
        glb = folder / "rim.glb"
        assert code == 0 and glb.is_file(), (way, code)
        png = root / f"{way}.png"
        report = viewer(glb, png, DELIVERY_SIZE)
        pixels = np.rint(decode_png(png.read_bytes())[..., :3] * 255).astype(np.int32)
        out[way] = {"doc": read_glb(glb)[0], "report": report, "pixels": pixels, "png": png}
    return out



def _attribute_types(doc: dict) -> dict[str, set[int]]:
    types: dict[str, set[int]] = {}
    for mesh in doc["meshes"]:
        for prim in mesh["primitives"]:
            for name, acc in prim["attributes"].items():
                types.setdefault(name, set()).add(doc["accessors"][acc]["componentType"])
    return types


def test_delivery_files_are_what_they_claim(delivered):
    """The three files differ the way their options say, so the checks below compare a
    quantized and a meshopt-compressed file against a float32 one (5126: FLOAT)."""
    plain, quant, packed = (delivered[w]["doc"] for w in DELIVERY)
    assert set(plain.get("extensionsUsed", [])).isdisjoint({"KHR_mesh_quantization", "EXT_meshopt_compression"})
    assert all(t == {5126} for t in _attribute_types(plain).values()), _attribute_types(plain)
    for doc in (quant, packed):
        types = _attribute_types(doc)
        assert "KHR_mesh_quantization" in doc.get("extensionsRequired", []), doc.get("extensionsRequired")
        # Integer positions (dequantized by the node's scale) are what makes this worth
        # testing; a sample that gets float32 positions needs a coarser tolerance.
        assert 5126 not in types["POSITION"] and 5126 not in types["NORMAL"], types
        assert 0 < quantization_mm(doc) < float(BATCH_TOLERANCE), quantization_mm(doc)
    assert "EXT_meshopt_compression" in packed.get("extensionsRequired", []), packed.get("extensionsRequired")
    assert "EXT_meshopt_compression" not in quant.get("extensionsUsed", [])


@pytest.mark.parametrize("way", list(DELIVERY))
def test_delivery_loads_without_errors(delivered, way):
    rep = delivered[way]["report"]
    assert_no_page_errors(rep)
    # GLTFLoader warns (not fails) on some extension trouble; none here.
    warnings = [c["text"] for c in rep["console"] if c["type"] == "warning"
                and any(w in c["text"].lower() for w in ("extension", "meshopt", "quantiz", "gltf"))]
    assert not warnings, warnings
    assert_not_blank(rep)


@pytest.mark.parametrize("way", ["quantized", "meshopt"])
def test_delivery_same_triangles(delivered, way):
    """three.js draws the triangles the plain file has: counted in the decoded index
    buffers, in what the renderer drew, and in the file's accessors."""
    plain, rep = delivered["plain"], delivered[way]["report"]
    expected = file_triangles(plain["doc"])
    assert plain["report"]["drawn"]["triangles"] == expected
    assert file_triangles(delivered[way]["doc"]) == expected
    assert rep["drawn"]["triangles"] == expected, rep["drawn"]
    assert rep["render_info"]["triangles"] == plain["report"]["render_info"]["triangles"] == expected


@pytest.mark.parametrize("way", ["quantized", "meshopt"])
def test_delivery_same_world_box(delivered, way):
    """The world-space box of the decoded, dequantized vertices (node scale applied) is the
    plain file's within the grid error the file states (extras.prep.position_quantization_mm):
    no vertex moved further than that, so no face of the box did either."""
    plain, got = delivered["plain"]["report"]["drawn"], delivered[way]["report"]["drawn"]
    tol_m = quantization_mm(delivered[way]["doc"]) / 1000.0 + FLOAT_SLACK_M
    lo_err = np.abs(np.subtract(got["min"], plain["min"]))
    hi_err = np.abs(np.subtract(got["max"], plain["max"]))
    assert max(lo_err.max(), hi_err.max()) <= tol_m, \
        f"box moved by {lo_err * 1e3} / {hi_err * 1e3} mm, allowed {tol_m * 1e3:.4f} mm: {got} vs {plain}"
    # The accessors' min/max (what three's own Box3 reads) agree as well.
    for key in ("min", "max"):
        np.testing.assert_allclose(delivered[way]["report"]["bounds"][key],
                                   delivered["plain"]["report"]["bounds"][key], rtol=0, atol=tol_m)


def picture_difference(a: np.ndarray, b: np.ndarray, background) -> dict:
    """How two (h, w, 3) 0..255 frames differ: the largest channel difference per pixel,
    summarised over the frame and over the part (pixels off the background in either)."""
    diff = np.abs(a - b).max(axis=2)
    bg = np.asarray(background[:3])
    fg_a = np.abs(a - bg).max(axis=2) > 2
    fg_b = np.abs(b - bg).max(axis=2) > 2
    part = fg_a | fg_b
    return {"share_within": float((diff <= LEVELS).mean()),
            "part_share_within": float((diff[part] <= LEVELS).mean()),
            "part_mean": float(diff[part].mean()),
            "max": int(diff.max()),
            "silhouette_change": float((fg_a != fg_b).sum() / max(1, part.sum()))}


@pytest.mark.parametrize("way", ["quantized", "meshopt"])
def test_delivery_same_picture(delivered, way):
    plain, got = delivered["plain"], delivered[way]
    d = picture_difference(got["pixels"], plain["pixels"], plain["report"]["image"]["background"])
    where = f"{d} ({got['png']} vs {plain['png']})"
    assert d["silhouette_change"] <= MAX_SILHOUETTE_CHANGE, where
    assert d["share_within"] >= MIN_SHARE_WITHIN, where
    assert d["part_share_within"] >= MIN_PART_SHARE_WITHIN, where
    assert d["part_mean"] <= MAX_PART_MEAN_LEVELS, where
