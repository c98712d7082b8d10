"""prep.render's shader library on a real OpenGL context (Mesa llvmpipe through EGL here):
chrome, glass and emissive lamps (chrome.frag, glass.frag, lamp.frag, library.glsl,
prep/render/library.py) against their numpy reference (prep/render/reference.py), glass's
transparent pass (composited onto a lamp behind it, panes sorted back to front, over the
empty background, refraction of volume glass, MSAA), numerical stability, the loader's
choice of model, and the lamp preset through prep's writer and the Khronos validator. No
mocks, no stored images: every assertion is on a measured quantity.

Reference comparisons render as tests/test_render.py's do (samples=0, debug geometry,
bilinear filtering, strict uniforms, a constant environment so that every environment
look-up is known at any mip). Where glass covers a pixel the debug attachments hold the
glass surface's inputs (the renderer's geometry-only glass program); what lies behind it
(a lamp plane, a second pane) is flat and at a known place, so the reference intersects the
pixel's ray with it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import assert_valid, read_glb
from test_render import LIGHTS, TOL, _write_glb, compare, look, plane, plane_view, sphere, sweep_non_finite

from prep.render import reference as ref
from prep.render.environment import constant, face_directions
from prep.render.lights import Light
from prep.render.renderer import Renderer, create_context
from prep.render.scene import Material, build_scene, load_gltf

ENV = (0.3, 0.32, 0.35)
BACKGROUND = (0.18, 0.18, 0.2, 1.0)  # Renderer.render's default


@pytest.fixture(scope="module")
def ctx():
    c = create_context()
    yield c
    c.release()


def chrome_material(**kw):
    args = dict(base_color_factor=(0.55, 0.556, 0.554, 1.0), roughness=0.08, metallic=1.0)
    args.update(kw)
    return Material(model="chrome", **args)


def glass_material(**kw):
    args = dict(base_color_factor=(0.95, 0.75, 0.55, 1.0), roughness=0.1, ior=1.52, transmission=1.0)
    args.update(kw)
    return Material(model="glass", **args)


def lamp_material(**kw):
    args = dict(base_color_factor=(0.6, 0.6, 0.6, 1.0), emissive=(1.0, 0.72, 0.42), emissive_strength=0.8)
    args.update(kw)
    return Material(model="lamp", **args)


def _texture(h=8, w=8, seed=1):
    return np.random.default_rng(seed).uniform(0.2, 1.0, (h, w, 4)).astype(np.float32)


def library_materials():
    """One material per library program path: chrome; thin glass with a base texture; volume
    glass, double-sided; a lamp with base and emissive textures (for the uniform agreement
    test in tests/test_render.py)."""
    return [chrome_material(), glass_material(base_tex=_texture()),
            glass_material(thickness=0.02, attenuation_color=(0.9, 0.8, 0.7), attenuation_distance=0.05,
                           double_sided=True),
            lamp_material(base_tex=_texture(), emissive_tex=_texture(seed=2)[..., :3])]


def render(ctx, mats, items, cam, lights, size=(64, 64), env=ENV, samples=0, faces=None):
    """One frame of `items` (geo dicts with a material index) under a constant environment
    (or cube `faces`)."""
    debug = samples == 0
    r = Renderer(size, samples=samples, ctx=ctx, debug_geometry=debug, filtering="bilinear", strict=True)
    r.set_environment(constant(env) if faces is None else faces)
    gpu = r.upload(build_scene(mats, items))
    frame = r.render(gpu, cam, lights)
    gpu.release()
    r.release()
    return frame


def _env(env=ENV):
    e = np.asarray(env, float)
    return lambda d: np.broadcast_to(e, d.shape)


def shade(mat, lights, P, N, V, uv, env=ENV):
    """The reference's linear (n, 4) pixel of `mat` alone over the cleared background."""
    T, B = ref.tangent_frame(N, np.zeros((len(N), 4)))
    if mat.model == "glass":
        src0, src1 = ref.shade_glass(mat, lights, P, N, T, B, V, uv, _env(env))
        return ref.glass_blend(src0, src1, np.zeros((len(P), 4)))
    fn = ref.shade_chrome if mat.model == "chrome" else ref.shade_lamp
    args = (P, N, T, B, V) + ((uv,) if mat.model == "lamp" else ())
    rad = fn(mat, lights, *args, _env(env))
    return np.concatenate([rad, np.ones((len(P), 1))], axis=1)


