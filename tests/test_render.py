"""prep.render on a real OpenGL context (Mesa llvmpipe through EGL here): the two study
shaders against their numpy reference, numerical stability, NDF anisotropy, the paint's
grazing reflectance, the glTF loader and `prep preview` (with broken files and sizes the GL
context cannot render), and the agreement of the renderer's uniforms with the shaders'
declarations (strict mode). No mocks, no stored images: every assertion is on a measured
quantity.

Reference comparisons render without MSAA (samples=0): then every covered pixel is exactly
one fragment shaded at the pixel centre, and the debug attachments hold the interpolated
inputs of that very fragment, so the reference sees the same vectors. With MSAA an edge pixel
averages the surface with the background by coverage, which the reference cannot know; the
MSAA path is covered by the stability sweep (finite resolved radiance) and the preview test.
"""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, RIM

from prep.render import reference as ref
from prep.render.camera import Camera
from prep.render.environment import constant, face_directions, studio
from prep.render.lights import Light
from prep.render.renderer import Renderer, create_context
from prep.render.scene import Material, build_scene, load_gltf
from prep.materials.textures import encode_png, flake_normals, ndf_gaussian, normals_to_rgb8, orange_peel_normals, paint_lut

TOL = 2.0 / 255.0


@pytest.fixture(scope="module")
def ctx():
    c = create_context()
    yield c
    c.release()


def sphere(n_lat=24, n_lon=48, r=1.0, uv_scale=(4.0, 2.0)):
    """Longitude-latitude sphere about the origin, tangents along +longitude (d/dphi)."""
    th = np.linspace(0.0, np.pi, n_lat + 1)
    ph = np.linspace(0.0, 2 * np.pi, n_lon + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    n = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    t = np.stack([-np.sin(P), np.cos(P), 0 * P, 1 + 0 * P], -1).reshape(-1, 4)
    uv = np.stack([P / (2 * np.pi) * uv_scale[0], T / np.pi * uv_scale[1]], -1).reshape(-1, 2)
    i = np.arange(n_lat)[:, None] * (n_lon + 1) + np.arange(n_lon)[None, :]
    a, b, c, d = i, i + 1, i + n_lon + 1, i + n_lon + 2
    tri = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return {"positions": n * r, "normals": n, "tangents": t, "uvs": uv, "indices": tri.reshape(-1)}


def plane(tilt_deg=0.0, half=1.0, tangent=(1.0, 0.0, 0.0, 1.0), uv_scale=1.0):
    """A square in z = 0 (normal +z, tangent +x), tilted about x by tilt_deg."""
    p = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], float)
    a = math.radians(tilt_deg)
    rot = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    n = np.tile(rot @ [0, 0, 1.0], (4, 1))
    t = np.tile(np.r_[rot @ np.asarray(tangent[:3], float), tangent[3]], (4, 1))
    uv = (p[:, :2] / (2 * half) + 0.5) * uv_scale
    return {"positions": p @ rot.T, "normals": n, "tangents": t, "uvs": uv, "indices": np.array([0, 1, 2, 0, 2, 3])}


def look(eye, target=(0, 0, 0), up=(0, 0, 1), fov=40.0):
    eye = np.asarray(eye, float)
    return Camera(eye=eye, target=np.asarray(target, float), up=np.asarray(up, float), fov_y_deg=fov,
                  near=0.05, far=50.0)


def ndf_material(size=64, sigma_t=0.08, sigma_b=0.25, angle=0.0, **kw):
    texel, scale = ndf_gaussian(size, sigma_t, sigma_b, angle)
    args = dict(ambient=(0.01, 0.012, 0.015), diffuse=(0.15, 0.15, 0.16), specular=(0.8, 0.8, 0.8),
                f0=(0.91, 0.92, 0.92))
    args.update(kw)
    return Material(model="ndf", ndf=texel.astype(np.float32), ndf_scale=scale, **args)


def paint_material(flakes=True, peel=True, **kw):
    args = dict(base_lut=paint_lut((0.55, 0.06, 0.03), 32).astype(np.float32), specular_color=(0.3, 0.3, 0.3),
                specular_exponent=30.0, flake_map=normals_to_rgb8(flake_normals(64, spread_deg=12)).astype(np.float32) / 255
                if flakes else None, flake_tiling=3.0, flake_color=(0.4, 0.4, 0.4), flake_exponent=8.0,
                flake_fade_start=2.0, flake_fade_end=8.0, clearcoat_f0=0.04,
                peel_map=normals_to_rgb8(orange_peel_normals(64)).astype(np.float32) / 255 if peel else None,
                peel_tiling=2.0, env_scale=0.8)
    args.update(kw)
    return Material(model="paint", **args)


