"""The key light's shadow-map frustum: an orthographic box around the scene in the light's frame.

In:  the direction towards a directional light (world, need not be unit), points that bound the
     scene (world, m: the corners of the parts' world boxes), the shadow map's size in texels.
Out: `LightFrustum`: `view_proj` (4, 4) world -> the light's clip space (OpenGL conventions,
     column vectors: what shadow.vert draws with), `matrix` (4, 4) world -> shadow-map
     coordinates (s, t, depth) in [0, 1]^3 (what shadow.glsl looks up with; depth 0 nearest the
     light), `texel_m` the world size of one texel (m, the larger of the two axes).
Units: metres.

The box is fitted tightly to the points in the light's frame (x, y across the light, z towards
it), then widened by PAD_TEXELS texels on every side so that shadow.glsl's offset and filter
taps of a receiver at the scene's edge stay inside the map. Only directional lights cast
(`prep.render.lights.Light.shadows`): their rays are parallel, so one orthographic box holds the
whole scene at one texel size; a point light would need a perspective frustum or a cube.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# shadow.glsl reaches SHADOW_NORMAL_OFFSET + SHADOW_DEPTH_OFFSET (3.5 + 1) texels off the
# surface plus 2 texels of filter taps; 8 leaves room.
PAD_TEXELS = 8


@dataclass(frozen=True, eq=False)
class LightFrustum:
    view_proj: np.ndarray   # (4, 4) float64, world -> clip
    matrix: np.ndarray      # (4, 4) float64, world -> (s, t, depth) in [0, 1]
    texel_m: float          # m


def light_frame(direction_to_light) -> np.ndarray:
    """(3, 3) rows (x, y, z): an orthonormal frame with z the unit direction to the light."""
    z = np.asarray(direction_to_light, dtype=np.float64)
    z = z / np.linalg.norm(z)
    helper = np.eye(3)[int(np.argmin(np.abs(z)))]  # the axis least parallel to z
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.array([x, np.cross(z, x), z])


def fit(direction_to_light, points: np.ndarray, size: int) -> LightFrustum:
    """The orthographic light frustum of a size x size map holding `points` (k, 3)."""
    frame = light_frame(direction_to_light)
    q = np.asarray(points, dtype=np.float64).reshape(-1, 3) @ frame.T
    lo, hi = q.min(axis=0), q.max(axis=0)
    ext = hi - lo
    # A flat scene seen edge-on or face-on still needs a box of some thickness.
    floor = max(1e-3 * float(ext.max()), 1e-6)
    ext = np.maximum(ext, floor)
    centre = (lo + hi) / 2.0
    grow = size / max(size - 2 * PAD_TEXELS, 1)
    ext[:2] *= grow
    ext[2] *= 1.02
    lo = centre - ext / 2.0
    hi = centre + ext / 2.0
    m = np.eye(4)
    m[0, :3], m[0, 3] = frame[0] / ext[0], -lo[0] / ext[0]
    m[1, :3], m[1, 3] = frame[1] / ext[1], -lo[1] / ext[1]
    m[2, :3], m[2, 3] = -frame[2] / ext[2], hi[2] / ext[2]   # depth 0 at the light's side
    to_clip = np.diag([2.0, 2.0, 2.0, 1.0])
    to_clip[:3, 3] = -1.0
    return LightFrustum(view_proj=to_clip @ m, matrix=m, texel_m=float(max(ext[0], ext[1]) / size))


def scene_points(scene) -> np.ndarray:
    """(k, 3) the corners of every part's world box (Batch.part_bounds), or of the scene's
    box where a batch has none: what `fit` bounds."""
    boxes = [b.part_bounds for b in scene.batches if b.part_bounds is not None and len(b.part_bounds)]
    if len(boxes) != len(scene.batches):
        boxes.append(np.array([[scene.bounds_min, scene.bounds_max]], dtype=np.float64))
    boxes = np.concatenate(boxes).reshape(-1, 2, 3)
    corner = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=bool)  # (8, 3)
    return np.where(corner[None, :, :], boxes[:, 1:2, :], boxes[:, 0:1, :]).reshape(-1, 3)
