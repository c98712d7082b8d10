"""numpy reference of prep's two study shaders and of the tone map, term by term as brdf.glsl.

In:  per-pixel geometry as arrays of shape (n, 3) (float64; world space; positions in m),
     glTF TANGENT (n, 4), TEXCOORD_0 (n, 2), the material parameters (as
     `prep.render.scene.Material`), the lights (`prep.render.lights.Light`), and the eye.
     Textures are the float arrays the renderer uploads (row 0 = t = 0, linear).
Out: linear radiance (n, 3) float64; `tonemap` turns it into display values in [0, 1].
Units: radiance in the lights' units; lengths in metres.

The functions carry the names and the order of brdf.glsl / surface.glsl / ndf.frag /
paint.frag (and, in a section of its own, cloth.frag) so the two read side by side; every
clamp is the same constant. Texture look-ups are bilinear at texel centres, as OpenGL's
GL_LINEAR (clamp-to-edge for the look-up tables, repeat for the normal maps); the
environment map is not sampled here (callers pass the environment radiance along each
reflection vector, e.g. a constant environment).

Shadows: the renderer multiplies the shadow-casting light's L_i by its visibility from the
shadow map (shadow.glsl, in lightloop.glsl's loop, after the N.L > 0 test). Here the visibility
is an input (`visibility=`, one entry per light, see `light_visibility`): the shading with a
given visibility is the reference; tests compute the visibility itself from the geometry.

The shader library (chrome, glass, lamp) follows at the end, in sections named after
library.glsl / chrome.frag / glass.frag / lamp.frag, same names and order as the GLSL. The
glass shader's two blend sources and the blend itself (`glass_blend`) are here too, and the
tone map's composite over the background (`tonemap_over_background`) that glass over the empty
background goes through.
"""

from __future__ import annotations

import functools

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


def light_visibility(visibility, k: int, n: int) -> np.ndarray:
    """(n, 1) the visibility of light k for n pixels: `visibility` None (every light
    unoccluded: 1) or a sequence with one entry per light, each a scalar or an (n,) array in
    [0, 1] (None: 1); it multiplies the light's L_i, as lightloop.glsl does."""
    v = 1.0 if visibility is None or visibility[k] is None else visibility[k]
    return np.broadcast_to(np.asarray(v, dtype=np.float64), (n,))[:, None]


def perturb_normal(N, T, B, nmap, uv, scale):
    n = sample_bilinear(nmap, uv, wrap="repeat") * 2.0 - 1.0
    n[:, :2] *= scale
    return safe_normalize(T * n[:, :1] + B * n[:, 1:2] + N * n[:, 2:3], N)


# --- ndf.frag ------------------------------------------------------------------------------

def shade_ndf(material, lights, P, N, T, B, V, visibility=None):
    """Linear radiance (n, 3) of the NDF shader; `material.ndf` the (h, w) texel array;
    visibility: per light, see `light_visibility`."""
    NoV = np.maximum(_dot(N, V), MIN_NOV)
    Lo = np.tile(np.asarray(material.ambient, dtype=np.float64), (len(P), 1))
    for k, light in enumerate(lights):
        L, Li, ok = light_at(light, P)
        Li = Li * light_visibility(visibility, k, len(P))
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

def shade_paint(material, lights, P, N, T, B, V, uv, eye, env_radiance, vertex_color=None, visibility=None):
    """Linear radiance (n, 3) of the paint shader; visibility: per light, see
    `light_visibility`.

    env_radiance: callable mapping reflection directions (n, 3) to radiance (n, 3) (the
    renderer's cube map, before environmentScale)."""
    m = material
    Nc = perturb_normal(N, T, B, m.peel_map, uv * m.peel_tiling, m.peel_scale) if m.peel_map is not None else N
    Nf = perturb_normal(N, T, B, m.flake_map, uv * m.flake_tiling, m.flake_scale) if m.flake_map is not None else N
    d = np.linalg.norm(np.asarray(eye)[None, :] - P, axis=1)
    fade = flakeFade(d, m.flake_fade_start, m.flake_fade_end)
    F = F_schlick(m.clearcoat_f0, _dot(Nc, V))
    total = np.zeros_like(P)
    for k, light in enumerate(lights):
        L, Li, ok = light_at(light, P)
        Li = Li * light_visibility(visibility, k, len(P))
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


