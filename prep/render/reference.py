"""numpy reference of prep's two study shaders and of the tone map, term by term as brdf.glsl.

In:  per-pixel geometry as arrays of shape (n, 3) (float64; world space; positions in m),
     glTF TANGENT (n, 4), TEXCOORD_0 (n, 2), the material parameters (as
     `prep.render.scene.Material`), the lights (`prep.render.lights.Light`), and the eye.
     Textures are the float arrays the renderer uploads (row 0 = t = 0, linear).
Out: linear radiance (n, 3) float64; `tonemap` turns it into display values in [0, 1].
Units: radiance in the lights' units; lengths in metres.

The functions carry the names and the order of brdf.glsl / surface.glsl / ndf.frag /
paint.frag so the two read side by side; every clamp is the same constant. Texture look-ups
are bilinear at texel centres, as OpenGL's GL_LINEAR (clamp-to-edge for the look-up tables,
repeat for the normal maps); the environment map is not sampled here (callers pass the
environment radiance along each reflection vector, e.g. a constant environment).
"""

from __future__ import annotations

import numpy as np

PI = 3.14159265358979
MIN_NOV = 1e-4
MIN_VOH = 1e-4
MIN_POW_BASE = 1e-8
MIN_LEN2 = 1e-20


def _dot(a, b):
    return np.einsum("ij,ij->i", a, b)


def safe_normalize(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """(n, 3) unit vectors along v, `fallback` (n, 3) where |v|^2 <= MIN_LEN2."""
    len2 = _dot(v, v)
    ok = len2 > MIN_LEN2
    out = np.array(np.broadcast_to(fallback, v.shape), dtype=np.float64)
    out[ok] = v[ok] / np.sqrt(len2[ok])[:, None]
    return out


def sample_bilinear(image: np.ndarray, st: np.ndarray, *, wrap: str) -> np.ndarray:
    """GL_LINEAR look-up of `image` (h, w) or (h, w, c) at st (n, 2) in [0, 1] texture units.

    Row 0 is t = 0 (glTF's first image row, uploaded as is). `wrap` "clamp" (clamp-to-edge)
    or "repeat". Returns (n,) or (n, c).
    """
    img = np.asarray(image, dtype=np.float64)
    h, w = img.shape[:2]
    x = st[:, 0] * w - 0.5
    y = st[:, 1] * h - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)

    def idx(i, n):
        return np.mod(i, n) if wrap == "repeat" else np.clip(i, 0, n - 1)

    xa, xb, ya, yb = idx(x0, w), idx(x0 + 1, w), idx(y0, h), idx(y0 + 1, h)
    if img.ndim == 3:
        fx = fx[:, None]
        fy = fy[:, None]
    top = img[ya, xa] * (1 - fx) + img[ya, xb] * fx
    bottom = img[yb, xa] * (1 - fx) + img[yb, xb] * fx
    return top * (1 - fy) + bottom * fy


# --- brdf.glsl -----------------------------------------------------------------------------

def pow5(x):
    x2 = x * x
    return x2 * x2 * x


def F_schlick(f0, cos_theta):
    """Schlick: f0 + (1 - f0)(1 - cos)^5, cos clamped to [0, 1]. f0 scalar -> (n,), (3,) -> (n, 3)."""
    f0 = np.asarray(f0, dtype=np.float64)
    k = pow5(1.0 - np.clip(cos_theta, 0.0, 1.0))
    if f0.ndim == 0:
        return f0 + (1.0 - f0) * k
    return f0[None, :] + (1.0 - f0)[None, :] * k[:, None]


def G_vGroove(NoH, NoV, NoL, VoH):
    """min(1, 2 (N.H)(N.V)/(V.H), 2 (N.H)(N.L)/(V.H))."""
    return np.minimum(1.0, 2.0 * NoH * np.minimum(NoV, NoL) / VoH)