def frame_reference(frame, mat, cam, lights, env=ENV):
    """(mask, reference display values (k, 3)) of the frame's covered pixels, from its own
    interpolated inputs."""
    d = frame.debug
    mask = d["position"][..., 3] > 0.5
    P, N, T, B, V = ref.surface(d["position"][mask][:, :3], d["normal"][mask][:, :3], d["tangent"][mask],
                                cam.eye, d["normal"][mask][:, 3], mat.double_sided)
    uv = d["uv"][mask][:, :2]
    if mat.model == "glass":
        src0, src1 = ref.shade_glass(mat, lights, P, N, T, B, V, uv, _env(env))
        lin = ref.glass_blend(src0, src1, np.zeros((len(P), 4)))
        return mask, ref.tonemap_over_background(lin, BACKGROUND)
    if mat.model == "chrome":
        rad = ref.shade_chrome(mat, lights, P, N, T, B, V, _env(env))
    else:
        rad = ref.shade_lamp(mat, lights, P, N, T, B, V, uv, _env(env))
    return mask, ref.tonemap(rad)


def display_error(frame, mask, display):
    """Max |GPU 8-bit - reference display value| over the masked pixels."""
    return float(np.abs(frame.image[..., :3][mask].astype(float) / 255.0 - display).max())


def float_error(frame, mask, display):
    """The same before the 8-bit output quantisation (which alone is up to 0.5/255): the float
    framebuffer through the reference's tone map and composite."""
    lin = frame.linear[mask].astype(np.float64)
    return float(np.abs(ref.tonemap_over_background(lin, BACKGROUND) - display).max())


MATERIALS = {"chrome": chrome_material, "glass": glass_material, "lamp": lamp_material}


# --------------------------------------------------------------------------- (a) against the reference


@pytest.mark.parametrize("model", ["chrome", "glass", "lamp"])
def test_sphere_matches_reference(ctx, model):
    """Every covered pixel of a lit sphere against the reference (the lamp's base colour and
    emission and the glass's tint textured); the glass sphere (single sided: its front faces
    only) over the empty background goes through the tone map's composite (premultiplied:
    mix(background, tonemap(R_o / A), A))."""
    mat = MATERIALS[model]()
    if model == "lamp":  # base colour and emissive textures too, sampled at TEXCOORD_0
        mat = lamp_material(base_tex=_texture(seed=4), emissive_tex=_texture(seed=3)[..., :3])
    elif model == "glass":  # a textured tint
        mat = glass_material(base_tex=_texture(seed=5))
    cam = look((0.4, -3.2, 1.2))
    frame = render(ctx, [mat], [dict(sphere(), material=0)], cam, LIGHTS)
    mask, display = frame_reference(frame, mat, cam, LIGHTS)
    assert mask.sum() > 0.3 * mask.size
    err = display_error(frame, mask, display)
    print(f"{model} sphere: max error {err * 255:.2f}/255 over {mask.sum()} pixels "
          f"(float framebuffer: {float_error(frame, mask, display) * 255:.4f}/255)")
    assert err <= TOL


@pytest.mark.parametrize("model", ["chrome", "glass", "lamp"])
@pytest.mark.parametrize("tilt", [0.0, 45.0, 75.0])
def test_plane_at_known_angles_matches_reference(ctx, model, tilt):
    """A plane tilted away from the viewer by 0, 45 and 75 degrees, a light near the mirror
    direction (the GGX highlight on screen) and a point light."""
    mat = MATERIALS[model](roughness=0.25) if model != "lamp" else lamp_material()
    cam, lights = plane_view(tilt)
    frame = render(ctx, [mat], [dict(plane(tilt), material=0)], cam, lights)
    mask, display = frame_reference(frame, mat, cam, lights)
    assert mask.sum() > 200
    err = display_error(frame, mask, display)
    print(f"{model} plane {tilt} deg: max error {err * 255:.2f}/255 "
          f"(float framebuffer: {float_error(frame, mask, display) * 255:.4f}/255)")
    assert err <= TOL


def _pixel_rays(frame, eye):
    """Unit rays from the eye through every covered pixel (the debug position of whatever
    surface the pixel shows lies on it) and the mask of covered pixels."""
    mask = frame.debug["position"][..., 3] > 0.5
    d = frame.debug["position"][mask][:, :3] - np.asarray(eye)[None, :]
    return mask, d / np.linalg.norm(d, axis=1, keepdims=True)


