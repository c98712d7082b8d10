"""Cube environment maps: a procedural studio, six user images, or one equirectangular image.

In:  an up axis (unit (3,) vector, world), a face size in texels, or image file paths
     (anything Pillow reads; 8- and 16-bit images are taken as sRGB-encoded and decoded to
     linear, float TIFFs as linear).
Out: `faces` (6, size, size, 3) float32 linear radiance in OpenGL's face order +X, -X, +Y,
     -Y, +Z, -Z, each face row 0 = t = 0 as OpenGL addresses it (uploaded as is).
Units: radiance relative to the lights' (a studio panel is about 4, the floor about 0.05).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from prep.errors import PrepError

FACE_NAMES = ("px", "nx", "py", "ny", "pz", "nz")


def _frame(up) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unit up, e1, e2): a right-handed orthonormal frame with e1, e2 horizontal."""
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    # Any axis not near `up` gives a horizontal direction by projection.
    a = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = a - up * (a @ up)
    e1 /= np.linalg.norm(e1)
    return up, e1, np.cross(up, e1)


def face_directions(size: int) -> np.ndarray:
    """(6, size, size, 3) unit directions through each texel centre of each cube face.

    OpenGL's cube-map table (spec 3.3, table 3.19): for a direction with major axis +X,
    s = (-z/|x| + 1)/2, t = (-y/|x| + 1)/2, and likewise for the others; inverted here.
    """
    c = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    sc, tc = np.meshgrid(c, c)  # sc varies along a row (s), tc down the rows (t)
    one = np.ones_like(sc)
    faces = [
        (one, -tc, -sc),    # +X
        (-one, -tc, sc),    # -X
        (sc, one, tc),      # +Y
        (sc, -one, -tc),    # -Y
        (sc, -tc, one),     # +Z
        (-sc, -tc, -one),   # -Z
    ]
    d = np.stack([np.stack(f, axis=-1) for f in faces])
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def studio(up=(0.0, 0.0, 1.0), size: int = 128) -> np.ndarray:
    """A procedural photo studio around the origin: a dark floor, a grey cyclorama brightening
    towards the top, and four soft-box panels (key, fill, two strip lights), so that
    reflections show shape. (6, size, size, 3) float32 linear radiance.
    """
    up, e1, e2 = _frame(up)  # a horizontal frame around `up` to place the panels
    d = face_directions(size)
    h = d @ up                                     # sine of the elevation
    x, y = d @ e1, d @ e2
    floor = np.array([0.045, 0.045, 0.05])
    wall_lo = np.array([0.18, 0.18, 0.19])
    wall_hi = np.array([0.55, 0.56, 0.6])
    t = np.clip(h, 0.0, 1.0)[..., None]
    rad = np.where((h < 0.0)[..., None], floor, wall_lo + (wall_hi - wall_lo) * t)
    # A soft horizon: the floor fades into the cyclorama over ~3 degrees.
    blend = np.clip((h + 0.05) / 0.05, 0.0, 1.0)[..., None]
    rad = floor + (rad - floor) * blend
    panels = [  # (azimuth deg, elevation deg, half width, half height (radians-ish), radiance)
        (35.0, 35.0, 0.35, 0.25, 4.0),
        (-60.0, 20.0, 0.30, 0.20, 1.5),
        (150.0, 10.0, 0.06, 0.55, 3.0),
        (-150.0, 10.0, 0.06, 0.55, 3.0),
    ]
    az = np.arctan2(y, x)
    el = np.arcsin(np.clip(h, -1.0, 1.0))
    for az0, el0, hw, hh, lum in panels:
        daz = np.angle(np.exp(1j * (az - np.radians(az0))))  # wrapped to (-pi, pi]
        u = daz * np.cos(el) / hw
        v = (el - np.radians(el0)) / hh
        # A flat panel with a soft edge (the diffuser's falloff), smooth for mip-mapping.
        m = np.clip(1.5 - np.maximum(np.abs(u), np.abs(v)) * 1.5, 0.0, 1.0) * 2.0
        rad = rad + (np.clip(m, 0.0, 1.0) * lum)[..., None]
    return rad.astype(np.float32)