def D_ndfTexture(ndf, scale, HoT, HoB, NoH):
    """scale * texel((H.T + 1)/2, (H.B + 1)/2); 0 where N.H <= 0."""
    st = np.stack([HoT, HoB], axis=1) * 0.5 + 0.5
    d = scale * sample_bilinear(ndf, st, wrap="clamp")
    return np.where(NoH > 0.0, d, 0.0)


def ndfSpecular(ks, f0, Li, D, NoH, NoV, NoL, VoH):
    G = G_vGroove(np.maximum(NoH, 0.0), NoV, NoL, VoH)
    return np.asarray(ks) * Li * (G * D / (PI * NoV))[:, None] * F_schlick(np.asarray(f0), VoH)


def paintBase(lut, NoL, NoH):
    st = np.stack([np.clip(NoL, 0, 1), np.clip(NoH, 0, 1)], axis=1)
    return sample_bilinear(lut, st, wrap="clamp")


def blinnSpecular(color, NoH, exponent):
    return np.asarray(color)[None, :] * np.power(np.clip(NoH, MIN_POW_BASE, 1.0), exponent)[:, None]


def flakeSpecular(color, NfoH, exponent, fade):
    return np.asarray(color)[None, :] * (np.power(np.clip(NfoH, MIN_POW_BASE, 1.0), exponent) * fade)[:, None]


def flakeFade(d, start, end):
    t = np.clip((d - start) / (end - start), 0.0, 1.0)
    return 1.0 - t * t * (3.0 - 2.0 * t)


def reflect(i, n):
    """GLSL reflect(I, N) = I - 2 (N.I) N, (n, 3)."""
    return i - 2.0 * _dot(n, i)[:, None] * n


# --- surface.glsl --------------------------------------------------------------------------

