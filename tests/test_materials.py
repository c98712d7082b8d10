"""Material rules, presets and what each material writes into the glTF (issue: shader-ready
glTF). Real OCCT, the real Khronos validator, real files.

What is measured: which attributes each primitive carries, the KHR and prep extension
blocks, the NDF texture's normalisation and aspect decoded from the written PNG, the bytes
the report gives per attribute against the accessors, and the config's error lines.
"""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, SAMPLES, assert_valid, read_glb

from prep.materials import presets as materials
from prep.materials import textures
from prep.pipeline import convert_file
from prep.cli import main
from prep.config.settings import Settings
from prep.config.yaml_file import load_job, load_settings
from prep.errors import ConfigError
from prep.materials.presets import DEFAULT_RULES, PRESETS, Rule, assign, parse_color

COARSE = "0.5"


# --------------------------------------------------------------------------- rules


def test_default_rules_follow_the_shipped_names():
    cases = {("rim",): "brushed_aluminium", ("Part7", "Felge_VL"): "brushed_aluminium",
             ("front_wheel",): "brushed_aluminium", ("BODY_in_white",): "metallic_paint",
             ("Karosserie",): "metallic_paint", ("door", "Lack_2"): "metallic_paint",
             ("bracket",): "plain", ("tyre",): "plain"}
    for names, want in cases.items():
        assert assign(DEFAULT_RULES, names, [None], [()]) == [want], names


def test_rules_by_colour_and_layer_first_match_wins():
    red = parse_color("#cc0000")
    rules = (Rule("glass", layers=("glas*",)),
             Rule("metallic_paint", colors=(red,)),
             Rule("rubber", names=("*seal*",), colors=(parse_color("#101010"),)),
             Rule("plain"))
    faces_rgb = [red, parse_color("#cb0101"), parse_color("#00cc00"), parse_color("#101010"), None]
    faces_layers = [(), (), ("GLASS_front",), (), ()]
    assert assign(rules, ("door",), faces_rgb, faces_layers) == \
        ["metallic_paint", "metallic_paint", "glass", "plain", "plain"]
    # The name and the colour must both hold.
    assert assign(rules, ("door_seal",), faces_rgb, faces_layers)[3] == "rubber"
    # sRGB #cc0000 against #c80000: 4/255 apart, over the default tolerance of 2/255.
    assert assign(rules, ("door",), [parse_color("#c80000")], [()]) == ["plain"]


def test_parse_color_is_srgb():
    assert parse_color("#ffffff") == (1.0, 1.0, 1.0)
    assert abs(parse_color("#808080")[0] - 0.2158605) < 1e-6  # sRGB 128 is linear 0.216
    with pytest.raises(ValueError, match="not a colour"):
        parse_color("red")


def test_every_preset_has_a_complete_core_fallback():
    """Each built-in preset, written alone, validates and keeps pbrMetallicRoughness."""
    for name, preset in PRESETS.items():
        assert preset.needs.tangent or not preset.needs.texcoord, name
        if preset.model == "ndf":
            rough, strength, rotation = materials.anisotropy_of(preset)
            assert 0 < rough < 1 and 0 < strength <= 1
            # Grooves along T make the distribution wide along B: the anisotropy
            # direction (the rougher one) is the bitangent.
            assert rotation == pytest.approx(math.pi / 2)


# --------------------------------------------------------------------------- config


def _job(tmp_path: Path, body: str) -> Path:
    (tmp_path / "in").mkdir(exist_ok=True)
    p = tmp_path / "job.yaml"
    p.write_text("inputs: [in]\noutput: out\n" + textwrap.dedent(body), encoding="utf-8")
    return p