def render_debug(ctx, mat, geo, cam, lights, size=(64, 64), env_radiance=(0.3, 0.32, 0.35), exposure=1.0):
    r = Renderer(size, samples=0, ctx=ctx, debug_geometry=True, filtering="bilinear", two_sided=False, strict=True)
    r.set_environment(constant(env_radiance))
    gpu = r.upload(build_scene([mat], [dict(geo, material=0)]))
    frame = r.render(gpu, cam, lights, exposure=exposure)
    gpu.release()
    r.release()
    return frame


def reference_pixels(frame, mat, cam, lights, env_radiance=(0.3, 0.32, 0.35)):
    """(mask (h, w), reference radiance (k, 3)) from the frame's own interpolated inputs."""
    d = frame.debug
    mask = d["position"][..., 3] > 0.5
    P, N, T, B, V = ref.surface(d["position"][mask][:, :3], d["normal"][mask][:, :3], d["tangent"][mask],
                                cam.eye, d["normal"][mask][:, 3], mat.double_sided)
    if mat.model == "ndf":
        return mask, ref.shade_ndf(mat, lights, P, N, T, B, V)
    env = np.asarray(env_radiance, float)
    return mask, ref.shade_paint(mat, lights, P, N, T, B, V, d["uv"][mask][:, :2], cam.eye,
                                 lambda R: np.broadcast_to(env, R.shape))


def compare(frame, mask, radiance, exposure=1.0):
    """Max |GPU tone-mapped 8-bit - reference tone-mapped| over covered pixels."""
    gpu = frame.image[..., :3][mask].astype(float) / 255.0
    return float(np.abs(gpu - ref.tonemap(radiance, exposure)).max())


LIGHTS = [Light("directional", (0.4, -0.7, 0.6), (2.0, 1.9, 1.8)),
          Light("directional", (-0.8, -0.2, 0.3), (0.5, 0.55, 0.6)),
          Light("point", (1.5, -2.0, 1.5), (6.0, 6.0, 6.0))]


@pytest.mark.parametrize("model", ["ndf", "paint"])
def test_sphere_matches_reference(ctx, model):
    """Every covered pixel of a lit sphere, both shaders, against the numpy reference:
    highlights, the N.L terminator, silhouettes (N.V -> 0) all included."""
    mat = ndf_material() if model == "ndf" else paint_material()
    assert sphere_error(ctx, mat, reference_pixels, model) <= TOL


def sphere_error(ctx, mat, reference, label, **render_kw) -> float:
    """Max tone-mapped error over the covered pixels of the lit test sphere against
    `reference(frame, mat, cam, lights)` ((mask, radiance), as reference_pixels); printed
    with the float framebuffer's error, before the 8-bit quantisation (which alone is up to
    0.5/255)."""
    cam = look((0.4, -3.2, 1.2))
    frame = render_debug(ctx, mat, sphere(), cam, LIGHTS, **render_kw)
    mask, rad = reference(frame, mat, cam, LIGHTS)
    assert mask.sum() > 0.3 * mask.size
    err = compare(frame, mask, rad)
    float_err = np.abs(ref.tonemap(frame.linear[..., :3][mask]) - ref.tonemap(rad)).max()
    print(f"{label} sphere: max error {err * 255:.2f}/255 over {mask.sum()} pixels "
          f"(float framebuffer: {float_err * 255:.4f}/255)")
    return err


def plane_view(tilt: float):
    """(camera, lights) for a plane tilted by `tilt` degrees: the camera above it, a
    directional light near the mirror direction (the specular lobe on screen) and a point
    light."""
    cam = look((0.0, -0.3, 3.0), up=(0, 1, 0), fov=50.0)
    a = math.radians(tilt)
    n = np.array([0.0, -math.sin(a), math.cos(a)])
    v = cam.eye / np.linalg.norm(cam.eye)
    mirror = 2 * (n @ v) * n - v
    lights = [Light("directional", tuple(mirror + [0.05, 0.02, 0.0]), (1.5, 1.5, 1.5)),
              Light("point", (0.5, 0.5, 1.0), (1.0, 1.0, 1.0))]
    return cam, lights


@pytest.mark.parametrize("model", ["ndf", "paint"])
@pytest.mark.parametrize("tilt", [0.0, 45.0, 75.0])
def test_plane_at_known_angles_matches_reference(ctx, model, tilt):
    """A plane tilted away from the viewer by 0, 45 and 75 degrees, light near the mirror
    direction, so the NDF lobe and the Blinn/flake terms are on screen."""
    mat = ndf_material() if model == "ndf" else paint_material()
    cam, lights = plane_view(tilt)
    frame = render_debug(ctx, mat, plane(tilt), cam, lights)
    mask, rad = reference_pixels(frame, mat, cam, lights)
    assert mask.sum() > 200
    err = compare(frame, mask, rad)
    print(f"{model} plane {tilt} deg: max error {err * 255:.2f}/255")
    assert err <= TOL