# --- cloth.frag ----------------------------------------------------------------------------

CLOTH_F0 = 0.04          # Schlick f0 of the cloth's dielectric base (ior 1.5)
MIN_ROUGHNESS = 0.03     # as pbr.frag: alpha -> 0 makes D_ggx a delta
MIN_SHEEN_ALPHA = 1e-3   # the Charlie exponent 1/a stays <= 1000
SHEEN_LUT_SIZE = 32      # the sheen albedo table's texels per side


# D_ggx and V_smithGGXCorrelated: the library's (below), as cloth.frag includes library.glsl.


def D_charlie(NoH, a):
    """Charlie sheen (Estevez & Kulla 2017): (2 + 1/a) sin(theta_h)^(1/a) / (2 pi), with
    sin^2 = 1 - (N.H)^2 clamped to [MIN_POW_BASE, 1] and raised to 1 / (2a)."""
    sin2 = np.clip(1.0 - NoH * NoH, MIN_POW_BASE, 1.0)
    return (2.0 + 1.0 / a) * np.power(sin2, 0.5 / a) / (2.0 * PI)


def V_neubelt(NoV, NoL):
    """Neubelt & Pettineo 2013: 1 / (4 (N.L + N.V - (N.L)(N.V))); N.L > 0, N.V >= MIN_NOV."""
    return 1.0 / (4.0 * (NoL + NoV - NoL * NoV))


def sheenAlpha(roughness):
    """The Charlie lobe's a = sheenRoughness^2 (roughness clamped to [0, 1]), >= MIN_SHEEN_ALPHA."""
    r = min(max(float(roughness), 0.0), 1.0)
    return max(r * r, MIN_SHEEN_ALPHA)


@functools.lru_cache(maxsize=4)
def sheen_albedo_table(size: int = SHEEN_LUT_SIZE, n_theta: int = 128, n_phi: int = 64) -> np.ndarray:
    """(size, size) float32: the sheen lobe's directional albedo
        E(mu, r) = integral over the hemisphere of D_charlie(N.H; a(r)) V_neubelt(mu, N.L) (N.L) dw_L
    for a unit sheen colour, mu = N.V; column j holds mu = (j + 0.5) / size, row i the sheen
    roughness r = (i + 0.5) / size (texel centres: the renderer samples it bilinearly,
    clamp to edge, at (N.V, r)). KHR_materials_sheen's albedo scaling of the base layer is
    1 - max(sheenColor) E. Midpoint rule in cos(theta_L) (n_theta steps: dw = dcos dphi) and
    in phi over [0, pi] (n_phi steps, doubled: the lobe is symmetric about the plane of N, V).
    Read-only, computed once per size."""
    mu = (np.arange(size) + 0.5) / size
    cl = (np.arange(n_theta) + 0.5) / n_theta
    ph = (np.arange(n_phi) + 0.5) / n_phi * PI
    sv, sl = np.sqrt(1.0 - mu * mu), np.sqrt(1.0 - cl * cl)
    # L.V and N.H for every (mu, cos theta_L, phi): H = (L + V) / |L + V|, |L + V|^2 = 2 + 2 L.V.
    LoV = sv[:, None, None] * sl[None, :, None] * np.cos(ph)[None, None, :] + mu[:, None, None] * cl[None, :, None]
    NoH = (mu[:, None, None] + cl[None, :, None]) / np.sqrt(np.maximum(2.0 + 2.0 * LoV, 1e-300))
    vis_cos = V_neubelt(mu[:, None, None], cl[None, :, None]) * cl[None, :, None]
    weight = (1.0 / n_theta) * (PI / n_phi) * 2.0
    table = np.empty((size, size))
    for i in range(size):
        a = sheenAlpha((i + 0.5) / size)
        table[i] = (D_charlie(NoH, a) * vis_cos).sum(axis=(1, 2)) * weight
    out = table.astype(np.float32)
    out.flags.writeable = False
    return out