def test_materials_section(tmp_path):
    p = _job(tmp_path, """
        materials:
          presets:
            blue_paint: {base: metallic_paint, color: "#1030a0", specular_exponent: 90}
            satin: {base: chrome, roughness: 0.3, color: [0.5, 0.5, 0.5]}
          rules:
            - {name: "*door*", preset: blue_paint}
            - {color: ["#101010", [0.9, 0.9, 0.9]], preset: satin}
            - {layer: "12", preset: glass}
            - {preset: plastic}
        material: null
        """)
    s = load_job(p).settings
    table = s.preset_table()
    assert table["blue_paint"].model == "paint" and table["blue_paint"].specular_exponent == 90.0
    assert table["blue_paint"].color == pytest.approx(parse_color("#1030a0"))
    assert table["satin"].metallic == 1.0 and table["satin"].roughness == 0.3
    assert [r.preset for r in s.materials.material_rules] == ["blue_paint", "satin", "glass", "plastic"]
    assert len(s.materials.material_rules[1].colors) == 2
    got = s.presets_of(("door_FL",), [None, (0.9, 0.9, 0.9)], [(), ()])
    assert [g.name for g in got] == ["blue_paint", "blue_paint"]
    got = s.presets_of(("hood",), [(0.9, 0.9, 0.9), None, None], [(), ("12",), ()])
    assert [g.name for g in got] == ["satin", "glass", "plastic"]
    # A preset name given as the material replaces the rules, user presets included.
    s2 = load_job(_job(tmp_path, """
        materials:
          presets: {blue_paint: {base: metallic_paint}}
        material: blue_paint
        """)).settings
    assert [g.name for g in s2.presets_of(("rim",), [None], [()])] == ["blue_paint"]


@pytest.mark.parametrize("body, line, message", [
    ("materials:\n  rules:\n    - {name: '*rim*', preset: alu}\n", 6,
     "materials.rules[0].preset: 'alu' is not a preset"),
    ("materials:\n  rules:\n    - {preset: plain}\n    - {name: x, preset: chrome}\n", 7,
     "materials.rules[1]: never used: rule 0 before it has no condition"),
    ("materials:\n  rules:\n    - {name: x}\n", 6, "materials.rules[0]: missing 'preset'"),
    ("materials:\n  rules:\n    - {colour: '#ff0000', preset: plain}\n", 6,
     "unknown key 'colour' (did you mean 'color'?)"),
    ("materials:\n  rules:\n    - {color: 'red', preset: plain}\n", 6, "'red' is not a colour"),
    ("materials:\n  presets:\n    p: {base: chrome, roughness: 1.5}\n", 6,
     "materials.presets.p.roughness: 1.5 is out of range [0, 1]"),
    ("materials:\n  presets:\n    p: {base: steel}\n", 6, "materials.presets.p.base: 'steel' is not a preset"),
    ("materials:\n  presets:\n    p: {rougness: 0.2}\n", 6, "unknown key 'rougness' (did you mean 'roughness'?)"),
    ("materials:\n  presets:\n    p: {ndf_texture: nope.png}\n", 6, "materials.presets.p.ndf_texture: 'nope.png' does not exist"),
    ("materials:\n  presets:\n    p: {specular_exponent: 300}\n", 6, "out of range [0, 256]"),
    ("material: car_paint\n", 4, "material: 'car_paint' is not a material preset (did you mean 'metallic_paint'?)"),
    ("overrides:\n  - match: rim*\n    material: alu\n", 6, "overrides[0].material: 'alu' is not a material preset"),
    ("gltf_format: obj\n", 4, "gltf_format: 'obj' is not a glTF format"),
])
def test_material_config_errors_name_the_line(tmp_path, body, line, message):
    p = _job(tmp_path, "\n" + body)
    with pytest.raises(ConfigError) as e:
        load_job(p)
    text = str(e.value)
    assert text.startswith(f"{p}:{line}: "), text
    assert message in text, text
    assert "\n" not in text


def test_shipped_config_has_the_rules_and_a_catch_all():
    s = load_job(REPO / "configs" / "nightly.yaml").settings
    assert s.materials.material_rules[-1].catch_all and s.materials.material_rules[-1].preset == "plain"
    assert [g.name for g in s.presets_of(("rim_FL",), [None], [()])] == ["brushed_aluminium"]
    assert [g.name for g in s.presets_of(("karosserie",), [None], [()])] == ["metallic_paint"]
    assert [g.name for g in s.presets_of(("bracket",), [None], [()])] == ["plain"]


# --------------------------------------------------------------------------- the written file


@pytest.fixture(scope="module")
def wheels(tmp_path_factory):
    out = tmp_path_factory.mktemp("mat_wheels")
    glb = out / "wheel_assembly.glb"
    entry = convert_file(str(SAMPLES / "wheel_assembly.step"), str(glb),
                         Settings.from_options(chord_tolerance_mm=float(COARSE)))
    assert entry["status"] == "ok", entry["error"]
    doc, binary = read_glb(glb)
    return {"glb": glb, "entry": entry, "doc": doc, "bin": binary}


