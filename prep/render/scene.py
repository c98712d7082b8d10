"""Load a glTF 2.0 file (.glb, or .gltf with embedded or side-by-side buffers) for rendering.

In:  a path, read and checked by `prep.gltf.read`. prep's own files carry
     `extensions.PREP_materials_shading` on their materials (prep/schema/
     PREP_materials_shading.md, keys and defaults in `prep.gltf.codes`); other files fall
     back to core pbrMetallicRoughness plus KHR_materials_clearcoat / _anisotropy, or, by
     `_library_model`'s rules, to the shader library's chrome, glass (KHR_materials_
     transmission, _ior, _volume) and lamp (emission, KHR_materials_emissive_strength).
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
    one range per primitive instance (for the benchmark's one-draw-per-part mode),
    part_bounds (len(parts), 2, 3) float64 m: each range's world box (min, max) of the
    vertices it uses (frustum culling, sorting of transparent parts), part_lods
    (len(parts), 2) int64: each range's MSFT_lod group (index into RenderScene.lod_*, -1 for a
    part without levels) and its level (0 the full mesh).

Levels of detail: a node with MSFT_lod contributes every level as parts of its own (the
levels' nodes take the node's place, so its world matrix, and its instances); the renderer
draws one level per group (`renderer.lod_levels`). RenderScene.lod_thresholds (G, L) float64
holds each group's MSFT_screencoverage (+inf past its own levels), lod_bounds (G, 2, 3) its
level-0 world box. `n_triangles` counts level 0 (the scene as drawn up close).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from prep.errors import PrepError
from prep.gltf import codes
from prep.gltf.read import Gltf, mesh_instances, read_gltf

_NDF, _PAINT = codes.NDF_KEYS, codes.PAINT_KEYS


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
    cloth: base_color_factor and roughness (as pbr's); normal_map (h, w, 3) float32 in glTF
        normal-map encoding or None, sampled at TEXCOORD_0 * normal_tiling (sx, sy: the
        normalTexture's KHR_texture_transform scale), xy scaled by normal_scale;
        sheen_color (3,) linear and sheen_roughness (KHR_materials_sheen; black: no sheen).
    chrome, glass, lamp (the shader library, prep/render/library.py; which core material
        gets which: `_library_model`): base_color_factor (chrome: its rgb is f0), base_tex
        (glass, lamp), roughness, env_scale; glass: ior (KHR_materials_ior), transmission
        (KHR_materials_transmission), thickness (KHR_materials_volume thicknessFactor, 0:
        thin-walled), attenuation_color and attenuation_distance (m, inf: none); lamp:
        emissive (emissiveFactor, linear), emissive_strength
        (KHR_materials_emissive_strength), emissive_tex (h, w, 3) float32 linear or None.

    Fields that a PREP_materials_shading key sets default to that key's default
    (`prep.gltf.codes`), so a Material built here and one read from a file that leaves the
    key out shade alike.
    """

    name: str = ""
    model: str = "pbr"
    double_sided: bool = False
    # ndf
    ndf: np.ndarray | None = None
    ndf_scale: float = _NDF["scale"].default
    f0: tuple = _NDF["f0"].default
    ambient: tuple = _NDF["ambient"].default
    diffuse: tuple = _NDF["diffuse"].default
    specular: tuple = _NDF["specular"].default
    # paint
    base_lut: np.ndarray | None = None
    base_color: tuple = (0.5, 0.5, 0.5)
    use_vertex_color: bool = False
    specular_color: tuple = _PAINT["specularColor"].default
    specular_exponent: float = _PAINT["specularExponent"].default
    flake_map: np.ndarray | None = None
    flake_tiling: float = _PAINT["flakeTiling"].default
    flake_scale: float = codes.NORMAL_TEXTURE_SCALE_DEFAULT
    flake_color: tuple = _PAINT["flakeColor"].default
    flake_exponent: float = _PAINT["flakeExponent"].default
    flake_fade_start: float = _PAINT["flakeFadeStart_m"].default
    flake_fade_end: float = _PAINT["flakeFadeEnd_m"].default
    clearcoat_f0: float = _PAINT["clearcoatF0"].default
    peel_map: np.ndarray | None = None
    peel_tiling: float = _PAINT["orangePeelTiling"].default
    peel_scale: float = codes.NORMAL_TEXTURE_SCALE_DEFAULT
    env_scale: float = _PAINT["environmentScale"].default
    # pbr fallback
    base_color_factor: tuple = (0.8, 0.8, 0.8, 1.0)
    base_tex: np.ndarray | None = None
    metallic: float = 0.0
    roughness: float = 0.5
    anisotropy: float = 0.0
    anisotropy_rotation: float = 0.0
    clearcoat: float = 0.0
    clearcoat_roughness: float = 0.0
    # cloth (base_color_factor and roughness above)
    normal_map: np.ndarray | None = None
    normal_tiling: tuple = (1.0, 1.0)
    normal_scale: float = codes.NORMAL_TEXTURE_SCALE_DEFAULT
    sheen_color: tuple = (0.0, 0.0, 0.0)      # KHR_materials_sheen's defaults
    sheen_roughness: float = 0.0
    # chrome, glass, lamp (base_color_factor, base_tex, roughness, env_scale above); glTF's defaults
    ior: float = codes.IOR_DEFAULT
    transmission: float = 0.0
    thickness: float = 0.0
    attenuation_color: tuple = (1.0, 1.0, 1.0)
    attenuation_distance: float = float("inf")
    emissive: tuple = (0.0, 0.0, 0.0)
    emissive_strength: float = 1.0
    emissive_tex: np.ndarray | None = None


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
    part_bounds: np.ndarray | None = None
    part_lods: np.ndarray | None = None

    @property
    def n_triangles(self) -> int:
        """Level-0 triangles (every triangle of a batch without levels of detail)."""
        if self.part_lods is None or len(self.part_lods) != len(self.parts):
            return len(self.indices) // 3
        return sum(c for (_, c), lv in zip(self.parts, self.part_lods[:, 1]) if lv == 0) // 3