def sheenAlbedo(lut, NoX, roughness):
    """E(N.X, sheenRoughness) from the table, bilinear, clamp to edge (textureLod 0)."""
    st = np.stack([np.asarray(NoX, dtype=np.float64), np.full(len(NoX), float(roughness))], axis=1)
    return sample_bilinear(lut, st, wrap="clamp")


def shade_cloth(material, lights, P, N, T, B, V, uv, env_radiance, visibility=None):
    """Linear radiance (n, 3) of the cloth shader (leather, fabric).

    env_radiance: callable mapping directions (n, 3) to radiance (n, 3); the shader reads the
    cube's lowest mip along N (its diffuse and sheen terms) and the mip of the roughness along
    R, which for a constant environment (the tests') are all that constant. visibility: per
    light, see `light_visibility`."""
    m = material
    if m.normal_map is not None:
        N = perturb_normal(N, T, B, m.normal_map, uv * np.asarray(m.normal_tiling, dtype=np.float64)[None, :],
                           m.normal_scale)
    base = np.asarray(m.base_color_factor, dtype=np.float64)[:3]
    rough = min(max(float(m.roughness), MIN_ROUGHNESS), 1.0)
    a = rough * rough
    a_s = sheenAlpha(m.sheen_roughness)
    sheen = np.asarray(m.sheen_color, dtype=np.float64)
    sheen_max = float(sheen.max())
    lut = sheen_albedo_table()
    NoV = np.maximum(_dot(N, V), MIN_NOV)
    Ev = sheenAlbedo(lut, NoV, m.sheen_roughness)
    Lo = np.zeros_like(P)
    for k, light in enumerate(lights):
        L, Li, ok = light_at(light, P)
        if visibility is not None:
            Li = Li * light_visibility(visibility, k, len(P))
        NoL = _dot(N, L)
        lit = ok & (NoL > 0.0)
        NoL = np.where(lit, NoL, 1.0)  # the unlit pixels' terms are dropped below
        h = L + V
        has_h = _dot(h, h) >= 1e-12
        H = safe_normalize(h, N)
        NoH = np.maximum(_dot(N, H), 0.0)
        VoH = np.clip(_dot(V, H), MIN_VOH, 1.0)
        El = sheenAlbedo(lut, NoL, m.sheen_roughness)
        scale = np.maximum(np.minimum(1.0 - sheen_max * Ev, 1.0 - sheen_max * El), 0.0)
        fd = base[None, :] / PI
        NxH = np.cross(N, H)
        fs = D_ggx(NoH, _dot(NxH, NxH), a) * V_smithGGXCorrelated(NoV, NoL, a) * F_schlick(CLOTH_F0, VoH)
        f_sheen = sheen[None, :] * (D_charlie(NoH, a_s) * V_neubelt(NoV, NoL))[:, None]
        c = np.where(has_h[:, None], scale[:, None] * (fd + fs[:, None]) + f_sheen, scale[:, None] * fd)
        Lo += np.where(lit[:, None], c * Li * NoL[:, None], 0.0)
    R = reflect(-V, N)
    avg = env_radiance(N)
    s_v = np.maximum(1.0 - sheen_max * Ev, 0.0)
    env_base = base[None, :] * avg + F_schlick(CLOTH_F0, NoV)[:, None] * env_radiance(R)
    return Lo + s_v[:, None] * env_base + sheen[None, :] * Ev[:, None] * avg


# --- library.glsl --------------------------------------------------------------------------

def ggxRoughness(roughness):
    """Roughness clamped to [0.03, 1]; GGX alpha is its square."""
    return float(np.clip(roughness, 0.03, 1.0))


def D_ggx(NoH, NxH2, a):
    """Isotropic GGX, a^2 / (pi ((N.H)^2 a^2 + |N x H|^2)^2)."""
    a2 = a * a
    d = NoH * NoH * a2 + NxH2
    return a2 / (PI * d * d)