def _hit_plane(eye, rays, z, centre_xy, half, margin=1e-3):
    """Where the rays meet the square z = const about centre_xy of half-side `half`: (points
    (n, 3), inside (n,), near an edge (n,): within `margin` m of it, where the rasteriser and
    the ray may disagree)."""
    t = (z - eye[2]) / rays[:, 2]
    p = eye[None, :] + rays * t[:, None]
    off = np.abs(p[:, :2] - np.asarray(centre_xy)[None, :]).max(axis=1)
    return p, (t > 0) & (off < half), (t > 0) & (np.abs(off - half) < margin)


def _square(z, centre_xy, half):
    g = plane(0.0, half=half)
    g["positions"] = g["positions"] + [centre_xy[0], centre_xy[1], z]
    return g


LAMP_Z = -0.5


def _lamp_behind(lamp, lights, eye, rays):
    """The reference linear pixel (n, 4) of the lamp plane z = LAMP_Z (normal +z) along `rays`."""
    p, _, _ = _hit_plane(eye, rays, LAMP_Z, (0.0, 0.0), 10.0)
    n = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    return shade(lamp, lights, p, n, -rays, np.zeros((len(p), 2)))


@pytest.mark.parametrize("thickness", [0.0, 0.03], ids=["thin", "volume"])
@pytest.mark.parametrize("tilt", [0.0, 45.0])
def test_glass_over_lamp(ctx, tilt, thickness):
    """A glass plane in front of a lamp plane of known emissive radiance (lit, and with its
    lens reflection): where the glass covers the lamp, the framebuffer holds
    reflection + transmittance * lamp radiance (thin glass), or the glass's own radiance with
    the environment along the refracted ray (volume glass, which hides what is behind it);
    elsewhere the lamp. Glass is kept out of the depth pre-pass: else the lamp behind it would
    fail the depth test and be missing."""
    glass = glass_material(roughness=0.2, transmission=0.85, thickness=thickness)
    lamp = lamp_material()
    cam = look((0.0, -0.3, 3.0), up=(0, 1, 0), fov=50.0)
    lifted = plane(tilt, half=0.8)
    lifted["positions"] = lifted["positions"] + [0.0, 0.0, 0.4]  # wholly in front of the lamp
    frame = render(ctx, [glass, lamp], [dict(lifted, material=0),
                                         dict(_square(LAMP_Z, (0, 0), 3.0), material=1)], cam, LIGHTS)
    mask, rays = _pixel_rays(frame, cam.eye)
    assert mask.all()  # the lamp fills the frame
    behind = _lamp_behind(lamp, LIGHTS, cam.eye, rays)
    d = frame.debug
    on_glass = (d["normal"][mask][:, 2] > 0.5) & (np.abs(d["position"][mask][:, 2] - LAMP_Z) > 1e-3)
    expected = behind.copy()
    P, N, T, B, V = ref.surface(d["position"][mask][on_glass][:, :3], d["normal"][mask][on_glass][:, :3],
                                d["tangent"][mask][on_glass], cam.eye)
    src0, src1 = ref.shade_glass(glass, LIGHTS, P, N, T, B, V, d["uv"][mask][on_glass][:, :2], _env())
    expected[on_glass] = ref.glass_blend(src0, src1, behind[on_glass])
    assert on_glass.sum() > 300 and (~on_glass).sum() > 300
    display = ref.tonemap_over_background(expected, BACKGROUND)
    err = display_error(frame, mask, display)
    seen = ref.tonemap(behind[on_glass][:, :3])
    print(f"glass ({'volume' if thickness else 'thin'}) at {tilt} deg over a lamp: max error {err * 255:.2f}/255 "
          f"(float framebuffer: {float_error(frame, mask, display) * 255:.4f}/255); "
          f"the lamp's own display value changes by up to {np.abs(display[on_glass] - seen).max() * 255:.0f}/255 "
          "under the glass")
    assert err <= TOL