def _stability_scene(mat):
    """A sphere (silhouettes all round), a one-sided plane seen from behind, and a strip of
    broken vertex data: zero-length tangents, tangents parallel to the normal, a zero normal
    and a degenerate triangle."""
    s = sphere(16, 32)
    s["tangents"][::3] = 0.0                       # zero-length tangents
    s["tangents"][1::7, :3] = s["normals"][1::7]   # tangent along the normal
    back = plane(0.0, half=0.8)
    back["positions"] = back["positions"] @ np.diag([1.0, 1.0, -1.0]).T + [0, 0, -1.5]
    back["normals"][:] = [0.0, 0.0, -1.0]           # faces away from a viewer above it
    bad = {"positions": np.array([[1.2, 0, 0], [1.8, 0, 0], [1.5, 0.5, 0], [1.5, 0.5, 0]]),
           "normals": np.array([[0.0, 0, 0], [0, 0, 1], [0, 0, -1], [0, 0, 1]]),
           "tangents": np.zeros((4, 4)), "uvs": np.zeros((4, 2)), "indices": np.array([0, 1, 2, 2, 3, 2])}
    return build_scene([mat], [dict(g, material=0) for g in (s, back, bad)])


def _directions(k):
    """k roughly uniform unit vectors (Fibonacci sphere) plus the six axes."""
    i = np.arange(k) + 0.5
    z = 1 - 2 * i / k
    phi = i * math.pi * (3 - math.sqrt(5))
    d = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], -1)
    return np.concatenate([d, np.eye(3), -np.eye(3)])


@pytest.mark.parametrize("model", ["ndf", "paint", "pbr"])
def test_stability_sweep(ctx, model):
    """Light and view over the whole sphere, grazing light (tangent to the surface at the
    sphere's equator), L = -V (a light straight behind the surface along the view ray), point
    lights on the surface: no NaN or Inf in the float framebuffer, with and without MSAA."""
    mat = {"ndf": ndf_material(), "paint": paint_material(), "pbr": Material(model="pbr", anisotropy=0.7,
                                                                                clearcoat=1.0)}[model]
    assert sweep_non_finite(ctx, mat, n_views=10, n_lights=22) == 0


def sweep_non_finite(ctx, mat, *, n_views: int, n_lights: int, env: bool = True) -> int:
    """Count of NaN/Inf values in the float framebuffer over the stability sweep of `mat`
    (test_stability_sweep's: views and lights over the sphere, 6 lights a frame plus L = -V
    and a point light on the sphere; single-sided without MSAA, two-sided with it)."""
    scene = _stability_scene(mat)
    views = _directions(n_views) * 4.0
    light_dirs = _directions(n_lights)
    bad = 0
    for samples in (0, 4):
        # Single-sided (back faces keep N.V < 0) without MSAA, two-sided with it.
        r = Renderer((24, 24), samples=samples, ctx=ctx, two_sided=bool(samples))
        if env:
            r.set_environment(studio(size=16))
        gpu = r.upload(scene)
        for eye in views:
            up = (0, 0, 1) if abs(eye[2]) < 3.9 else (0, 1, 0)
            cam = look(eye, up=up, fov=70.0)
            view_dir = eye / np.linalg.norm(eye)
            # Rotate through the sweep, 6 lights a frame; every frame also holds -V and a
            # point light on the sphere.
            for start in range(0, len(light_dirs), 6):
                ls = [Light("directional", tuple(d)) for d in light_dirs[start:start + 6]]
                ls += [Light("directional", tuple(-view_dir)), Light("point", (1.0, 0.0, 0.0))]
                f = r.render(gpu, cam, ls)
                bad += int((~np.isfinite(f.linear)).sum())
        gpu.release()
        r.release()
    return bad


def test_reference_guards_on_exact_degenerate_vectors():
    """The reference (and so the shader, term for term) on exact L = -V, N.V = 0, light on
    the horizon and a zero tangent: finite, and zero specular where H is undefined."""
    mat = ndf_material()
    N = np.array([[0, 0, 1.0]] * 4)
    V = np.array([[0, -0.6, -0.8], [1, 0, 0], [0, 0.6, 0.8], [0, 0, 1.0]])  # below, grazing, ...
    P = np.zeros((4, 3))
    T, B = ref.tangent_frame(N, np.zeros((4, 4)))
    assert np.allclose(np.linalg.norm(T, axis=1), 1) and np.allclose(np.einsum("ij,ij->i", T, N), 0)
    lights = [Light("directional", (0, 0.6, 0.8)), Light("directional", (1, 0, 0))]  # L = -V for row 0
    out = ref.shade_ndf(mat, lights, P, N, T, B, V)
    assert np.isfinite(out).all()
    diffuse_only = np.asarray(mat.ambient) + np.asarray(mat.diffuse) / ref.PI * 0.8
    assert np.allclose(out[0], diffuse_only)


def _moments(img, x, y):
    w = np.clip(img, 0, None)
    w = w / w.sum()
    mx, my = (w * x).sum(), (w * y).sum()
    cxx = (w * (x - mx) ** 2).sum()
    cyy = (w * (y - my) ** 2).sum()
    cxy = (w * (x - mx) * (y - my)).sum()
    evals, evecs = np.linalg.eigh(np.array([[cxx, cxy], [cxy, cyy]]))
    return math.sqrt(evals[1] / evals[0]), evecs[:, 1]  # aspect, major axis (x, y)