def V_smithGGXCorrelated(NoV, NoL, a):
    """Height-correlated Smith visibility, 1 / (4 N.V N.L) included."""
    a2 = a * a
    gv = NoL * np.sqrt(NoV * NoV * (1.0 - a2) + a2)
    gl = NoV * np.sqrt(NoL * NoL * (1.0 - a2) + a2)
    return 0.5 / np.maximum(gv + gl, 1e-8)


def ggxLobe(f0, N, V, H, Li, NoL, NoV, a):
    """(n, 3) D V F_schlick(f0, V.H) L_i (N.L); f0 (3,)."""
    NoH = np.clip(_dot(N, H), 0.0, 1.0)
    NxH = np.cross(N, H)
    VoH = np.clip(_dot(V, H), MIN_VOH, 1.0)
    g = D_ggx(NoH, _dot(NxH, NxH), a) * V_smithGGXCorrelated(NoV, NoL, a) * NoL
    return g[:, None] * F_schlick(np.asarray(f0, dtype=np.float64), VoH) * Li


def f0FromIor(ior):
    r = (ior - 1.0) / (ior + 1.0)
    return r * r


def refract(i, n, eta):
    """GLSL refract(I, N, eta), (n, 3): zero where k = 1 - eta^2 (1 - (N.I)^2) < 0."""
    d = _dot(n, i)
    k = 1.0 - eta * eta * (1.0 - d * d)
    t = eta * i - (eta * d + np.sqrt(np.maximum(k, 0.0)))[:, None] * n
    return np.where((k < 0.0)[:, None], 0.0, t)


def refractedDirection(N, V, ior):
    t = refract(-V, N, 1.0 / ior)
    return np.where((_dot(t, t) > 1e-12)[:, None], t, reflect(-V, N))


def _library_lights(lights, P, N, V, visibility):
    """lightloop.glsl for the library shaders: per light (Li (n, 3), NoL (n,), lit (n,): a
    direction and N.L > 0, hasH (n,), H (n, 3))."""
    for k, light in enumerate(lights):
        L, Li, ok = light_at(light, P)
        Li = Li * light_visibility(visibility, k, len(P))
        NoL = _dot(N, L)
        h = L + V
        yield Li, NoL, ok & (NoL > 0.0), _dot(h, h) >= 1e-12, safe_normalize(h, N)


def _base_color(m, uv):
    """(n, 4) baseColorFactor times the base texture at uv (repeat, bilinear) where there is one."""
    base = np.asarray(m.base_color_factor, dtype=np.float64)[None, :]
    if m.base_tex is not None:
        return base * sample_bilinear(m.base_tex, uv, wrap="repeat")
    return np.repeat(base, len(uv), axis=0)


# --- chrome.frag ---------------------------------------------------------------------------

def chromeReflection(f0, N, V, scale, env_radiance):
    return F_schlick(np.asarray(f0, dtype=np.float64), _dot(N, V)) * scale * env_radiance(reflect(-V, N))


def shade_chrome(material, lights, P, N, T, B, V, env_radiance, visibility=None):
    """Linear radiance (n, 3) of chrome.frag; env_radiance as shade_paint's."""
    m = material
    rough = ggxRoughness(m.roughness)
    a = rough * rough
    f0 = np.asarray(m.base_color_factor[:3], dtype=np.float64)
    NoV = np.maximum(_dot(N, V), MIN_NOV)
    Lo = np.zeros_like(P)
    for Li, NoL, lit, hasH, H in _library_lights(lights, P, N, V, visibility):
        Lo += np.where((lit & hasH)[:, None], ggxLobe(f0, N, V, H, Li, NoL, NoV, a), 0.0)
    return Lo + chromeReflection(f0, N, V, m.env_scale, env_radiance)


# --- glass.frag ----------------------------------------------------------------------------

def glassTransmittance(F, t, tint):
    return ((1.0 - F) * t)[:, None] * tint


def glassOpacity(Tr):
    return np.clip(1.0 - Tr.sum(axis=1) / 3.0, 0.0, 1.0)


