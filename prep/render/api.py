"""The renderer's Python API: files or scenes in, images or PNG files out.

In:  a glTF path or `RenderScene`; size (w, h) pixels; up axis "x" / "y" / "z" (prep's CAD
     output is Y-up, as glTF says); camera azimuth / elevation, degrees; an environment spec (None: the
     procedural studio; a path to one equirectangular image; six face paths or a directory
     of px/nx/py/ny/pz/nz images); lights (None: the studio rig fitted to the scene).
Out: (h, w, 3) uint8 sRGB (or (h, w, 4) with alpha=True); PNG files written atomically.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from prep.atomic import write_atomically
from prep.errors import PrepError

from prep.render import camera as cammod
from prep.render import environment as envmod
from prep.render.lights import studio_rig
from prep.render.scene import RenderScene, load_gltf

DEFAULT_BACKGROUND = (0.18, 0.18, 0.2, 1.0)  # sRGB-encoded, a neutral dark grey


def _up(up) -> np.ndarray:
    if isinstance(up, str):
        if up.lower() not in cammod.UP_AXES:
            raise PrepError(f"up axis must be x, y or z, got {up!r}")
        return np.array(cammod.UP_AXES[up.lower()])
    return np.asarray(up, dtype=np.float64)


def _frames(scene: RenderScene, size, *, n_views: int, up, azimuth_deg, elevation_deg, env, lights,
            samples, exposure, alpha, renderer=None):
    from prep.render.renderer import Renderer

    w, h = int(size[0]), int(size[1])
    upv = _up(up)
    cam = cammod.fit(scene.bounds_min, scene.bounds_max, up=upv, aspect=w / h,
                     azimuth_deg=azimuth_deg, elevation_deg=elevation_deg)
    cams = cammod.turntable(cam, n_views) if n_views > 1 else [cam]
    if lights is None:
        radius = float(np.linalg.norm(scene.bounds_max - scene.bounds_min)) / 2.0 or 1.0
        lights = studio_rig(cam.eye, cam.target, cam.up, radius)
    r = renderer or Renderer((w, h), samples=samples)
    try:
        r.resize((w, h))
        r.set_environment(env if isinstance(env, np.ndarray) else envmod.load(env, up=upv))
        gpu = r.upload(scene)
        try:
            bg = DEFAULT_BACKGROUND if not alpha else (0.0, 0.0, 0.0, 0.0)
            for c in cams:
                img = r.render(gpu, c, lights, exposure=exposure, background=bg).image
                yield img if alpha else img[..., :3].copy()
        finally:
            gpu.release()
    finally:
        if renderer is None:
            r.release()


def render_scene(scene: RenderScene, size=(800, 600), *, up="y", azimuth_deg: float = 35.0,
                 elevation_deg: float = 25.0, env=None, lights=None, samples: int = 4,
                 exposure: float = 1.0, alpha: bool = False) -> np.ndarray:
    """One picture of `scene`, camera fitted to its bounds: (h, w, 3|4) uint8 sRGB."""
    return next(_frames(scene, size, n_views=1, up=up, azimuth_deg=azimuth_deg, elevation_deg=elevation_deg,
                        env=env, lights=lights, samples=samples, exposure=exposure, alpha=alpha))


def render_file(path, size=(800, 600), **kwargs) -> np.ndarray:
    """One picture of the glTF file at `path` (see `render_scene` for the keywords)."""
    return render_scene(load_gltf(path), size, **kwargs)


def turntable_paths(out_png, n: int) -> list[Path]:
    """Where an n-view turntable of `out_png` goes: NAME_000.png ... (just NAME.png for n <= 1)."""
    out_png = Path(out_png)
    if n <= 1:
        return [out_png]
    width = max(3, len(str(n - 1)))
    return [out_png.with_name(f"{out_png.stem}_{i:0{width}d}{out_png.suffix or '.png'}") for i in range(n)]


def encode_png_rgb(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def preview_file(path, out_png, size=(800, 600), *, turntable: int = 0, env=None, up="y",
                 samples: int = 4, exposure: float = 1.0, alpha: bool = False,
                 azimuth_deg: float = 35.0, elevation_deg: float = 25.0) -> list[Path]:
    """Render `path` to PNG(s): one view, or a turntable of `turntable` views 360/n degrees
    apart (NAME_000.png ...). Each file is written atomically. Returns the paths written.
    A PrepError that names no file (the renderer's: a size the GPU cannot render) is
    raised again naming `path`."""
    scene = load_gltf(path)
    n = max(int(turntable), 1)
    targets = turntable_paths(out_png, n)
    for target in targets:  # fail before rendering anything when the directory is wrong
        if not target.parent.is_dir():
            raise PrepError(f"directory {str(target.parent)!r} does not exist", path=str(target))
    frames = _frames(scene, size, n_views=n, up=up, azimuth_deg=azimuth_deg, elevation_deg=elevation_deg,
                     env=env, lights=None, samples=samples, exposure=exposure, alpha=alpha)
    try:
        for target, img in zip(targets, frames):
            write_atomically(target, [encode_png_rgb(img)], what="preview image")
    except PrepError as err:
        if err.path is None:
            raise PrepError(err.reason, path=str(path)) from None
        raise
    return targets