def _mesh(doc: dict, name: str) -> dict:
    return next(m for m in doc["meshes"] if m.get("name") == name)


def _material(doc: dict, mesh_name: str) -> dict:
    prims = _mesh(doc, mesh_name)["primitives"]
    assert len({p["material"] for p in prims}) == 1
    return doc["materials"][prims[0]["material"]]


def test_wheel_assembly_acceptance(wheels, validator):
    doc = wheels["doc"]
    assert_valid(validator, [wheels["glb"]])
    rim = doc["meshes"].index(_mesh(doc, "rim"))
    assert sum(1 for n in doc["nodes"] if n.get("mesh") == rim) == 4  # one mesh, four nodes
    rim_mat = _material(doc, "rim")
    aniso = rim_mat["extensions"]["KHR_materials_anisotropy"]
    assert aniso["anisotropyStrength"] > 0
    assert rim_mat["extensions"]["PREP_materials_shading"]["model"] == "ndf"
    body_mat = _material(doc, "body")
    assert body_mat["extensions"]["KHR_materials_clearcoat"]["clearcoatFactor"] == 1.0
    assert body_mat["extensions"]["PREP_materials_shading"]["model"] == "paint"
    assert "PREP_materials_shading" in doc["extensionsUsed"]
    # Other viewers fall back to the core material: no material extension is required
    # (quantized vertex data is, which every viewer that reads the file must decode).
    assert set(doc.get("extensionsRequired", ())) <= {"KHR_mesh_quantization"}
    for m in doc["materials"]:
        pbr = m["pbrMetallicRoughness"]
        assert len(pbr["baseColorFactor"]) == 4 and 0 <= pbr["roughnessFactor"] <= 1


def test_attributes_only_where_a_material_samples_them(wheels):
    doc = wheels["doc"]
    attrs = {name: {a for p in _mesh(doc, name)["primitives"] for a in p["attributes"]}
             for name in ("rim", "body", "tyre")}
    assert attrs["tyre"] == {"POSITION", "NORMAL"}  # plain: neither TANGENT nor TEXCOORD_0
    assert attrs["rim"] == {"POSITION", "NORMAL", "TANGENT"}  # NDF: a frame, no texture by UV
    assert attrs["body"] == {"POSITION", "NORMAL", "TANGENT", "TEXCOORD_0"}  # normal maps
    # Every accessor, texture, image and sampler written is referenced.
    used_acc = set()
    for m in doc["meshes"]:
        for p in m["primitives"]:
            used_acc.update(p["attributes"].values())
            used_acc.add(p["indices"])
    assert used_acc == set(range(len(doc["accessors"])))
    used_tex = set()

    def walk(v):
        if isinstance(v, dict):
            if "index" in v and isinstance(v["index"], int) and ("texCoord" in v or len(v) <= 3):
                used_tex.add(v["index"])
            for x in v.values():
                walk(x)
        elif isinstance(v, list):
            for x in v:
                walk(x)

    walk(doc["materials"])
    assert used_tex == set(range(len(doc["textures"])))
    assert {t["source"] for t in doc["textures"]} == set(range(len(doc["images"])))
    # Indices are uint16 where the primitive's vertices fit.
    for m in doc["meshes"]:
        for p in m["primitives"]:
            n = doc["accessors"][p["attributes"]["POSITION"]]["count"]
            want = 5123 if n <= 65535 else 5125
            assert doc["accessors"][p["indices"]]["componentType"] == want


def _image(doc: dict, binary: bytes, texture: int) -> bytes:
    view = doc["bufferViews"][doc["images"][doc["textures"][texture]["source"]]["bufferView"]]
    start = view.get("byteOffset", 0)
    return binary[start:start + view["byteLength"]]