def tangent_frame(N, tangent):
    """(T, B) as surface.glsl: Gram-Schmidt, the study's fixed-axis fallback, B = N x T * w."""
    t = tangent[:, :3]
    tt = t - N * _dot(N, t)[:, None]
    bad = _dot(tt, tt) < 1e-12
    axis = np.where((np.abs(N[:, 1]) < 0.999)[:, None], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    alt = axis - N * _dot(N, axis)[:, None]
    tt = np.where(bad[:, None], alt, tt)
    T = tt / np.linalg.norm(tt, axis=1, keepdims=True)
    w = np.where(tangent[:, 3] < 0.0, -1.0, 1.0)
    B = np.cross(N, T) * w[:, None]
    return T, B


def surface(position, normal, tangent, eye, front_facing=None, double_sided=False):
    """Shading frame as surface.glsl's surface(): (P, N, T, B, V), each (n, 3).

    `normal` is the raw interpolated normal; a zero one falls back to +Z here (the shader
    uses the screen-space face normal, which needs derivatives the reference lacks)."""
    P = np.asarray(position, dtype=np.float64)
    N = safe_normalize(np.asarray(normal, dtype=np.float64), np.array([0.0, 0.0, 1.0]))
    if double_sided and front_facing is not None:
        N = np.where(np.asarray(front_facing)[:, None] < 0, -N, N)
    V = safe_normalize(np.asarray(eye, dtype=np.float64)[None, :] - P, N)
    T, B = tangent_frame(N, np.asarray(tangent, dtype=np.float64))
    return P, N, T, B, V


def light_at(light, P):
    """(L (n, 3), Li (n, 3), ok (n,)) for one light, as surface.glsl's lightAt()."""
    rad = np.asarray(light.radiance, dtype=np.float64)
    if light.kind == "directional":
        L = np.broadcast_to(light.direction_to_light(), P.shape).astype(np.float64)
        return L, np.broadcast_to(rad, P.shape), np.ones(len(P), bool)
    d = np.asarray(light.position, dtype=np.float64)[None, :] - P
    d2 = _dot(d, d)
    ok = d2 >= 1e-12
    d2s = np.where(ok, d2, 1.0)
    return d / np.sqrt(d2s)[:, None], rad[None, :] / d2s[:, None], ok


def perturb_normal(N, T, B, nmap, uv, scale):
    n = sample_bilinear(nmap, uv, wrap="repeat") * 2.0 - 1.0
    n[:, :2] *= scale
    return safe_normalize(T * n[:, :1] + B * n[:, 1:2] + N * n[:, 2:3], N)


# --- ndf.frag ------------------------------------------------------------------------------

def shade_ndf(material, lights, P, N, T, B, V):
    """Linear radiance (n, 3) of the NDF shader; `material.ndf` the (h, w) texel array."""
    NoV = np.maximum(_dot(N, V), MIN_NOV)
    Lo = np.tile(np.asarray(material.ambient, dtype=np.float64), (len(P), 1))
    for light in lights:
        L, Li, ok = light_at(light, P)
        NoL = _dot(N, L)
        lit = ok & (NoL > 0.0)
        Lo += np.where(lit[:, None], np.asarray(material.diffuse) / PI * Li * NoL[:, None], 0.0)
        h = L + V
        lit &= _dot(h, h) >= 1e-12
        H = safe_normalize(h, N)
        NoH = _dot(N, H)
        VoH = np.clip(_dot(V, H), MIN_VOH, 1.0)
        D = D_ndfTexture(material.ndf, material.ndf_scale, _dot(H, T), _dot(H, B), NoH)
        spec = ndfSpecular(material.specular, material.f0, Li, D, NoH, NoV, NoL, VoH)
        Lo += np.where(lit[:, None], spec, 0.0)
    return Lo


# --- paint.frag ----------------------------------------------------------------------------

def shade_paint(material, lights, P, N, T, B, V, uv, eye, env_radiance, vertex_color=None):
    """Linear radiance (n, 3) of the paint shader.

    env_radiance: callable mapping reflection directions (n, 3) to radiance (n, 3) (the
    renderer's cube map, before environmentScale)."""
    m = material
    Nc = perturb_normal(N, T, B, m.peel_map, uv * m.peel_tiling, m.peel_scale) if m.peel_map is not None else N
    Nf = perturb_normal(N, T, B, m.flake_map, uv * m.flake_tiling, m.flake_scale) if m.flake_map is not None else N
    d = np.linalg.norm(np.asarray(eye)[None, :] - P, axis=1)
    fade = flakeFade(d, m.flake_fade_start, m.flake_fade_end)
    F = F_schlick(m.clearcoat_f0, _dot(Nc, V))
    total = np.zeros_like(P)
    for light in lights:
        L, Li, ok = light_at(light, P)
        NoL = _dot(N, L)
        h = L + V
        lit = ok & (NoL > 0.0) & (_dot(h, h) >= 1e-12)
        H = safe_normalize(h, N)
        NoH = _dot(N, H)
        if m.base_lut is not None:
            base = paintBase(m.base_lut, NoL, NoH)
        elif vertex_color is not None:
            base = np.asarray(vertex_color)[:, :3] * NoL[:, None]
        else:
            base = np.asarray(m.base_color)[None, :] * NoL[:, None]
        c = base + blinnSpecular(m.specular_color, NoH, m.specular_exponent)
        flake = flakeSpecular(m.flake_color, _dot(Nf, H), m.flake_exponent, fade)
        c = c + np.where((_dot(Nf, L) > 0.0)[:, None], flake, 0.0)
        total += np.where(lit[:, None], c * Li, 0.0)
    R = reflect(-V, Nc)
    return (1.0 - F)[:, None] * total + F[:, None] * m.env_scale * env_radiance(R)


# --- tonemap.frag --------------------------------------------------------------------------

def aces_fit(x):
    """Narkowicz 2015 ACES fit, clamped to [0, 1]."""
    return np.clip(x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14), 0.0, 1.0)


def srgb_encode(c):
    c = np.asarray(c, dtype=np.float64)
    return np.where(c < 0.0031308, 12.92 * c, 1.055 * np.power(np.maximum(c, 0.0), 1 / 2.4) - 0.055)


def tonemap(radiance, exposure=1.0):
    """Linear radiance (..., 3) -> display-encoded values in [0, 1], as tonemap.frag."""
    return srgb_encode(aces_fit(np.maximum(radiance, 0.0) * exposure))
