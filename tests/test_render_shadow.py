"""The key light's shadow map (prep/render/shadow.glsl, shadow.vert, prep.render.shadowmap) on a
real OpenGL context (Mesa llvmpipe through EGL here): shadows where the geometry says and
nowhere else, no acne at grazing light, shadows attached to their occluders, and the switch.

As tests/test_render.py: no mocks, no stored images; every frame is rendered without MSAA
(samples=0) with the debug attachments, so each covered pixel is one fragment at its centre
and the numpy reference (prep.render.reference) shades the very position and normal the GPU
shaded. The reference takes the light's visibility as an input; the expected visibility comes
from the geometry (a ray from the surface point towards the light meets the occluder or not),
and each pixel's measured visibility is read back from the linear framebuffer: the shading is
linear in the key light's L_i, so v = (GPU - reference(v = 0)) / (reference(v = 1) -
reference(v = 0)), summed over the colour channels.

Distances across the light (the shadow map's plane) are in shadow-map texels (the renderer's
`shadow_frustum.texel_m`). A shadow edge is not sharp to the texel: the filter reaches
FILTER_REACH texels from a look-up, the occluder's edge is rasterised to within half a texel
diagonal, and the look-up point is lifted off the receiver (shadow.glsl's normal offset), which
moves the whole footprint by NORMAL_OFFSET sin^2(theta) texels across the light. Pixels
farther than that from the analytic footprint's edge must be fully shadowed or fully lit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_render import look, ndf_material, paint_material, plane, sphere

from prep.render import reference as ref
from prep.render import shadowmap
from prep.render.environment import constant
from prep.render.lights import Light, shadow_caster, studio_rig
from prep.render.renderer import Renderer, create_context
from prep.render.scene import build_scene

TOL = 2.0 / 255.0
MAP = 1024                       # shadow map side for these tests (texels)
SIZE = (96, 96)                  # image (pixels)
FILTER_REACH = 2 * math.sqrt(2)  # shadow.glsl: 3x3 taps 1 texel apart, each a bilinear 2x2
RASTER = math.sqrt(0.5)          # an edge rasterised into the map: within half a texel diagonal
NORMAL_OFFSET = 3.5              # shadow.glsl's SHADOW_NORMAL_OFFSET (texels, times sin theta)
ENV = (0.3, 0.32, 0.35)


@pytest.fixture(scope="module")
def ctx():
    c = create_context()
    yield c
    c.release()


def box(lo, hi):
    """A closed axis-aligned box (outward normals, flat faces: 4 own vertices each)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pos, nrm, tan, idx = [], [], [], []
    for axis in range(3):
        for side in (0, 1):
            n = np.zeros(3)
            n[axis] = 1.0 if side else -1.0
            u, v = (axis + 1) % 3, (axis + 2) % 3
            c = np.empty((4, 3))
            c[:, axis] = hi[axis] if side else lo[axis]
            for k, (a, b) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
                c[k, u] = hi[u] if a else lo[u]
                c[k, v] = hi[v] if b else lo[v]
            base = len(pos) * 4
            quad = [0, 1, 2, 0, 2, 3] if side else [0, 2, 1, 0, 3, 2]  # counter-clockwise from outside
            idx += [base + q for q in quad]
            pos.append(c)
            nrm.append(np.tile(n, (4, 1)))
            t = np.zeros(4)
            t[u], t[3] = 1.0, 1.0
            tan.append(np.tile(t, (4, 1)))
    return {"positions": np.concatenate(pos), "normals": np.concatenate(nrm), "tangents": np.concatenate(tan),
            "uvs": np.zeros((24, 2)), "indices": np.array(idx)}


def square(centre, half, z):
    """A horizontal square (normal +z) at height z."""
    g = plane(0.0, half=half)
    g["positions"] = g["positions"] + np.array([centre[0], centre[1], z])
    return g


def toward(theta_deg, azimuth_deg):
    """The unit direction to a light theta_deg from +z, azimuth_deg about z from +x."""
    t, a = math.radians(theta_deg), math.radians(azimuth_deg)
    return np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)])


def render(ctx, geos, cam, lights, *, shadows=True, size=SIZE, mat=None):
    """(frame, renderer's shadow frustum or None) for the geometries in one material (ndf
    unless given)."""
    mat = mat or ndf_material()
    r = Renderer(size, samples=0, ctx=ctx, debug_geometry=True, filtering="bilinear", strict=True,
                 shadows=shadows, shadow_map_size=MAP)
    r.set_environment(constant(ENV))
    gpu = r.upload(build_scene([mat], [dict(g, material=0) for g in geos]))
    frame = r.render(gpu, cam, lights)
    frustum = r.shadow_frustum
    gpu.release()
    r.release()
    return frame, frustum


