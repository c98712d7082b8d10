"""The small procedural textures prep's materials embed, and PNG encoding.

In:  texture parameters (sizes in texels, widths as tangent-plane slopes, angles in degrees,
     linear RGB colours).
Out: float64 numpy images, row-major ((size, size) or (size, size, 3)); row 0 is the top
     row, which glTF addresses as t = 0. `encode_png` turns them into PNG bytes.
Units: none beyond those above; see prep/schema/PREP_materials_shading.md for how the
renderer indexes each texture.

Everything here is deterministic (seeded `numpy.random.Generator`s, Pillow's PNG encoder
at a fixed compression level), so a material's bytes, and the GLB around it, are the same
on every run.
"""

from __future__ import annotations

import io
import math

import numpy as np


def ndf_gaussian(size: int = 64, sigma_t: float = 0.05, sigma_b: float = 0.3,
                 angle_deg: float = 0.0) -> tuple[np.ndarray, float]:
    """An anisotropic Gaussian normal distribution for the NDF shader.

    Args:
        size: texels per side (>= 8).
        sigma_t, sigma_b: standard deviations of the half vector's tangent-plane components
            x = H.T and y = H.B (> 0). Brushing grooves along T spread the micro-normals
            across the grooves: sigma_b > sigma_t.
        angle_deg: the (T, B) axes of the Gaussian are turned by this angle about N.

    Returns:
        (texel, scale): texel (size, size) float64 in [0, 1] with maximum 1, indexed
        texel[row, col] with x = 2 (col + 0.5) / size - 1, y = 2 (row + 0.5) / size - 1,
        zero outside the unit disk; D(x, y) = scale * texel, so that the integral of D over
        the unit disk, which is the integral of D(h) (N.h) over the hemisphere of half
        vectors, is 1.
    """
    assert size >= 8 and sigma_t > 0 and sigma_b > 0, (size, sigma_t, sigma_b)
    c = (np.arange(size) + 0.5) * (2.0 / size) - 1.0
    x, y = np.meshgrid(c, c)  # x varies along a row (col), y down the rows
    a = math.radians(angle_deg)
    u = math.cos(a) * x + math.sin(a) * y
    v = -math.sin(a) * x + math.cos(a) * y
    d = np.exp(-0.5 * ((u / sigma_t) ** 2 + (v / sigma_b) ** 2))
    d[x * x + y * y >= 1.0] = 0.0  # no half vector lies outside the unit disk
    peak = d.max()
    texel = d / peak
    # The texel integral over the disk by the midpoint rule; a texel covers (2/size)^2.
    integral = texel.sum() * (2.0 / size) ** 2
    return texel, float(1.0 / integral)


def paint_lut(base_rgb: tuple[float, float, float], size: int = 64, *, flop: float = 0.35,
              face_lift: float = 0.25) -> np.ndarray:
    """The metallic paint's base-colour lookup, indexed by (N.L, N.H).

    A stand-in for a goniometric measurement: the colour is brightest and most saturated
    near the specular direction ("face", N.H -> 1) and darker towards the "flop" (N.H -> 0),
    which is how effect paints look; N.L falloff is included.

    Args:
        base_rgb: linear RGB of the paint, each in [0, 1].
        size: texels per side.
        flop: the colour's brightness at N.H = 0 relative to N.H = 1, (0, 1].
        face_lift: extra brightness towards the face, >= 0.

    Returns:
        (size, size, 3) float64 linear RGB in [0, 1]: row = N.H, col = N.L, both sampled
        at texel centres (i + 0.5) / size.
    """
    base = np.clip(np.asarray(base_rgb, dtype=np.float64).reshape(3), 0.0, 1.0)
    c = (np.arange(size) + 0.5) / size
    n_dot_l = c[None, :, None]
    n_dot_h = c[:, None, None]
    # A smooth ramp in N.H: squared, so the face lift is concentrated near the highlight.
    gonio = flop + (1.0 - flop) * n_dot_h ** 2 + face_lift * n_dot_h ** 8
    return np.clip(base[None, None, :] * gonio * n_dot_l, 0.0, 1.0)


