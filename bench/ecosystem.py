"""What survives of a prep file in the glTF ecosystem: gltfpack and gltf-transform on one GLB.

In:  sample_cad/wheel_assembly.step converted by prep's CLI (`prep batch -c CONFIG`) with a
     config written here that makes one file carry everything prep writes: levels of detail
     (lods [0.5, 0.1]: MSFT_lod on the nodes, MSFT_screencoverage in their extras), GPU
     instancing of the four rims and tyres (gpu_instancing_min 4: EXT_mesh_gpu_instancing),
     KHR_mesh_quantization (the default), and the materials metallic_paint on the body
     (KHR_materials_clearcoat, its orange-peel normal map under KHR_texture_transform,
     PREP_materials_shading), brushed_aluminium on the rims (KHR_materials_anisotropy,
     PREP_materials_shading) and glass on the tyres (KHR_materials_transmission and _ior; a
     stand-in: the sample has no glass part); chord tolerance 0.5 mm.
     The yardsticks pinned in bench/package.json (`npm ci --prefix bench`): gltfpack 1.3.0
     and @gltf-transform/cli 4.5.1, each command of COMMANDS run on that GLB.
     Each output, and prep's file, loaded by three.js's GLTFLoader (with its meshopt decoder)
     in headless Chromium through tests/viewer/three_render.mjs (.tools from `make`,
     /usr/bin/chromium), 256 px.
Out: a Markdown table on stdout, per tool and command: what of the list FEATURES survives
     (kept, partly kept n/m, dropped; a dropped one "warned" when the tool's messages name
     it, else "silently"; for the coarser levels, whether they are still outside the scene,
     removed, or drawn), the output's bytes, the tool's warnings, and what three.js makes of
     it: loads without page errors, the triangles it draws, per material the world-space box
     of the decoded vertices against prep's file (largest corner difference, mm), the part
     pixels (off the background in either picture) within 8 levels of 0..255 of prep's
     picture, the KHR effects it built (clearcoat, anisotropy, transmission) and whether its
     materials' properties are prep's. Written, with the explanation, the position
     accessor types of prep's file and the findings (NOTES), to bench/results/ecosystem.md.
     check_lod_roots first asserts prep's scene roots are no level-of-detail nodes (a
     writer bug, fixed; the run stops if it is back).
Units: mm, pixels 0..255, bytes.

Run: npm ci --prefix bench --no-audit --no-fund && .venv/bin/python bench/ecosystem.py

three.js ignores PREP_materials_shading and MSFT_lod, so its picture of prep's own file is
the KHR fallback; a tool's output rendering like it means every material still renders
through its KHR fallback after what the tool dropped.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
BIN = ROOT / "bench" / "node_modules" / ".bin"
GLTFPACK = BIN / "gltfpack"
GLTF_TRANSFORM = BIN / "gltf-transform"
PREP = ROOT / ".venv" / "bin" / "prep"
SAMPLE = ROOT / "sample_cad" / "wheel_assembly.step"
RENDER = ROOT / "tests" / "viewer" / "three_render.mjs"
TOOLS = ROOT / ".tools"
CHROMIUM = Path(os.environ.get("PREP_CHROMIUM", "/usr/bin/chromium"))
SIZE = 256
LEVELS = 8  # two pictures agree at a pixel when no channel differs by more than this

CONFIG = """\
tessellation: {chord_tolerance_mm: 0.5}
lods: [0.5, 0.1]
scene: {gpu_instancing_min: 4}
materials:
  rules:
    - {name: ["*rim*"], preset: brushed_aluminium}
    - {name: ["*body*"], preset: metallic_paint}
    - {name: ["*tyre*", "*tire*"], preset: glass}
    - {preset: plain}