@dataclass(frozen=True, eq=False)
class RenderScene:
    materials: tuple
    batches: tuple
    bounds_min: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bounds_max: np.ndarray = field(default_factory=lambda: np.zeros(3))
    source: str = ""
    lod_thresholds: np.ndarray | None = None
    lod_bounds: np.ndarray | None = None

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
    bounds: list = field(default_factory=list)
    lods: list = field(default_factory=list)
    n_vertices: int = 0
    n_indices: int = 0


def build_scene(materials, items, source: str = "", lod_thresholds=()) -> RenderScene:
    """A RenderScene from primitive instances.

    materials: list of Material; items: iterable of dicts with keys material (int),
    positions (n, 3), normals (n, 3) or None (then smooth normals are computed), indices
    (m,) or None, optional tangents (n, 4), uvs (n, 2), colors (n, 4), and matrix (4, 4)
    world transform (column vectors, m), lod (group, level): the item is level `level` of
    MSFT_lod group `group` (an index into `lod_thresholds`, a sequence of per-group
    threshold sequences; absent: no levels). Instances are grouped by material; an attribute
    that some instances of a material lack is filled (tangent 0: the shader's fallback frame;
    uv 0; colour 1).
    """
    groups: dict[int, _Collect] = {}
    group_box: dict[int, tuple] = {}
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
        g.bounds.append((used.min(axis=0), used.max(axis=0)))
        group, level = it.get("lod", (-1, 0))
        g.lods.append((int(group), int(level)))
        if level == 0:  # the coarser levels lie within (and are not what bounds a view)
            lo = np.minimum(lo, g.bounds[-1][0])
            hi = np.maximum(hi, g.bounds[-1][1])
            if group >= 0:
                glo, ghi = group_box.get(group, (g.bounds[-1][0], g.bounds[-1][1]))
                group_box[group] = (np.minimum(glo, g.bounds[-1][0]), np.maximum(ghi, g.bounds[-1][1]))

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
                             parts=tuple(g.parts), part_bounds=np.array(g.bounds, dtype=np.float64).reshape(-1, 2, 3),
                             part_lods=np.array(g.lods, dtype=np.int64).reshape(-1, 2)))
    if not batches:
        lo = hi = np.zeros(3)
    n_groups = len(lod_thresholds)
    width = max((len(t) for t in lod_thresholds), default=0)
    thr = np.full((n_groups, max(width, 1)), np.inf)
    box = np.zeros((n_groups, 2, 3))
    for k, t in enumerate(lod_thresholds):
        thr[k, :len(t)] = t
        if k in group_box:
            box[k] = group_box[k]
    return RenderScene(materials=tuple(materials), batches=tuple(batches), bounds_min=lo,
                       bounds_max=hi, source=source, lod_thresholds=thr if n_groups else None,
                       lod_bounds=box if n_groups else None)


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


