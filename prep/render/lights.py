"""Lights for the renderer: directional and point lights, and the default studio rig.

In:  directions (unit vectors towards the light, or travelling directions), positions in
     metres, radiance/intensity as linear RGB.
Out: `Light` records and the packed uniform arrays the shaders read.
Units: directional lights carry radiance L_i directly; point lights carry intensity I, and
the shaders use L_i = I / d^2 with d in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_LIGHTS = 8  # the shaders' too: renderer.shader_source #defines MAX_LIGHTS from this


@dataclass(frozen=True)
class Light:
    """One light.

    Attributes:
        kind: "directional" or "point".
        vector: (3,) directional: the direction towards the light (need not be unit);
            point: the position, m, world.
        radiance: (3,) linear RGB; L_i for a directional light, intensity I for a point light.
        shadows: this light casts shadows (the renderer's one shadow map, prep/render/
            shadow.glsl). Directional lights only, and at most one per frame
            (`shadow_caster`); studio_rig's key light casts.
    """

    kind: str
    vector: tuple[float, float, float]
    radiance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    shadows: bool = False

    def __post_init__(self):
        assert self.kind in ("directional", "point"), self.kind
        if self.kind == "directional":
            assert np.linalg.norm(self.vector) > 0, "a directional light needs a direction"
        assert not (self.shadows and self.kind != "directional"), "only directional lights cast shadows"

    def direction_to_light(self) -> np.ndarray:
        v = np.asarray(self.vector, dtype=np.float64)
        return v / np.linalg.norm(v)

    @property
    def position(self) -> np.ndarray:
        return np.asarray(self.vector, dtype=np.float64)


def pack(lights: list[Light]) -> tuple[int, np.ndarray, np.ndarray]:
    """(count, vec (MAX_LIGHTS, 4) float32, radiance (MAX_LIGHTS, 3) float32) for the shaders."""
    if len(lights) > MAX_LIGHTS:
        raise ValueError(f"at most {MAX_LIGHTS} lights, got {len(lights)}")
    vec = np.zeros((MAX_LIGHTS, 4), np.float32)
    rad = np.zeros((MAX_LIGHTS, 3), np.float32)
    for i, light in enumerate(lights):
        if light.kind == "directional":
            vec[i, :3] = light.direction_to_light()
            vec[i, 3] = 0.0
        else:
            vec[i, :3] = light.position
            vec[i, 3] = 1.0
        rad[i] = light.radiance
    return len(lights), vec, rad


def shadow_caster(lights: list[Light]) -> int:
    """The index of the light that casts shadows, -1 for none. ValueError for more than
    one: the renderer keeps one shadow map."""
    casting = [i for i, light in enumerate(lights) if light.shadows]
    if len(casting) > 1:
        raise ValueError(f"one shadow-casting light at most, got {len(casting)} (lights {casting})")
    return casting[0] if casting else -1


def studio_rig(eye: np.ndarray, target: np.ndarray, up: np.ndarray, radius_m: float) -> list[Light]:
    """A key, fill and rim light placed relative to the first camera view, fixed in the world
    thereafter (a turntable then shows the part turning under them). The key light casts
    shadows (`Light.shadows`).

    eye, target, up: (3,) m / unit; radius_m: the scene's bounding radius (the point light,
    a low kicker, sits at 2 radii so its inverse-square falloff is mild across the part).
    """
    f = target - eye
    f = f / np.linalg.norm(f)
    r = np.cross(f, up)
    r = r / np.linalg.norm(r)
    u = np.cross(r, f)
    key = -f + 0.8 * u + 0.6 * r      # above, right, from the viewer's side
    fill = -f + 0.2 * u - 0.9 * r     # low, left, weaker
    rim = f + 0.9 * u                 # behind, above: outlines the silhouette
    kicker = target + 2.0 * radius_m * (-0.3 * u - 0.6 * r - 0.7 * f)
    d = 2.0 * radius_m
    return [
        Light("directional", tuple(key), (2.2, 2.1, 2.0), shadows=True),
        Light("directional", tuple(fill), (0.5, 0.55, 0.6)),
        Light("directional", tuple(rim), (0.9, 0.9, 1.0)),
        Light("point", tuple(kicker), tuple(0.4 * d * d * np.ones(3))),
    ]