@pytest.mark.parametrize("angle", [0.0, 30.0])
def test_ndf_highlight_elongation_follows_texture(ctx, angle):
    """A flat brushed plate facing the camera, a point light at the eye: then H = V at each
    pixel, and the highlight is the NDF itself, seen through H.T ~ x/d, H.B ~ y/d. Its image
    moments give the aspect and the direction of elongation.

    "Along the brush direction" (schema): grooves run along T; they tilt the micro-normals
    across themselves, so D is wide in H.B and the highlight stretches ACROSS the grooves,
    along B. Here T = +x (image right) and B = +y (image up): at angle 0 the highlight must be
    3x taller than wide; turning the NDF by `angle` turns the highlight with it."""
    st, sb = 0.04, 0.12
    mat = ndf_material(size=128, sigma_t=st, sigma_b=sb, angle=angle, ambient=(0, 0, 0), diffuse=(0, 0, 0),
                       specular=(1, 1, 1), f0=(1, 1, 1))
    cam = look((0, 0, 1.0), up=(0, 1, 0), fov=60.0)
    frame = render_debug(ctx, mat, plane(0.0, half=1.5), cam, [Light("point", (0, 0, 1.0), (1, 1, 1))],
                         size=(128, 128), env_radiance=(0, 0, 0))
    img = frame.linear[..., 0].astype(float)
    rows, cols = np.mgrid[0:128, 0:128]
    aspect_img, axis_img = _moments(img, cols + 0.5, -(rows + 0.5))  # (x right, y up) = (T, B)
    texel, _ = ndf_gaussian(128, st, sb, angle)
    c = (np.arange(128) + 0.5) / 64 - 1
    tx, ty = np.meshgrid(c, c)
    aspect_tex, axis_tex = _moments(texel, tx, ty)  # texel x = H.T, y = H.B
    print(f"angle {angle}: highlight aspect {aspect_img:.3f}, NDF texture aspect {aspect_tex:.3f}, "
          f"major axis {np.degrees(np.arctan2(axis_img[1], axis_img[0])) % 180:.1f} deg "
          f"(texture {np.degrees(np.arctan2(axis_tex[1], axis_tex[0])) % 180:.1f})")
    assert abs(aspect_img / aspect_tex - 1) <= 0.15
    # The wide axis is B = +y (90 deg) turned by `angle` about N.
    expected = (90.0 + angle) % 180
    got = np.degrees(np.arctan2(axis_img[1], axis_img[0])) % 180
    assert min(abs(got - expected), 180 - abs(got - expected)) < 3.0


def test_paint_coat_reaches_schlick_at_grazing(ctx):
    """No lights, a uniform environment of radiance 1: every pixel is F * environmentScale,
    so the framebuffer is the coat's Fresnel reflectance itself. It must follow Schlick
    (f0 = 0.04) everywhere, and towards the silhouette rise to what Schlick predicts there
    (the study's shader reflected too little in these zones)."""
    mat = paint_material(flakes=False, peel=False, env_scale=1.0, base_lut=None, base_color=(0, 0, 0))
    cam = look((0, -6.0, 0.0), fov=22.0)
    frame = render_debug(ctx, mat, sphere(48, 96), cam, [], size=(128, 128), env_radiance=(1, 1, 1))
    d = frame.debug
    mask = d["position"][..., 3] > 0.5
    P, N, T, B, V = ref.surface(d["position"][mask][:, :3], d["normal"][mask][:, :3], d["tangent"][mask], cam.eye)
    nov = np.einsum("ij,ij->i", N, V)
    F = frame.linear[..., 0][mask]
    predicted = 0.04 + 0.96 * (1 - np.clip(nov, 0, 1)) ** 5
    assert np.abs(F - predicted).max() < 1e-3
    graze = nov < 0.1
    assert graze.sum() > 20
    print(f"grazing (N.V < 0.1, {graze.sum()} px): F measured {F[graze].mean():.4f}, Schlick {predicted[graze].mean():.4f}; "
          f"most grazing N.V {nov.min():.4f}: F {F[np.argmin(nov)]:.4f}; at normal incidence {F[np.argmax(nov)]:.4f}")
    assert F[graze].mean() > 0.6 and F[np.argmin(nov)] > 0.9
    assert abs(F[np.argmax(nov)] - 0.04) < 1e-3


