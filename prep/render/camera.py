"""Cameras: a perspective camera fitted to the scene's bounds, turntable orbits, stereo
pairs with off-axis frusta, and the frustum planes that culling tests boxes against.

In:  world bounds (m), an up axis (unit (3,)), the image aspect (w / h), angles in degrees,
     the interpupillary distance and the convergence distance (m).
Out: `Camera` with eye, target, up and the 4x4 view / projection matrices (float64, column
     vectors, OpenGL clip conventions: z in [-1, 1]); `Stereo` (left, right) cameras;
     `frustum_planes` (6, 4) and `boxes_in_frustum` (k,) bool.
Units: metres, degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

UP_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


@dataclass(frozen=True, eq=False)
class Camera:
    eye: np.ndarray       # (3,) m
    target: np.ndarray    # (3,) m
    up: np.ndarray        # (3,) unit
    fov_y_deg: float = 30.0
    near: float = 0.01    # m
    far: float = 100.0    # m
    # Off-axis (asymmetric) frustum: the window is shifted sideways by this many view-space
    # units per unit of depth (a stereo eye's frustum, so that both eyes' windows meet on
    # the convergence plane). 0: the usual symmetric frustum.
    shift_x: float = 0.0

    def view(self) -> np.ndarray:
        f = self.target - self.eye
        f = f / np.linalg.norm(f)
        s = np.cross(f, self.up)
        if np.linalg.norm(s) < 1e-9:  # looking along up: any perpendicular will do
            s = np.cross(f, np.array([1.0, 0.0, 0.0]) if abs(f[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
        s = s / np.linalg.norm(s)
        u = np.cross(s, f)
        m = np.eye(4)
        m[0, :3], m[1, :3], m[2, :3] = s, u, -f
        m[:3, 3] = -m[:3, :3] @ self.eye
        return m

    def projection(self, aspect: float) -> np.ndarray:
        t = 1.0 / math.tan(math.radians(self.fov_y_deg) / 2.0)
        n, f = self.near, self.far
        # x_ndc = (t / aspect) (x / -z - shift_x): the third column carries the shift.
        return np.array([[t / aspect, 0, (t / aspect) * self.shift_x, 0], [0, t, 0, 0],
                         [0, 0, (f + n) / (n - f), 2 * f * n / (n - f)], [0, 0, -1, 0]])

    def view_projection(self, aspect: float) -> np.ndarray:
        return self.projection(aspect) @ self.view()


def orbit_frame(up) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(up, front, side): a right-handed frame around `up`, front = the azimuth-0 direction."""
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    # Z-up CAD: look from -Y (the drawing's front view); Y-up: from +Z.
    ref = np.array([0.0, -1.0, 0.0]) if abs(up[1]) < 0.9 else np.array([0.0, 0.0, 1.0])
    front = ref - up * (ref @ up)
    front /= np.linalg.norm(front)
    return up, front, np.cross(up, front)


def fit(bounds_min, bounds_max, *, up=(0.0, 0.0, 1.0), aspect: float = 1.0, azimuth_deg: float = 35.0,
        elevation_deg: float = 25.0, fov_y_deg: float = 30.0, margin: float = 1.1) -> Camera:
    """A camera whose view contains the bounding sphere of the bounds, from azimuth (about
    `up`, 0 = front, counter-clockwise seen from above) and elevation above the horizon."""
    lo = np.asarray(bounds_min, dtype=np.float64)
    hi = np.asarray(bounds_max, dtype=np.float64)
    centre = (lo + hi) / 2.0
    radius = max(float(np.linalg.norm(hi - lo)) / 2.0, 1e-6)
    half = math.radians(fov_y_deg) / 2.0
    # The narrower of the two fields of view must hold the sphere.
    half_min = min(half, math.atan(math.tan(half) * aspect))
    dist = margin * radius / math.sin(half_min)
    up, front, side = orbit_frame(up)
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    d = math.cos(el) * (math.cos(az) * front + math.sin(az) * side) + math.sin(el) * up
    eye = centre + dist * d
    return Camera(eye=eye, target=centre, up=up, fov_y_deg=fov_y_deg,
                  near=max(dist - radius * 1.5, dist * 1e-3), far=dist + radius * 1.5)


