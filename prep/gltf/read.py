"""Read a glTF 2.0 file into plain data, checked before anything draws or computes with it.

In:  a path: .glb, or .gltf whose buffers and images are base64 `data:` URIs or files beside
     it. Relative URIs are percent-decoded (prep's writer percent-encodes the .bin name, so
     `wheel rim.gltf` refers to `wheel%20rim.bin`).
Out: `Gltf`: the JSON document as parsed, the buffers (bytes; b"" for an
     EXT_meshopt_compression fallback buffer, which is not read), and the accessor arrays
     that mesh primitives use, decoded, read-only, (count, components): every vertex
     attribute float32 (normalized integers as glTF's value / type max, at least -1; other
     integers, from KHR_mesh_quantization, as their plain value), indices in their stored
     integer type; likewise the EXT_mesh_gpu_instancing attributes of nodes. Buffer views
     with EXT_meshopt_compression are decoded (almeshopt: ATTRIBUTES with the filters NONE,
     OCTAHEDRAL, QUATERNION and EXPONENTIAL, TRIANGLES), each once, where an accessor read
     uses them; the decoded bytes stand in for the view's data. `image_bytes`
     gives an image's encoded bytes, `node_matrix` a node's local transform and
     `mesh_instances` the default scene's meshes with their world matrices, one per
     instance of an EXT_mesh_gpu_instancing node.
Units: as stored: glTF's metres and radians. Matrices are (4, 4) float64 for column vectors
     (world = parent @ local).

Checked, each failure a one-line `PrepError` "FILE: JSON.path: problem" (for example
`x.glb: meshes[0].primitives[0].attributes.POSITION: accessor 7 does not exist`):
  * the container: GLB header and chunks, JSON syntax, asset.version 2.x;
  * the fields prep's renderer reads have glTF's JSON types (integers, finite numbers,
    arrays of the stated length), required fields are present, and every index names an
    object that exists;
  * extensionsUsed / extensionsRequired are arrays of strings;
  * buffers hold their byteLength (fallback buffers need not), buffer views lie inside
    their buffers, accessors inside their views;
  * EXT_meshopt_compression (the extension in extensionsUsed): the view extension's fields,
    its compressed bytes inside a buffer that holds data, byteLength = count x byteStride,
    the spec's byteStride / count / filter rules per mode, only compressed views on a
    fallback buffer; where decoded, the stream's header byte (0xa0 ATTRIBUTES, 0xe1
    TRIANGLES) and that it decodes. Mode INDICES is refused where a decoded accessor uses it;
  * mesh attributes (POSITION, NORMAL, TANGENT, every TEXCOORD_n, COLOR_0) and indices have
    a component type and type glTF allows for them, the integer types of
    KHR_mesh_quantization only where extensionsUsed lists it; all attributes of a primitive
    one count, POSITION only finite values, indices below the vertex count;
  * materials: core factors (emission included), the clearcoat, anisotropy, transmission,
    ior, volume and emissive-strength numbers, and the keys of
    `PREP_materials_shading` by the types `prep.gltf.codes` gives them;
  * the node tree has no cycles;
  * EXT_mesh_gpu_instancing: TRANSLATION and SCALE are VEC3 FLOAT, ROTATION VEC4 FLOAT (or
    normalized BYTE / SHORT), all of one count and finite; other attributes are counted.
Not read, so not checked: animations, skins, cameras, morph targets, accessor min / max
(a quantized POSITION's dequantization is its node's scale and translation, in
`node_matrix`); sparse accessors are refused where a mesh uses one, images in compressed
buffer views where `image_bytes` is asked for one.
"""

from __future__ import annotations

import base64
import json
import math
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from prep.errors import PrepError
from prep.gltf import codes

# What each attribute may hold (glTF 2.0, 3.7.2.1): component types as floats, as normalized
# integers and as plain (not normalized) integers, and accessor types. TEXCOORD stands for
# every TEXCOORD_n (a texture may name any set). Attributes prep's renderer does not read are
# only counted.
_FLOATS = frozenset({codes.FLOAT})
_UNORMS = frozenset({codes.UNSIGNED_BYTE, codes.UNSIGNED_SHORT})
_SNORMS = frozenset({codes.BYTE, codes.SHORT})
_SMALL_INTS = _UNORMS | _SNORMS
_NONE = frozenset()
_ATTRIBUTES = {
    "POSITION": (_FLOATS, _NONE, _NONE, ("VEC3",)),
    "NORMAL": (_FLOATS, _NONE, _NONE, ("VEC3",)),
    "TANGENT": (_FLOATS, _NONE, _NONE, ("VEC4",)),
    "TEXCOORD": (_FLOATS, _UNORMS, _NONE, ("VEC2",)),
    "COLOR_0": (_FLOATS, _UNORMS, _NONE, ("VEC3", "VEC4")),
}
# KHR_mesh_quantization's table: what the same attributes may hold where extensionsUsed
# lists it.
_QUANTIZED = {
    **_ATTRIBUTES,
    "POSITION": (_FLOATS, _SMALL_INTS, _SMALL_INTS, ("VEC3",)),
    "NORMAL": (_FLOATS, _SNORMS, _NONE, ("VEC3",)),
    "TANGENT": (_FLOATS, _SNORMS, _NONE, ("VEC4",)),
    "TEXCOORD": (_FLOATS, _SMALL_INTS, _SMALL_INTS, ("VEC2",)),
}
_TEXCOORD = re.compile(r"TEXCOORD_[0-9]+")
_INDEX_TYPES = frozenset({codes.UNSIGNED_BYTE, codes.UNSIGNED_SHORT, codes.UNSIGNED_INT})
EXT_MESH_GPU_INSTANCING = codes.EXT_MESH_GPU_INSTANCING
MESHOPT = codes.EXT_MESHOPT_COMPRESSION
# The extension's attributes as _ATTRIBUTES (its spec: TRANSLATION and SCALE float only).
_INSTANCE_ATTRIBUTES = {
    "TRANSLATION": (_FLOATS, _NONE, _NONE, ("VEC3",)),
    "ROTATION": (_FLOATS, _SNORMS, _NONE, ("VEC4",)),
    "SCALE": (_FLOATS, _NONE, _NONE, ("VEC3",)),
}
# The first byte of each EXT_meshopt_compression stream (its spec, Appendix A): the vertex
# codec's version 0 and the index codec's version 1. meshoptimizer also decodes other
# versions (0xa1), which the extension does not allow and other loaders may not read.
_MESHOPT_HEADERS = {"ATTRIBUTES": 0xA0, "TRIANGLES": 0xE1}