def flake_normals(size: int = 256, coverage: float = 0.3, spread_deg: float = 25.0,
                  seed: int = 0) -> np.ndarray:
    """Tangent-space normals of mica flakes: each flake texel tilted at random.

    Args:
        size: texels per side; the map tiles seamlessly (texels are independent).
        coverage: fraction of texels that are flakes, [0, 1]; the rest point straight up.
        spread_deg: flakes' tilt is uniform in direction and half-normal in angle with
            this standard deviation, degrees.
        seed: the random generator's seed.

    Returns:
        (size, size, 3) float64 unit vectors (x along T, y along B, z along N), z > 0.
    """
    rng = np.random.default_rng(seed)
    tilt = np.abs(rng.normal(0.0, math.radians(spread_deg), (size, size)))
    tilt = np.minimum(tilt, math.radians(80.0))  # a flake lying on its edge is invisible
    azimuth = rng.uniform(0.0, 2.0 * math.pi, (size, size))
    is_flake = rng.uniform(0.0, 1.0, (size, size)) < coverage
    tilt = np.where(is_flake, tilt, 0.0)
    return np.stack([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth),
                     np.cos(tilt)], axis=-1)


def orange_peel_normals(size: int = 128, amplitude_deg: float = 1.5, waves: int = 6,
                        seed: int = 1) -> np.ndarray:
    """Tangent-space normals of a clear coat's orange peel: a smooth random height field.

    The height is a sum of sinusoids with integer wave numbers (up to `waves` per tile),
    so the map tiles seamlessly, and the normals come from its exact derivatives.

    Args:
        size: texels per side.
        amplitude_deg: the RMS tilt of the coat's normal, degrees.
        waves: highest wave number per tile side.
        seed: the random generator's seed.

    Returns:
        (size, size, 3) float64 unit vectors (x along T, y along B, z along N).
    """
    rng = np.random.default_rng(seed)
    c = (np.arange(size) + 0.5) / size * 2.0 * math.pi
    x, y = np.meshgrid(c, c)
    dhx = np.zeros((size, size))
    dhy = np.zeros((size, size))
    for kx in range(-waves, waves + 1):
        for ky in range(0, waves + 1):
            if (kx, ky) == (0, 0) or (ky == 0 and kx < 0):
                continue  # (kx, ky) and (-kx, -ky) are one wave
            k = math.hypot(kx, ky)
            amp = rng.normal() / k ** 2  # redder than white noise: a smooth, lumpy coat
            phase = rng.uniform(0.0, 2.0 * math.pi)
            s = -amp * np.sin(kx * x + ky * y + phase)
            dhx += kx * s
            dhy += ky * s
    rms = math.sqrt(float((dhx ** 2 + dhy ** 2).mean())) or 1.0
    slope = math.tan(math.radians(amplitude_deg)) / rms
    n = np.stack([-dhx * slope, -dhy * slope, np.ones((size, size))], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _slopes_to_normals(dhx: np.ndarray, dhy: np.ndarray, amplitude_deg: float) -> np.ndarray:
    """Unit normals (x along T, y along B, z along N) of a height field with slopes
    (dhx, dhy) (any common scale), the slopes rescaled so that the RMS tilt's tangent is
    tan(amplitude_deg)."""
    rms = math.sqrt(float((dhx ** 2 + dhy ** 2).mean())) or 1.0
    slope = math.tan(math.radians(amplitude_deg)) / rms
    n = np.stack([-dhx * slope, -dhy * slope, np.ones(dhx.shape)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def leather_grain_normals(size: int = 256, cells: int = 8, amplitude_deg: float = 14.0,
                          groove: float = 0.12, seed: int = 2) -> np.ndarray:
    """Tangent-space normals of a pebbled leather grain: cellular (Worley) noise.

    One feature point per cell of a `cells` x `cells` grid, jittered at random inside its
    cell; F1, F2 are a texel's distances (in cell widths) to the nearest and the second
    nearest point, the distances taken across the tile's edges (a 5 x 5 neighbourhood of
    cells, modulo the grid), so the map tiles seamlessly. e = F2 - F1 is 0 on the border
    between two cells and grows towards a cell's point; the height is a rounded pebble
    h = c (1 - exp(-e / groove)), c a random height per cell in [0.7, 1.3]: flat-topped
    pebbles with steep-walled grooves between them, as on embossed upholstery leather.
    The normals come from the exact gradient, grad e = unit(p - q2) - unit(p - q1) (h is
    continuous across the borders, where e = 0).

    Args:
        size: texels per side.
        cells: pebbles per tile side.
        amplitude_deg: the RMS tilt of the normals, degrees.
        groove: the grooves' width, in cell widths.
        seed: the random generator's seed.

    Returns:
        (size, size, 3) float64 unit vectors (x along T, y along B, z along N), z > 0.
    """
    assert size >= 8 and cells >= 1 and groove > 0, (size, cells, groove)
    rng = np.random.default_rng(seed)
    jitter = rng.uniform(0.0, 1.0, (cells, cells, 2))  # (row, col) -> (x, y) in the cell
    height = rng.uniform(0.7, 1.3, (cells, cells))
    c = (np.arange(size) + 0.5) / size * cells      # texel centres in cell units
    x, y = np.meshgrid(c, c)                          # x along a row (col), y down the rows
    cx, cy = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    best = [np.full((size, size), np.inf), np.full((size, size), np.inf)]  # F1, F2
    vec = [np.zeros((size, size, 2)), np.zeros((size, size, 2))]          # p - q1, p - q2
    near = np.zeros((size, size), np.int64)                              # nearest cell id
    for dy in range(-2, 3):
        for dx in range(-2, 3):
            gx, gy = cx + dx, cy + dy
            jx, jy = np.mod(gx, cells), np.mod(gy, cells)
            d = np.stack([x - (gx + jitter[jy, jx, 0]), y - (gy + jitter[jy, jx, 1])], axis=-1)
            dist = np.linalg.norm(d, axis=-1)
            first = dist < best[0]
            second = ~first & (dist < best[1])
            best[1] = np.where(first, best[0], np.where(second, dist, best[1]))
            vec[1] = np.where(first[..., None], vec[0], np.where(second[..., None], d, vec[1]))
            best[0] = np.where(first, dist, best[0])
            vec[0] = np.where(first[..., None], d, vec[0])
            near = np.where(first, jy * cells + jx, near)
    e = best[1] - best[0]
    grad_e = vec[1] / best[1][..., None] - vec[0] / np.maximum(best[0], 1e-12)[..., None]
    dh = (height.reshape(-1)[near] * np.exp(-e / groove) / groove)[..., None] * grad_e
    return _slopes_to_normals(dh[..., 0], dh[..., 1], amplitude_deg)


def weave_normals(size: int = 128, threads: int = 8, amplitude_deg: float = 22.0,
                  undulation: float = 0.5) -> np.ndarray:
    """Tangent-space normals of a plain weave: warp threads along B, weft threads along T,
    each passing over one thread of the other and under the next.

    In thread units (u, v) = (x, y) * threads, the thread of column i = floor(u) and of
    row j = floor(v), across-thread offsets fu = frac(u) - 1/2, fv = frac(v) - 1/2:
        warp  h_w = cos(pi fu) + undulation * sin(pi (v - i))
        weft  h_f = cos(pi fv) - undulation * sin(pi (u - j))
    and the surface is the upper of the two, h = max(h_w, h_f): at a crossing (i + 1/2,
    j + 1/2) the warp lies on top where i + j is even, the weft where it is odd. Both are
    periodic over 2 threads, so `threads` must be even for the map to tile. The normals come
    from the exact gradient of the thread on top (creases where the threads cross over).

    Args:
        size: texels per side (a multiple of `threads` puts texel rows on the threads alike).
        threads: threads per tile side, even.
        amplitude_deg: the RMS tilt of the normals, degrees.
        undulation: the over-under wave's height relative to the thread's own crown.

    Returns:
        (size, size, 3) float64 unit vectors (x along T, y along B, z along N), z > 0.
    """
    assert size >= 8 and threads >= 2 and threads % 2 == 0, (size, threads)
    c = (np.arange(size) + 0.5) / size * threads
    u, v = np.meshgrid(c, c)
    i, j = np.floor(u), np.floor(v)
    fu, fv = u - i - 0.5, v - j - 0.5
    hw = np.cos(math.pi * fu) + undulation * np.sin(math.pi * (v - i))
    hf = np.cos(math.pi * fv) - undulation * np.sin(math.pi * (u - j))
    warp = hw >= hf
    dhx = np.where(warp, -math.pi * np.sin(math.pi * fu), -undulation * math.pi * np.cos(math.pi * (u - j)))
    dhy = np.where(warp, undulation * math.pi * np.cos(math.pi * (v - i)), -math.pi * np.sin(math.pi * fv))
    return _slopes_to_normals(dhx, dhy, amplitude_deg)


def normals_to_rgb8(normals: np.ndarray) -> np.ndarray:
    """glTF normal-map encoding: (size, size, 3) unit vectors -> uint8, c = (n + 1) / 2."""
    return np.clip(np.rint((np.asarray(normals) + 1.0) * 127.5), 0, 255).astype(np.uint8)


def linear_to_srgb8(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) linear RGB in [0, 1] -> sRGB-encoded uint8."""
    c = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, 1.0)
    s = np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)
    return np.clip(np.rint(s * 255.0), 0, 255).astype(np.uint8)


def encode_png(image: np.ndarray, bits: int = 8) -> bytes:
    """PNG bytes of an image (no colour management chunks: the consumer knows the space).

    Args:
        image: (h, w) grey or (h, w, 3) RGB; uint8 is written as is, floats in [0, 1] are
            quantised to `bits`.
        bits: 8, or 16 for greyscale only (the NDF needs the dynamic range).
    """
    from PIL import Image  # imported here: only materials with textures need Pillow

    a = np.asarray(image)
    if a.dtype != np.uint8:
        top = 65535 if bits == 16 else 255
        a = np.clip(np.rint(np.clip(a, 0.0, 1.0) * top), 0, top)
        a = a.astype(np.uint16 if bits == 16 else np.uint8)
    if a.dtype == np.uint16:
        assert a.ndim == 2, "16-bit PNG is written for greyscale only"
    # Pillow picks the mode from the dtype and shape: I;16, L or RGB.
    img = Image.fromarray(np.ascontiguousarray(a.astype("<u2") if a.dtype == np.uint16 else a))
    out = io.BytesIO()
    # Fixed settings: the same pixels give the same bytes, so GLBs are reproducible.
    img.save(out, format="PNG", compress_level=9, optimize=False)
    return out.getvalue()


def decode_png(data: bytes) -> np.ndarray:
    """Pixels of PNG (or any Pillow-readable) bytes as float64 in [0, 1]: (h, w) grey or
    (h, w, c) colour, 16-bit images scaled by 65535."""
    from PIL import Image

    img = Image.open(io.BytesIO(data))
    img.load()
    if img.mode in ("I;16", "I;16B", "I;16L", "I"):
        return np.asarray(img, dtype=np.float64) / 65535.0
    if img.mode not in ("L", "RGB", "RGBA"):
        img = img.convert("RGBA" if "A" in img.mode else "RGB")
    return np.asarray(img, dtype=np.float64) / 255.0