def test_equirect_and_faces_agree(tmp_path):
    """A lat-long image of the studio, turned into a cube map, gives back the studio's cube
    (within the resampling blur): the equirect's axes and the cube's faces line up."""
    from PIL import Image

    from prep.render import environment as env

    h, w = 128, 256
    lat = (0.5 - (np.arange(h) + 0.5) / h) * np.pi
    lon = ((np.arange(w) + 0.5) / w - 0.5) * 2 * np.pi
    LON, LAT = np.meshgrid(lon, lat)
    d = np.stack([np.cos(LAT) * np.cos(LON), np.cos(LAT) * np.sin(LON), np.sin(LAT)], -1)
    img = (np.clip(d * 0.5 + 0.5, 0, 1) * 255).round().astype(np.uint8)  # colour = direction
    Image.fromarray(img).save(tmp_path / "env.png")
    cube = env.from_equirect(tmp_path / "env.png", up=(0, 0, 1), size=32)
    srgb = np.where(cube <= 0.0031308, cube * 12.92, 1.055 * np.power(cube, 1 / 2.4) - 0.055)
    assert np.abs(srgb * 2 - 1 - face_directions(32)).max() < 0.06


def _write_glb(path, materials_json, images, prims):
    """A small GLB by hand: prims = [(material, geo dict)], images = [png bytes]."""
    blob = bytearray()
    views, accessors = [], []

    def add(data: bytes, target=None):
        blob.extend(b"\0" * (-len(blob) % 4))
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data), **({"target": target} if target else {})})
        blob.extend(data)
        return len(views) - 1

    def acc(a, ctype, typ):
        dt = {5126: np.float32, 5125: np.uint32, 5123: np.uint16}[ctype]
        a = np.ascontiguousarray(a, dt)
        v = add(a.tobytes())
        e = {"bufferView": v, "componentType": ctype, "count": len(a), "type": typ}
        if typ == "VEC3" and ctype == 5126:
            e["min"], e["max"] = a.min(0).tolist(), a.max(0).tolist()
        accessors.append(e)
        return len(accessors) - 1

    meshes = []
    for mat, g in prims:
        attrs = {"POSITION": acc(g["positions"], 5126, "VEC3"), "NORMAL": acc(g["normals"], 5126, "VEC3")}
        if "tangents" in g:
            attrs["TANGENT"] = acc(g["tangents"], 5126, "VEC4")
            attrs["TEXCOORD_0"] = acc(g["uvs"], 5126, "VEC2")
        idx = acc(g["indices"], 5123, "SCALAR")
        meshes.append({"primitives": [{"attributes": attrs, "indices": idx, "material": mat}]})
    img_json = [{"bufferView": add(b), "mimeType": "image/png"} for b in images]
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
           "nodes": [{"children": list(range(1, len(meshes) + 1)), "rotation": [0, 0, 0.3826834, 0.9238795]}]
           + [{"mesh": i, "translation": [2.5 * i, 0, 0], "scale": [1, 1, 1 if i % 2 == 0 else -1]}
              for i in range(len(meshes))],
           "meshes": meshes, "materials": materials_json, "accessors": accessors, "bufferViews": views,
           "buffers": [{"byteLength": len(blob)}], "extensionsUsed": ["PREP_materials_shading"],
           "images": img_json, "textures": [{"source": i} for i in range(len(images))]}
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    blob.extend(b"\0" * (-len(blob) % 4))
    total = 12 + 8 + len(js) + 8 + len(blob)
    Path(path).write_bytes(struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
                           + struct.pack("<II", len(blob), 0x004E4942) + bytes(blob))


def _sample_glb(path):
    texel, scale = ndf_gaussian(32, 0.05, 0.3)
    images = [encode_png(texel, bits=16),
              encode_png(np.clip(paint_lut((0.5, 0.05, 0.03), 16), 0, 1) ** (1 / 2.2)),
              encode_png(normals_to_rgb8(flake_normals(32))), encode_png(normals_to_rgb8(orange_peel_normals(32)))]
    mats = [
        {"name": "brushed", "pbrMetallicRoughness": {"metallicFactor": 1, "roughnessFactor": 0.3},
         "extensions": {"PREP_materials_shading": {"model": "ndf", "ndf": {
             "texture": {"index": 0}, "scale": scale, "f0": [0.9, 0.9, 0.9], "ambient": [0.02] * 3,
             "diffuse": [0.1] * 3, "specular": [0.9] * 3, "sigmaT": 0.05, "sigmaB": 0.3}}}},
        {"name": "paint", "pbrMetallicRoughness": {"baseColorFactor": [0.5, 0.05, 0.03, 1]},
         "extensions": {"PREP_materials_shading": {"model": "paint", "paint": {
             "baseColorLUT": {"index": 1}, "specularColor": [0.3] * 3, "specularExponent": 40,
             "flakeNormalTexture": {"index": 2}, "flakeTiling": 4, "flakeColor": [0.4] * 3, "flakeExponent": 30,
             "flakeFadeStart_m": 1, "flakeFadeEnd_m": 5, "clearcoatF0": 0.04,
             "orangePeelTexture": {"index": 3}, "orangePeelTiling": 2, "environmentScale": 1}}}},
        {"name": "plain", "pbrMetallicRoughness": {"baseColorFactor": [0.2, 0.4, 0.8, 1], "metallicFactor": 0,
                                                   "roughnessFactor": 0.5},
         "extensions": {"KHR_materials_clearcoat": {"clearcoatFactor": 1.0}}},
    ]
    s = sphere(12, 24)
    _write_glb(path, mats, images, [(0, s), (1, s), (2, {k: v for k, v in s.items() if k not in ("tangents", "uvs")})])