def test_overlapping_panes_sorted_back_to_front(ctx):
    """Two panes of different tints and a partly opaque body (transmission 0.6, so the order
    of their blends matters), over a lamp, the near pane submitted first (its material comes
    first, so its batch does): the frame holds the back-to-front result
    front(back(lamp)) everywhere, and not the submission order's back(front(lamp)).
    The pane overlap, each pane alone and the lamp alone are all on screen."""
    front = glass_material(base_color_factor=(0.9, 0.35, 0.3, 1.0), transmission=0.6, roughness=0.3)
    back = glass_material(base_color_factor=(0.3, 0.4, 0.9, 1.0), transmission=0.6, roughness=0.3)
    lamp = lamp_material()
    cam = look((0.0, 0.0, 3.0), up=(0, 1, 0), fov=50.0)
    panes = {"front": (0.6, (0.3, 0.05), front), "back": (0.0, (-0.3, -0.05), back)}
    items = [dict(_square(z, c, 0.5), material=k) for k, (z, c, _) in enumerate(panes.values())]
    items.append(dict(_square(LAMP_Z, (0, 0), 3.0), material=2))
    frame = render(ctx, [front, back, lamp], items, cam, LIGHTS)
    mask, rays = _pixel_rays(frame, cam.eye)
    assert mask.all()
    eye = cam.eye
    dst = _lamp_behind(lamp, LIGHTS, eye, rays)
    sources, inside, edge = {}, {}, np.zeros(len(rays), bool)
    for name, (z, c, mat) in panes.items():
        p, inside[name], near = _hit_plane(eye, rays, z, c, 0.5)
        edge |= near
        n = np.tile([0.0, 0.0, 1.0], (len(p), 1))
        T, B = ref.tangent_frame(n, np.zeros((len(p), 4)))
        sources[name] = ref.shade_glass(mat, LIGHTS, p, n, T, B, -rays, np.zeros((len(p), 2)), _env())

    def over(order):
        out = dst.copy()
        for name in order:
            hit = inside[name]
            out[hit] = ref.glass_blend(sources[name][0][hit], sources[name][1][hit], out[hit])
        return ref.tonemap_over_background(out, BACKGROUND)

    right, wrong = over(("back", "front")), over(("front", "back"))
    both = inside["front"] & inside["back"] & ~edge
    regions = {"both": both, "front only": inside["front"] & ~inside["back"] & ~edge,
               "back only": inside["back"] & ~inside["front"] & ~edge,
               "lamp only": ~inside["front"] & ~inside["back"] & ~edge}
    assert all(r.sum() > 30 for r in regions.values()), {k: int(v.sum()) for k, v in regions.items()}
    got = frame.image[..., :3][mask].astype(float) / 255.0
    err = float(np.abs(got - right)[~edge].max())
    order_matters = float(np.abs(right - wrong)[both].max())
    print(f"two panes: max error {err * 255:.2f}/255 (back to front); the submission order would differ by "
          f"up to {order_matters * 255:.0f}/255 where they overlap; per region: "
          + ", ".join(f"{k} {np.abs(got - right)[r].max() * 255:.2f}" for k, r in regions.items()))
    assert order_matters > 10 * TOL  # the test can tell the orders apart
    assert err <= TOL


def test_glass_over_background_composites_by_its_opacity(ctx):
    """Clear thin glass (tint 1, transmission 1) over the empty background, no lights: the
    resolved pixel is (F * env, 1 - (1 - F)) = (F env, F), and the picture is the background
    dimmed to 1 - F plus F times the tone-mapped environment; at normal incidence F = f0 =
    0.04, so the background shows through at 96 %."""
    mat = glass_material(base_color_factor=(1, 1, 1, 1), roughness=0.0)
    cam = look((0.0, 0.0, 3.0), up=(0, 1, 0), fov=20.0)
    frame = render(ctx, [mat], [dict(plane(0.0, half=0.3), material=0)], cam, [], env=(1.0, 1.0, 1.0))
    mask = frame.debug["position"][..., 3] > 0.5
    centre = frame.linear[32, 32]
    f0 = ((1.52 - 1) / (1.52 + 1)) ** 2
    v = np.array([0, 0, 3.0]) - frame.debug["position"][32, 32, :3]
    F = f0 + (1 - f0) * (1 - v[2] / np.linalg.norm(v)) ** 5
    assert np.allclose(centre, [F, F, F, F], atol=1e-5), (centre, F)
    predicted = np.asarray(BACKGROUND[:3]) * (1 - F) + ref.tonemap(np.ones(3)) * F
    assert np.abs(frame.image[32, 32, :3] / 255.0 - predicted).max() <= TOL
    assert np.abs(frame.image[~mask][:, :3] / 255.0 - BACKGROUND[:3]).max() <= 0.5 / 255 + 1e-9


