"""The renderer's Python API: files or scenes in, images or PNG files out.

In:  a glTF path or `RenderScene`; size (w, h) pixels; up axis "x" / "y" / "z" (prep's CAD
     output is Y-up, as glTF says); camera azimuth / elevation, degrees; an environment spec (None: the
     procedural studio; a path to one equirectangular image; six face paths or a directory
     of px/nx/py/ny/pz/nz images); lights (None: the studio rig fitted to the scene); for
     stereo, the interpupillary distance and the convergence distance (mm, as prep's
     settings; None: the distance to the scene centre, which then sits on the screen plane).
Out: (h, w, 3) uint8 sRGB (or (h, w, 4) with alpha=True), a (left, right) pair of them
     (`render_stereo`), or a side-by-side (h, 2 w) picture of both eyes (`preview_file` with
     stereo=True); PNG files written atomically.
"""

from __future__ import annotations

import io
import math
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
            samples, exposure, alpha, renderer=None, stereo_mm=None):
    """Pictures of `scene`, one per turntable view: (h, w, 3|4) uint8, or (h, 2 w, 3|4) with
    both eyes side by side where stereo_mm = (ipd_mm, convergence_mm or None)."""
    from prep.render.renderer import Renderer

    w, h = int(size[0]), int(size[1])
    upv = _up(up)
    cam = cammod.fit(scene.bounds_min, scene.bounds_max, up=upv, aspect=w / h,
                     azimuth_deg=azimuth_deg, elevation_deg=elevation_deg)
    cams = cammod.turntable(cam, n_views) if n_views > 1 else [cam]
    if lights is None:
        radius = float(np.linalg.norm(scene.bounds_max - scene.bounds_min)) / 2.0 or 1.0
        lights = studio_rig(cam.eye, cam.target, cam.up, radius)
    target = (2 * w, h) if stereo_mm is not None else (w, h)
    r = renderer or Renderer(target, samples=samples)
    try:
        r.resize(target)
        r.set_environment(env if isinstance(env, np.ndarray) else envmod.load(env, up=upv))
        gpu = r.upload(scene)
        try:
            bg = DEFAULT_BACKGROUND if not alpha else (0.0, 0.0, 0.0, 0.0)
            for c in cams:
                if stereo_mm is not None:
                    ipd, conv = stereo_mm
                    c = cammod.stereo(c, ipd / 1000.0, None if conv is None else conv / 1000.0)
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


def render_stereo(scene: RenderScene, size=(800, 600), *, ipd_mm: float = 64.0, convergence_mm: float | None = None,
                  up="y", azimuth_deg: float = 35.0, elevation_deg: float = 25.0, env=None, lights=None,
                  samples: int = 4, exposure: float = 1.0, alpha: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Both eyes of `scene` (left, right), each (h, w, 3|4) uint8 sRGB for size (w, h): the
    mono camera of `render_scene`, eyes ipd_mm apart with off-axis frusta converging at
    convergence_mm (None: the scene centre), drawn in one pass (`Renderer.draw`)."""
    _check_stereo(ipd_mm, convergence_mm)
    img = next(_frames(scene, size, n_views=1, up=up, azimuth_deg=azimuth_deg, elevation_deg=elevation_deg,
                       env=env, lights=lights, samples=samples, exposure=exposure, alpha=alpha,
                       stereo_mm=(ipd_mm, convergence_mm)))
    w = int(size[0])
    return img[:, :w].copy(), img[:, w:].copy()


def _check_stereo(ipd_mm, convergence_mm) -> None:
    if not (isinstance(ipd_mm, (int, float)) and math.isfinite(ipd_mm) and ipd_mm >= 0):
        raise PrepError(f"stereo: the interpupillary distance must be a number >= 0 mm, got {ipd_mm!r}")
    if convergence_mm is not None and not (isinstance(convergence_mm, (int, float))
                                           and math.isfinite(convergence_mm) and convergence_mm > 0):
        raise PrepError(f"stereo: the convergence distance must be a number > 0 mm, got {convergence_mm!r}")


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
                 azimuth_deg: float = 35.0, elevation_deg: float = 25.0, stereo: bool = False,
                 ipd_mm: float = 64.0, convergence_mm: float | None = None) -> list[Path]:
    """Render `path` to PNG(s): one view, or a turntable of `turntable` views 360/n degrees
    apart (NAME_000.png ...); with stereo=True each picture holds both eyes side by side
    (left eye left, (h, 2 w) for size (w, h); see `render_stereo`). Each file is written
    atomically. Returns the paths written.
    A PrepError that names no file (the renderer's: a size the GPU cannot render) is
    raised again naming `path`."""
    if stereo:
        _check_stereo(ipd_mm, convergence_mm)
    scene = load_gltf(path)
    n = max(int(turntable), 1)
    targets = turntable_paths(out_png, n)
    for target in targets:  # fail before rendering anything when the directory is wrong
        if not target.parent.is_dir():
            raise PrepError(f"directory {str(target.parent)!r} does not exist", path=str(target))
    frames = _frames(scene, size, n_views=n, up=up, azimuth_deg=azimuth_deg, elevation_deg=elevation_deg,
                     env=env, lights=None, samples=samples, exposure=exposure, alpha=alpha,
                     stereo_mm=(ipd_mm, convergence_mm) if stereo else None)
    try:
        for target, img in zip(targets, frames):
            write_atomically(target, [encode_png_rgb(img)], what="preview image")
    except PrepError as err:
        if err.path is None:
            raise PrepError(err.reason, path=str(path)) from None
        raise
    return targets