# --- glTF to a RenderScene -----------------------------------------------------------------

def _srgb_to_linear(a: np.ndarray) -> np.ndarray:
    return np.where(a <= 0.04045, a / 12.92, ((a + 0.055) / 1.055) ** 2.4)


def _rgb(a: np.ndarray | None) -> np.ndarray | None:
    if a is None:
        return None
    return np.repeat(a[..., :1], 3, axis=-1) if a.shape[-1] < 3 else a[..., :3]


def _base_color_factor(pbr: dict) -> tuple:
    """pbrMetallicRoughness.baseColorFactor as 4 floats, glTF's (1, 1, 1, 1) where absent."""
    return tuple(float(x) for x in pbr.get("baseColorFactor", (1, 1, 1, 1)))


def _vec3(v, default):
    v = default if v is None else v
    return tuple(float(x) for x in v)[:3]


def _image(g: Gltf, texture: int, images: dict) -> np.ndarray:
    """textures[texture]'s image as float64 (h, w, c) in [0, 1], as stored (no colour
    decoding); `images` (image index -> array) decodes each image once per load."""
    from prep.materials.textures import decode_png

    src = g.document["textures"][texture]["source"]
    if src not in images:
        try:
            a = decode_png(g.image_bytes(src))
        except PrepError:
            raise
        except Exception as e:  # Pillow raises many types for bad image bytes
            g.fail(f"images[{src}]", f"cannot decode ({e.__class__.__name__}: {e})")
        images[src] = a[..., None] if a.ndim == 2 else a
    return images[src]