def volumeAttenuation(color, thickness, inv_distance):
    return np.power(np.maximum(np.asarray(color, dtype=np.float64), 1e-8), thickness * inv_distance)


def shade_glass(material, lights, P, N, T, B, V, uv, env_radiance, visibility=None):
    """glass.frag's two blend sources: (o_color (n, 4), o_transmit (n, 4)); see
    `glass_blend` for what the framebuffer then holds."""
    m = material
    base = _base_color(m, uv)
    rough = ggxRoughness(m.roughness)
    t = float(np.clip(m.transmission, 0.0, 1.0))
    f0 = f0FromIor(m.ior)
    a = rough * rough
    NoV = np.maximum(_dot(N, V), MIN_NOV)
    F = F_schlick(f0, _dot(N, V))
    diffuse = ((1.0 - F) * (1.0 - t))[:, None] * base[:, :3] / PI
    Lo = np.zeros_like(P)
    for Li, NoL, lit, hasH, H in _library_lights(lights, P, N, V, visibility):
        Lo += np.where(lit[:, None], diffuse * Li * NoL[:, None], 0.0)
        Lo += np.where((lit & hasH)[:, None], ggxLobe(np.full(3, f0), N, V, H, Li, NoL, NoV, a), 0.0)
    Lo += F[:, None] * m.env_scale * env_radiance(reflect(-V, N))
    Lo += diffuse * PI * m.env_scale * env_radiance(N)
    Tr = glassTransmittance(F, t, base[:, :3])
    one = np.ones((len(P), 1))
    if m.thickness > 0.0:
        att = volumeAttenuation(m.attenuation_color, m.thickness, 1.0 / m.attenuation_distance)
        seen = m.env_scale * env_radiance(refractedDirection(N, V, m.ior))
        return np.concatenate([Lo + Tr * att * seen, one], axis=1), np.zeros((len(P), 4))
    A = glassOpacity(Tr)[:, None]
    return np.concatenate([Lo, A], axis=1), np.concatenate([Tr, one - A], axis=1)


def glass_blend(src0, src1, dst):
    """The framebuffer after one glass fragment over `dst` (n, 4): dual-source blending with
    (ONE, SRC1_COLOR) for rgb and (ONE, SRC1_ALPHA) for alpha: src0 + src1 * dst."""
    return src0 + src1 * dst


def tonemap_over_background(linear, background, exposure=1.0):
    """tonemap.frag on a linear pixel (n, 4) (alpha = coverage): (n, 3) display values of the
    radiance over alpha, tone mapped, mixed over `background` (sRGB-encoded rgb) by alpha."""
    a = np.clip(linear[:, 3:4], 0.0, 1.0)
    lin = np.where(a > 0.0, linear[:, :3] / np.where(a > 0.0, a, 1.0), 0.0)
    return np.asarray(background[:3], dtype=np.float64)[None, :] * (1.0 - a) + tonemap(lin, exposure) * a


# --- lamp.frag -----------------------------------------------------------------------------

LAMP_LENS_F0 = 0.04


def lampEmission(factor, strength, texel):
    return np.asarray(factor, dtype=np.float64)[None, :] * strength * texel


def lensReflection(N, V, scale, env_radiance):
    return F_schlick(LAMP_LENS_F0, _dot(N, V))[:, None] * scale * env_radiance(reflect(-V, N))


def shade_lamp(material, lights, P, N, T, B, V, uv, env_radiance, visibility=None):
    """Linear radiance (n, 3) of lamp.frag."""
    m = material
    base = _base_color(m, uv)
    texel = sample_bilinear(m.emissive_tex, uv, wrap="repeat")[:, :3] if m.emissive_tex is not None else 1.0
    Lo = lampEmission(m.emissive, m.emissive_strength, texel * np.ones((len(P), 3))) + lensReflection(
        N, V, m.env_scale, env_radiance)
    for Li, NoL, lit, _, _ in _library_lights(lights, P, N, V, visibility):
        Lo += np.where(lit[:, None], base[:, :3] / PI * Li * NoL[:, None], 0.0)
    return Lo