def turntable(camera: Camera, n: int) -> list[Camera]:
    """n cameras orbiting camera.target about camera.up, 360/n degrees apart, starting at
    `camera`."""
    rel = camera.eye - camera.target
    k = camera.up
    out = []
    for i in range(n):
        a = 2 * math.pi * i / n
        # Rodrigues' rotation of rel about the unit axis k.
        r = rel * math.cos(a) + np.cross(k, rel) * math.sin(a) + k * (k @ rel) * (1 - math.cos(a))
        out.append(Camera(eye=camera.target + r, target=camera.target, up=camera.up,
                          fov_y_deg=camera.fov_y_deg, near=camera.near, far=camera.far))
    return out


@dataclass(frozen=True, eq=False)
class Stereo:
    """Two eyes of one viewer: each a Camera with its own off-axis frustum. The renderer
    draws them side by side (left eye in the left half) into one double-wide target."""

    left: Camera
    right: Camera

    @property
    def eyes(self) -> tuple[Camera, Camera]:
        return self.left, self.right


def stereo(camera: Camera, ipd_m: float = 0.064, convergence_m: float | None = None) -> Stereo:
    """The stereo pair of a mono `camera`: eyes ipd_m apart along the camera's right vector,
    view axes parallel (no toe-in, which would tilt the two image planes against each other
    and give vertical parallax), each frustum shifted so that both windows coincide on the
    plane convergence_m in front of the camera (default: the distance to its target): points
    there have zero parallax, nearer ones cross, farther ones diverge.

    An eye offset o along the right vector sees a point of the convergence plane c straight
    ahead of the mono camera at view x = -o, z = -c; shift_x = -o / c puts it at x_ndc = 0 in
    both eyes."""
    if not (np.isfinite(ipd_m) and ipd_m >= 0.0):
        raise ValueError(f"interpupillary distance must be >= 0 m, got {ipd_m!r}")
    fwd = camera.target - camera.eye
    c = float(np.linalg.norm(fwd)) if convergence_m is None else float(convergence_m)
    if not (np.isfinite(c) and c > 0.0):
        raise ValueError(f"convergence distance must be > 0 m, got {convergence_m!r}")
    right = camera.view()[0, :3]
    eyes = []
    for o in (-0.5 * ipd_m, 0.5 * ipd_m):
        d = right * o
        eyes.append(Camera(eye=camera.eye + d, target=camera.target + d, up=camera.up, fov_y_deg=camera.fov_y_deg,
                           near=camera.near, far=camera.far, shift_x=camera.shift_x - o / c))
    return Stereo(*eyes)


def frustum_planes(view_projection: np.ndarray) -> np.ndarray:
    """(6, 4) planes (a, b, c, d), a x + b y + c z + d >= 0 inside, of the clip volume of the
    4x4 `view_projection` (column vectors): the rows' sums and differences (Gribb and
    Hartmann 2001), normalised so that d is a distance in world units."""
    m = np.asarray(view_projection, dtype=np.float64)
    planes = np.array([m[3] + m[0], m[3] - m[0], m[3] + m[1], m[3] - m[1], m[3] + m[2], m[3] - m[2]])
    return planes / np.maximum(np.linalg.norm(planes[:, :3], axis=1, keepdims=True), 1e-300)


def boxes_in_frustum(planes: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(k,) bool: which boxes (lo, hi (k, 3), world) are not wholly outside any plane of
    `planes` (6, 4). Conservative: a box near a frustum corner may pass although outside
    (the usual price of testing planes one by one); never a visible box culled."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    # For each plane the box corner farthest along its normal (the "positive vertex").
    pv = np.where(planes[None, :, :3] >= 0.0, hi[:, None, :], lo[:, None, :])
    dist = np.einsum("kpj,pj->kp", pv, planes[:, :3]) + planes[None, :, 3]
    return np.all(dist >= 0.0, axis=1)