@dataclass(frozen=True, eq=False)
class Gltf:
    """One file, read and checked.

    path: the file; document: its JSON; buffers: one bytes per `buffers` entry (b"" for an
    EXT_meshopt_compression fallback); accessors: accessor index -> decoded array, for every
    accessor a mesh primitive or an EXT_mesh_gpu_instancing attribute uses."""

    path: Path
    document: dict
    buffers: tuple
    accessors: dict

    def fail(self, where: str, problem: str):
        raise PrepError(f"{where}: {problem}", path=str(self.path))

    def image_bytes(self, image: int) -> bytes:
        """The encoded bytes (PNG, JPEG) of `images[image]`, from its buffer view or URI."""
        img = self.document["images"][image]
        where = f"images[{image}]"
        if "bufferView" in img:
            view = self.document["bufferViews"][img["bufferView"]]
            if MESHOPT in view.get("extensions", {}):
                # The codecs are for geometry and animation; prep's writer never compresses images.
                self.fail(f"{where}.bufferView", f"images in {MESHOPT} buffer views are not supported")
            off = view.get("byteOffset", 0)
            return self.buffers[view["buffer"]][off: off + view["byteLength"]]
        return _uri_bytes(self.path, img["uri"], f"{where}.uri")


def read_gltf(path) -> Gltf:
    """Read and check `path` (.glb or .gltf); see the module docstring for what is checked."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise PrepError("file not found", path=str(path)) from None
    except OSError as e:
        raise PrepError(f"cannot read: {e.strerror or e}", path=str(path)) from None
    if data[:4] == b"glTF":
        document, bin_chunk = _glb(data, str(path))
    else:
        try:
            document = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise PrepError("not a glTF file (neither GLB nor glTF JSON)", path=str(path)) from None
        bin_chunk = None
    asset = document.get("asset") if isinstance(document, dict) else None
    if not isinstance(asset, dict) or not str(asset.get("version", "")).startswith("2"):
        raise PrepError("not a glTF 2.0 file (asset.version is not 2.x)", path=str(path))
    c = _Checker(path, document)
    c.extension_lists()
    buffers = tuple(c.buffer(i, b, bin_chunk) for i, b in enumerate(c.array("buffers")))
    for i, view in enumerate(c.array("bufferViews")):
        c.buffer_view(i, view)
    for i, acc in enumerate(c.array("accessors")):
        c.accessor(i, acc)
    for i, img in enumerate(c.array("images")):
        c.image(i, img)
    for i, tex in enumerate(c.array("textures")):
        c.texture(i, tex)
    for i, mat in enumerate(c.array("materials")):
        c.material(i, mat)
    c.array("samplers")
    accessors: dict[int, np.ndarray] = {}
    for i, mesh in enumerate(c.array("meshes")):
        c.mesh(i, mesh, buffers, accessors)
    for i, node in enumerate(c.array("nodes")):
        c.node(i, node, buffers, accessors)
    c.node_tree()
    for i, scene in enumerate(c.array("scenes")):
        c.index_list(scene, "nodes", f"scenes[{i}]", "nodes", "node")
    c.index(document, "scene", "", "scenes", "scene")
    return Gltf(path=path, document=document, buffers=buffers, accessors=accessors)


def node_matrix(node: dict) -> np.ndarray:
    """(4, 4) float64 local transform of a (checked) node: `matrix`, else T @ R @ S."""
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T  # column-major in JSON
    t = np.asarray(node.get("translation", (0, 0, 0)), dtype=np.float64)
    x, y, z, w = (float(c) for c in node.get("rotation", (0, 0, 0, 1)))
    q = math.sqrt(x * x + y * y + z * z + w * w) or 1.0  # glTF asks for unit; tolerate others
    x, y, z, w = x / q, y / q, z / q, w / q
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    s = np.asarray(node.get("scale", (1, 1, 1)), dtype=np.float64)
    m = np.eye(4)
    m[:3, :3] = r * s[None, :]
    m[:3, 3] = t
    return m


def mesh_instances(g: Gltf) -> list[tuple[int, int, np.ndarray]]:
    """(node index, mesh index, world matrix (4, 4)) for every node with a mesh in the
    default scene (`scene`, else scenes[0]; without scenes, every node that is no node's
    child), depth first in preorder, children in their order. A node reached along two
    paths is listed twice; a node with EXT_mesh_gpu_instancing once per instance, in
    instance order, world = node world @ T(translation) @ R(rotation) @ S(scale)."""
    j = g.document
    nodes = j.get("nodes", [])
    scenes = j.get("scenes", [])
    if scenes:
        roots = scenes[j.get("scene", 0)].get("nodes", [])
    else:
        children = {c for n in nodes for c in n.get("children", [])}
        roots = [i for i in range(len(nodes)) if i not in children]
    out = []
    stack = [(r, np.eye(4)) for r in reversed(roots)]
    while stack:
        ni, parent = stack.pop()
        n = nodes[ni]
        world = parent @ node_matrix(n)
        instancing = n.get("extensions", {}).get(EXT_MESH_GPU_INSTANCING)
        if "mesh" in n and instancing is not None:
            trs = {key: g.accessors[ai] for key, ai in instancing["attributes"].items()
                   if key in _INSTANCE_ATTRIBUTES}
            count = next(iter(g.document["accessors"][ai]["count"]
                              for ai in instancing["attributes"].values()), 0)
            for k in range(count):
                local = node_matrix({key.lower(): a[k] for key, a in trs.items()})
                out.append((ni, n["mesh"], world @ local))
        elif "mesh" in n:
            out.append((ni, n["mesh"], world))
        for c in reversed(n.get("children", [])):
            stack.append((c, world))
    return out


# --------------------------------------------------------------------------- container


def _glb(data: bytes, file: str) -> tuple[object, bytes | None]:
    """(the JSON document, the BIN chunk or None) of GLB bytes."""
    def fail(msg):
        raise PrepError(msg, path=file)

    if len(data) < 20:
        fail("truncated GLB (shorter than its header)")
    _, version, length = struct.unpack_from("<III", data, 0)
    if version != codes.GLB_VERSION:
        fail(f"GLB version {version}, only 2 is supported")
    if length > len(data):
        fail(f"truncated GLB: header says {length} bytes, file has {len(data)}")
    off, doc, bin_chunk = 12, None, None
    while off + 8 <= length:
        clen, ctype = struct.unpack_from("<II", data, off)
        chunk = data[off + 8: off + 8 + clen]
        if len(chunk) < clen:
            fail("truncated GLB chunk")
        if ctype == codes.CHUNK_JSON and doc is None:
            try:
                doc = json.loads(chunk.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as e:
                fail(f"corrupt GLB JSON chunk ({e.__class__.__name__})")
        elif ctype == codes.CHUNK_BIN and bin_chunk is None:
            bin_chunk = chunk
        off += 8 + clen + (-clen % 4)
    if doc is None:
        fail("GLB has no JSON chunk")
    return doc, bin_chunk


def _uri_bytes(path: Path, uri: str, where: str) -> bytes:
    """The bytes a buffer or image URI names: base64 data, or a file relative to `path`."""
    if uri.startswith("data:"):
        head, sep, payload = uri.partition(",")
        if not sep or not head.endswith(";base64"):
            raise PrepError(f"{where}: a data: URI must be base64 (data:...;base64,...)", path=str(path))
        try:
            return base64.b64decode(payload)
        except ValueError:
            raise PrepError(f"{where}: bad base64 in the data: URI", path=str(path)) from None
    target = path.parent / unquote(uri)
    if not target.exists() and (path.parent / uri).exists():
        target = path.parent / uri  # a writer that did not percent-encode a literal '%'
    try:
        return target.read_bytes()
    except OSError as e:
        raise PrepError(f"{where}: cannot read {str(target)!r} ({e.strerror or e})", path=str(path)) from None


# --------------------------------------------------------------------------- EXT_meshopt_compression


def _meshopt_layout_problem(mode: str, filt: str, count: int, stride: int) -> str | None:
    """What breaks the extension's rules for this mode / filter / layout, or None. Checked
    before decoding as well: meshoptimizer asserts on some (a stride of 0 aborts the process)."""
    if count < 1:
        return f"count {count}: a compressed view holds at least one element"
    if mode == "ATTRIBUTES":
        if stride < 4 or stride > 256 or stride % 4:
            return f"byteStride {stride}: ATTRIBUTES needs a multiple of 4 in 4..256"
        if filt == "OCTAHEDRAL" and stride not in (4, 8):
            return f"byteStride {stride}: the OCTAHEDRAL filter needs 4 or 8"
        if filt == "QUATERNION" and stride != 8:
            return f"byteStride {stride}: the QUATERNION filter needs 8"
        return None
    if stride not in (2, 4):
        return f"byteStride {stride}: {mode} needs 2 or 4"
    if filt != "NONE":
        return f"filter {filt} applies to ATTRIBUTES only, the mode is {mode}"
    if mode == "TRIANGLES" and count % 3:
        return f"count {count} is not a multiple of 3 (TRIANGLES)"
    return None


def _round_half_away(v: np.ndarray) -> np.ndarray:
    """C's round(): halves away from zero (numpy's rint rounds them to even)."""
    return np.trunc(v + np.copysign(np.float32(0.5), v))


def _filter_octahedral(raw: np.ndarray) -> np.ndarray:
    """The OCTAHEDRAL filter (the spec's Appendix B) on (count, 4 or 8) decoded bytes: four
    signed 8- or 16-bit components x, y (octahedral), 1.0 in K bits, w (kept) become the
    unit vector's x, y, z as normalized integers of the same width, and w."""
    itype = np.dtype("<i1") if raw.shape[1] == 4 else np.dtype("<i2")
    q = raw.view(itype)
    c = q.astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):  # one = 0: undefined by the spec
        x, y = c[:, 0] / c[:, 2], c[:, 1] / c[:, 2]
        z = 1 - np.abs(x) - np.abs(y)
        t = np.minimum(z, 0)  # the negative hemisphere folded back
        x, y = x - np.copysign(t, x), y - np.copysign(t, y)
        v = np.stack([x, y, z], axis=1) / np.sqrt(x * x + y * y + z * z)[:, None]
    top = np.float32(np.iinfo(itype).max)
    out = q.copy()
    out[:, :3] = np.clip(_round_half_away(np.nan_to_num(v) * top), -top, top).astype(itype)
    return out.view(np.uint8)