def _material(g: Gltf, i: int, m: dict, images: dict) -> Material:
    """The Material of materials[i] (checked by prep.gltf.read): PREP_materials_shading's
    model where the file has one prep knows, else the core fallback. Keys a block leaves
    out take their defaults from prep.gltf.codes."""
    name = m.get("name", f"material {i}")
    ext = m.get("extensions", {})
    pbr = m.get("pbrMetallicRoughness", {})
    common = {"name": name, "double_sided": bool(m.get("doubleSided", False))}
    prep_ext = ext.get(codes.PREP_MATERIALS_SHADING, {})
    model = prep_ext.get("model")
    if model == "ndf":
        p = prep_ext["ndf"]

        def v(key):
            return p.get(key, _NDF[key].default)

        tex = p.get("texture", {}).get("index")
        if tex is not None:
            ndf = _image(g, tex, images)[..., 0].astype(np.float32)  # linear 16-bit grey, value / 65535
            scale = float(v("scale"))
        else:  # no painted table: prep's Gaussian of the stated widths
            from prep.materials.textures import ndf_gaussian
            t, scale = ndf_gaussian(codes.NDF_GAUSSIAN_TEXELS, float(v("sigmaT")), float(v("sigmaB")))
            ndf = t.astype(np.float32)
        if not scale > 0:
            g.fail(f"materials[{i}].extensions.{codes.PREP_MATERIALS_SHADING}.ndf.scale", "must be > 0")
        return Material(model="ndf", ndf=ndf, ndf_scale=scale, f0=_vec3(v("f0"), None),
                        ambient=_vec3(v("ambient"), None), diffuse=_vec3(v("diffuse"), None),
                        specular=_vec3(v("specular"), None), **common)
    if model == "paint":
        p = prep_ext["paint"]

        def v(key):
            return p.get(key, _PAINT[key].default)

        lut_i = p.get("baseColorLUT", {}).get("index")
        flake = p.get("flakeNormalTexture", {})
        peel = p.get("orangePeelTexture", {})
        start = float(v("flakeFadeStart_m"))
        end = float(v("flakeFadeEnd_m"))
        if not end > start:  # smoothstep(start, end, .) is undefined for start >= end
            end = start + 1e-3
        bcf = pbr.get("baseColorFactor", [0.5, 0.5, 0.5, 1.0])
        exponent = _PAINT["specularExponent"]
        return Material(
            model="paint",
            base_lut=None if lut_i is None else _srgb_to_linear(_rgb(_image(g, lut_i, images))).astype(np.float32),
            base_color=_vec3(bcf, None),
            specular_color=_vec3(v("specularColor"), None),
            specular_exponent=float(np.clip(v("specularExponent"), exponent.minimum, exponent.maximum)),
            flake_map=None if flake.get("index") is None else _rgb(_image(g, flake["index"], images)).astype(np.float32),
            flake_tiling=float(v("flakeTiling")),
            flake_scale=float(flake.get("scale", codes.NORMAL_TEXTURE_SCALE_DEFAULT)),
            flake_color=_vec3(v("flakeColor"), None), flake_exponent=float(v("flakeExponent")),
            flake_fade_start=start, flake_fade_end=end,
            clearcoat_f0=float(v("clearcoatF0")),
            peel_map=None if peel.get("index") is None else _rgb(_image(g, peel["index"], images)).astype(np.float32),
            peel_tiling=float(v("orangePeelTiling")),
            peel_scale=float(peel.get("scale", codes.NORMAL_TEXTURE_SCALE_DEFAULT)),
            env_scale=float(v("environmentScale")), **common)
    if model == "cloth":
        return _cloth_material(g, m, images, common)
    # Fallback: core metallic-roughness plus the KHR extensions prep writes beside its own.
    base_tex = pbr.get("baseColorTexture", {}).get("index")
    bt = _image(g, base_tex, images) if base_tex is not None else None
    if bt is not None:
        rgb = _srgb_to_linear(_rgb(bt))
        alpha = bt[..., 3:4] if bt.shape[-1] == 4 else np.ones(bt.shape[:2] + (1,))
        bt = np.concatenate([rgb, alpha], axis=-1).astype(np.float32)
    library = _library_material(g, m, bt, images, common)  # chrome, glass, lamp
    if library is not None:
        return library
    aniso = ext.get(codes.KHR_MATERIALS_ANISOTROPY, {})
    cc = ext.get(codes.KHR_MATERIALS_CLEARCOAT, {})
    return Material(model="pbr", base_color_factor=_base_color_factor(pbr),
                    base_tex=bt, metallic=float(pbr.get("metallicFactor", 1.0)),
                    roughness=float(pbr.get("roughnessFactor", 1.0)),
                    anisotropy=float(aniso.get("anisotropyStrength", 0.0)),
                    anisotropy_rotation=float(aniso.get("anisotropyRotation", 0.0)),
                    clearcoat=float(cc.get("clearcoatFactor", 0.0)),
                    clearcoat_roughness=float(cc.get("clearcoatRoughnessFactor", 0.0)), **common)


# The core material's textures: any of them keeps a smooth metal off the chrome model
# (chrome.frag samples none).
_CORE_TEXTURES = ("baseColorTexture", "metallicRoughnessTexture", "normalTexture", "occlusionTexture",
                  "emissiveTexture")
CHROME_MIN_METALLIC = 0.99
CHROME_MAX_ROUGHNESS = 0.2