"""

# (tool, arguments; IN and OUT stand for the files)
COMMANDS = [
    ("gltfpack", ["-i", "IN", "-o", "OUT"]),
    ("gltfpack", ["-i", "IN", "-o", "OUT", "-c"]),
    ("gltfpack", ["-i", "IN", "-o", "OUT", "-cc"]),
    ("gltfpack", ["-i", "IN", "-o", "OUT", "-kn", "-km", "-ke"]),
    ("gltfpack", ["-i", "IN", "-o", "OUT", "-cc", "-kn", "-km", "-ke"]),
    ("gltfpack", ["-i", "IN", "-o", "OUT", "-noq", "-kn", "-km", "-ke"]),
    # What gltfpack's position warning suggests: floating-point position quantization.
    ("gltfpack", ["-i", "IN", "-o", "OUT", "-cc", "-vpf"]),
    ("gltfpack", ["-i", "IN", "-o", "OUT", "-cc", "-vpf", "-kn", "-km", "-ke"]),
    ("gltf-transform", ["copy", "IN", "OUT"]),
    ("gltf-transform", ["prune", "IN", "OUT"]),
    ("gltf-transform", ["dequantize", "IN", "OUT"]),
    ("gltf-transform", ["quantize", "IN", "OUT"]),
    ("gltf-transform", ["meshopt", "IN", "OUT"]),
    ("gltf-transform", ["optimize", "IN", "OUT"]),
    ("gltf-transform", ["optimize", "IN", "OUT", "--flatten", "false", "--join", "false",
                        "--simplify", "false", "--instance", "false", "--palette", "false"]),
]

# Column name -> what is counted in a document (compared with prep's file).
FEATURES = ["PREP_materials_shading", "MSFT_lod", "LOD meshes", "MSFT_screencoverage",
            "KHR_materials_clearcoat", "KHR_materials_anisotropy", "KHR_materials_ior",
            "KHR_materials_transmission", "KHR_texture_transform", "EXT_mesh_gpu_instancing",
            "KHR_mesh_quantization", "extras.prep", "TANGENT", "images"]


def read_glb_json(path: Path) -> dict:
    data = path.read_bytes()
    magic, _, _ = struct.unpack_from("<III", data, 0)
    if magic != 0x46546C67:
        return json.loads(data.decode("utf-8"))
    n, _ = struct.unpack_from("<II", data, 12)
    return json.loads(data[20:20 + n].decode("utf-8"))


def check_lod_roots(doc: dict) -> None:
    """Fail when a scene root of `doc` is some node's MSFT_lod level: the writer bug that
    `_add_instancing_node` (prep/gltf/write.py) had with lods and gpu_instancing_min
    together, returning the coarsest level's node instead of the instancing node."""
    level_of = {i: k for k, n in enumerate(doc.get("nodes", []))
                for i in ((n.get("extensions") or {}).get("MSFT_lod") or {}).get("ids", [])}
    bad = [f"scene root {r} ({doc['nodes'][r].get('name')}) is a level of node {level_of[r]} "
           f"({doc['nodes'][level_of[r]].get('name')})"
           for scene in doc.get("scenes", []) for r in scene.get("nodes", []) if r in level_of]
    if bad:
        raise SystemExit("prep's file has level-of-detail scene roots (the writer bug is back): "
                         + "; ".join(bad))


COMPONENT = {5120: "BYTE", 5121: "UNSIGNED_BYTE", 5122: "SHORT", 5123: "UNSIGNED_SHORT", 5126: "FLOAT"}


def position_types(doc: dict) -> dict[str, int]:
    """How many POSITION accessors of each type ("normalized SHORT", "FLOAT", ...)."""
    accs = {p["attributes"]["POSITION"] for m in doc.get("meshes", []) for p in m["primitives"]}
    out: dict[str, int] = {}
    for a in sorted(accs):
        acc = doc["accessors"][a]
        kind = ("normalized " if acc.get("normalized") else "") + COMPONENT.get(acc["componentType"], "?")
        out[kind] = out.get(kind, 0) + 1
    return out


def scene_nodes(doc: dict) -> list[int]:
    """The nodes of the default scene (roots and their descendants)."""
    if not doc.get("scenes"):
        return []
    stack, seen = list(doc["scenes"][doc.get("scene", 0)].get("nodes", [])), []
    while stack:
        i = stack.pop()
        if i in seen:
            continue
        seen.append(i)
        stack.extend(doc["nodes"][i].get("children", []))
    return seen