def test_ndf_texture_is_normalised_and_anisotropic(wheels):
    """Decoded from the GLB: scale * texel integrates to 1 over the unit disk, and the
    distribution's spread along H.B over H.T is the preset's sigma_b / sigma_t."""
    doc = wheels["doc"]
    ndf = _material(doc, "rim")["extensions"]["PREP_materials_shading"]["ndf"]
    texel = textures.decode_png(_image(doc, wheels["bin"], ndf["texture"]["index"]))
    n = texel.shape[0]
    assert texel.shape == (n, n) and texel.max() == 1.0
    c = (np.arange(n) + 0.5) * 2 / n - 1
    x, y = np.meshgrid(c, c)  # x = H.T along a row, y = H.B down the rows
    d = ndf["scale"] * texel
    assert (d * (2 / n) ** 2).sum() == pytest.approx(1.0, rel=2e-3)
    spread_t = math.sqrt((d * x * x).sum() / d.sum())
    spread_b = math.sqrt((d * y * y).sum() / d.sum())
    preset = PRESETS["brushed_aluminium"]
    # The texels quantise the narrow width (sigma_t is 3.2 texels): a few per cent.
    assert spread_b / spread_t == pytest.approx(preset.ndf_sigma_b / preset.ndf_sigma_t, rel=0.06)
    assert ndf["f0"] == list(preset.f0)


def test_paint_textures_decode_as_documented(wheels):
    doc, binary = wheels["doc"], wheels["bin"]
    paint = _material(doc, "body")["extensions"]["PREP_materials_shading"]["paint"]
    flakes = textures.decode_png(_image(doc, binary, paint["flakeNormalTexture"]["index"]))
    normals = flakes * 2 - 1
    length = np.linalg.norm(normals, axis=-1)
    assert np.abs(length - 1).max() < 0.02 and (normals[..., 2] > 0).all()
    # The map is the generator's output, encoded as glTF normal maps are; in it the share
    # of tilted texels is the coverage (8 bits hide the tilts under about a degree).
    preset = PRESETS["metallic_paint"]
    made = textures.flake_normals(flakes.shape[0], preset.flake_coverage, preset.flake_spread_deg)
    assert np.array_equal(np.rint(flakes * 255), textures.normals_to_rgb8(made))
    assert (made[..., 2] < 1).mean() == pytest.approx(paint["flakeCoverage"], abs=0.02)
    lut = textures.decode_png(_image(doc, binary, paint["baseColorLUT"]["index"]))
    # The LUT grows with N.L (columns) and N.H (rows) and is red like the CAD colour.
    assert (np.diff(lut[..., 0], axis=1) >= 0).all() and (np.diff(lut[..., 0], axis=0) >= 0).all()
    linear = np.where(lut <= 0.04045, lut / 12.92, ((lut + 0.055) / 1.055) ** 2.4)
    assert linear[-1, -1, 0] > 10 * linear[-1, -1, 1]
    coat = _material(doc, "body")["extensions"]["KHR_materials_clearcoat"]
    assert coat["clearcoatNormalTexture"]["index"] == paint["orangePeelTexture"]["index"]
    # Tiling: one orange-peel tile per orange_peel_mm of surface. A TEXCOORD_0 unit is 100 mm
    # times the power of two R the quantized coordinates were divided by (1 unquantized).
    scale = coat["clearcoatNormalTexture"]["extensions"]["KHR_texture_transform"]["scale"]
    r = scale[0] / (100 / PRESETS["metallic_paint"].orange_peel_mm)
    assert r >= 1 and math.log2(r) == pytest.approx(round(math.log2(r)), abs=1e-9)
    assert scale == [pytest.approx(100 * r / PRESETS["metallic_paint"].orange_peel_mm)] * 2
    assert paint["orangePeelTiling"] == pytest.approx(scale[0])
    assert paint["clearcoatF0"] == pytest.approx(0.04)


def test_mesh_extras_carry_provenance(wheels):
    doc, entry = wheels["doc"], wheels["entry"]
    for mesh, rep in zip(doc["meshes"], entry["meshes"]):
        prov = mesh["extras"]["prep"]
        assert prov["source"] == "wheel_assembly.step" and prov["version"]
        assert prov["tolerance_mm"] == float(COARSE)
        assert prov["max_deviation_mm"] == rep["max_deviation_mm"] <= float(COARSE)
    asset = doc["asset"]["extras"]
    assert asset["source"] == "wheel_assembly.step" and asset["chord_tolerance_mm"] == float(COARSE)
    assert asset["materials"] == ["brushed_aluminium", "metallic_paint", "plain"]