def _filter_quaternion(raw: np.ndarray) -> np.ndarray:
    """The QUATERNION filter on (count, 8) decoded bytes: three int16 components (the
    largest left out, scaled by sqrt 2) and 1.0 in K bits whose low 2 bits name the left-out
    component become four normalized int16 quaternion components."""
    q = raw.view("<i2")
    one = (q[:, 3] | 3).astype(np.float32)
    scale = np.float32(1 / math.sqrt(2))
    x, y, z = (q[:, k].astype(np.float32) / one * scale for k in range(3))
    w = np.sqrt(np.maximum(0, 1 - x * x - y * y - z * z))  # the largest, positive
    left_out = (q[:, 3] & 3).astype(np.intp)
    out = np.empty_like(q)
    rows = np.arange(len(q))
    for k, value in enumerate((w, x, y, z)):  # a cyclic rotation starting at the left-out one
        out[rows, (left_out + k) % 4] = np.clip(_round_half_away(value * np.float32(32767)), -32767, 32767)
    return out.view(np.uint8)


def _filter_exponential(raw: np.ndarray) -> np.ndarray:
    """The EXPONENTIAL filter on (count, 4k) decoded bytes: each little-endian int32, an
    8-bit signed exponent e over a 24-bit signed mantissa m, becomes the float32 m * 2^e."""
    v = raw.view("<i4")
    e = v >> 24  # arithmetic shift: the sign comes along
    m = ((v & 0xFFFFFF) ^ 0x800000) - 0x800000  # sign-extend the low 24 bits
    with np.errstate(over="ignore"):  # e outside the spec's -100..100: undefined; inf then
        f = np.ldexp(m.astype(np.float32), e)
    return np.ascontiguousarray(f, dtype="<f4").view(np.uint8)