def mesh_triangles(doc: dict, mesh: int) -> int:
    n = 0
    for prim in doc["meshes"][mesh]["primitives"]:
        if prim.get("mode", 4) != 4:
            continue
        acc = prim["indices"] if "indices" in prim else prim["attributes"]["POSITION"]
        n += doc["accessors"][acc]["count"] // 3
    return n


def instances(doc: dict, node: dict) -> int:
    attrs = ((node.get("extensions") or {}).get("EXT_mesh_gpu_instancing") or {}).get("attributes")
    return doc["accessors"][next(iter(attrs.values()))]["count"] if attrs else 1


def _walk(obj, key: str):
    """Every value stored under `key` anywhere inside obj (dicts and lists)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k == key:
                yield v
            yield from _walk(v, key)
    elif isinstance(obj, list):
        for v in obj:
            yield from _walk(v, key)


def count_features(doc: dict) -> dict[str, int]:
    """Per FEATURES column, how many carriers the document has: materials with the material
    extension; nodes with MSFT_lod or extras.MSFT_screencoverage; the triangles of meshes the
    default scene does not draw (prep's coarser levels, "LOD meshes"); texture references
    with KHR_texture_transform; nodes of the scene with EXT_mesh_gpu_instancing; 1 / 0 for
    KHR_mesh_quantization in extensionsUsed; meshes and nodes with extras.prep; primitives
    of drawn meshes with a TANGENT attribute; images. Also "drawn": the triangles the
    default scene draws, instances counted."""
    nodes, mats = doc.get("nodes", []), doc.get("materials", [])
    out = {}
    for ext in ("PREP_materials_shading", "KHR_materials_clearcoat", "KHR_materials_anisotropy",
                "KHR_materials_ior", "KHR_materials_transmission"):
        out[ext] = sum(ext in (m.get("extensions") or {}) for m in mats)
    out["MSFT_lod"] = sum("MSFT_lod" in (n.get("extensions") or {}) for n in nodes)
    out["MSFT_screencoverage"] = sum("MSFT_screencoverage" in (n.get("extras") or {}) for n in nodes)
    in_scene = scene_nodes(doc)
    drawn_meshes = {nodes[i]["mesh"] for i in in_scene if "mesh" in nodes[i]}
    out["LOD meshes"] = sum(mesh_triangles(doc, m) for m in range(len(doc.get("meshes", [])))
                            if m not in drawn_meshes)
    out["drawn"] = sum(mesh_triangles(doc, nodes[i]["mesh"]) * instances(doc, nodes[i])
                       for i in in_scene if "mesh" in nodes[i])
    out["KHR_texture_transform"] = sum(1 for ext in _walk(mats, "extensions")
                                       if isinstance(ext, dict) and "KHR_texture_transform" in ext)
    out["EXT_mesh_gpu_instancing"] = sum("EXT_mesh_gpu_instancing" in (nodes[i].get("extensions") or {})
                                         for i in in_scene)
    out["KHR_mesh_quantization"] = int("KHR_mesh_quantization" in doc.get("extensionsUsed", []))
    out["extras.prep"] = sum("prep" in (x.get("extras") or {}) for x in [*doc.get("meshes", []), *nodes])
    out["TANGENT"] = sum("TANGENT" in p["attributes"] for m in sorted(drawn_meshes)
                         for p in doc["meshes"][m]["primitives"])
    out["images"] = len(doc.get("images", []))
    return out


def survival(name: str, before: int, after: int, warnings: list[str]) -> str:
    if before == 0:
        return "added" if after else "-"
    if after >= before:
        return "kept"
    warned = any(name.lower() in w.lower() for w in warnings)
    if after == 0:
        return "dropped, warned" if warned else "dropped silently"
    return f"partly {after}/{before}" + (", warned" if warned else "")


def lod_fate(before: dict, after: dict) -> str:
    """What became of the coarser levels' meshes (triangles the scene does not draw, and
    the triangles it draws, against prep's file)."""
    lod0, lod1, drawn0, drawn1 = before["LOD meshes"], after["LOD meshes"], before["drawn"], after["drawn"]
    parts = []
    if drawn1 > drawn0:
        parts.append(f"{drawn1 - drawn0:,} tris of levels now drawn over the full meshes")
    elif drawn1 < drawn0:
        parts.append(f"scene simplified to {drawn1:,} of {drawn0:,} tris")
    if lod1 >= lod0:
        parts.append("kept, unreferenced")
    elif lod1 == 0:
        parts.append("removed")
    else:
        parts.append(f"{lod1:,} of {lod0:,} tris kept unreferenced")
    return "; ".join(parts)


def tool_warnings(log: str) -> list[str]:
    """gltfpack's `Warning: ...` lines, gltf-transform's `warn: ...` lines (and errors)."""
    out = []
    for line in log.splitlines():
        s = re.sub(r"\x1b\[[0-9;]*m", "", line).strip()
        if re.match(r"(warning|warn|error)\b", s, re.IGNORECASE):
            out.append(s)
    return out


def render(glb: Path, png: Path) -> dict:
    cmd = ["node", str(RENDER), str(glb), "--size", str(SIZE), "--png", str(png), "--timeout", "120",
           "--tools", str(TOOLS), "--chromium", str(CHROMIUM)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    try:
        return json.loads(p.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        return {"ok": False, "error": f"no JSON (exit {p.returncode}): {p.stderr.strip()[-300:]}"}


def pixels(png: Path) -> np.ndarray:
    sys.path.insert(0, str(ROOT))
    from prep.materials.textures import decode_png

    return np.rint(decode_png(png.read_bytes())[..., :3] * 255).astype(np.int32)


MATERIAL_KEYS = ("type", "clearcoat", "clearcoatRoughness", "anisotropy", "anisotropyRotation", "ior",
                 "transmission", "metalness", "roughness", "color")


def _material_view(rep: dict) -> dict:
    """Per glTF material name, what three.js built: MATERIAL_KEYS, numbers rounded."""
    out = {}
    for m in rep.get("materials", []):
        out[m.get("gltf_name") or m.get("name")] = tuple(
            round(m[k], 3) if isinstance(m.get(k), float) else m.get(k) for k in MATERIAL_KEYS)
    return out


def three_summary(rep: dict, base: dict | None, png: Path, base_png: Path | None) -> dict:
    """What three.js made of one file, against prep's own file (`base`) where given: the
    triangles drawn, per material the largest world-box corner difference (mm), the part
    pixels (off the background in either picture) within LEVELS, and the materials whose
    three.js properties changed."""
    if not rep.get("ok"):
        return {"loads": False, "error": rep.get("error")}
    errors = [c["text"] for c in rep.get("console", []) if c["type"] == "error"] + rep.get("page_errors", [])
    mats = rep.get("materials", [])
    s = {"loads": not errors, "errors": errors[:3],
         "triangles": rep["drawn"]["triangles"],
         "clearcoat": sum((m.get("clearcoat") or 0) > 0 for m in mats),
         "anisotropy": sum((m.get("anisotropy") or 0) > 0 for m in mats),
         "transmission": sum((m.get("transmission") or 0) > 0 for m in mats),
         "materials": len(mats)}
    if base is None:
        return s
    worst, worst_mm = None, 0.0
    got = rep["drawn"].get("by_material", {})
    for name, want in base["drawn"].get("by_material", {}).items():
        have = got.get(name)
        if have is None:
            worst, worst_mm = name, float("inf")
            break
        d = float(np.abs(np.subtract([have["min"], have["max"]], [want["min"], want["max"]])).max() * 1000.0)
        if d > worst_mm:
            worst, worst_mm = name, d
    s["box_mm"], s["box_worst"] = worst_mm, worst
    a, b = pixels(png), pixels(base_png)
    bg = np.asarray(base["image"]["background"][:3])
    part = (np.abs(a - bg).max(axis=2) > 2) | (np.abs(b - bg).max(axis=2) > 2)
    s["same_part_pixels"] = float((np.abs(a - b).max(axis=2)[part] <= LEVELS).mean())
    mine, theirs = _material_view(rep), _material_view(base)
    s["materials_changed"] = sorted(k for k in theirs if mine.get(k) != theirs[k])
    s["material_changes"] = {k: {key: (theirs[k][i], mine.get(k, (None,) * len(MATERIAL_KEYS))[i])
                                 for i, key in enumerate(MATERIAL_KEYS)
                                 if mine.get(k, (None,) * len(MATERIAL_KEYS))[i] != theirs[k][i]}
                             for k in s["materials_changed"]}
    return s


def run_tool(tool: str, args: list[str], src: Path, dst: Path) -> tuple[int, str]:
    exe = GLTFPACK if tool == "gltfpack" else GLTF_TRANSFORM
    argv = [str(exe)] + [str(src) if a == "IN" else str(dst) if a == "OUT" else a for a in args]
    env = dict(os.environ, NO_COLOR="1", FORCE_COLOR="0")
    p = subprocess.run(argv, capture_output=True, text=True, timeout=600, env=env)
    return p.returncode, p.stdout + p.stderr


SHORT = {"PREP_materials_shading": "PREP shading", "MSFT_lod": "MSFT_lod", "LOD meshes": "LOD meshes",
         "MSFT_screencoverage": "screencoverage", "KHR_materials_clearcoat": "clearcoat",
         "KHR_materials_anisotropy": "anisotropy", "KHR_materials_ior": "ior",
         "KHR_materials_transmission": "transmission", "KHR_texture_transform": "texture_transform",
         "EXT_mesh_gpu_instancing": "gpu_instancing", "KHR_mesh_quantization": "quantization",
         "extras.prep": "extras.prep", "TANGENT": "TANGENT", "images": "images"}


def markdown(rows: list[dict], base: dict) -> str:
    head = ["tool + command"] + [SHORT[f] for f in FEATURES] + ["bytes", "tool warnings", "three.js"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [f"`{r['command']}`"]
        cells += [r["survival"].get(f, "-") for f in FEATURES]
        cells.append(f"{r['bytes']:,}" if r.get("bytes") else "-")
        cells.append("; ".join(r["warnings"]).replace("|", "\\|") or "none")
        t = r["three"]
        if not t.get("loads"):
            cells.append(f"FAILS: {(t.get('error') or '; '.join(t.get('errors', [])))[:120]}")
        else:
            extra = [f"{t['triangles']:,} tris"]
            if "box_mm" in t:
                where = f" ({t['box_worst'].split(' ')[0]})" if t["box_mm"] > 0.5 else ""
                extra.append(f"box {t['box_mm']:.2f} mm{where}")
                extra.append(f"{100 * t['same_part_pixels']:.1f}% part px")
                for name, ch in t["material_changes"].items():
                    extra.append(name.split(" ")[0] + " " + ", ".join(f"{k} {v[0]}->{v[1]}" for k, v in ch.items()))
            effects = [k for k in ("clearcoat", "anisotropy", "transmission") if t[k]]
            lost = [k for k in ("clearcoat", "anisotropy", "transmission") if base[k] and not t[k]]
            extra.append("+".join(effects) if effects else "no KHR effects")
            if lost:
                extra.append("LOST " + "+".join(lost))
            if "material_changes" in t and not t["material_changes"]:
                extra.append("materials as prep's")
            cells.append("loads; " + ", ".join(extra))
        lines.append("| " + " | ".join(c.replace("\n", " ") for c in cells) + " |")
    return "\n".join(lines)


def survey(src: Path, commands: list, work: Path, tag: str, can_render: bool) -> list[dict]:
    """Run `commands` on `src` and describe each output against `src`; the first row is
    `src` itself."""
    before = count_features(read_glb_json(src))
    base_png = work / f"{tag}-input.png"
    base_rep = render(src, base_png) if can_render else {"ok": False, "error": "no node/chromium/three"}
    base = three_summary(base_rep, None, base_png, None)
    rows = [{"command": f"{tag} (input)", "survival": {f: ("has " + str(before[f]) if before[f] else "-")
                                                      for f in FEATURES},
             "bytes": src.stat().st_size, "warnings": [], "three": base}]
    for k, (tool, targs) in enumerate(commands):
        dst = work / f"{tag}-{k:02d}.glb"
        code, log = run_tool(tool, targs, src, dst)
        shown = " ".join(a for a in targs if a not in ("IN", "OUT", "-i", "-o"))
        row = {"command": f"{tool} {shown}".strip(), "warnings": tool_warnings(log), "log": log}
        if code != 0 or not dst.is_file():
            row.update(survival={}, bytes=None, three={"loads": False, "error": f"tool exit {code}"})
            rows.append(row)
            continue
        after = count_features(read_glb_json(dst))
        row["survival"] = {f: survival(f, before[f], after[f], row["warnings"]) for f in FEATURES}
        row["survival"]["LOD meshes"] = lod_fate(before, after)
        row["counts"] = after
        row["bytes"] = dst.stat().st_size
        png = work / f"{tag}-{k:02d}.png"
        row["three"] = three_summary(render(dst, png), base_rep, png, base_png) \
            if can_render and base_rep.get("ok") else {"loads": False, "error": "not rendered"}
        rows.append(row)
        print(f"# {tag}: {row['command']}: done", file=sys.stderr, flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "ecosystem.md"))
    ap.add_argument("--keep", help="keep the files in this folder instead of a temporary one")
    args = ap.parse_args(argv)
    missing = [str(p) for p in (GLTFPACK, GLTF_TRANSFORM, PREP) if not p.exists()]
    if missing:
        print(f"missing: {missing}; run `npm ci --prefix bench --no-audit --no-fund` (and make)", file=sys.stderr)
        return 2
    can_render = bool(shutil.which("node")) and os.access(CHROMIUM, os.X_OK) and \
        (TOOLS / "node_modules" / "three" / "package.json").is_file()
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="prep-ecosystem-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        (work / "config.yaml").write_text(CONFIG, encoding="utf-8")
        p = subprocess.run([str(PREP), "batch", str(SAMPLE), "-o", str(work / "prep"), "-c",
                            str(work / "config.yaml"), "-q", "--force"], capture_output=True, text=True)
        src = work / "prep" / "wheel_assembly.glb"
        if p.returncode != 0 or not src.is_file():
            print(f"prep failed (exit {p.returncode}): {p.stderr.strip()[-500:]}", file=sys.stderr)
            return 1
        doc = read_glb_json(src)
        check_lod_roots(doc)
        kinds = ", ".join(f"{n} {k}" for k, n in position_types(doc).items())
        rows = survey(src, COMMANDS, work, "prep", can_render)
        table = markdown(rows, rows[0]["three"])
        print(table)
        Path(args.out).write_text(INTRO + f"\nprep's POSITION accessors: {kinds}.\n\n" + table + "\n" + NOTES,
                                  encoding="utf-8")
        print(f"wrote {args.out}", file=sys.stderr)
        (work / "rows.json").write_text(json.dumps({"rows": rows}, indent=1, default=str) + "\n")
        return 0
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


INTRO = """\
## Survival in the ecosystem: gltfpack and gltf-transform on a prep file

Made by `bench/ecosystem.py` (its docstring says how): sample_cad/wheel_assembly.step through
`prep batch` at 0.5 mm with levels of detail [0.5, 0.1] (MSFT_lod, MSFT_screencoverage), GPU
instancing of the 4 rims and 4 tyres (EXT_mesh_gpu_instancing), quantization (the default:
KHR_mesh_quantization; positions as normalized SHORT / BYTE where the part's deviation budget
allows, the grid step x 32767 / 127 in the placing node's or instances' scale, else float32),
metallic paint on the body (clearcoat, PREP_materials_shading, an orange-peel normal map under
KHR_texture_transform), brushed aluminium on the rims (anisotropy, PREP_materials_shading,
TANGENT) and glass on the tyres (transmission, ior; a stand-in, the sample has no glass); then
each command below on that GLB, with gltfpack 1.3.0 and @gltf-transform/cli 4.5.1
(bench/package.json).

A cell says whether what its column counts is kept, partly kept (n of m), or dropped, and
whether the tool's messages name it ("warned") or not ("silently"). Counted: materials with
PREP_materials_shading / clearcoat / anisotropy / ior / transmission; nodes with MSFT_lod;
"LOD meshes": what became of the coarser levels (triangles of meshes the scene does not
draw); nodes with extras.MSFT_screencoverage; texture references with KHR_texture_transform;
scene nodes with EXT_mesh_gpu_instancing; KHR_mesh_quantization in extensionsUsed; meshes and
nodes with extras.prep; drawn primitives with TANGENT; images. "three.js": three r187's
GLTFLoader with MeshoptDecoder in headless Chromium (SwiftShader), 256 px: whether it loads
without errors, the triangles it draws, the largest world-box corner difference from prep's
file over the parts (each material's geometry, the worst named when over 0.5 mm), the share
of part pixels (off the background in either picture) within 8 levels (0..255) of the
picture of prep's file, the KHR effects it built, and whether its materials' properties
(clearcoat, anisotropy, ior, transmission, metalness, roughness, colour; by material name)
are prep's. three.js ignores PREP_materials_shading and MSFT_lod, so its picture of prep's
file is the KHR fallback.
"""

NOTES = """
Findings (the run of 2026-12-22, the pins above):

* PREP_materials_shading and MSFT_lod: dropped by every command. gltfpack drops both
  silently; gltf-transform says "Missing optional extension" for each when it reads the file,
  then drops them. MSFT_screencoverage (node extras) stays with gltf-transform, and with
  gltfpack only under -ke; without MSFT_lod it means nothing. Images only
  PREP_materials_shading used: gltf-transform prune / optimize remove them (4 -> 1), gltfpack
  and the other commands keep them.
* The coarser levels: gltfpack adds the levels of the instanced parts (rims, tyres: nodes
  outside the scene with EXT_mesh_gpu_instancing) to the scene, drawn over the full meshes
  (+68,200 triangles, +44 %), silently, with every option tried; the body's levels stay as
  nodes outside the scene. gltf-transform copy / quantize / meshopt keep them outside the
  scene, prune and optimize delete them.
* KHR_materials_clearcoat / anisotropy / ior / transmission, KHR_texture_transform,
  EXT_mesh_gpu_instancing: kept by every command, and three.js builds the same materials
  (by name, the properties above) from every output. KHR_mesh_quantization goes only where
  asked (gltfpack -noq, gltf-transform dequantize).
* But the brushed rims do not render through their KHR fallback after gltfpack (every
  option) and gltf-transform prune / optimize: these drop the rims' TANGENT (no normal
  texture uses it; KHR_materials_anisotropy does), silently, and three.js then draws the
  rims white: at most 86.0 % of part pixels as before (gltfpack -noq, gltf-transform prune:
  geometry exact), the same as deleting only that TANGENT from prep's file by hand.
* Geometry: every command keeps it within 0.2 mm of prep's file. Where a tool quantizes
  positions again, the worst parts are the float32 body (4 m long) and tyres on the tool's
  own 14-bit grid: gltfpack 0.10-0.13 mm, gltf-transform quantize / meshopt / optimize with
  its options off 0.11 mm, optimize 0.19 mm; gltfpack -vpf 0.03-0.04 mm; -noq, copy, prune,
  dequantize 0.00 mm. prep's normalized SHORT rim moves 0.02-0.04 mm with gltfpack (plain,
  -cc, -cc -vpf), 0.007 mm with gltf-transform. Apart from the TANGENT loss, the pictures
  agree: gltf-transform quantize 99.6 %, meshopt 97.8 % of part pixels. Before, with the
  rim written as non-normalized SHORT integers, gltfpack collapsed the body and tyres
  (1.37-1.44 m off, warning "position data has significant error (525%)") and gltf-transform
  quantize / meshopt / optimize flattened the rim (214.8 mm off, silently); neither happens
  now, nor on rim.step alone (`prep batch sample_cad/rim.step --tolerance 0.5`, then
  `gltf-transform quantize`: 0.007 mm) or on the default `prep batch
  sample_cad/wheel_assembly.step --tolerance 0.5` (then `gltfpack -cc`: 0.12 mm).
* extras.prep: gltfpack drops it, keeps the nodes' under -ke (2 of 5: not the meshes');
  gltf-transform keeps it.
* three.js loads every output without errors (MeshoptDecoder for -c / -cc / meshopt /
  optimize). gltfpack's warnings never name a dropped extension; its one warning, with every
  option, is "file uses quantized geometry; repacking may result in increased quantization
  error".
"""

if __name__ == "__main__":
    raise SystemExit(main())
