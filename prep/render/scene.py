"""Load a glTF 2.0 file (.glb, or .gltf with embedded or side-by-side buffers) for rendering.

In:  a path. prep's own files carry `extensions.PREP_materials_shading` on their materials
     (prep/schema/PREP_materials_shading.md); other files fall back to core
     pbrMetallicRoughness plus KHR_materials_clearcoat / KHR_materials_anisotropy.
Out: a `RenderScene`: one `Batch` per material, holding every primitive that uses it,
     pre-transformed into world space (so one draw call draws all of a material's parts),
     plus the `Material`s and the world bounds.
Units: metres (glTF's), world frame of the file. No up axis is assumed here: prep writes
     Y-up as glTF says (CAD's Z-up is turned when written), other files may differ;
     the camera decides (`prep.render.camera`).

Arrays in a Batch:
    positions (n, 3) float32 m, normals (n, 3) float32 unit, tangents (n, 4) float32 or None
    (glTF TANGENT: xyz, w = handedness), uvs (n, 2) float32 or None, colors (n, 4) float32
    linear or None, indices (m,) uint32 triangle list, parts: ((first_index, count), ...)
    one range per primitive instance (for the benchmark's one-draw-per-part mode).
"""

from __future__ import annotations

import base64
import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from prep.errors import PrepError

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16,
              5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_GLB_MAGIC, _CHUNK_JSON, _CHUNK_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942
_TRIANGLES = 4


@dataclass(frozen=True, eq=False)
class Material:
    """What the shaders need of one glTF material. `model` picks the shader.

    ndf: `ndf` (h, w) float32 D / ndf_scale, linear; f0, ambient, diffuse, specular (3,).
    paint: base_lut (h, w, 3) float32 linear or None (then base_color, or COLOR_0 when
        use_vertex_color), flake_map / peel_map (h, w, 3) float32 in glTF normal-map
        encoding or None, their tilings (repeats per TEXCOORD_0 unit) and normal scales,
        flake fade distances in metres (start < end).
    pbr: base_color_factor (4,), base_tex (h, w, 4) float32 linear or None, metallic,
        roughness, anisotropy strength and rotation (rad), clearcoat and its roughness.
    """

    name: str = ""
    model: str = "pbr"
    double_sided: bool = False
    # ndf
    ndf: np.ndarray | None = None
    ndf_scale: float = 1.0
    f0: tuple = (0.91, 0.92, 0.92)
    ambient: tuple = (0.0, 0.0, 0.0)
    diffuse: tuple = (0.0, 0.0, 0.0)
    specular: tuple = (1.0, 1.0, 1.0)
    # paint
    base_lut: np.ndarray | None = None
    base_color: tuple = (0.5, 0.5, 0.5)
    use_vertex_color: bool = False
    specular_color: tuple = (0.0, 0.0, 0.0)
    specular_exponent: float = 64.0
    flake_map: np.ndarray | None = None
    flake_tiling: float = 1.0
    flake_scale: float = 1.0
    flake_color: tuple = (0.0, 0.0, 0.0)
    flake_exponent: float = 32.0
    flake_fade_start: float = 0.5
    flake_fade_end: float = 2.0
    clearcoat_f0: float = 0.04
    peel_map: np.ndarray | None = None
    peel_tiling: float = 1.0
    peel_scale: float = 1.0
    env_scale: float = 1.0
    # pbr fallback
    base_color_factor: tuple = (0.8, 0.8, 0.8, 1.0)
    base_tex: np.ndarray | None = None
    metallic: float = 0.0
    roughness: float = 0.5
    anisotropy: float = 0.0
    anisotropy_rotation: float = 0.0
    clearcoat: float = 0.0
    clearcoat_roughness: float = 0.0


@dataclass(frozen=True, eq=False)
class Batch:
    material: int
    positions: np.ndarray
    normals: np.ndarray
    indices: np.ndarray
    tangents: np.ndarray | None = None
    uvs: np.ndarray | None = None
    colors: np.ndarray | None = None
    parts: tuple = ()

    @property
    def n_triangles(self) -> int:
        return len(self.indices) // 3


