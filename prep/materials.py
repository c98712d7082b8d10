"""What each material preset needs from the mesh: texture coordinates, tangent frames and
which direction the tangent follows.

In:  a preset name (from `Settings.material` or a per-part override), or None.
Out: a `Needs` record; `needs(None)` and names this table does not know ask for nothing.
Units: none.

Why here and not in the renderer: prep writes a vertex attribute only where a material
samples something with it (a glTF viewer gains nothing from unused TEXCOORD_0/TANGENT, and
they cost bytes). The two materials of the shader study both do:
  * brushed_aluminium: the NDF texture is indexed by the half vector in tangent space, so
    it needs a tangent frame; the brushing runs along the exact surface's u direction
    (lathe-turned and rolled parts are parameterised along the tool path), and the grain
    texture needs UVs of uniform density.
  * car_paint: the mica-flake normal map needs UVs and a tangent frame consistent with
    them (MikkTSpace from the atlas, the glTF convention).
The shading side of the presets (factors, textures, extensions) comes with the glTF
materials work; this table only says what geometry they need.
"""

from __future__ import annotations

from dataclasses import dataclass

TANGENT_SOURCES = ("atlas", "surface_u", "surface_v", "axis")


@dataclass(frozen=True)
class Needs:
    """Per-vertex data a material samples.

    Attributes:
        texcoord: TEXCOORD_0.
        tangent: TANGENT (implies texcoord when the source is "atlas").
        tangent_source: "atlas" (MikkTSpace from TEXCOORD_0), "surface_u" / "surface_v"
            (the exact surface's derivative), "axis" (a fixed axis projected), or None.
        uv_mode: "atlas" or "surface" (`prep.uv`), the material's preference where the
            config names none.
    """

    texcoord: bool = False
    tangent: bool = False
    tangent_source: str | None = None
    uv_mode: str | None = None


PRESETS: dict[str, Needs] = {
    # Grain runs along the surface parameter, so its UVs are the surface's too.
    "brushed_aluminium": Needs(texcoord=True, tangent=True, tangent_source="surface_u", uv_mode="surface"),
    # Flakes are isotropic: an atlas gives the least stretch.
    "car_paint": Needs(texcoord=True, tangent=True, tangent_source="atlas", uv_mode="atlas"),
}


def needs(material: str | None, tangent_source: str | None = None,
          uv_mode: str | None = None) -> Needs:
    """What `material` needs; `tangent_source` and `uv_mode` (from the config) replace the
    preset's where the material needs a tangent or texture coordinates at all."""
    base = PRESETS.get(material or "", Needs())
    if base.tangent and tangent_source is not None:
        assert tangent_source in TANGENT_SOURCES, tangent_source
        base = Needs(texcoord=base.texcoord or tangent_source == "atlas", tangent=True,
                     tangent_source=tangent_source, uv_mode=base.uv_mode or "atlas")
    if base.texcoord and uv_mode is not None:
        base = Needs(base.texcoord, base.tangent, base.tangent_source, uv_mode)
    return base