def shade(frame, cam, lights, key, mat=None):
    """(mask, P, N, GPU linear (k, 3), GPU 8-bit as [0, 1] (k, 3), reference with light `key`
    unoccluded (k, 3), with it fully shadowed (k, 3), measured visibility (k,))."""
    mat = mat or ndf_material()
    d = frame.debug
    mask = d["position"][..., 3] > 0.5
    P, N, T, B, V = ref.surface(d["position"][mask][:, :3], d["normal"][mask][:, :3], d["tangent"][mask], cam.eye)
    env = np.asarray(ENV, float)

    def reference(visibility):
        if mat.model == "ndf":
            return ref.shade_ndf(mat, lights, P, N, T, B, V, visibility=visibility)
        return ref.shade_paint(mat, lights, P, N, T, B, V, d["uv"][mask][:, :2], cam.eye,
                               lambda R: np.broadcast_to(env, R.shape), visibility=visibility)

    lit = reference(None)
    dark = reference([0.0 if k == key else None for k in range(len(lights))])
    gpu = frame.linear[..., :3][mask].astype(float)
    span = (lit - dark).sum(axis=1)
    vis = np.where(span > 1e-6, (gpu - dark).sum(axis=1) / np.where(span > 1e-6, span, 1.0), 1.0)
    return mask, P, N, gpu, frame.image[..., :3][mask].astype(float) / 255.0, lit, dark, vis


def err(image01, radiance):
    """Per pixel max |GPU 8-bit - reference tone-mapped| over the channels."""
    return np.abs(image01 - ref.tonemap(radiance)).max(axis=1)


def edge_distance(points2, polygon2):
    """(k,) for points (k, 2) and a convex polygon (m, 2) counter-clockwise: the largest signed
    distance to its edge lines, negative inside (minus the distance to the nearest edge), and
    outside a lower bound of the distance to the polygon."""
    a = polygon2
    b = np.roll(polygon2, -1, axis=0)
    e = b - a
    outward = np.stack([e[:, 1], -e[:, 0]], axis=1) / np.linalg.norm(e, axis=1, keepdims=True)
    return np.einsum("kmj,mj->km", points2[:, None, :] - a[None, :, :], outward).max(axis=1)


def hull_ccw(p):
    """The four corners of a projected square (4, 2), in counter-clockwise order."""
    c = p.mean(axis=0)
    return p[np.argsort(np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0]))]


@pytest.mark.parametrize("theta, model", [(30.0, "ndf"), (60.0, "ndf"), (60.0, "paint")])
def test_square_shadow_where_the_geometry_says(ctx, theta, model):
    """A 0.5 m square held 0.3 m above a 2 m ground plane, the key light theta from the
    vertical (azimuth 30 degrees: the square's edges lie oblique to the map's texels), a
    weaker light that casts nothing. The camera looks down at the footprint from close by
    (160 x 160 pixels, about 2.5 texels a pixel), the square mostly out of its view: what the
    camera does not see still casts. Every ground pixel more than the edge margin inside the
    analytic footprint (the ray to the light meets the square) is the reference with the key
    light off, every one that far outside the reference with it on, both within 2/255. The
    paint shader (flakes, orange peel) gets the same shadow from the shared light loop."""
    L = toward(theta, 30.0)
    lights = [Light("directional", tuple(L), (2.0, 1.9, 1.8), shadows=True),
              Light("directional", (-0.3, -0.5, 0.8), (0.3, 0.3, 0.35))]
    centre, half, height = np.array([0.1, 0.05]), 0.25, 0.3
    shift = -height * L[:2] / L[2]                       # the square's footprint on z = 0
    target = np.r_[centre + shift, 0.0]
    cam = look(target + [0.1, -0.2, 1.4], target=target, up=(0, 1, 0), fov=34.0)
    size = (160, 160)
    mat = ndf_material() if model == "ndf" else paint_material()
    frame, fr = render(ctx, [plane(0.0, half=1.0), square(centre, half, height)], cam, lights, size=size, mat=mat)
    mask, P, N, gpu, img, lit, dark, vis = shade(frame, cam, lights, 0, mat)
    ground = np.abs(P[:, 2]) < 1e-4
    frame2 = shadowmap.light_frame(L)[:2]
    corners = np.array([[centre[0] + sx * half, centre[1] + sy * half, height] for sx in (-1, 1) for sy in (-1, 1)])
    dist = edge_distance(P[ground] @ frame2.T, hull_ccw(corners @ frame2.T)) / fr.texel_m  # texels
    s2 = 1.0 - L[2] ** 2
    margin = FILTER_REACH + RASTER + NORMAL_OFFSET * s2 + 0.25
    inside, outside = dist < -margin, dist > margin
    e = err(img[ground], np.where(inside[:, None], dark[ground], lit[ground]))
    v = vis[ground]
    pixel_m = np.linalg.norm(cam.eye - target) * 2 * math.tan(math.radians(17.0)) / size[1]
    ramp = (v > 0.05) & (v < 0.95)
    print(f"{model}, theta {theta}: texel {fr.texel_m * 1e3:.2f} mm, pixel {pixel_m * 1e3:.2f} mm, "
          f"margin {margin:.2f} texels; inside {inside.sum()} px: shadowed (v < 0.5) {np.mean(v[inside] < 0.5):.3f}, "
          f"max v {v[inside].max():.4f}, max err {e[inside].max() * 255:.2f}/255; outside {outside.sum()} px: "
          f"shadowed {np.mean(v[outside] < 0.5):.3f}, "
          f"min v {v[outside].min():.4f}, max err {e[outside].max() * 255:.2f}/255; "
          f"{ramp.sum()} px in the penumbra (0.05 < v < 0.95) at {dist[ramp].min():+.2f} .. {dist[ramp].max():+.2f} "
          f"texels from the edge (mean {dist[ramp].mean():+.2f}; the normal offset shifts the footprint by "
          f"{NORMAL_OFFSET * s2:.2f})")
    assert inside.sum() > 1500 and outside.sum() > 3000
    assert e[inside].max() <= TOL and e[outside].max() <= TOL
    assert v[inside].max() < 0.01 and v[outside].min() > 0.99