def _library_model(m: dict) -> str | None:
    """The shader-library model of core material `m` (one without a PREP_materials_shading
    model prep knows), or None for pbr.frag. First match wins:

      glass   KHR_materials_transmission transmissionFactor > 0 (glass.frag; emission ignored);
      lamp    emissiveFactor * KHR_materials_emissive_strength nonzero in some channel
              (lamp.frag; emissiveTexture optional, multiplied in);
      chrome  metallicFactor >= 0.99 and roughnessFactor <= 0.2 (glTF's defaults 1 and 1), no
              texture at all (base colour, metallic-roughness, normal, occlusion, emissive),
              and neither KHR_materials_anisotropy strength nor KHR_materials_clearcoat factor
              above 0 (chrome.frag renders neither; pbr.frag does).
    """
    ext = m.get("extensions", {})
    pbr = m.get("pbrMetallicRoughness", {})
    if float(ext.get(codes.KHR_MATERIALS_TRANSMISSION, {}).get("transmissionFactor", 0.0)) > 0.0:
        return "glass"
    strength = float(ext.get(codes.KHR_MATERIALS_EMISSIVE_STRENGTH, {}).get("emissiveStrength", 1.0))
    if max(float(c) for c in m.get("emissiveFactor", (0.0, 0.0, 0.0))) * strength > 0.0:
        return "lamp"
    textured = any(k in pbr or k in m for k in _CORE_TEXTURES)
    if (float(pbr.get("metallicFactor", 1.0)) >= CHROME_MIN_METALLIC
            and float(pbr.get("roughnessFactor", 1.0)) <= CHROME_MAX_ROUGHNESS and not textured
            and float(ext.get(codes.KHR_MATERIALS_ANISOTROPY, {}).get("anisotropyStrength", 0.0)) <= 0.0
            and float(ext.get(codes.KHR_MATERIALS_CLEARCOAT, {}).get("clearcoatFactor", 0.0)) <= 0.0):
        return "chrome"
    return None


def _library_material(g: Gltf, m: dict, base_tex, images: dict, common: dict) -> Material | None:
    """The Material of a core material that `_library_model` gives a library model, else None.
    base_tex: the decoded base colour texture (linear RGBA) or None. KHR_materials_ior's ior
    is taken at >= 1 (below, f0 and refraction would describe a medium thinner than air);
    KHR_materials_volume's thicknessFactor is in the mesh's units, taken as metres (the
    node's scale is not applied), attenuationDistance > 0 (absent: infinite, no absorption)."""
    model = _library_model(m)
    if model is None:
        return None
    ext = m.get("extensions", {})
    pbr = m.get("pbrMetallicRoughness", {})
    volume = ext.get(codes.KHR_MATERIALS_VOLUME, {})
    distance = float(volume.get("attenuationDistance", float("inf")))
    emissive_tex = None
    tex = m.get("emissiveTexture", {}).get("index")
    if model == "lamp" and tex is not None:
        emissive_tex = _srgb_to_linear(_rgb(_image(g, tex, images))).astype(np.float32)
    return Material(
        model=model, base_color_factor=_base_color_factor(pbr),
        base_tex=base_tex if model != "chrome" else None,
        metallic=float(pbr.get("metallicFactor", 1.0)), roughness=float(pbr.get("roughnessFactor", 1.0)),
        ior=max(float(ext.get(codes.KHR_MATERIALS_IOR, {}).get("ior", codes.IOR_DEFAULT)), 1.0),
        transmission=float(np.clip(ext.get(codes.KHR_MATERIALS_TRANSMISSION, {}).get("transmissionFactor", 0.0),
                                   0.0, 1.0)),
        thickness=max(float(volume.get("thicknessFactor", 0.0)), 0.0),
        attenuation_color=_vec3(volume.get("attenuationColor"), (1.0, 1.0, 1.0)),
        attenuation_distance=distance if distance > 0.0 else float("inf"),
        emissive=_vec3(m.get("emissiveFactor"), (0.0, 0.0, 0.0)),
        emissive_strength=max(float(ext.get(codes.KHR_MATERIALS_EMISSIVE_STRENGTH, {}).get("emissiveStrength", 1.0)),
                              0.0),
        emissive_tex=emissive_tex, **common)


def _add_mesh_items(items: list, j: dict, arrays, mesh: int, world, default: int, lod) -> None:
    """Append meshes[mesh]'s triangle primitives, placed by `world`, to `items` (build_scene's
    dicts); lod: (group, level) or None."""
    for prim in j["meshes"][mesh]["primitives"]:
        if prim.get("mode", codes.TRIANGLES) != codes.TRIANGLES:
            continue  # lines and points are not shaded surfaces
        attr = prim["attributes"]
        if "POSITION" not in attr:
            continue
        color = arrays[attr["COLOR_0"]] if "COLOR_0" in attr else None
        if color is not None and color.shape[1] == 3:
            color = np.concatenate([color, np.ones((len(color), 1), color.dtype)], axis=1)
        item = {
            "material": prim.get("material", default), "positions": arrays[attr["POSITION"]],
            "matrix": world,
            "normals": arrays[attr["NORMAL"]] if "NORMAL" in attr else None,
            "tangents": arrays[attr["TANGENT"]] if "TANGENT" in attr else None,
            "uvs": arrays[attr["TEXCOORD_0"]] if "TEXCOORD_0" in attr else None,
            "colors": color,
            "indices": arrays[prim["indices"]].reshape(-1) if "indices" in prim else None,
        }
        if lod is not None:
            item["lod"] = lod
        items.append(item)