def constant(radiance=(1.0, 1.0, 1.0), size: int = 4) -> np.ndarray:
    """A uniform environment, (6, size, size, 3): the tests' known reflected radiance."""
    return np.broadcast_to(np.asarray(radiance, np.float32), (6, size, size, 3)).copy()


def _read_linear(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            img.load()
            mode = img.mode
            if mode in ("F", "I"):  # float TIFF / 32-bit: linear already
                a = np.asarray(img, dtype=np.float64)
                a = a / 65535.0 if mode == "I" else a
                return np.repeat(a[..., None], 3, axis=-1)
            if mode in ("I;16", "I;16B", "I;16L"):
                a = np.asarray(img, dtype=np.float64) / 65535.0
                a = np.repeat(a[..., None], 3, axis=-1)
            else:
                a = np.asarray(img.convert("RGB"), dtype=np.float64) / 255.0
    except FileNotFoundError:
        raise PrepError("environment image not found", path=str(path)) from None
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise PrepError(f"cannot read the environment image ({e})", path=str(path)) from None
    # sRGB EOTF (IEC 61966-2-1): the image was display-encoded.
    return np.where(a <= 0.04045, a / 12.92, ((a + 0.055) / 1.055) ** 2.4)


def from_equirect(path, up=(0.0, 0.0, 1.0), size: int = 256) -> np.ndarray:
    """A cube map from one equirectangular (longitude-latitude, 2:1) image.

    The image's vertical axis is `up`; its centre column looks along the horizontal axis
    perpendicular to `up` chosen as in `studio` (e1), longitude growing towards e2.
    """
    img = _read_linear(Path(path))
    h, w = img.shape[:2]
    up, e1, e2 = _frame(up)
    d = face_directions(size).reshape(-1, 3)
    lon = np.arctan2(d @ e2, d @ e1)               # (-pi, pi], 0 at the image centre
    lat = np.arcsin(np.clip(d @ up, -1.0, 1.0))    # +pi/2 at the top row
    col = (lon / (2 * np.pi) + 0.5) * w - 0.5
    row = (0.5 - lat / np.pi) * h - 0.5
    c0 = np.floor(col).astype(int)
    r0 = np.floor(row).astype(int)
    fc = (col - c0)[:, None]
    fr = (row - r0)[:, None]
    ca, cb = np.mod(c0, w), np.mod(c0 + 1, w)        # longitude wraps
    ra, rb = np.clip(r0, 0, h - 1), np.clip(r0 + 1, 0, h - 1)
    out = (img[ra, ca] * (1 - fc) + img[ra, cb] * fc) * (1 - fr) + (img[rb, ca] * (1 - fc) + img[rb, cb] * fc) * fr
    return out.reshape(6, size, size, 3).astype(np.float32)


def from_faces(paths) -> np.ndarray:
    """A cube map from six square images in OpenGL order +X, -X, +Y, -Y, +Z, -Z."""
    paths = [Path(p) for p in paths]
    if len(paths) != 6:
        raise PrepError(f"a cube map needs six face images (+X -X +Y -Y +Z -Z), got {len(paths)}")
    faces = [_read_linear(p) for p in paths]
    size = faces[0].shape[0]
    for p, f in zip(paths, faces):
        if f.shape[:2] != (size, size):
            raise PrepError(f"cube face is {f.shape[1]}x{f.shape[0]}, expected {size}x{size} like the first",
                            path=str(p))
    return np.stack(faces).astype(np.float32)


def load(spec, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """The environment a user named: None -> studio; one path -> equirectangular; six paths
    (a list, or one string with commas), or a directory holding px/nx/py/ny/pz/nz images
    -> cube faces."""
    if spec is None:
        return studio(up)
    if isinstance(spec, (list, tuple)):
        return from_faces(spec) if len(spec) != 1 else from_equirect(spec[0], up)
    s = str(spec)
    if "," in s:
        return from_faces([p.strip() for p in s.split(",")])
    p = Path(s)
    if p.is_dir():
        found = []
        for name in FACE_NAMES:
            hits = sorted(q for q in p.iterdir() if q.stem.lower() == name)
            if not hits:
                raise PrepError(f"no {name}.* face image in the environment directory", path=s)
            found.append(hits[0])
        return from_faces(found)
    return from_equirect(p, up)