@pytest.mark.parametrize("azimuth", [0.0, 35.0])
@pytest.mark.parametrize("theta", [80.0, 85.0, 88.0])
def test_no_acne_on_a_plane_at_grazing_light(ctx, theta, azimuth):
    """A plane with nothing above it, the key light 80, 85 and 88 degrees from its normal
    (radiance 3 / cos(theta), so that the light's share of every pixel stays large and a
    shadowed pixel stands out): every pixel is the unshadowed reference within 2/255."""
    L = toward(theta, azimuth)
    lights = [Light("directional", tuple(L), tuple(np.full(3, 3.0 / L[2])), shadows=True),
              Light("directional", (-0.3, -0.5, 0.8), (0.3, 0.3, 0.35))]
    cam = look((0.2, -0.6, 2.6), fov=50.0)
    frame, fr = render(ctx, [plane(0.0, half=1.0)], cam, lights)
    mask, P, N, gpu, img, lit, dark, vis = shade(frame, cam, lights, 0)
    e = err(img, lit)
    contrast = np.abs(ref.tonemap(lit) - ref.tonemap(dark)).max(axis=1)
    print(f"plane, light {theta} deg (azimuth {azimuth}): {mask.sum()} px, min visibility {vis.min():.4f}, "
          f"max err {e.max() * 255:.2f}/255 (a shadowed pixel would differ by >= {contrast.min() * 255:.0f}/255)")
    assert mask.sum() > 3000
    assert contrast.min() > 5 * TOL
    assert e.max() <= TOL and vis.min() > 0.99


@pytest.mark.parametrize("L", [(0.4, -0.7, 0.6), (1.0, 0.2, -0.1), (-0.9, -0.5, 0.3)])
def test_no_acne_on_a_sphere(ctx, L):
    """A lone sphere (48 x 24 facets, as test_render's) under a casting key light from three
    directions: no pixel with N.L > 0.1 is shadowed (within 2/255 of the unshadowed
    reference); the terminator band below that is at most darker, never brighter."""
    lights = [Light("directional", L, (2.0, 1.9, 1.8), shadows=True),
              Light("directional", (-0.8, -0.2, 0.3), (0.5, 0.55, 0.6))]
    cam = look((0.4, -3.2, 1.2))
    frame, fr = render(ctx, [sphere()], cam, lights)
    mask, P, N, gpu, img, lit, dark, vis = shade(frame, cam, lights, 0)
    nol = N @ (np.asarray(L) / np.linalg.norm(L))
    e = err(img, lit)
    away = nol > 0.1
    shadowed = (nol > 0) & (vis < 0.99)
    print(f"sphere, light {L}: {away.sum()} px with N.L > 0.1: max err {e[away].max() * 255:.2f}/255, min visibility "
          f"{vis[away].min():.4f}; {shadowed.sum()} px with N.L > 0 and visibility < 0.99, the largest N.L "
          f"among them {nol[shadowed].max() if shadowed.any() else 0.0:.4f}")
    assert away.sum() > 800
    assert e[away].max() <= TOL and vis[away].min() > 0.99
    assert vis[nol > 0].max() < 1.01