def test_loader_reads_extension_and_fallback(tmp_path):
    glb = tmp_path / "s.glb"
    _sample_glb(glb)
    scene = load_gltf(glb)
    models = [scene.materials[b.material].model for b in scene.batches]
    assert models == ["ndf", "paint", "pbr"]
    assert scene.materials[0].ndf.shape == (32, 32) and abs(scene.materials[0].ndf.max() - 1) < 1e-4
    assert scene.materials[1].base_lut.shape == (16, 16, 3) and scene.materials[1].flake_map is not None
    assert scene.materials[2].clearcoat == 1.0
    # Node TRS: the root turns the row of spheres 45 degrees about z; the mirrored one
    # (scale z -1) keeps outward normals.
    centre = [(b.positions.min(axis=0) + b.positions.max(axis=0)) / 2 for b in scene.batches]
    assert np.allclose(centre[2][:2], [5 * math.cos(math.pi / 4), 5 * math.sin(math.pi / 4)], atol=1e-3)
    b = scene.batches[1]
    out = np.einsum("ij,ij->i", b.normals, b.positions - centre[1])
    assert (out > 0).mean() > 0.95


def test_preview_cli(tmp_path, capsys):
    from prep.render.cli import main

    glb = tmp_path / "s.glb"
    _sample_glb(glb)
    out = tmp_path / "pic.png"
    assert main(["preview", str(glb), "-o", str(out), "--size", "48x32", "--turntable", "3"]) == 0
    from PIL import Image

    files = sorted(tmp_path.glob("pic_*.png"))
    assert [f.name for f in files] == ["pic_000.png", "pic_001.png", "pic_002.png"]
    imgs = [np.asarray(Image.open(f)) for f in files]
    assert all(i.shape == (32, 48, 3) for i in imgs)
    bg = np.round(np.array([0.18, 0.18, 0.2]) * 255)
    for i in imgs:  # the spheres cover part of the frame, the rest is background
        covered = (np.abs(i.astype(float) - bg).max(axis=-1) > 3).mean()
        assert 0.05 < covered < 0.9
    assert not np.array_equal(imgs[0], imgs[1])  # the turntable turned
    assert not list(tmp_path.glob(".*tmp"))  # atomic writes leave no temp files


@pytest.mark.parametrize("content, why", [(None, "file not found"), (b"hello", "not a glTF file"),
                                          (b"glTF\x02\0\0\0\xff\xff\0\0", "truncated GLB"),
                                          (b'{"asset": {"version": "1.0"}}', "not a glTF 2.0 file")])