def test_volume_glass_shows_the_environment_along_the_refracted_ray(ctx):
    """Volume glass (thicknessFactor > 0) tilted 50 degrees to nearly parallel view rays, in a
    cube map whose colour is its direction: the transmitted colour is the environment along
    refract(-V, N, 1 / ior), not along -V (thin glass: what is behind, unbent). Measured by
    taking the transmitted part out: (pixel - F env(R)) / ((1 - F) tint)."""
    faces = face_directions(32).astype(np.float32) * 0.5 + 0.5
    mat = glass_material(base_color_factor=(1, 1, 1, 1), roughness=0.0, thickness=0.05, ior=1.5)
    tilt = 50.0
    cam = look((0.0, 0.0, 40.0), up=(0, 1, 0), fov=1.0)
    frame = render(ctx, [mat], [dict(plane(tilt, half=0.4), material=0)], cam, [], size=(16, 16), faces=faces)
    a = math.radians(tilt)
    N = np.array([[0.0, -math.sin(a), math.cos(a)]])
    V = np.array([[0.0, 0.0, 1.0]])
    f0 = 0.04
    F = f0 + (1 - f0) * (1 - math.cos(a)) ** 5
    R = ref.reflect(-V, N)[0]
    seen = (frame.linear[8, 8, :3] - F * (R * 0.5 + 0.5)) / (1 - F)
    refracted = ref.refractedDirection(N, V, 1.5)[0]
    print(f"refracted {refracted.round(3)}, measured direction {(seen * 2 - 1).round(3)}, straight {-V[0]}")
    assert np.allclose(seen * 2 - 1, refracted, atol=0.03)
    assert np.abs(refracted - (-V[0])).max() > 0.2  # far from the unbent direction


def test_glass_keeps_msaa(ctx):
    """With 4x MSAA the glass edge over the lamp is antialiased (pixels between the glass and
    the lamp values), and inside and outside it the picture is the single-sample one."""
    glass = glass_material(base_color_factor=(0.3, 0.9, 0.4, 1.0), transmission=0.9)
    lamp = lamp_material()
    cam = look((0.0, 0.0, 3.0), up=(0, 1, 0), fov=50.0)
    items = [dict(plane(0.0, half=0.5), material=0), dict(_square(LAMP_Z, (0, 0), 3.0), material=1)]
    one = render(ctx, [glass, lamp], items, cam, LIGHTS, samples=0)
    four = render(ctx, [glass, lamp], items, cam, LIGHTS, samples=4)
    assert np.isfinite(four.linear).all()
    diff = np.abs(one.image.astype(int) - four.image.astype(int)).max(axis=-1)
    changed = diff > 2
    # Only along the glass square's outline (its 4 sides: at most ~2 pixels wide each).
    rows, cols = np.nonzero(changed)
    assert 0 < changed.sum() < 4 * 2 * 40
    inside = (np.abs(one.debug["position"][..., 2]) < 1e-3)
    g = one.image[..., 0].astype(int)
    lo, hi = g[inside].mean(), g[~inside].mean()
    mid = four.image[rows, cols, 0].astype(int)
    between = ((mid > min(lo, hi) + 3) & (mid < max(lo, hi) - 3)).sum()
    print(f"MSAA: {changed.sum()} edge pixels differ from the single-sample frame, {between} lie between "
          f"the glass ({lo:.0f}) and lamp ({hi:.0f}) values")
    assert between > 20


# --------------------------------------------------------------------------- (b) stability


@pytest.mark.parametrize("variant", ["chrome", "glass", "glass-volume", "lamp"])
def test_stability_sweep(ctx, variant):
    """tests/test_render.py's sweep on the library: light and view over the whole sphere,
    grazing light, L = -V, point lights on the surface, zero and degenerate normals and
    tangents, a single-sided back face; two-sided with MSAA, single-sided without: no NaN or
    Inf in the float framebuffer (glass composites over the lamp-less background and over
    its own back faces)."""
    mat = {"chrome": chrome_material(roughness=0.0), "glass": glass_material(roughness=0.0, double_sided=True),
           "glass-volume": glass_material(thickness=0.1, attenuation_color=(0.0, 0.5, 1.0), attenuation_distance=0.01),
           "lamp": lamp_material(emissive_tex=_texture()[..., :3])}[variant]
    assert sweep_non_finite(ctx, mat, n_views=6, n_lights=14, env=False) == 0