@pytest.mark.parametrize("theta", [45.0, 70.0])
def test_shadow_starts_at_the_contact_line(ctx, theta):
    """Peter-panning: a thin fin (2 mm thick, under a texel; 0.5 m wide, 0.3 m tall) standing
    on the ground, the light theta from the vertical, across the fin. Its shadow must begin
    where the fin meets the ground: no lit ground pixel between the contact line and the
    shadow's middle (the largest such gap, in pixels and mm, is the peter-panning); the far end
    of the shadow moves towards the fin by about the normal offset (printed)."""
    H, W, thick = 0.3, 0.25, 0.002
    L = toward(theta, 0.0)                      # from +x: the shadow falls on x < 0
    lights = [Light("directional", tuple(L), (2.0, 1.9, 1.8), shadows=True),
              Light("directional", (-0.3, -0.5, 0.8), (0.3, 0.3, 0.35))]
    length = H * math.tan(math.radians(theta))
    target = np.array([-0.35 * length, 0.0, 0.0])
    cam = look(target + [-0.25, -0.5, 1.0], target=target, up=(0, 0, 1), fov=28.0)
    frame, fr = render(ctx, [plane(0.0, half=1.0), box((0.0, -W, 0.0), (thick, W, H))], cam, lights)
    mask, P, N, gpu, img, lit, dark, vis = shade(frame, cam, lights, 0)
    # The ground behind the fin, away from its ends (the light's filter margin): x = 0 is the
    # contact line, -x the distance from it.
    strip = (np.abs(P[:, 2]) < 1e-4) & (P[:, 0] < 0) & (np.abs(P[:, 1]) < W - 0.03)
    x = -P[strip, 0]
    v = vis[strip]
    pixel_m = np.linalg.norm(cam.eye - target) * 2 * math.tan(math.radians(14.0)) / SIZE[1]
    near = x < 0.5 * length
    gap = float(x[near & (v > 0.5)].max()) if (near & (v > 0.5)).any() else 0.0
    past = (v > 0.5) & ~near
    end = f"{np.sort(x[past])[0] * 1e3:.1f} mm" if past.any() else "beyond the view"
    dark_e = err(img[strip], dark[strip])
    print(f"fin, light {theta} deg: nearest ground pixel to the contact line {x.min() * 1e3:.2f} mm "
          f"(visibility {v[np.argmin(x)]:.2f}), "
          f"peter-panning gap {gap * 1e3:.1f} mm = {gap / pixel_m:.2f} px (pixel {pixel_m * 1e3:.1f} mm, "
          f"texel {fr.texel_m * 1e3:.2f} mm); first lit pixel past the shadow's end at {end}, "
          f"the geometric end at {length * 1e3:.1f} mm")
    assert near.sum() > 300 and x.min() < 2 * pixel_m
    assert gap <= 2 * pixel_m
    # The first half of the shadow, past the filter's reach from the fin's edge as the light
    # sees it, is full shadow to the reference's 2/255.
    core = near & (x > (FILTER_REACH + RASTER) * fr.texel_m / L[2])
    assert dark_e[core].max() <= TOL


def test_shadows_switch_off(ctx):
    """Renderer(shadows=False), or the light not flagged: the occluded ground is the
    unshadowed reference; the flag on a point light or on two lights is refused; the studio
    rig's key light casts."""
    L = toward(45.0, 30.0)
    cam = look((0.0, -0.5, 2.5), fov=50.0)
    geos = [plane(0.0, half=1.0), square((0.1, 0.05), 0.25, 0.3)]
    casting = [Light("directional", tuple(L), (2.0, 1.9, 1.8), shadows=True)]
    for lights, shadows in ((casting, False), ([Light("directional", tuple(L), (2.0, 1.9, 1.8))], True)):
        frame, fr = render(ctx, geos, cam, lights, shadows=shadows)
        mask, P, N, gpu, img, lit, dark, vis = shade(frame, cam, lights, 0)
        assert fr is None and err(img, lit).max() <= TOL and vis.min() > 0.99
    frame, fr = render(ctx, geos, cam, casting)
    vis = shade(frame, cam, casting, 0)[-1]
    assert fr is not None and (vis < 0.01).sum() > 100  # the same scene with shadows on
    with pytest.raises(AssertionError, match="only directional lights cast shadows"):
        Light("point", (0, 0, 1), shadows=True)
    with pytest.raises(ValueError, match="one shadow-casting light at most"):
        shadow_caster(casting * 2)
    rig = studio_rig(np.array([0.0, -3, 1]), np.zeros(3), np.array([0.0, 0, 1]), 1.0)
    assert shadow_caster(rig) == 0
