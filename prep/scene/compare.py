"""Does a reduced scene look like the full one? Pictures of both from the same views.

In:  two glTF files (the full scene and the one the scene stage reduced), a number of
     views, an image size.
Out: per view the fraction of pixels that differ (any channel by more than 2/255, the
     shader tests' tolerance), from cameras on a sphere around the FULL scene's bounds,
     turned away from the directions the visibility pass rendered (a seeded random
     rotation of its lattice, so the test views are not the ones removal used).
Units: fractions of the image's pixels.

Both files are drawn by prep's renderer (`prep.render`) with the same lights and
environment, so a pixel differs only where the geometry does.
"""

from __future__ import annotations

import numpy as np

PIXEL_TOLERANCE = 2  # of 255, per channel


def unseen_directions(n: int, seed: int = 12345) -> np.ndarray:
    """(n, 3) unit view directions: a Fibonacci lattice of n points under a random rotation."""
    from prep.scene.visibility import sphere_directions

    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return sphere_directions(n) @ q.T


def view_differences(full_path, reduced_path, *, views: int = 64, size: int = 256, seed: int = 12345,
                     directions: np.ndarray | None = None) -> np.ndarray:
    """(views,) float: per view the fraction of pixels where the two files' pictures differ."""
    from prep.render import environment as envmod
    from prep.render.camera import Camera
    from prep.render.lights import studio_rig
    from prep.render.renderer import Renderer
    from prep.render.scene import load_gltf

    full, reduced = load_gltf(full_path), load_gltf(reduced_path)
    lo, hi = np.asarray(full.bounds_min, dtype=np.float64), np.asarray(full.bounds_max, dtype=np.float64)
    centre = (lo + hi) / 2.0
    radius = max(float(np.linalg.norm(hi - lo)) / 2.0, 1e-9)
    fov = 30.0
    dist = 1.1 * radius / np.sin(np.radians(fov) / 2.0)
    dirs = unseen_directions(views, seed) if directions is None else np.asarray(directions, dtype=np.float64)
    # No shadows: the shadow map is fitted to each file's part boxes, so its texels (and the
    # shadow edges) would differ between the two files where the geometry does not.
    renderer = Renderer((size, size), samples=4, shadows=False)
    try:
        renderer.set_environment(envmod.load(None, up=np.array([0.0, 1.0, 0.0])))
        gpus = [renderer.upload(full), renderer.upload(reduced)]
        out = []
        for d in dirs:
            up = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
            cam = Camera(eye=centre + dist * d, target=centre, up=up, fov_y_deg=fov,
                         near=max(dist - 1.5 * radius, dist * 1e-3), far=dist + 1.5 * radius)
            lights = studio_rig(cam.eye, cam.target, cam.up, radius)
            a, b = (renderer.render(g, cam, lights).image[..., :3].astype(np.int16) for g in gpus)
            out.append(float((np.abs(a - b).max(axis=2) > PIXEL_TOLERANCE).mean()))
        for g in gpus:
            g.release()
        return np.asarray(out)
    finally:
        renderer.release()