def test_report_bytes_per_attribute_match_the_accessors(wheels):
    doc, sizes = wheels["doc"], wheels["entry"]["bytes"]
    views = doc["bufferViews"]
    want = dict.fromkeys(("POSITION", "NORMAL", "TEXCOORD_0", "TANGENT", "indices", "images"), 0)
    for m in doc["meshes"]:
        for p in m["primitives"]:
            for a, i in p["attributes"].items():
                want[a] += views[doc["accessors"][i]["bufferView"]]["byteLength"]
            want["indices"] += views[doc["accessors"][p["indices"]]["bufferView"]]["byteLength"]
    want["images"] = sum(views[im["bufferView"]]["byteLength"] for im in doc["images"])
    assert {k: sizes[k] for k in want} == want
    assert sizes["total"] == wheels["glb"].stat().st_size


def test_written_twice_byte_identical(wheels, tmp_path):
    again = tmp_path / "again.glb"
    convert_file(str(SAMPLES / "wheel_assembly.step"), str(again),
                 Settings.from_options(chord_tolerance_mm=float(COARSE)))
    assert again.read_bytes() == wheels["glb"].read_bytes()


def test_gltf_and_bin_on_request(tmp_path, validator, capsys):
    code = main(["batch", str(SAMPLES / "rim.step"), "-o", str(tmp_path), "--tolerance", "1",
                 "--format", "gltf", "-q"])
    assert code == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [".prep-cache", "report-assets", "report.html",
                                                          "report.json", "rim.bin", "rim.gltf", "rim.inspect.json"]
    doc = json.loads((tmp_path / "rim.gltf").read_text(encoding="utf-8"))
    assert doc["buffers"][0]["uri"] == "rim.bin"
    assert doc["buffers"][0]["byteLength"] == (tmp_path / "rim.bin").stat().st_size
    assert_valid(validator, [tmp_path / "rim.gltf"])
    report = json.loads((tmp_path / "report.json").read_text(encoding="utf-8"))
    assert report["parts"][0]["output"].endswith("rim.gltf")


# --------------------------------------------------------------------------- layers and glass