def _cloth_material(g: Gltf, m: dict, images: dict, common: dict) -> Material:
    """PREP_materials_shading model "cloth": every parameter from the core material and
    KHR data (prep/schema/PREP_materials_shading.md): baseColorFactor, roughnessFactor, the
    normalTexture (its scale, and KHR_texture_transform's scale as the tiling; offset and
    rotation, which prep does not write, are not applied) and KHR_materials_sheen."""
    pbr = m.get("pbrMetallicRoughness", {})
    normal = m.get("normalTexture", {})
    tiling = normal.get("extensions", {}).get(codes.KHR_TEXTURE_TRANSFORM, {}).get("scale", (1.0, 1.0))
    sheen = m.get("extensions", {}).get(codes.KHR_MATERIALS_SHEEN, {})
    return Material(
        model="cloth", base_color_factor=_base_color_factor(pbr),
        roughness=float(pbr.get("roughnessFactor", 1.0)),
        normal_map=None if normal.get("index") is None else _rgb(_image(g, normal["index"], images)).astype(np.float32),
        normal_tiling=(float(tiling[0]), float(tiling[1])),
        normal_scale=float(normal.get("scale", codes.NORMAL_TEXTURE_SCALE_DEFAULT)),
        sheen_color=_vec3(sheen.get("sheenColorFactor"), (0.0, 0.0, 0.0)),
        sheen_roughness=float(sheen.get("sheenRoughnessFactor", 0.0)), **common)


def load_gltf(path, *, lods: bool = True) -> RenderScene:
    """Read `path` (.glb or .gltf) into a RenderScene, with every MSFT_lod level (lods=False:
    the full meshes alone, as a viewer without MSFT_lod sees the file); PrepError (one line, naming the file
    and, for bad content, the JSON path) for a missing, truncated, corrupt, inconsistent or
    non-glTF file (`prep.gltf.read`), before anything is drawn."""
    g = read_gltf(path)
    j = g.document
    images: dict[int, np.ndarray] = {}
    materials = [_material(g, i, m, images) for i, m in enumerate(j.get("materials", []))]
    default = len(materials)
    materials.append(Material(name="default", model="pbr", metallic=0.0, roughness=0.6))
    arrays = g.accessors
    items = []
    nodes = j.get("nodes", [])
    thresholds = []
    for ni, mesh, world in mesh_instances(g):
        levels = [(mesh, -1)]
        lod = nodes[ni].get("extensions", {}).get(codes.MSFT_LOD) if lods else None
        if lod is not None:
            level_meshes = [nodes[k]["mesh"] for k in lod.get("ids", []) if "mesh" in nodes[k]]
            cover = nodes[ni].get("extras", {}).get("MSFT_screencoverage")
            cover = [float(c) for c in cover] if isinstance(cover, list) and all(
                isinstance(c, (int, float)) for c in cover) else []
            if level_meshes:
                # Without (usable) thresholds the full mesh is always the one drawn.
                thresholds.append(cover[: len(level_meshes) + 1] if cover else [0.0])
                levels = [(m, len(thresholds) - 1) for m in [mesh] + level_meshes]
        for level, (level_mesh, group) in enumerate(levels):
            _add_mesh_items(items, j, arrays, level_mesh, world, default, (group, level) if group >= 0 else None)
    scene = build_scene(materials, items, source=str(path), lod_thresholds=thresholds)
    if not scene.batches:
        raise PrepError("no triangles to render (no mesh with TRIANGLES primitives in the scene)", path=str(path))
    return scene
