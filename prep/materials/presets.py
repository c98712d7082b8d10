"""Material presets, the rules that assign them to CAD faces, and what each needs from the
mesh.

In:  preset names and user presets (from the config's `materials:` section), part and
     instance names, CAD colours (linear RGBA) and layer names.
Out: a `Preset` per face (`assign`), and per preset the vertex data it samples (`Needs`)
     and its shading parameters, which `prep.gltf.write` writes as core pbrMetallicRoughness,
     KHR extensions and prep's own `PREP_materials_shading` (prep/schema/).
Units: colours linear RGB in [0, 1]; lengths mm unless the name says _m; angles degrees.

Why presets decide the vertex data: prep writes a vertex attribute only where a material
samples something with it (a glTF viewer gains nothing from unused TEXCOORD_0/TANGENT, and
they cost bytes).
  * brushed_aluminium (model "ndf"): the NDF is indexed by the half vector in tangent
    space and KHR_materials_anisotropy needs a tangent, so it needs TANGENT, along the
    exact surface's u direction (lathe-turned and rolled parts are parameterised along the
    tool path: the grooves run along u). It samples no texture by UV: no TEXCOORD_0.
  * metallic_paint (model "paint"): the flake and orange-peel normal maps need UVs and a
    tangent frame consistent with them (MikkTSpace from an xatlas atlas, glTF's convention).
  * chrome, plastic, glass, rubber, lamp, plain (model "pbr"): factors only, no vertex data
    (prep's renderer shades chrome, glass and lamp with its shader library,
    prep.render.library, chosen from these factors by prep.render.scene._library_model).
  * leather, fabric (model "cloth"): a generated grain / weave normal map tiled over the
    surface at the scene's texel density (`uv.mm_per_repeat` mm per TEXCOORD_0 unit, so
    one tile is `cloth_tile_mm` mm on every part), hence TEXCOORD_0 and a tangent frame
    consistent with it, as the paint's maps: xatlas atlas UVs and MikkTSpace tangents.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import math
from dataclasses import dataclass

TANGENT_SOURCES = ("atlas", "surface_u", "surface_v", "axis")
MODELS = ("pbr", "ndf", "paint", "cloth")
# The cloth model's generated normal maps (`prep.materials.textures`): "leather" a pebbled
# grain (cellular noise), "weave" a plain weave of threads.
CLOTH_PATTERNS = ("leather", "weave")
DEFAULT_PRESET = "plain"


@dataclass(frozen=True)
class Needs:
    """Per-vertex data a material samples.

    Attributes:
        texcoord: TEXCOORD_0.
        tangent: TANGENT (implies texcoord when the source is "atlas").
        tangent_source: "atlas" (MikkTSpace from TEXCOORD_0), "surface_u" / "surface_v"
            (the exact surface's derivative), "axis" (a fixed axis projected), or None.
        uv_mode: "atlas" or "surface" (`prep.mesh.uv`), the material's preference where the
            config names none.
    """

    texcoord: bool = False
    tangent: bool = False
    tangent_source: str | None = None
    uv_mode: str | None = None


@dataclass(frozen=True)
class Preset:
    """A material: what it looks like and what it needs. The field defaults are a plain
    dielectric; the built-in presets below and user presets (YAML `materials.presets`,
    `base:` one of these) set the rest.

    Attributes:
        name: the preset's name (the glTF material is named "<name> <#rrggbb>").
        model: "pbr" (factors only), "ndf" (brushed metal), "paint" (metallic paint) or
            "cloth" (leather and fabric: a normal map, a diffuse base and a sheen).
        color: linear RGB, or None to take the CAD colour (neutral grey where the CAD
            file gives none).
        metallic, roughness: core pbrMetallicRoughness factors, [0, 1].
        ior: index of refraction for KHR_materials_ior, or None for glTF's 1.5.
        transmission: KHR_materials_transmission factor, [0, 1] (glass).
        clearcoat, clearcoat_roughness: KHR_materials_clearcoat factors (0: no coat).
        ndf_sigma_t, ndf_sigma_b: widths of the generated Gaussian NDF in H.T and H.B
            (tangent-plane slopes; grooves along T make sigma_b the wide one).
        ndf_angle_deg: the NDF's axes turned from (T, B) by this angle.
        ndf_size: NDF texture texels per side.
        ndf_texture: path of a user-painted 16-bit greyscale NDF PNG, or None to generate.
        f0: Schlick reflectance at normal incidence (NDF), or None for the colour.
        ambient, diffuse: k_a and k_d of the NDF model as fractions of the colour.
        specular: k_s of the NDF model.
        specular_exponent: Blinn exponent of the paint, [0, 256].
        flake_coverage, flake_size_mm, flake_spread_deg, flake_exponent: mica flakes.
        flake_fade_start_m, flake_fade_end_m: flakes fade out between these eye distances.
        orange_peel_deg: RMS tilt of the clear coat's orange peel, degrees.
        orange_peel_mm: the orange-peel texture's tile size on the surface, mm.
        environment_scale: multiplies the environment's radiance in the coat reflection.
        cloth_pattern: the cloth model's generated normal map, one of CLOTH_PATTERNS.
        cloth_tile_mm: that map's tile size on the surface, mm (8 pebbles or 8 threads
            per tile side).
        cloth_normal_scale: the normal map's strength (normalTextureInfo.scale: its x and
            y are multiplied by this).
        sheen_color: KHR_materials_sheen's sheenColorFactor, linear RGB; (0, 0, 0) for no
            sheen (the extension is not written), None for the material's colour.
        sheen_roughness: KHR_materials_sheen's sheenRoughnessFactor, [0, 1].
        emissive: emitted colour, linear RGB in [0, 1], or None for none (a lamp).
        emissive_strength: multiplies `emissive`: the emitted radiance is emissive *
            emissive_strength, in the renderer's light units (written as glTF's
            emissiveFactor, clamped to [0, 1], times KHR_materials_emissive_strength).
    """

    name: str
    model: str = "pbr"
    color: tuple[float, float, float] | None = None
    metallic: float = 0.0
    roughness: float = 0.5
    ior: float | None = None
    transmission: float = 0.0
    clearcoat: float = 0.0
    clearcoat_roughness: float = 0.0
    ndf_sigma_t: float = 0.05
    ndf_sigma_b: float = 0.3
    ndf_angle_deg: float = 0.0
    ndf_size: int = 128
    ndf_texture: str | None = None
    f0: tuple[float, float, float] | None = None
    ambient: float = 0.02
    diffuse: float = 0.15
    specular: float = 1.0
    specular_exponent: float = 64.0
    flake_coverage: float = 0.3
    flake_size_mm: float = 0.2
    flake_spread_deg: float = 25.0
    flake_exponent: float = 200.0
    flake_fade_start_m: float = 0.5
    flake_fade_end_m: float = 3.0
    orange_peel_deg: float = 1.0
    orange_peel_mm: float = 25.0
    environment_scale: float = 1.0
    cloth_pattern: str = "leather"
    cloth_tile_mm: float = 16.0
    cloth_normal_scale: float = 1.0
    sheen_color: tuple[float, float, float] | None = (0.0, 0.0, 0.0)
    sheen_roughness: float = 0.5
    emissive: tuple[float, float, float] | None = None
    emissive_strength: float = 1.0

    def __post_init__(self):
        assert self.model in MODELS, self.model
        assert self.cloth_pattern in CLOTH_PATTERNS, self.cloth_pattern

    @property
    def needs(self) -> Needs:
        if self.model == "ndf":
            return Needs(tangent=True, tangent_source="surface_u")
        if self.model in ("paint", "cloth"):
            return Needs(texcoord=True, tangent=True, tangent_source="atlas", uv_mode="atlas")
        return Needs()


# Reflectances are linear RGB at normal incidence (aluminium ~0.91, chrome ~0.55: the
# usual measured values for these metals in the visible range).
PRESETS: dict[str, Preset] = {p.name: p for p in (
    Preset("brushed_aluminium", model="ndf", color=(0.91, 0.92, 0.92), metallic=1.0,
           f0=(0.91, 0.92, 0.92)),
    Preset("metallic_paint", model="paint", metallic=0.5, roughness=0.35, clearcoat=1.0,
           clearcoat_roughness=0.03, ior=1.5),
    Preset("chrome", color=(0.55, 0.556, 0.554), metallic=1.0, roughness=0.05),
    Preset("plastic", roughness=0.4, ior=1.46),
    Preset("glass", color=(1.0, 1.0, 1.0), roughness=0.02, transmission=1.0, ior=1.52),
    Preset("rubber", color=(0.03, 0.03, 0.03), roughness=0.9, ior=1.52),
    # Finished upholstery leather: a semi-gloss dielectric over a pebble grain of about
    # 2 mm (16 mm tiles of 8 pebbles); no sheen (its fibres are sealed under the finish).
    Preset("leather", model="cloth", roughness=0.45, cloth_pattern="leather", cloth_tile_mm=16.0,
           cloth_normal_scale=1.0),
    # Woven upholstery fabric: threads of 1 mm (8 mm tiles of 8 threads), a broad specular
    # lobe, and a sheen in the fabric's own colour from the fibres standing off the weave.
    Preset("fabric", model="cloth", roughness=0.85, cloth_pattern="weave", cloth_tile_mm=8.0,
           cloth_normal_scale=1.0, sheen_color=None, sheen_roughness=0.5),
    # An emissive lamp behind a clear lens: warm white (about 3000 K in linear sRGB), five
    # times as bright as a white surface under a light of radiance 1.
    Preset("lamp", color=(0.8, 0.8, 0.8), roughness=0.1, emissive=(1.0, 0.72, 0.42),
           emissive_strength=5.0),
    Preset("plain"),
)}

# The fields a YAML preset may set, with their kinds (the config checks them).
PRESET_FIELDS = {f.name: f.type for f in dataclasses.fields(Preset) if f.name != "name"}


def derive(name: str, base: Preset, fields: dict) -> Preset:
    """A user preset: `base` with `fields` replaced (checked by the config)."""
    return dataclasses.replace(base, name=name, **fields)


# --------------------------------------------------------------------------- rules


@dataclass(frozen=True)
class Rule:
    """Assigns a preset to the faces it matches; the first matching rule wins.

    Every condition given must hold; a rule with none matches everything (the catch-all
    that ends the list).

    Attributes:
        preset: the preset name.
        names: fnmatch globs matched case-insensitively against the part's name and the
            names of the nodes that place it ("*rim*" takes "Rim_FL" and "front_rim").
        colors: linear RGB colours; a face matches when its CAD colour is within
            `color_tolerance` (max over channels, in sRGB 0..1 units, so "#cc0000" written
            by one CAD system and read back as #cb0000 still matches).
        color_tolerance: see colors.
        layers: fnmatch globs matched case-insensitively against the face's CAD layers
            (IGES levels arrive as their numbers, "12").
    """

    preset: str
    names: tuple[str, ...] = ()
    colors: tuple[tuple[float, float, float], ...] = ()
    color_tolerance: float = 2 / 255
    layers: tuple[str, ...] = ()

    @property
    def catch_all(self) -> bool:
        return not (self.names or self.colors or self.layers)

    def matches(self, names: tuple[str, ...], rgb: tuple[float, float, float] | None,
                layers: tuple[str, ...]) -> bool:
        if self.names and not any(fnmatch.fnmatchcase(n.casefold(), g.casefold())
                                  for n in names for g in self.names):
            return False
        if self.colors:
            if rgb is None:
                return False
            s = [srgb_encode(c) for c in rgb]
            if not any(max(abs(a - srgb_encode(b)) for a, b in zip(s, want)) <= self.color_tolerance
                       for want in self.colors):
                return False
        if self.layers and not any(fnmatch.fnmatchcase(layer.casefold(), g.casefold())
                                   for layer in layers for g in self.layers):
            return False
        return True


# The shipped default (configs/nightly.yaml writes the same list out, for users to edit).
DEFAULT_RULES = (
    Rule("brushed_aluminium", names=("*rim*", "*felge*", "*wheel*")),
    Rule("metallic_paint", names=("*body*", "*paint*", "*lack*", "*karosserie*")),
    Rule(DEFAULT_PRESET),
)


def assign(rules: tuple[Rule, ...], names: tuple[str, ...], face_rgb: list,
           face_layers: list) -> list[str]:
    """The preset name of each face: the first rule that matches it, else "plain".

    Args:
        rules: in order.
        names: the part's name and its instances' names.
        face_rgb: per face, linear RGB (3 floats) or None where the face has no colour.
        face_layers: per face, a tuple of layer names.
    """
    cache: dict = {}
    out = []
    for rgb, layers in zip(face_rgb, face_layers):
        key = (rgb, layers)
        if key not in cache:
            cache[key] = next((r.preset for r in rules if r.matches(names, rgb, layers)),
                              DEFAULT_PRESET)
        out.append(cache[key])
    return out


def needs(preset: Preset | None, tangent_source: str | None = None,
          uv_mode: str | None = None) -> Needs:
    """What `preset` needs; `tangent_source` and `uv_mode` (from the config) replace the
    preset's where the material needs a tangent or texture coordinates at all."""
    base = preset.needs if preset is not None else Needs()
    if base.tangent and tangent_source is not None:
        assert tangent_source in TANGENT_SOURCES, tangent_source
        base = Needs(texcoord=base.texcoord or tangent_source == "atlas", tangent=True,
                     tangent_source=tangent_source, uv_mode=base.uv_mode or "atlas")
    if base.texcoord and uv_mode is not None:
        base = Needs(base.texcoord, base.tangent, base.tangent_source, uv_mode)
    return base


def srgb_encode(c: float) -> float:
    """The sRGB encoding (0..1) of a linear channel value, clamped to [0, 1] first."""
    c = min(max(float(c), 0.0), 1.0)
    return 12.92 * c if c <= 0.0031308 else 1.055 * c ** (1 / 2.4) - 0.055


def parse_color(text: str) -> tuple[float, float, float]:
    """Linear RGB of an sRGB hex colour "#rrggbb" (how CAD and design tools show colours).
    Raises ValueError."""
    s = text.strip()
    if not (len(s) == 7 and s[0] == "#"):
        raise ValueError(f"{text!r} is not a colour; write '#rrggbb' (sRGB) or [r, g, b] (linear)")
    try:
        values = [int(s[i:i + 2], 16) / 255 for i in (1, 3, 5)]
    except ValueError:
        raise ValueError(f"{text!r} is not a colour; write '#rrggbb' (sRGB) or [r, g, b] (linear)") from None
    return tuple(v / 12.92 if v <= 0.04045 else ((v + 0.055) / 1.055) ** 2.4 for v in values)


def anisotropy_of(p: Preset) -> tuple[float, float, float]:
    """(roughness, anisotropyStrength, anisotropyRotation radians) for
    KHR_materials_anisotropy approximating the NDF preset's Gaussian.

    For small slopes a Gaussian of slope deviation sigma is a Beckmann lobe of
    m = sqrt(2) sigma, and GGX alpha ~ m. The extension keeps alpha (= roughness^2) along
    the bitangent and stretches it along its direction to mix(alpha, 1, strength^2), so the
    narrow width gives the roughness, the wide one the strength, and the direction is the
    wide axis: across the grooves, B turned by the NDF's angle.
    """
    narrow, wide = sorted((p.ndf_sigma_t, p.ndf_sigma_b))
    alpha_n = min(math.sqrt(2.0) * narrow, 1.0)
    alpha_w = min(math.sqrt(2.0) * wide, 1.0)
    strength = math.sqrt(max(alpha_w - alpha_n, 0.0) / max(1.0 - alpha_n, 1e-9))
    wide_along_b = p.ndf_sigma_b >= p.ndf_sigma_t
    rotation = math.radians(p.ndf_angle_deg) + (math.pi / 2 if wide_along_b else 0.0)
    return math.sqrt(alpha_n), min(strength, 1.0), rotation