def test_preview_bad_input_one_line(tmp_path, capsys, content, why):
    from prep.render.cli import main

    src = tmp_path / "in.glb"
    if content is not None:
        src.write_bytes(content)
    assert main(["preview", str(src), "-o", str(tmp_path / "o.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(src) in err[0] and why in err[0]
    assert not (tmp_path / "o.png").exists()


def test_preview_bad_size(tmp_path, capsys):
    from prep.render.cli import main

    glb = tmp_path / "s.glb"
    _sample_glb(glb)
    with pytest.raises(SystemExit) as e:
        main(["preview", str(glb), "-o", str(tmp_path / "o.png"), "--size", "0x10"])
    assert e.value.code == 2
    assert "--size" in capsys.readouterr().err


def test_preview_of_prep_batch_output(tmp_path):
    """End to end on prep's own output for the sample rim: whatever material path the GLB
    takes (PREP_materials_shading once prep.gltf.write writes it, else the core fallback), it renders."""
    res = subprocess.run([sys.executable, "-m", "prep.cli", "batch", str(RIM), "-o",
                          str(tmp_path), "--material", "brushed_aluminium", "-q"], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    glb = tmp_path / "rim.glb"
    if not glb.exists():
        pytest.skip(f"prep batch wrote no GLB here (exit {res.returncode}: {res.stderr.strip()[-200:]})")
    from prep.render import render_file

    scene = load_gltf(glb)
    img = render_file(glb, size=(64, 48))
    assert img.shape == (48, 64, 3)
    assert img.std() > 2.0
    print("rim materials:", [scene.materials[b.material].model for b in scene.batches])


def test_cube_faces_and_reflection_direction(ctx):
    """A mirror coat (clearcoatF0 = 1, so F = 1 and L_o = env(reflect(-V, N))) on a plate
    facing the camera along each axis reflects the cube face of that axis, and the texel
    layout inside a face follows face_directions: the colour of each face texel encodes its
    direction, so the reflected colour must be (about) the reflected direction itself."""
    faces = face_directions(8).astype(np.float32) * 0.5 + 0.5  # colour = direction
    mat = paint_material(flakes=False, peel=False, base_lut=None, base_color=(0, 0, 0), clearcoat_f0=1.0,
                         env_scale=1.0, specular_color=(0, 0, 0))
    for axis in np.concatenate([np.eye(3), -np.eye(3)]):
        # A plate through the origin with normal `axis`, the camera on that axis.
        helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        t = np.cross(helper, axis)
        b = np.cross(axis, t)
        p = np.array([-t - b, t - b, t + b, -t + b]) * 0.5
        geo = {"positions": p, "normals": np.tile(axis, (4, 1)), "tangents": np.tile(np.r_[t, 1.0], (4, 1)),
               "uvs": np.zeros((4, 2)), "indices": np.array([0, 1, 2, 0, 2, 3])}
        r = Renderer((16, 16), samples=0, ctx=ctx, filtering="bilinear", two_sided=False)
        r.set_environment(faces)
        gpu = r.upload(build_scene([mat], [dict(geo, material=0)]))
        cam = look(axis * 20.0, up=helper, fov=1.0)  # nearly parallel rays: R ~ axis everywhere
        f = r.render(gpu, cam, [])
        gpu.release()
        r.release()
        centre = f.linear[8, 8, :3] * 2 - 1
        assert np.allclose(centre, axis, atol=0.1), (axis, centre)


# --------------------------------------------------------------------------- renderer and shaders agree


def test_every_uniform_written_is_declared_and_every_used_one_written(ctx):
    """Strict mode on every program (the three materials, with and without a paint LUT and
    with COLOR_0, the depth pre-pass, the key light's shadow pass (the first light casts),
    the benchmark's diffuse override, the tone map, debug geometry or MSAA): the renderer
    never writes a uniform a program does not declare (it would raise), and writes every
    uniform each linked program kept."""
    import moderngl

    colors = sphere(8, 16)
    colors["colors"] = np.tile([0.2, 0.5, 0.7, 1.0], (len(colors["positions"]), 1))
    mats = [ndf_material(), paint_material(), paint_material(base_lut=None), Material(model="pbr", clearcoat=0.5)]
    mats.append(Material(model="cloth", normal_map=np.tile(np.float32([0.5, 0.5, 1.0]), (4, 4, 1)),
                         sheen_color=(0.5, 0.5, 0.5)))  # cloth.frag (tests/test_render_cloth.py)
    from test_render_library import library_materials  # chrome, glass (thin, volume), lamp

    mats += library_materials()
    scene = build_scene(mats, [dict(sphere(8, 16), material=0), dict(sphere(8, 16), material=1),
                               dict(colors, material=2), dict(sphere(8, 16), material=3),
                               dict(sphere(8, 16), material=4)]
                        + [dict(sphere(8, 16), material=k) for k in range(5, len(mats))])
    for samples, debug in ((0, True), (4, False)):
        r = Renderer((16, 16), samples=samples, ctx=ctx, debug_geometry=debug, strict=True)
        gpu = r.upload(scene)
        r.render(gpu, look((0, -4, 1)), [Light("directional", LIGHTS[0].vector, LIGHTS[0].radiance, shadows=True)]
                 + LIGHTS[1:])
        r.draw(gpu, look((0, -4, 1)), LIGHTS, shader="diffuse")
        r.finish_frame()
        for key, prog in r.programs.items():
            active = {name for name in prog if isinstance(prog[name], moderngl.Uniform)}
            assert active, key
            assert active <= r.written.get(key, set()), (key, active - r.written.get(key, set()))
            assert r.written[key] <= r.declared[key], key
        # The check itself: a uniform the diffuse shader lacks is an error, not a no-op.
        with pytest.raises(AssertionError, match="'u_eye', which the diffuse program does not declare"):
            r._set("diffuse", "u_eye", (0.0, 0.0, 0.0))
        gpu.release()
        r.release()


def test_one_light_loop_and_one_light_limit(ctx):
    """The light limit is prep.render.lights.MAX_LIGHTS alone: no shader file defines it, every
    shading program's light arrays have that length; and one file holds the loop over the
    lights, which the three material shaders include."""
    from prep.render import lights
    from prep.render.renderer import SHADER_DIR, shader_source

    files = {f.name: f.read_text() for f in SHADER_DIR.iterdir() if f.suffix in (".glsl", ".frag", ".vert")}
    assert not [n for n, text in files.items() if "#define MAX_LIGHTS" in text]
    assert [n for n, text in files.items() if "i < u_num_lights" in text] == ["lightloop.glsl"]
    for model in ("ndf", "paint", "pbr"):
        assert '#include "lightloop.glsl"' in files[f"{model}.frag"]
        src = shader_source(f"{model}.frag")
        assert f"#define MAX_LIGHTS {lights.MAX_LIGHTS}\n" in src and "#include" not in src
    r = Renderer((8, 8), samples=0, ctx=ctx, strict=True)
    for model in ("ndf", "paint", "pbr"):
        for name in ("u_light_vec", "u_light_radiance"):
            assert r.programs[model][name].array_length == lights.MAX_LIGHTS, (model, name)
    r.release()
    with pytest.raises(ValueError, match=f"at most {lights.MAX_LIGHTS} lights"):
        lights.pack([Light("directional", (0, 0, 1))] * (lights.MAX_LIGHTS + 1))


# --------------------------------------------------------------------------- preview errors


def _rewrite_glb(src, dst, mutate, mutate_bin=None):
    """dst: the GLB src with its JSON passed through mutate(doc) (and its binary chunk through
    mutate_bin(bytearray))."""
    data = Path(src).read_bytes()
    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + jlen])
    blob = bytearray(data[20 + jlen + 8:])
    mutate(doc)
    if mutate_bin is not None:
        mutate_bin(doc, blob)
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    Path(dst).write_bytes(struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
                          + struct.pack("<II", len(blob), 0x004E4942) + bytes(blob))


def _nan_first_position(doc, blob):
    acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
    view = doc["bufferViews"][acc["bufferView"]]
    off = view.get("byteOffset", 0) + acc.get("byteOffset", 0) + 12 * 5  # vertex 5's x
    blob[off:off + 4] = np.array([np.nan], "<f4").tobytes()


def _drop(key):
    def mutate(doc):
        del doc["accessors"][0][key]
    return mutate


@pytest.mark.parametrize("mutate, mutate_bin, why", [
    (_drop("componentType"), None, "accessors[0].componentType: required field is missing"),
    (lambda d: d["accessors"][0].update(count="12"), None,
     "accessors[0].count: expected an integer >= 0, got the string '12'"),
    (lambda d: d["meshes"][0]["primitives"][0]["attributes"].update(NORMAL=99), None,
     "meshes[0].primitives[0].attributes.NORMAL: accessor 99 does not exist"),
    (lambda d: d["materials"][1]["extensions"]["PREP_materials_shading"]["paint"].update(flakeTiling=[4]), None,
     "materials[1].extensions.PREP_materials_shading.paint.flakeTiling: expected a finite number, got an array"),
    (lambda d: None, _nan_first_position,
     "meshes[0].primitives[0].attributes.POSITION: accessor 0 holds NaN or infinite values (vertex 5)"),
], ids=["missing-field", "wrong-type", "no-such-accessor", "prep-key-type", "nan-position"])
def test_preview_broken_gltf_one_line(tmp_path, capsys, mutate, mutate_bin, why):
    """A broken file gives exit 2 and one line `prep: error: FILE: json.path: problem`, and no
    picture, whatever field is broken."""
    from prep.render.cli import main

    good = tmp_path / "good.glb"
    _sample_glb(good)
    bad = tmp_path / "bad.glb"
    _rewrite_glb(good, bad, mutate, mutate_bin)
    assert main(["preview", str(bad), "-o", str(tmp_path / "o.png"), "--size", "16x16"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"prep: error: {bad}: {why}"]
    assert not (tmp_path / "o.png").exists()


def test_preview_size_over_the_gl_limit(tmp_path, capsys, ctx):
    """One pixel wider than the context renders: exit 2, one line naming the file and the
    limit, before any allocation."""
    from prep.render.cli import main
    from prep.render.renderer import max_image_side

    limit = max_image_side(ctx)
    glb = tmp_path / "s.glb"
    _sample_glb(glb)
    assert main(["preview", str(glb), "-o", str(tmp_path / "o.png"), "--size", f"{limit + 1}x16"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"prep: error: {glb}: image size {limit + 1}x16 is over this OpenGL's limit of {limit} "
                   f"pixels a side ({ctx.info['GL_RENDERER']})"]
    assert not (tmp_path / "o.png").exists()


def test_preview_8192_square(tmp_path, capsys, ctx):
    """8192x8192 with 4x MSAA is 4 GiB of float colour samples. Where the driver cannot
    allocate that (Mesa's llvmpipe refuses such a renderbuffer), one line and exit 2, not a
    traceback; where it can, the picture."""
    from prep.render.cli import main

    glb = tmp_path / "s.glb"
    _sample_glb(glb)
    out = tmp_path / "o.png"
    code = main(["preview", str(glb), "-o", str(out), "--size", "8192x8192"])
    err = capsys.readouterr().err.strip().splitlines()
    if "llvmpipe" in ctx.info["GL_RENDERER"]:
        assert code == 2
    if code == 2:
        assert len(err) == 1 and err[0].startswith(f"prep: error: {glb}: cannot allocate render targets of "
                                                   "8192x8192 pixels (4x MSAA RGBA32F, 4.0 GiB")
        assert "this OpenGL allows" in err[0] and not out.exists()
    else:
        from PIL import Image

        assert code == 0 and Image.open(out).size == (8192, 8192)