@dataclass(frozen=True, eq=False)
class RenderScene:
    materials: tuple
    batches: tuple
    bounds_min: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bounds_max: np.ndarray = field(default_factory=lambda: np.zeros(3))
    source: str = ""

    @property
    def n_triangles(self) -> int:
        return sum(b.n_triangles for b in self.batches)

    @property
    def n_parts(self) -> int:
        return sum(len(b.parts) for b in self.batches)


# --- building scenes from arrays (tests, benchmark, and the loader's last step) ------------

@dataclass
class _Collect:
    pos: list = field(default_factory=list)
    nrm: list = field(default_factory=list)
    tan: list = field(default_factory=list)
    uv: list = field(default_factory=list)
    col: list = field(default_factory=list)
    idx: list = field(default_factory=list)
    parts: list = field(default_factory=list)
    n_vertices: int = 0
    n_indices: int = 0


def build_scene(materials, items, source: str = "") -> RenderScene:
    """A RenderScene from primitive instances.

    materials: list of Material; items: iterable of dicts with keys material (int),
    positions (n, 3), normals (n, 3) or None (then smooth normals are computed), indices
    (m,) or None, optional tangents (n, 4), uvs (n, 2), colors (n, 4), and matrix (4, 4)
    world transform (column vectors, m). Instances are grouped by material; an attribute
    that some instances of a material lack is filled (tangent 0: the shader's fallback frame;
    uv 0; colour 1).
    """
    groups: dict[int, _Collect] = {}
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for it in items:
        pos = np.asarray(it["positions"], dtype=np.float64)
        if len(pos) == 0:
            continue
        idx = it.get("indices")
        idx = np.arange(len(pos), dtype=np.int64) if idx is None else np.asarray(idx, dtype=np.int64)
        idx = idx[: len(idx) // 3 * 3]
        nrm = it.get("normals")
        nrm = smooth_normals(pos, idx) if nrm is None else np.asarray(nrm, dtype=np.float64)
        m = np.asarray(it.get("matrix", np.eye(4)), dtype=np.float64)
        a = m[:3, :3]
        pos = pos @ a.T + m[:3, 3]
        det = np.linalg.det(a)
        if abs(det) < 1e-30:
            continue  # a node scaled to nothing draws nothing
        nrm = nrm @ np.linalg.inv(a)  # (inverse transpose) applied to row vectors
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
        tan = it.get("tangents")
        if tan is not None:
            tan = np.asarray(tan, dtype=np.float64).copy()
            tan[:, :3] = tan[:, :3] @ a.T
            # A mirroring transform flips cross(N, T): flip w so that B keeps following +v.
            tan[:, 3] *= 1.0 if det > 0 else -1.0
        if det < 0:  # mirrored: keep counter-clockwise front faces
            idx = idx.reshape(-1, 3)[:, ::-1].reshape(-1)
        g = groups.setdefault(int(it.get("material", 0)), _Collect())
        n = len(pos)
        g.pos.append(pos.astype(np.float32))
        g.nrm.append(nrm.astype(np.float32))
        g.tan.append(None if tan is None else tan.astype(np.float32))
        g.uv.append(None if it.get("uvs") is None else np.asarray(it["uvs"], np.float32))
        g.col.append(None if it.get("colors") is None else np.asarray(it["colors"], np.float32))
        g.idx.append((idx + g.n_vertices).astype(np.uint32))
        g.parts.append((g.n_indices, len(idx)))
        g.n_vertices += n
        g.n_indices += len(idx)
        used = pos[np.unique(idx)] if len(idx) else pos
        lo = np.minimum(lo, used.min(axis=0))
        hi = np.maximum(hi, used.max(axis=0))

    def cat(chunks, sizes, width, fill):
        if all(c is None for c in chunks):
            return None
        return np.concatenate([c if c is not None else np.full((s, width), fill, np.float32)
                               for c, s in zip(chunks, sizes)])

    batches = []
    for mat, g in sorted(groups.items()):
        sizes = [len(p) for p in g.pos]
        batches.append(Batch(material=mat, positions=np.concatenate(g.pos), normals=np.concatenate(g.nrm),
                             indices=np.concatenate(g.idx), tangents=cat(g.tan, sizes, 4, 0.0),
                             uvs=cat(g.uv, sizes, 2, 0.0), colors=cat(g.col, sizes, 4, 1.0),
                             parts=tuple(g.parts)))
    if not batches:
        lo = hi = np.zeros(3)
    return RenderScene(materials=tuple(materials), batches=tuple(batches), bounds_min=lo,
                       bounds_max=hi, source=source)


def smooth_normals(pos: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (n, 3) for meshes without NORMAL (glTF says flat; smooth
    reads better for tessellated CAD and keeps the vertex count)."""
    tri = idx.reshape(-1, 3)
    fn = np.cross(pos[tri[:, 1]] - pos[tri[:, 0]], pos[tri[:, 2]] - pos[tri[:, 0]])
    n = np.zeros_like(pos)
    for k in range(3):
        np.add.at(n, tri[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 0, n / np.maximum(length, 1e-300), [0.0, 0.0, 1.0])


# --- glTF reading --------------------------------------------------------------------------

class _Doc:
    """One parsed file: JSON, buffers, and memoised accessors and images for this load."""

    def __init__(self, path: Path):
        self.path = path
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise PrepError("file not found", path=str(path)) from None
        except OSError as e:
            raise PrepError(f"cannot read: {e.strerror or e}", path=str(path)) from None
        self.bin = None
        if data[:4] == b"glTF":
            self.json = self._glb(data)
        else:
            try:
                self.json = json.loads(data.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError):
                raise PrepError("not a glTF file (neither GLB nor glTF JSON)", path=str(path)) from None
        if not isinstance(self.json, dict) or not str(self.json.get("asset", {}).get("version", "")).startswith("2"):
            raise PrepError("not a glTF 2.0 file (asset.version is not 2.x)", path=str(path))
        self.buffers = [self._buffer(i, b) for i, b in enumerate(self.json.get("buffers", []))]
        self._accessors: dict[int, np.ndarray] = {}
        self._images: dict[int, np.ndarray] = {}

    def fail(self, msg: str):
        raise PrepError(msg, path=str(self.path))

    def _glb(self, data: bytes) -> dict:
        if len(data) < 20:
            self.fail("truncated GLB (shorter than its header)")
        magic, version, length = struct.unpack_from("<III", data, 0)
        if version != 2:
            self.fail(f"GLB version {version}, only 2 is supported")
        if length > len(data):
            self.fail(f"truncated GLB: header says {length} bytes, file has {len(data)}")
        off, doc = 12, None
        while off + 8 <= length:
            clen, ctype = struct.unpack_from("<II", data, off)
            chunk = data[off + 8: off + 8 + clen]
            if len(chunk) < clen:
                self.fail("truncated GLB chunk")
            if ctype == _CHUNK_JSON and doc is None:
                try:
                    doc = json.loads(chunk.decode("utf-8"))
                except (UnicodeDecodeError, json.JSONDecodeError) as e:
                    self.fail(f"corrupt GLB JSON chunk ({e.__class__.__name__})")
            elif ctype == _CHUNK_BIN and self.bin is None:
                self.bin = chunk
            off += 8 + clen + (-clen % 4)
        if doc is None:
            self.fail("GLB has no JSON chunk")
        return doc

    def _buffer(self, i: int, b: dict) -> bytes:
        uri = b.get("uri")
        if uri is None:
            if self.bin is None:
                self.fail(f"buffer {i} refers to a GLB binary chunk that is missing")
            return self.bin
        if uri.startswith("data:"):
            try:
                return base64.b64decode(uri.split(",", 1)[1])
            except (IndexError, ValueError):
                self.fail(f"buffer {i}: bad data URI")
        p = self.path.parent / uri
        try:
            return p.read_bytes()
        except OSError:
            self.fail(f"buffer {i}: cannot read {uri!r}")

    def view_bytes(self, vi: int) -> tuple[bytes, int, int | None]:
        try:
            v = self.json["bufferViews"][vi]
            buf = self.buffers[v["buffer"]]
        except (KeyError, IndexError, TypeError):
            self.fail(f"bad bufferView {vi}")
        off, length = v.get("byteOffset", 0), v["byteLength"]
        if off + length > len(buf):
            self.fail(f"bufferView {vi} runs past the end of its buffer (truncated file?)")
        return buf, off, v.get("byteStride")

    def accessor(self, ai: int) -> np.ndarray:
        if ai in self._accessors:
            return self._accessors[ai]
        try:
            a = self.json["accessors"][ai]
            dtype = np.dtype(_COMPONENT[a["componentType"]]).newbyteorder("<")
            width = _WIDTH[a["type"]]
            count = int(a["count"])
        except (KeyError, IndexError, TypeError):
            self.fail(f"bad accessor {ai}")
        if "sparse" in a:
            self.fail(f"accessor {ai}: sparse accessors are not supported")
        if "bufferView" not in a:
            out = np.zeros((count, width), dtype)
        else:
            buf, off, stride = self.view_bytes(a["bufferView"])
            off += a.get("byteOffset", 0)
            item = dtype.itemsize * width
            stride = stride or item
            need = off + stride * (count - 1) + item if count else off
            if need > len(buf):
                self.fail(f"accessor {ai} runs past the end of its buffer (truncated file?)")
            raw = np.frombuffer(buf, dtype=np.uint8, count=need - off, offset=off) if count else np.zeros(0, np.uint8)
            if stride == item:
                out = raw.view(dtype).reshape(count, width)
            else:
                rows = np.lib.stride_tricks.as_strided(raw, shape=(count, item), strides=(stride, 1))
                out = rows.copy().view(dtype).reshape(count, width)
            if a.get("normalized") and dtype.kind in "iu":
                top = float(np.iinfo(dtype).max)
                out = np.maximum(out.astype(np.float32) / top, -1.0)
        self._accessors[ai] = out
        return out

    def image(self, ti: int | None) -> np.ndarray | None:
        """Texture ti's image as float64 (h, w, c) in [0, 1], as stored (no colour decoding)."""
        from prep.materials.textures import decode_png

        if ti is None:
            return None
        try:
            src = self.json["textures"][ti]["source"]
            img = self.json["images"][src]
        except (KeyError, IndexError, TypeError):
            self.fail(f"bad texture {ti}")
        if src in self._images:
            return self._images[src]
        if "bufferView" in img:
            buf, off, _ = self.view_bytes(img["bufferView"])
            data = buf[off: off + self.json["bufferViews"][img["bufferView"]]["byteLength"]]
        elif "uri" in img:
            uri = img["uri"]
            if uri.startswith("data:"):
                data = base64.b64decode(uri.split(",", 1)[1])
            else:
                try:
                    data = (self.path.parent / uri).read_bytes()
                except OSError:
                    self.fail(f"image {src}: cannot read {uri!r}")
        else:
            self.fail(f"image {src} has neither bufferView nor uri")
        try:
            a = decode_png(data)
        except Exception as e:  # Pillow raises many types for bad image bytes
            self.fail(f"image {src}: cannot decode ({e.__class__.__name__}: {e})")
        if a.ndim == 2:
            a = a[..., None]
        self._images[src] = a
        return a


def _srgb_to_linear(a: np.ndarray) -> np.ndarray:
    return np.where(a <= 0.04045, a / 12.92, ((a + 0.055) / 1.055) ** 2.4)


def _rgb(a: np.ndarray | None) -> np.ndarray | None:
    if a is None:
        return None
    return np.repeat(a[..., :1], 3, axis=-1) if a.shape[-1] < 3 else a[..., :3]


def _vec3(v, default):
    v = default if v is None else v
    return tuple(float(x) for x in v)[:3]


def _material(doc: _Doc, i: int, m: dict) -> Material:
    name = m.get("name", f"material {i}")
    ext = m.get("extensions", {}) or {}
    pbr = m.get("pbrMetallicRoughness", {}) or {}
    common = {"name": name, "double_sided": bool(m.get("doubleSided", False))}
    prep_ext = ext.get("PREP_materials_shading")
    if isinstance(prep_ext, dict) and prep_ext.get("model") == "ndf" and isinstance(prep_ext.get("ndf"), dict):
        p = prep_ext["ndf"]
        tex = (p.get("texture") or {}).get("index")
        if tex is not None:
            ndf = doc.image(tex)[..., 0].astype(np.float32)  # linear 16-bit grey, value / 65535
            scale = float(p.get("scale", 1.0))
        else:  # no painted table: prep's Gaussian of the stated widths
            from prep.materials.textures import ndf_gaussian
            t, scale = ndf_gaussian(64, float(p.get("sigmaT", 0.05)), float(p.get("sigmaB", 0.3)))
            ndf = t.astype(np.float32)
        if not scale > 0:
            doc.fail(f"material {name!r}: PREP_materials_shading ndf.scale must be > 0")
        return Material(model="ndf", ndf=ndf, ndf_scale=scale, f0=_vec3(p.get("f0"), (0.91, 0.92, 0.92)),
                        ambient=_vec3(p.get("ambient"), (0, 0, 0)), diffuse=_vec3(p.get("diffuse"), (0, 0, 0)),
                        specular=_vec3(p.get("specular"), (1, 1, 1)), **common)
    if isinstance(prep_ext, dict) and prep_ext.get("model") == "paint" and isinstance(prep_ext.get("paint"), dict):
        p = prep_ext["paint"]
        lut_i = (p.get("baseColorLUT") or {}).get("index")
        flake = p.get("flakeNormalTexture") or {}
        peel = p.get("orangePeelTexture") or {}
        start = float(p.get("flakeFadeStart_m", 0.5))
        end = float(p.get("flakeFadeEnd_m", 2.0))
        if not end > start:  # smoothstep(start, end, .) is undefined for start >= end
            end = start + 1e-3
        bcf = pbr.get("baseColorFactor", [0.5, 0.5, 0.5, 1.0])
        return Material(
            model="paint",
            base_lut=None if lut_i is None else _srgb_to_linear(_rgb(doc.image(lut_i))).astype(np.float32),
            base_color=_vec3(bcf, (0.5, 0.5, 0.5)),
            specular_color=_vec3(p.get("specularColor"), (0, 0, 0)),
            specular_exponent=float(np.clip(p.get("specularExponent", 64.0), 0.0, 256.0)),
            flake_map=None if flake.get("index") is None else _rgb(doc.image(flake["index"])).astype(np.float32),
            flake_tiling=float(p.get("flakeTiling", 1.0)), flake_scale=float(flake.get("scale", 1.0)),
            flake_color=_vec3(p.get("flakeColor"), (0, 0, 0)), flake_exponent=float(p.get("flakeExponent", 32.0)),
            flake_fade_start=start, flake_fade_end=end,
            clearcoat_f0=float(p.get("clearcoatF0", 0.04)),
            peel_map=None if peel.get("index") is None else _rgb(doc.image(peel["index"])).astype(np.float32),
            peel_tiling=float(p.get("orangePeelTiling", 1.0)), peel_scale=float(peel.get("scale", 1.0)),
            env_scale=float(p.get("environmentScale", 1.0)), **common)
    # Fallback: core metallic-roughness plus the KHR extensions prep writes beside its own.
    base_tex = (pbr.get("baseColorTexture") or {}).get("index")
    bt = doc.image(base_tex) if base_tex is not None else None
    if bt is not None:
        rgb = _srgb_to_linear(_rgb(bt))
        alpha = bt[..., 3:4] if bt.shape[-1] == 4 else np.ones(bt.shape[:2] + (1,))
        bt = np.concatenate([rgb, alpha], axis=-1).astype(np.float32)
    aniso = ext.get("KHR_materials_anisotropy", {}) or {}
    cc = ext.get("KHR_materials_clearcoat", {}) or {}
    return Material(model="pbr", base_color_factor=tuple(float(x) for x in pbr.get("baseColorFactor", (1, 1, 1, 1))),
                    base_tex=bt, metallic=float(pbr.get("metallicFactor", 1.0)),
                    roughness=float(pbr.get("roughnessFactor", 1.0)),
                    anisotropy=float(aniso.get("anisotropyStrength", 0.0)),
                    anisotropy_rotation=float(aniso.get("anisotropyRotation", 0.0)),
                    clearcoat=float(cc.get("clearcoatFactor", 0.0)),
                    clearcoat_roughness=float(cc.get("clearcoatRoughnessFactor", 0.0)), **common)


def _node_matrix(n: dict) -> np.ndarray:
    if "matrix" in n:
        return np.asarray(n["matrix"], dtype=np.float64).reshape(4, 4).T  # column-major in JSON
    t = np.asarray(n.get("translation", (0, 0, 0)), dtype=np.float64)
    x, y, z, w = (float(c) for c in n.get("rotation", (0, 0, 0, 1)))
    q = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / q, y / q, z / q, w / q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    s = np.asarray(n.get("scale", (1, 1, 1)), dtype=np.float64)
    m = np.eye(4)
    m[:3, :3] = r * s[None, :]
    m[:3, 3] = t
    return m


def load_gltf(path) -> RenderScene:
    """Read `path` (.glb or .gltf) into a RenderScene; PrepError (one line, naming the file)
    for a missing, truncated, corrupt or non-glTF file."""
    path = Path(path)
    doc = _Doc(path)
    j = doc.json
    try:
        materials = [_material(doc, i, m) for i, m in enumerate(j.get("materials", []))]
    except PrepError:
        raise
    except (KeyError, IndexError, TypeError, ValueError) as e:
        doc.fail(f"bad material ({e.__class__.__name__}: {e})")
    default = len(materials)
    materials.append(Material(name="default", model="pbr", metallic=0.0, roughness=0.6))
    nodes = j.get("nodes", [])
    scenes = j.get("scenes", [])
    if scenes:
        roots = scenes[j.get("scene", 0)].get("nodes", [])
    else:  # no scene: every node that is nobody's child
        children = {c for n in nodes for c in n.get("children", [])}
        roots = [i for i in range(len(nodes)) if i not in children]
    items = []
    stack = [(r, np.eye(4), 0) for r in reversed(roots)]
    while stack:
        ni, parent, depth = stack.pop()
        if depth > 1000 or not (0 <= ni < len(nodes)):
            doc.fail(f"bad node tree (node {ni}: a cycle or an index out of range)")
        n = nodes[ni]
        world = parent @ _node_matrix(n)
        if "mesh" in n:
            try:
                mesh = j["meshes"][n["mesh"]]
            except (KeyError, IndexError, TypeError):
                doc.fail(f"node {ni}: bad mesh index")
            for prim in mesh.get("primitives", []):
                if prim.get("mode", _TRIANGLES) != _TRIANGLES:
                    continue  # lines and points are not shaded surfaces
                attr = prim.get("attributes", {})
                if "POSITION" not in attr:
                    continue
                pos = doc.accessor(attr["POSITION"])
                color = doc.accessor(attr["COLOR_0"]) if "COLOR_0" in attr else None
                if color is not None and color.shape[1] == 3:
                    color = np.concatenate([color, np.ones((len(color), 1), color.dtype)], axis=1)
                mat = prim.get("material", default)
                if not (0 <= mat < default):
                    mat = default
                items.append({
                    "material": mat, "positions": pos, "matrix": world,
                    "normals": doc.accessor(attr["NORMAL"]) if "NORMAL" in attr else None,
                    "tangents": doc.accessor(attr["TANGENT"]) if "TANGENT" in attr else None,
                    "uvs": doc.accessor(attr["TEXCOORD_0"]) if "TEXCOORD_0" in attr else None,
                    "colors": color,
                    "indices": doc.accessor(prim["indices"]).reshape(-1) if "indices" in prim else None,
                })
                idx = items[-1]["indices"]
                if idx is not None and len(idx) and int(idx.max()) >= len(pos):
                    doc.fail(f"mesh {n['mesh']}: index {int(idx.max())} out of range ({len(pos)} vertices)")
        for c in reversed(n.get("children", [])):
            stack.append((c, world, depth + 1))
    scene = build_scene(materials, items, source=str(path))
    if not scene.batches:
        doc.fail("no triangles to render (no mesh with TRIANGLES primitives in the scene)")
    return scene