def test_reference_guards_on_exact_degenerate_vectors():
    """The reference (so the shaders, term for term) on exact L = -V, N.V = 0, N.V < 0, a light
    on the horizon and a zero tangent: finite everywhere, no highlight where H is undefined."""
    N = np.array([[0, 0, 1.0]] * 4)
    V = np.array([[0, -0.6, -0.8], [1, 0, 0], [0, 0.6, 0.8], [0, 0, 1.0]])
    P = np.zeros((4, 3))
    T, B = ref.tangent_frame(N, np.zeros((4, 4)))
    uv = np.zeros((4, 2))
    lights = [Light("directional", (0, 0.6, 0.8)), Light("directional", (1, 0, 0))]  # L = -V for row 0
    chrome = ref.shade_chrome(chrome_material(roughness=0.0), lights, P, N, T, B, V, _env())
    lamp = ref.shade_lamp(lamp_material(), lights, P, N, T, B, V, uv, _env())
    thin = ref.shade_glass(glass_material(roughness=0.0), lights, P, N, T, B, V, uv, _env())
    vol = ref.shade_glass(glass_material(thickness=1.0), lights, P, N, T, B, V, uv, _env())
    for a in (chrome, lamp, *thin, *vol):
        assert np.isfinite(a).all()
    # Row 0 (viewed from below, L = -V): chrome is the full mirror of the environment alone.
    assert np.allclose(chrome[0], np.asarray(ENV) * 1.0)
    d = ref.refractedDirection(N, V, 1.5)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)


# --------------------------------------------------------------------------- (c) loader and writer


def _glb_materials(path, materials):
    s = sphere(6, 12)
    _write_glb(path, materials, [], [(i, s) for i in range(len(materials))])


def test_loader_picks_the_library_models(tmp_path):
    """Core materials go to chrome / glass / lamp by the documented rules (prep.render.scene
    `_library_model`), others stay pbr, PREP_materials_shading's model wins."""
    from prep.materials.textures import encode_png

    png = encode_png(np.full((4, 4, 3), 200, np.uint8))
    mats = [
        ("chrome", {"pbrMetallicRoughness": {"baseColorFactor": [0.55, 0.56, 0.55, 1], "metallicFactor": 1.0,
                                             "roughnessFactor": 0.1}}),
        ("chrome", {"pbrMetallicRoughness": {"roughnessFactor": 0.2}}),          # metallic defaults to 1
        ("pbr", {"pbrMetallicRoughness": {"metallicFactor": 1.0, "roughnessFactor": 0.25}}),
        ("pbr", {"pbrMetallicRoughness": {"metallicFactor": 0.9, "roughnessFactor": 0.1}}),
        ("pbr", {"pbrMetallicRoughness": {"metallicFactor": 1, "roughnessFactor": 0.1,
                                          "baseColorTexture": {"index": 0}}}),
        ("pbr", {"pbrMetallicRoughness": {"metallicFactor": 1, "roughnessFactor": 0.1},
                 "extensions": {"KHR_materials_clearcoat": {"clearcoatFactor": 1.0}}}),
        ("glass", {"pbrMetallicRoughness": {"baseColorFactor": [0.9, 0.95, 1, 1], "metallicFactor": 0,
                                            "roughnessFactor": 0.05},
                   "extensions": {"KHR_materials_transmission": {"transmissionFactor": 0.9},
                                  "KHR_materials_ior": {"ior": 1.6}}}),
        ("glass", {"pbrMetallicRoughness": {"metallicFactor": 0},
                   "extensions": {"KHR_materials_transmission": {"transmissionFactor": 1.0},
                                  "KHR_materials_volume": {"thicknessFactor": 0.01, "attenuationDistance": 0.2,
                                                           "attenuationColor": [0.5, 0.9, 0.9]}}}),
        ("lamp", {"pbrMetallicRoughness": {"metallicFactor": 0}, "emissiveFactor": [1, 0.5, 0.25],
                  "emissiveTexture": {"index": 0},
                  "extensions": {"KHR_materials_emissive_strength": {"emissiveStrength": 4.0}}}),
        ("pbr", {"pbrMetallicRoughness": {"metallicFactor": 0}, "emissiveFactor": [1, 1, 1],
                 "extensions": {"KHR_materials_emissive_strength": {"emissiveStrength": 0.0}}}),
        ("ndf", {"pbrMetallicRoughness": {"metallicFactor": 1, "roughnessFactor": 0.1},
                 "extensions": {"PREP_materials_shading": {"model": "ndf", "ndf": {}}}}),
    ]
    path = tmp_path / "library.glb"
    s = sphere(6, 12)
    _write_glb(path, [m for _, m in mats], [png], [(i, s) for i in range(len(mats))])
    scene = load_gltf(path)
    got = [scene.materials[b.material].model for b in scene.batches]
    assert got == [want for want, _ in mats]
    m = scene.materials
    assert m[0].base_color_factor[:3] == (0.55, 0.56, 0.55) and m[0].roughness == pytest.approx(0.1)
    assert m[6].transmission == pytest.approx(0.9) and m[6].ior == pytest.approx(1.6) and m[6].thickness == 0.0
    assert m[7].ior == 1.5 and m[7].thickness == pytest.approx(0.01)
    assert m[7].attenuation_distance == pytest.approx(0.2) and m[7].attenuation_color == (0.5, 0.9, 0.9)
    assert m[6].attenuation_distance == math.inf
    assert m[8].emissive == (1.0, 0.5, 0.25) and m[8].emissive_strength == 4.0
    assert m[8].emissive_tex.shape == (4, 4, 3)
    assert np.allclose(m[8].emissive_tex, ((200 / 255 + 0.055) / 1.055) ** 2.4, atol=1e-4)  # sRGB decoded