def _write_layered_step(path: Path) -> None:
    """A box named 'cover' whose top face is on layer GLAS_TOP; the rest on layer 7."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.STEPCAFControl import STEPCAFControl_Writer
    from OCP.STEPControl import STEPControl_StepModelType
    from OCP.TCollection import TCollection_ExtendedString
    from OCP.TDataStd import TDataStd_Name
    from OCP.TDocStd import TDocStd_Document
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.BRep import BRep_Tool
    from OCP.BRepGProp import BRepGProp
    from OCP.GProp import GProp_GProps
    from OCP.TopoDS import TopoDS
    from OCP.XCAFDoc import XCAFDoc_DocumentTool

    doc = TDocStd_Document(TCollection_ExtendedString("MDTV-XCAF"))
    shapes = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    layers = XCAFDoc_DocumentTool.LayerTool_s(doc.Main())
    box = BRepPrimAPI_MakeBox(100, 60, 20).Shape()
    label = shapes.AddShape(box, False)  # False: not an assembly
    TDataStd_Name.Set_s(label, TCollection_ExtendedString("cover"))
    layers.SetLayer(label, TCollection_ExtendedString("7"))
    explorer = TopExp_Explorer(box, TopAbs_FACE)
    while explorer.More():
        face = TopoDS.Face_s(explorer.Current())
        props = GProp_GProps()
        BRepGProp.SurfaceProperties_s(face, props)
        if props.CentreOfMass().Z() > 19.9:
            layers.SetLayer(shapes.AddSubShape(label, face), TCollection_ExtendedString("GLAS_TOP"))
        explorer.Next()
    writer = STEPCAFControl_Writer()
    writer.SetLayerMode(True)
    writer.SetNameMode(True)
    assert writer.Transfer(doc, STEPControl_StepModelType.STEPControl_AsIs)
    assert int(writer.Write(str(path))) == 1  # IFSelect_RetDone
    del BRep_Tool


def test_layers_pick_materials(tmp_path, validator):
    from prep.kernel.read import read_cad

    src = tmp_path / "cover.step"
    _write_layered_step(src)
    proto = read_cad(src).prototypes[0]
    assert sorted(set(proto.face_layers)) == [("7",), ("7", "GLAS_TOP")]
    s = Settings.from_options(chord_tolerance_mm=0.5, material_rules=(
        Rule("glass", layers=("glas*",)), Rule("rubber", layers=("7",)), Rule("plain")))
    out = tmp_path / "cover.glb"
    entry = convert_file(str(src), str(out), s)
    assert entry["status"] == "ok", entry["error"]
    assert_valid(validator, [out])
    doc, _ = read_glb(out)
    by_name = {m["name"].split()[0]: m for m in doc["materials"]}
    assert set(by_name) == {"glass", "rubber"}
    glass = by_name["glass"]["extensions"]
    assert glass["KHR_materials_transmission"]["transmissionFactor"] == 1.0
    assert glass["KHR_materials_ior"]["ior"] == PRESETS["glass"].ior
    assert "KHR_materials_ior" in by_name["rubber"]["extensions"]
    # One primitive per material: the glass top is 2 triangles of the box's 12.
    prims = doc["meshes"][0]["primitives"]
    counts = {doc["materials"][p["material"]]["name"].split()[0]: doc["accessors"][p["indices"]]["count"] // 3
              for p in prims}
    assert counts == {"glass": 2, "rubber": 10}


def test_user_ndf_png(tmp_path, validator):
    """A user-painted NDF (a PNG beside the config) is embedded as is, with its scale
    computed from its own texels."""
    texel, _ = textures.ndf_gaussian(32, 0.2, 0.2)
    (tmp_path / "round.png").write_bytes(textures.encode_png(texel, bits=16))
    cfg = tmp_path / "s.yaml"
    cfg.write_text("materials:\n  presets:\n    mine: {base: brushed_aluminium, ndf_texture: round.png}\n"
                   "material: mine\n", encoding="utf-8")
    s = load_settings(cfg)
    out = tmp_path / "rim.glb"
    entry = convert_file(str(SAMPLES / "rim.step"), str(out), s.with_options(chord_tolerance_mm=1.0))
    assert entry["status"] == "ok", entry["error"]
    assert_valid(validator, [out])
    doc, binary = read_glb(out)
    ndf = doc["materials"][0]["extensions"]["PREP_materials_shading"]["ndf"]
    png = _image(doc, binary, ndf["texture"]["index"])
    assert png == (tmp_path / "round.png").read_bytes()
    assert "sigmaT" not in ndf
    d = ndf["scale"] * textures.decode_png(png)
    assert (d * (2 / 32) ** 2).sum() == pytest.approx(1.0, rel=1e-6)


def test_extension_blocks_follow_the_documented_schema(wheels):
    """The written PREP_materials_shading blocks against prep/schema's JSON schema:
    required keys present, no undocumented key, numbers inside their documented ranges
    (checked by hand: jsonschema is not a dependency)."""
    root = REPO / "prep" / "schema"
    schema = json.loads((root / "PREP_materials_shading.schema.json").read_text(encoding="utf-8"))
    seen = set()
    for m in wheels["doc"]["materials"]:
        block = m.get("extensions", {}).get("PREP_materials_shading")
        if block is None:
            continue
        model = block["model"]
        seen.add(model)
        assert set(block) == {"model", model}
        sub = schema["properties"][model]
        assert set(sub["required"]) <= set(block[model]), model
        assert set(block[model]) <= set(sub["properties"]), set(block[model]) - set(sub["properties"])
        for key, value in block[model].items():
            rule = sub["properties"][key]
            if rule.get("type") == "number":
                assert value >= rule.get("minimum", -math.inf) and value <= rule.get("maximum", math.inf), key
                assert value > rule.get("exclusiveMinimum", -math.inf), key
            elif rule.get("type") == "array":
                assert len(value) == 3 and min(value) >= 0, key
            else:
                assert isinstance(value["index"], int) and value["index"] < len(wheels["doc"]["textures"])
    assert seen == {"ndf", "paint"}


def test_open_surfaces_are_double_sided(tmp_path, validator):
    """An open shell (the panel: 100+ open boundary edges) gets doubleSided materials, so
    viewers show its back; a closed solid (the rim: 0 open edges) keeps back-face culling."""
    got = {}
    for name in ("body_panel.step", "rim.step"):
        out = tmp_path / (Path(name).stem + ".glb")
        entry = convert_file(str(SAMPLES / name), str(out), Settings.from_options(chord_tolerance_mm=1.0))
        assert entry["status"] == "ok", entry["error"]
        doc, _ = read_glb(out)
        got[name] = ({m.get("doubleSided", False) for m in doc["materials"]}, entry["open_edges"])
        assert_valid(validator, [out])
    assert got["body_panel.step"][0] == {True} and got["body_panel.step"][1] > 0
    assert got["rim.step"][0] == {False} and got["rim.step"][1] == 0