_MESHOPT_FILTERS = {"NONE": lambda raw: raw, "OCTAHEDRAL": _filter_octahedral,
                    "QUATERNION": _filter_quaternion, "EXPONENTIAL": _filter_exponential}


# --------------------------------------------------------------------------- checks


def _what(v) -> str:
    """How a JSON value is named in a message."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return f"the number {v}"
    if isinstance(v, str):
        return f"the string {v[:40]!r}"
    return "an array" if isinstance(v, list) else "an object"


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    # json.loads accepts NaN and Infinity; glTF (JSON) has neither.
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _allows(spec: tuple, ctype: int, normalized: bool) -> bool:
    """Whether an attribute `spec` (_ATTRIBUTES) allows this component type."""
    floats, norms, ints, _ = spec
    return ctype in floats or ctype in (norms if normalized else ints)


def _allowed(spec: tuple) -> str:
    """An attribute `spec`'s component types, for a message: "FLOAT, or normalized BYTE / SHORT"."""
    floats, norms, ints, _ = spec

    def names(types):
        return " / ".join(codes.COMPONENT_NAMES[c] for c in sorted(types))

    text = " / ".join(codes.COMPONENT_NAMES[c] for c in sorted(floats))
    if norms and norms == ints:
        return f"{text}, or {names(norms)} (normalized or not)"
    if norms:
        text += f", or normalized {names(norms)}"
    if ints:
        text += f", or {names(ints)} (not normalized)"
    return text