def test_loader_rejects_bad_library_fields(tmp_path):
    """The fields the library reads are type-checked by prep.gltf.read: one line naming the
    JSON path, before anything is drawn."""
    from prep.errors import PrepError

    path = tmp_path / "bad.glb"
    _glb_materials(path, [{"emissiveFactor": [1, 1]}])
    with pytest.raises(PrepError, match=r"materials\[0\]\.emissiveFactor: expected an array of 3 finite numbers"):
        load_gltf(path)
    _glb_materials(path, [{"extensions": {"KHR_materials_transmission": {"transmissionFactor": "1"}}}])
    with pytest.raises(PrepError, match="KHR_materials_transmission.transmissionFactor: expected a finite number"):
        load_gltf(path)


def _box_step(path):
    import cadquery as cq

    cq.exporters.export(cq.Workplane("XY").box(40, 30, 20), str(path))


@pytest.mark.parametrize("preset, model", [("lamp", "lamp"), ("chrome", "chrome"), ("glass", "glass")])
def test_presets_write_valid_files_that_load_into_their_models(tmp_path, validator, preset, model):
    """prep's writer: the built-in lamp preset writes emissiveFactor (largest channel 1, as
    glTF's [0, 1] allows) and KHR_materials_emissive_strength with the rest of the intensity,
    listed in extensionsUsed; the file validates clean (Khronos validator), and prep's loader
    gives back the preset's emission and picks the lamp model. The chrome and glass presets
    load into chrome and glass."""
    from prep.config.settings import Settings
    from prep.materials.presets import PRESETS, Rule
    from prep.pipeline import convert_file

    src = tmp_path / "box.step"
    _box_step(src)
    out = tmp_path / f"{preset}.glb"
    entry = convert_file(str(src), str(out), Settings.from_options(chord_tolerance_mm=0.5,
                                                                   material_rules=(Rule(preset),)))
    assert entry["status"] == "ok", entry["error"]
    assert_valid(validator, [out])
    doc, _ = read_glb(out)
    (mat,) = doc["materials"]
    scene = load_gltf(out)
    (m,) = [scene.materials[b.material] for b in scene.batches]
    assert m.model == model
    p = PRESETS[preset]
    if preset == "lamp":
        factor = mat["emissiveFactor"]
        strength = mat["extensions"]["KHR_materials_emissive_strength"]["emissiveStrength"]
        assert max(factor) == 1.0 and min(factor) >= 0.0
        assert "KHR_materials_emissive_strength" in doc["extensionsUsed"]
        assert np.allclose(np.array(factor) * strength, np.array(p.emissive) * p.emissive_strength, rtol=1e-5)
        assert np.allclose(np.array(m.emissive) * m.emissive_strength, np.array(p.emissive) * p.emissive_strength,
                           rtol=1e-5)
    else:
        assert "emissiveFactor" not in mat