class _Checker:
    """The checks of one document; every failure names the JSON path."""

    def __init__(self, path: Path, doc: dict):
        self.path = path
        self.doc = doc
        self.used: frozenset = frozenset()  # extensionsUsed
        self.buffer_lengths: list[int] = []  # per buffer: its bytes, or a fallback's byteLength
        self.fallbacks: set[int] = set()  # EXT_meshopt_compression placeholder buffers
        self.decoded: dict[int, bytes] = {}  # bufferView -> its EXT_meshopt_compression data

    def fail(self, where: str, problem: str):
        raise PrepError(f"{where}: {problem}", path=str(self.path))

    # --- fields

    def array(self, name: str) -> list:
        """The top-level array `name` ([] when absent), each element an object."""
        v = self.doc.get(name, [])
        if not isinstance(v, list):
            self.fail(name, f"expected an array, got {_what(v)}")
        for i, item in enumerate(v):
            if not isinstance(item, dict):
                self.fail(f"{name}[{i}]", f"expected an object, got {_what(item)}")
        return v

    def field(self, obj: dict, key: str, where: str, kind: str, *, required: bool = False, n: int = 0):
        """obj[key] checked against `kind` ("int": integer >= 0, "number": finite, "bool",
        "str", "object", "numbers": an array of `n` finite numbers), or None when absent."""
        at = f"{where}.{key}" if where else key
        if key not in obj:
            if required:
                self.fail(at, "required field is missing")
            return None
        v = obj[key]
        if kind == "int":
            ok, want = _is_int(v) and v >= 0, "an integer >= 0"
        elif kind == "number":
            ok, want = _is_number(v), "a finite number"
        elif kind == "bool":
            ok, want = isinstance(v, bool), "true or false"
        elif kind == "str":
            ok, want = isinstance(v, str), "a string"
        elif kind == "object":
            ok, want = isinstance(v, dict), "an object"
        else:
            assert kind == "numbers", kind
            ok = isinstance(v, list) and len(v) == n and all(_is_number(x) for x in v)
            want = f"an array of {n} finite numbers"
        if not ok:
            self.fail(at, f"expected {want}, got {_what(v)}")
        return v

    def index(self, obj: dict, key: str, where: str, array: str, what: str, *,
              required: bool = False) -> int | None:
        """obj[key] as an index into the top-level `array` whose elements are `what`s."""
        i = self.field(obj, key, where, "int", required=required)
        if i is not None and i >= len(self.doc.get(array, [])):
            self.fail(f"{where}.{key}" if where else key, f"{what} {i} does not exist")
        return i

    def index_list(self, obj: dict, key: str, where: str, array: str, what: str) -> list:
        """obj[key] as an array of indices into the top-level `array` ([] when absent)."""
        v = obj.get(key, [])
        if not isinstance(v, list):
            self.fail(f"{where}.{key}", f"expected an array of indices, got {_what(v)}")
        n = len(self.doc.get(array, []))
        for k, x in enumerate(v):
            if not (_is_int(x) and x >= 0):
                self.fail(f"{where}.{key}[{k}]", f"expected an integer >= 0, got {_what(x)}")
            if x >= n:
                self.fail(f"{where}.{key}[{k}]", f"{what} {x} does not exist")
        return v

    def extension_lists(self) -> None:
        """extensionsUsed and extensionsRequired are arrays of strings; keeps the first."""
        for key in ("extensionsUsed", "extensionsRequired"):
            v = self.doc.get(key, [])
            if not isinstance(v, list):
                self.fail(key, f"expected an array of strings, got {_what(v)}")
            for k, name in enumerate(v):
                if not isinstance(name, str):
                    self.fail(f"{key}[{k}]", f"expected a string, got {_what(name)}")
        self.used = frozenset(self.doc.get("extensionsUsed", []))

    def declared(self, name: str, where: str) -> None:
        """The extension `name`, met at `where`, is in extensionsUsed (glTF 2.0, 3.12)."""
        if name not in self.used:
            self.fail(where, f"{name} is used but not listed in extensionsUsed")

    # --- buffers, views, accessors

    def buffer(self, i: int, b: dict, bin_chunk: bytes | None) -> bytes:
        where = f"buffers[{i}]"
        length = self.field(b, "byteLength", where, "int", required=True)
        uri = self.field(b, "uri", where, "str")
        if self.is_fallback(i, b, uri, bin_chunk):
            # Only compressed views may use it (checked in buffer_view), and they are decoded
            # from their extension's buffer: its data, if any, is never needed.
            self.fallbacks.add(i)
            self.buffer_lengths.append(length)
            return b""
        if uri is None:
            if bin_chunk is None:
                self.fail(where, "no uri, and no GLB binary chunk to refer to")
            data = bin_chunk
        else:
            data = _uri_bytes(self.path, uri, f"{where}.uri")
        if len(data) < length:
            self.fail(where, f"holds {len(data)} bytes, byteLength says {length} (truncated file?)")
        self.buffer_lengths.append(len(data))
        return data

    def is_fallback(self, i: int, b: dict, uri: str | None, bin_chunk: bytes | None) -> bool:
        """Whether buffers[i] is an EXT_meshopt_compression fallback: tagged so, or, in a
        document using the extension, without uri and not the GLB binary chunk (the spec's
        untagged placeholder `{"byteLength": N}`; only buffer 0 may be the chunk)."""
        where = f"buffers[{i}].extensions"
        ext = self.field(b, "extensions", f"buffers[{i}]", "object") or {}
        tag = self.field(ext, MESHOPT, where, "object")
        if tag is not None:
            self.declared(MESHOPT, f"{where}.{MESHOPT}")
            if self.field(tag, "fallback", f"{where}.{MESHOPT}", "bool"):
                return True
        return MESHOPT in self.used and uri is None and not (i == 0 and bin_chunk is not None)

    def buffer_view(self, i: int, v: dict) -> None:
        where = f"bufferViews[{i}]"
        buf = self.index(v, "buffer", where, "buffers", "buffer", required=True)
        length = self.field(v, "byteLength", where, "int", required=True)
        off = self.field(v, "byteOffset", where, "int") or 0
        stride = self.field(v, "byteStride", where, "int")
        if stride is not None and not (4 <= stride <= 252 and stride % 4 == 0):
            self.fail(f"{where}.byteStride", f"{stride} is not a multiple of 4 in 4..252")
        if off + length > self.buffer_lengths[buf]:
            self.fail(where, f"bytes {off}..{off + length} run past the end of buffer {buf} "
                             f"({self.buffer_lengths[buf]} bytes; truncated file?)")
        ext = self.field(v, "extensions", where, "object") or {}
        compressed = self.field(ext, MESHOPT, f"{where}.extensions", "object")
        if compressed is not None:
            self.meshopt_view(i, v, compressed)
        elif buf in self.fallbacks:
            self.fail(f"{where}.buffer", f"buffer {buf} is an {MESHOPT} fallback (no data to read); "
                                         "only compressed buffer views may use it")

    def meshopt_view(self, i: int, v: dict, ext: dict) -> None:
        """bufferViews[i]'s EXT_meshopt_compression object: fields, bytes, the spec's rules."""
        at = f"bufferViews[{i}].extensions.{MESHOPT}"
        self.declared(MESHOPT, at)
        buf = self.index(ext, "buffer", at, "buffers", "buffer", required=True)
        off = self.field(ext, "byteOffset", at, "int") or 0
        length = self.field(ext, "byteLength", at, "int", required=True)
        stride = self.field(ext, "byteStride", at, "int", required=True)
        count = self.field(ext, "count", at, "int", required=True)
        mode = self.field(ext, "mode", at, "str", required=True)
        if mode not in codes.MESHOPT_MODES:
            self.fail(f"{at}.mode", f"{mode!r} is not a mode of {MESHOPT} ({', '.join(codes.MESHOPT_MODES)})")
        filt = self.field(ext, "filter", at, "str")
        if filt is not None and filt not in codes.MESHOPT_FILTERS:
            self.fail(f"{at}.filter",
                      f"{filt!r} is not a filter of {MESHOPT} ({', '.join(codes.MESHOPT_FILTERS)})")
        if buf in self.fallbacks:
            self.fail(f"{at}.buffer", f"buffer {buf} is a fallback buffer (no data); "
                                      "the compressed bytes must lie in a buffer that holds them")
        if off + length > self.buffer_lengths[buf]:
            self.fail(at, f"compressed bytes {off}..{off + length} run past the end of buffer {buf} "
                          f"({self.buffer_lengths[buf]} bytes; truncated file?)")
        if v.get("byteStride") is not None and v["byteStride"] != stride:
            self.fail(at, f"byteStride {stride}, the bufferView's byteStride is {v['byteStride']}")
        if count * stride != v["byteLength"]:
            self.fail(at, f"count {count} x byteStride {stride} = {count * stride} bytes, "
                          f"the bufferView's byteLength is {v['byteLength']}")
        problem = _meshopt_layout_problem(mode, filt or "NONE", count, stride)
        if problem:
            self.fail(at, problem)

    def view_data(self, vi: int, buffers: tuple) -> tuple[bytes, int]:
        """(bytes, offset of the view in them) of bufferViews[vi]: its buffer, or for an
        EXT_meshopt_compression view the decoded data (decoded on first use, then kept, as
        several accessors may share a view)."""
        view = self.doc["bufferViews"][vi]
        if MESHOPT not in view.get("extensions", {}):
            return buffers[view["buffer"]], view.get("byteOffset", 0)
        if vi not in self.decoded:
            self.decoded[vi] = self.meshopt_decode(vi, buffers)
        return self.decoded[vi], 0

    def meshopt_decode(self, vi: int, buffers: tuple) -> bytes:
        """bufferViews[vi]'s EXT_meshopt_compression data (checked by meshopt_view), decoded
        and filtered: count x byteStride bytes."""
        import almeshopt  # the compiled codec, loaded only for files that need it

        at = f"bufferViews[{vi}].extensions.{MESHOPT}"
        ext = self.doc["bufferViews"][vi]["extensions"][MESHOPT]
        mode, count, stride = ext["mode"], ext["count"], ext["byteStride"]
        if mode == "INDICES":
            self.fail(at, 'mode "INDICES" is not supported (prep reads ATTRIBUTES and TRIANGLES)')
        off = ext.get("byteOffset", 0)
        data = bytes(buffers[ext["buffer"]][off: off + ext["byteLength"]])
        header = _MESHOPT_HEADERS[mode]
        if not data or data[0] != header:
            first = f"byte 0x{data[0]:02x}" if data else "no byte (byteLength 0)"
            self.fail(at, f"the {mode} stream starts with {first}, {MESHOPT} streams with 0x{header:02x}")
        try:
            if mode == "ATTRIBUTES":
                raw = almeshopt.decode_vertex_buffer(data, count, stride, dtype=np.uint8)
            else:
                indices = almeshopt.decode_index_buffer(data, count)
        except (RuntimeError, ValueError):
            self.fail(at, f"the {mode} data ({len(data)} bytes) does not decode to {count} x {stride} bytes "
                          "(corrupt or truncated)")
        if mode == "TRIANGLES":
            if stride == 2 and int(indices.max()) > 0xFFFF:
                self.fail(at, f"index {int(indices.max())} does not fit byteStride 2")
            return indices.astype("<u2" if stride == 2 else "<u4").tobytes()
        return _MESHOPT_FILTERS[ext.get("filter", "NONE")](raw).tobytes()

    def accessor(self, i: int, a: dict) -> None:
        where = f"accessors[{i}]"
        ctype = self.field(a, "componentType", where, "int", required=True)
        if ctype not in codes.COMPONENT_DTYPES:
            self.fail(f"{where}.componentType", f"{ctype} is not a glTF component type "
                      f"({', '.join(map(str, codes.COMPONENT_DTYPES))})")
        typ = self.field(a, "type", where, "str", required=True)
        if typ not in codes.TYPE_WIDTHS:
            self.fail(f"{where}.type", f"{typ!r} is not a glTF accessor type ({', '.join(codes.TYPE_WIDTHS)})")
        count = self.field(a, "count", where, "int", required=True)
        self.field(a, "normalized", where, "bool")
        self.field(a, "sparse", where, "object")
        vi = self.index(a, "bufferView", where, "bufferViews", "bufferView")
        off = self.field(a, "byteOffset", where, "int") or 0
        if vi is None or not count:
            return
        view = self.doc["bufferViews"][vi]
        item = codes.COMPONENT_DTYPES[ctype].itemsize * codes.TYPE_WIDTHS[typ]
        stride = view.get("byteStride") or item
        need = off + stride * (count - 1) + item
        if need > view["byteLength"]:
            self.fail(where, f"{count} x {typ} from byteOffset {off} need {need} bytes, bufferView {vi} "
                             f"has {view['byteLength']} (truncated file?)")

    def decode(self, ai: int, buffers: tuple, *, floats: bool = False) -> np.ndarray:
        """Accessor `ai` (already checked) as a read-only (count, width) array; normalized
        integers as float32, and with `floats` (vertex attributes) all other integers too."""
        a = self.doc["accessors"][ai]
        dtype = codes.COMPONENT_DTYPES[a["componentType"]]
        width = codes.TYPE_WIDTHS[a["type"]]
        count = a["count"]
        if "sparse" in a:
            self.fail(f"accessors[{ai}]", "sparse accessors are not supported")
        if "bufferView" not in a:
            out = np.zeros((count, width), dtype)  # glTF: an accessor without a view is zeros
        else:
            view = self.doc["bufferViews"][a["bufferView"]]
            buf, off = self.view_data(a["bufferView"], buffers)
            off += a.get("byteOffset", 0)
            item = dtype.itemsize * width
            stride = view.get("byteStride") or item
            need = off + stride * (count - 1) + item if count else off
            raw = (np.frombuffer(buf, dtype=np.uint8, count=need - off, offset=off) if count
                   else np.zeros(0, np.uint8))
            if stride == item:
                out = raw.view(dtype).reshape(count, width)
            else:
                rows = np.lib.stride_tricks.as_strided(raw, shape=(count, item), strides=(stride, 1))
                out = rows.copy().view(dtype).reshape(count, width)
        if a.get("normalized") and dtype.kind in "iu":
            top = np.float32(np.iinfo(dtype).max)
            out = np.maximum(out.astype(np.float32) / top, np.float32(-1.0))
        elif floats and dtype.kind in "iu":
            out = out.astype(np.float32)  # KHR_mesh_quantization's plain integers: the value itself
        out.flags.writeable = False
        return out

    # --- images, textures, materials

    def image(self, i: int, img: dict) -> None:
        where = f"images[{i}]"
        self.index(img, "bufferView", where, "bufferViews", "bufferView")
        self.field(img, "uri", where, "str")
        self.field(img, "mimeType", where, "str")
        if "bufferView" not in img and "uri" not in img:
            self.fail(where, "has neither bufferView nor uri")

    def texture(self, i: int, t: dict) -> None:
        self.index(t, "source", f"textures[{i}]", "images", "image")
        self.index(t, "sampler", f"textures[{i}]", "samplers", "sampler")

    def texture_info(self, obj: dict, key: str, where: str, *, normal: bool = False) -> None:
        info = self.field(obj, key, where, "object")
        if info is None:
            return
        at = f"{where}.{key}"
        ti = self.index(info, "index", at, "textures", "texture", required=True)
        if "source" not in self.doc["textures"][ti]:
            self.fail(f"{at}.index", f"texture {ti} has no source image")
        self.field(info, "texCoord", at, "int")
        if normal:
            self.field(info, "scale", at, "number")

    def texture_scale(self, info, where: str) -> None:
        """A textureInfo's KHR_texture_transform scale (the tiling prep's renderer reads)."""
        if not isinstance(info, dict):
            return
        block = self.field(self.field(info, "extensions", where, "object") or {},
                           codes.KHR_TEXTURE_TRANSFORM, f"{where}.extensions", "object")
        if block is not None:
            self.field(block, "scale", f"{where}.extensions.{codes.KHR_TEXTURE_TRANSFORM}", "numbers", n=2)

    def library_fields(self, m: dict, ext: dict, where: str) -> None:
        """What prep's renderer reads for its chrome, glass and lamp shaders (prep.render.scene
        `_library_material`): emissiveFactor, emissiveTexture and the numbers of
        KHR_materials_transmission, _ior, _volume and _emissive_strength."""
        self.field(m, "emissiveFactor", where, "numbers", n=3)
        self.texture_info(m, "emissiveTexture", where)
        at = f"{where}.extensions"
        for name, keys in ((codes.KHR_MATERIALS_TRANSMISSION, ("transmissionFactor",)),
                           (codes.KHR_MATERIALS_IOR, ("ior",)),
                           (codes.KHR_MATERIALS_VOLUME, ("thicknessFactor", "attenuationDistance")),
                           (codes.KHR_MATERIALS_EMISSIVE_STRENGTH, ("emissiveStrength",))):
            block = self.field(ext, name, at, "object")
            for key in keys if block is not None else ():
                self.field(block, key, f"{at}.{name}", "number")
            if block is not None and name == codes.KHR_MATERIALS_VOLUME:
                self.field(block, "attenuationColor", f"{at}.{name}", "numbers", n=3)

    def material(self, i: int, m: dict) -> None:
        where = f"materials[{i}]"
        self.field(m, "name", where, "str")
        self.field(m, "doubleSided", where, "bool")
        pbr = self.field(m, "pbrMetallicRoughness", where, "object")
        if pbr is not None:
            at = f"{where}.pbrMetallicRoughness"
            self.field(pbr, "baseColorFactor", at, "numbers", n=4)
            self.field(pbr, "metallicFactor", at, "number")
            self.field(pbr, "roughnessFactor", at, "number")
            self.texture_info(pbr, "baseColorTexture", at)
        self.texture_info(m, "normalTexture", where, normal=True)
        self.texture_scale(m.get("normalTexture"), f"{where}.normalTexture")
        ext = self.field(m, "extensions", where, "object") or {}
        at = f"{where}.extensions"
        sheen = self.field(ext, codes.KHR_MATERIALS_SHEEN, at, "object")
        if sheen is not None:
            self.field(sheen, "sheenColorFactor", f"{at}.{codes.KHR_MATERIALS_SHEEN}", "numbers", n=3)
            self.field(sheen, "sheenRoughnessFactor", f"{at}.{codes.KHR_MATERIALS_SHEEN}", "number")
        for name, keys in ((codes.KHR_MATERIALS_ANISOTROPY, ("anisotropyStrength", "anisotropyRotation")),
                           (codes.KHR_MATERIALS_CLEARCOAT, ("clearcoatFactor", "clearcoatRoughnessFactor"))):
            block = self.field(ext, name, at, "object")
            for key in keys if block is not None else ():
                self.field(block, key, f"{at}.{name}", "number")
        self.library_fields(m, ext, where)
        prep = self.field(ext, codes.PREP_MATERIALS_SHADING, at, "object")
        if prep is None:
            return
        at = f"{at}.{codes.PREP_MATERIALS_SHADING}"
        model = self.field(prep, "model", at, "str", required=True)
        if model not in codes.SHADING_MODELS:
            return  # a model of a later prep: the renderer falls back to the core material
        block = self.field(prep, model, at, "object", required=True)
        at = f"{at}.{model}"
        for key, spec in codes.SHADING_MODELS[model].items():
            if spec.kind == "rgb":
                self.field(block, key, at, "numbers", n=3)
            elif spec.kind == "number":
                self.field(block, key, at, "number")
            else:
                self.texture_info(block, key, at, normal=spec.kind == "normalTexture")

    # --- meshes, nodes

    def mesh(self, i: int, mesh: dict, buffers: tuple, arrays: dict) -> None:
        where = f"meshes[{i}]"
        prims = mesh.get("primitives")
        if prims is None:
            self.fail(f"{where}.primitives", "required field is missing")
        if not isinstance(prims, list) or not prims:
            self.fail(f"{where}.primitives", f"expected a non-empty array, got {_what(prims)}")
        for k, prim in enumerate(prims):
            at = f"{where}.primitives[{k}]"
            if not isinstance(prim, dict):
                self.fail(at, f"expected an object, got {_what(prim)}")
            self.primitive(prim, at, buffers, arrays)

    def primitive(self, prim: dict, where: str, buffers: tuple, arrays: dict) -> None:
        mode = self.field(prim, "mode", where, "int")
        if mode is not None and mode > codes.MAX_MODE:
            self.fail(f"{where}.mode", f"{mode} is not a glTF primitive mode (0..{codes.MAX_MODE})")
        self.index(prim, "material", where, "materials", "material")
        attrs = self.field(prim, "attributes", where, "object", required=True)
        counts = {}
        for name in attrs:
            at = f"{where}.attributes.{name}"
            ai = self.index(attrs, name, f"{where}.attributes", "accessors", "accessor")
            acc = self.doc["accessors"][ai]
            kind = "TEXCOORD" if _TEXCOORD.fullmatch(name) else name
            if kind in _ATTRIBUTES:
                quantized = codes.KHR_MESH_QUANTIZATION in self.used
                self.attribute(name, ai, (_QUANTIZED if quantized else _ATTRIBUTES)[kind], at, buffers, arrays,
                               wider=None if quantized else _QUANTIZED[kind])
            counts[name] = (ai, acc["count"])
        if "POSITION" in counts:
            pa, n = counts["POSITION"]
            for name, (ai, count) in counts.items():
                if count != n:
                    self.fail(f"{where}.attributes.{name}",
                              f"accessor {ai} has {count} elements, POSITION (accessor {pa}) has {n}")
            pos = arrays[pa]
            finite = np.isfinite(pos).all(axis=1)
            if not finite.all():
                self.fail(f"{where}.attributes.POSITION",
                          f"accessor {pa} holds NaN or infinite values (vertex {int(np.argmin(finite))})")
        ii = self.index(prim, "indices", where, "accessors", "accessor")
        if ii is None:
            return
        at = f"{where}.indices"
        acc = self.doc["accessors"][ii]
        if acc["componentType"] not in _INDEX_TYPES or acc["type"] != "SCALAR" or acc.get("normalized"):
            norm = " normalized" if acc.get("normalized") else ""
            self.fail(at, f"accessor {ii} is{norm} {acc['type']} {codes.COMPONENT_NAMES[acc['componentType']]}; "
                          "indices must be SCALAR UNSIGNED_BYTE / UNSIGNED_SHORT / UNSIGNED_INT")
        if ii not in arrays:
            arrays[ii] = self.decode(ii, buffers)
        idx = arrays[ii]
        if "POSITION" in counts and len(idx) and int(idx.max()) >= counts["POSITION"][1]:
            self.fail(at, f"accessor {ii}: index {int(idx.max())} out of range "
                          f"({counts['POSITION'][1]} vertices)")

    def attribute(self, name: str, ai: int, spec: tuple, at: str, buffers: tuple, arrays: dict,
                  wider: tuple | None = None) -> None:
        """Accessor `ai`, used as attribute `name`, has a component type and type that
        `spec` (floats, normalized integers, plain integers, types) allows; decoded into
        `arrays` as float32. `wider`: what KHR_mesh_quantization would allow, named in the
        message where it would have allowed the accessor."""
        floats, norms, ints, types = spec
        acc = self.doc["accessors"][ai]
        ctype = acc["componentType"]
        normalized = bool(acc.get("normalized"))
        if not _allows(spec, ctype, normalized):
            what = codes.COMPONENT_NAMES[ctype]
            if ctype in (norms | ints) - floats:
                what += " (normalized)" if normalized else " (not normalized)"
            hint = ""
            if wider is not None and _allows(wider, ctype, normalized):
                hint = f" (this type only with {codes.KHR_MESH_QUANTIZATION} in extensionsUsed)"
            self.fail(at, f"accessor {ai} is {what}; {name} must be {_allowed(spec)}{hint}")
        if acc["type"] not in types:
            self.fail(at, f"accessor {ai} is {acc['type']}; {name} must be {' or '.join(types)}")
        if ai not in arrays:
            arrays[ai] = self.decode(ai, buffers, floats=True)

    def node(self, i: int, n: dict, buffers: tuple, arrays: dict) -> None:
        where = f"nodes[{i}]"
        self.index(n, "mesh", where, "meshes", "mesh")
        self.index_list(n, "children", where, "nodes", "node")
        for key, size in (("matrix", 16), ("translation", 3), ("rotation", 4), ("scale", 3)):
            self.field(n, key, where, "numbers", n=size)
        ext = self.field(n, "extensions", where, "object") or {}
        instancing = self.field(ext, EXT_MESH_GPU_INSTANCING, f"{where}.extensions", "object")
        if instancing is not None:
            self.instancing(instancing, f"{where}.extensions.{EXT_MESH_GPU_INSTANCING}", buffers, arrays)

    def instancing(self, ext: dict, where: str, buffers: tuple, arrays: dict) -> None:
        """An EXT_mesh_gpu_instancing object: its attributes as the module docstring says."""
        attrs = self.field(ext, "attributes", where, "object", required=True)
        if not attrs:
            self.fail(f"{where}.attributes", "expected at least one attribute, got none")
        at = f"{where}.attributes"
        first = None  # (name, accessor, count) all others must match
        for name in attrs:
            ai = self.index(attrs, name, at, "accessors", "accessor")
            count = self.doc["accessors"][ai]["count"]
            if name in _INSTANCE_ATTRIBUTES:
                self.attribute(name, ai, _INSTANCE_ATTRIBUTES[name], f"{at}.{name}", buffers, arrays)
                finite = np.isfinite(arrays[ai]).all(axis=1)
                if not finite.all():
                    self.fail(f"{at}.{name}", f"accessor {ai} holds NaN or infinite values "
                                              f"(instance {int(np.argmin(finite))})")
            if first is None:
                first = (name, ai, count)
            elif count != first[2]:
                self.fail(f"{at}.{name}", f"accessor {ai} has {count} elements, "
                                          f"{first[0]} (accessor {first[1]}) has {first[2]}")

    def node_tree(self) -> None:
        """No node is its own ancestor (iterative colouring: deep trees need no recursion)."""
        nodes = self.doc.get("nodes", [])
        state = [0] * len(nodes)  # 0 unseen, 1 on the current path, 2 done
        for start in range(len(nodes)):
            if state[start]:
                continue
            state[start] = 1
            stack = [(start, iter(enumerate(nodes[start].get("children", []))))]
            while stack:
                ni, children = stack[-1]
                for k, c in children:
                    if state[c] == 1:
                        self.fail(f"nodes[{ni}].children[{k}]",
                                  f"node {c} is an ancestor of node {ni} (the node tree has a cycle)")
                    if state[c] == 0:
                        state[c] = 1
                        stack.append((c, iter(enumerate(nodes[c].get("children", [])))))
                        break
                else:
                    state[ni] = 2
                    stack.pop()
