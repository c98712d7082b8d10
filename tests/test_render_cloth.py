"""The cloth shader (leather and fabric, issue 18) on a real OpenGL context (Mesa llvmpipe
through EGL here): cloth.frag against its numpy twin (reference.py's cloth.frag section) on
a sphere and on planes at known tilts, the sheen's grazing brightening against the Charlie
lobe, numerical stability, the generated grain and weave maps, the config's cloth keys, and
prep's own files with the leather and fabric presets: Khronos-valid, the normal map at the
scene's texel density, loaded as model "cloth". No mocks, no stored images: every assertion
is on a measured quantity.

Reference comparisons render as tests/test_render.py's do (samples=0, debug geometry, strict
uniforms, bilinear textures, a constant environment): every covered pixel is one fragment at
the pixel centre, and the reference evaluates the same interpolated inputs.
"""

from __future__ import annotations

import dataclasses
import math
import re
import textwrap

import numpy as np
import pytest
from conftest import SAMPLES, assert_valid, read_glb
from test_render import LIGHTS, TOL, compare, ctx, look, plane, plane_view, render_debug, sphere, sphere_error, sweep_non_finite  # noqa: F401

from prep.config.settings import Settings
from prep.config.yaml_file import load_job
from prep.errors import ConfigError
from prep.gltf import codes
from prep.gltf.read import mesh_instances, read_gltf
from prep.materials import textures
from prep.materials.presets import PRESETS
from prep.pipeline import convert_file
from prep.render import reference as ref
from prep.render.environment import constant, studio
from prep.render.lights import Light
from prep.render.renderer import Renderer
from prep.render.scene import Material, build_scene, load_gltf

ENV = (0.3, 0.32, 0.35)


def cloth_material(kind: str = "fabric", **kw) -> Material:
    """A leather (grain, no sheen) or a fabric (weave, sheen) Material as the loader builds
    them, the maps at 64 texels (8-bit, as a file holds them) tiled 3 times per uv unit."""
    nmap = (textures.weave_normals(64, threads=4) if kind == "fabric"
            else textures.leather_grain_normals(64, cells=4))
    args = dict(base_color_factor=(0.45, 0.12, 0.08, 1.0), roughness=0.6 if kind == "fabric" else 0.4,
                normal_map=textures.normals_to_rgb8(nmap).astype(np.float32) / 255, normal_tiling=(3.0, 3.0),
                normal_scale=1.0, sheen_color=(0.6, 0.5, 0.4) if kind == "fabric" else (0.0, 0.0, 0.0),
                sheen_roughness=0.45)
    args.update(kw)
    return Material(model="cloth", **args)


def reference_pixels(frame, mat, cam, lights, env=ENV):
    """(mask (h, w), reference radiance (k, 3)) from the frame's own interpolated inputs."""
    d = frame.debug
    mask = d["position"][..., 3] > 0.5
    P, N, T, B, V = ref.surface(d["position"][mask][:, :3], d["normal"][mask][:, :3], d["tangent"][mask],
                                cam.eye, d["normal"][mask][:, 3], mat.double_sided)
    e = np.asarray(env, float)
    return mask, ref.shade_cloth(mat, lights, P, N, T, B, V, d["uv"][mask][:, :2],
                                 lambda R: np.broadcast_to(e, R.shape))


# --------------------------------------------------------------------------- GPU against the reference


@pytest.mark.parametrize("kind", ["leather", "fabric"])
def test_sphere_matches_reference(ctx, kind):
    """Every covered pixel of a lit sphere against the numpy reference: the normal map, the
    highlights, the terminator, the sheen at the silhouette (N.V -> 0) all included."""
    assert sphere_error(ctx, cloth_material(kind), reference_pixels, kind, env_radiance=ENV) <= TOL


@pytest.mark.parametrize("kind", ["leather", "fabric"])
@pytest.mark.parametrize("tilt", [0.0, 45.0, 75.0])
def test_plane_at_known_angles_matches_reference(ctx, kind, tilt):
    """A plane tilted away from the viewer by 0, 45 and 75 degrees (the last one a grazing
    view: the sheen's side), light near the mirror direction plus a point light."""
    mat = cloth_material(kind)
    cam, lights = plane_view(tilt)
    frame = render_debug(ctx, mat, plane(tilt), cam, lights, env_radiance=ENV)
    mask, rad = reference_pixels(frame, mat, cam, lights)
    assert mask.sum() > 200
    err = compare(frame, mask, rad)
    # The grain is on screen: against the same plane without its normal map.
    flat = render_debug(ctx, dataclasses.replace(mat, normal_map=None), plane(tilt), cam, lights, env_radiance=ENV)
    grain = np.abs(frame.linear[..., :3][mask] - flat.linear[..., :3][mask]).mean(axis=1)
    print(f"{kind} plane {tilt} deg: max error {err * 255:.2f}/255; the normal map changes the radiance "
          f"by {grain.mean():.4f} on average")
    assert err <= TOL
    assert grain.mean() > 0.01


def test_sheen_brightens_the_rim_as_the_charlie_lobe_says(ctx):
    """A black fabric sphere without its normal map, lit by a point light at the eye in a
    black environment: then L = V and H = V at every pixel, so N.H = N.L = N.V = mu and the
    sheen adds sheenColor D_charlie(mu) V_neubelt(mu, mu) mu L_i, which is 0 where the sphere
    faces the eye (sin(theta_h) = 0) and largest towards the silhouette (near mu = 0.1, where
    the lobe's growth meets the cosine's fall). The sheen's share,
    the frame minus the same frame with a black sheen colour, must be the reference's per
    pixel, follow the Charlie lobe (the base's change, its GGX lobe times albedo scaling, is
    a few per cent of it here), and brighten the rim many times over the centre."""
    eye = np.array([0.0, -4.0, 0.0])
    cam = look(eye, fov=32.0)
    lights = [Light("point", tuple(eye), (16.0, 16.0, 16.0))]  # L_i = 1 on the sphere's front
    geo = sphere(48, 96)
    with_sheen = cloth_material("fabric", base_color_factor=(0.0, 0.0, 0.0, 1.0), normal_map=None, roughness=0.85,
                                sheen_color=(0.8, 0.8, 0.8), sheen_roughness=0.5)
    without = cloth_material("fabric", base_color_factor=(0.0, 0.0, 0.0, 1.0), normal_map=None, roughness=0.85,
                             sheen_color=(0.0, 0.0, 0.0), sheen_roughness=0.5)
    frames = [render_debug(ctx, m, geo, cam, lights, size=(128, 128), env_radiance=(0, 0, 0))
              for m in (with_sheen, without)]
    mask = frames[0].debug["position"][..., 3] > 0.5
    assert (mask == (frames[1].debug["position"][..., 3] > 0.5)).all()
    gpu = frames[0].linear[..., 0][mask].astype(float) - frames[1].linear[..., 0][mask]
    refs = [reference_pixels(f, m, cam, lights, env=(0, 0, 0))[1][:, 0] for f, m in zip(frames, (with_sheen, without))]
    want = refs[0] - refs[1]
    d = frames[0].debug
    P, N, T, B, V = ref.surface(d["position"][mask][:, :3], d["normal"][mask][:, :3], d["tangent"][mask], eye)
    mu = np.clip(np.einsum("ij,ij->i", N, V), ref.MIN_NOV, 1.0)
    Li = 16.0 / np.einsum("ij,ij->i", eye - P, eye - P)
    charlie = 0.8 * ref.D_charlie(mu, ref.sheenAlpha(0.5)) * ref.V_neubelt(mu, mu) * mu * Li
    assert np.abs(gpu - want).max() <= 1e-3 * max(want.max(), 1.0)
    rim, mid, centre = mu < 0.3, (mu > 0.45) & (mu < 0.6), mu > 0.9
    assert rim.sum() > 100 and mid.sum() > 100 and centre.sum() > 100
    lobe_err = np.abs(gpu[rim | mid] - charlie[rim | mid]) / charlie[rim | mid]
    print(f"sheen share: rim (N.V < 0.3) {gpu[rim].mean():.4f}, mid {gpu[mid].mean():.4f}, centre "
          f"{gpu[centre].mean():.5f}; GPU - reference max {np.abs(gpu - want).max():.2e}; against the bare "
          f"Charlie lobe max {lobe_err.max() * 100:.1f}% (rim and mid)")
    assert lobe_err.max() < 0.06
    # D_charlie V_neubelt mu grows from 0 at mu = 1 to its maximum near mu = 0.1.
    assert gpu[rim].mean() > 1.15 * gpu[mid].mean() > 0 and gpu[rim].mean() > 20 * abs(gpu[centre].mean())
    # And in the picture: the rim is visibly brighter with the sheen.
    img = [f.image[..., 0][mask].astype(float) for f in frames]
    assert (img[0] - img[1])[rim].mean() > 40


def test_albedo_table_is_the_lobe_integral():
    """The sheen albedo table E(mu, r) against an independent integral of the same lobe, a
    Monte Carlo estimate over uniformly sampled directions (2 million samples, seeded), at a
    few (mu, roughness) texel centres; and the albedo scaling it gives stays in [0, 1]."""
    table = ref.sheen_albedo_table()
    n = table.shape[0]
    rng = np.random.default_rng(7)
    k = 2_000_000
    cos_l = rng.uniform(0.0, 1.0, k)                   # uniform on the hemisphere: pdf 1 / (2 pi)
    phi = rng.uniform(0.0, 2 * math.pi, k)
    L = np.stack([np.sqrt(1 - cos_l ** 2) * np.cos(phi), np.sqrt(1 - cos_l ** 2) * np.sin(phi), cos_l], -1)
    for j, i in ((4, 16), (16, 16), (28, 16), (16, 28), (8, 8)):
        mu, r = (j + 0.5) / n, (i + 0.5) / n
        V = np.array([math.sqrt(1 - mu * mu), 0.0, mu])
        H = L + V
        NoH = H[:, 2] / np.linalg.norm(H, axis=1)
        f = ref.D_charlie(NoH, ref.sheenAlpha(r)) * ref.V_neubelt(mu, cos_l) * cos_l
        mc = f.mean() * 2 * math.pi
        print(f"E(mu {mu:.3f}, r {r:.3f}): table {table[i, j]:.4f}, Monte Carlo {mc:.4f}")
        assert table[i, j] == pytest.approx(mc, rel=0.02)
    assert (table >= 0).all() and np.isfinite(table).all()


# --------------------------------------------------------------------------- stability


def test_stability_sweep(ctx):
    """As test_render's sweep, for the cloth shader at its clamps (roughness 0, sheen roughness
    0: alpha at MIN_SHEEN_ALPHA, the Charlie exponent 1000) with a strong normal map: light
    and view over the whole sphere, grazing light, L = -V, point lights on the surface, zero
    and normal-parallel tangents, a zero normal, a degenerate triangle, a back face: no NaN or
    Inf in the float framebuffer, with and without MSAA."""
    mat = cloth_material("fabric", roughness=0.0, sheen_roughness=0.0, normal_scale=2.0, sheen_color=(1.0, 1.0, 1.0))
    assert sweep_non_finite(ctx, mat, n_views=6, n_lights=16) == 0


def test_reference_guards_on_exact_degenerate_vectors():
    """The reference (and so the shader, term for term) on exact L = -V, N.V = 0, a light on
    the horizon, a zero tangent and the sheen's clamps: finite; where H is undefined only the
    (albedo-scaled) diffuse term."""
    mat = cloth_material("fabric", roughness=0.0, sheen_roughness=0.0, normal_map=None)
    N = np.array([[0, 0, 1.0]] * 4)
    V = np.array([[0, -0.6, -0.8], [1, 0, 0], [0, 0.6, 0.8], [0, 0, 1.0]])
    P = np.zeros((4, 3))
    T, B = ref.tangent_frame(N, np.zeros((4, 4)))
    lights = [Light("directional", (0, 0.6, 0.8)), Light("directional", (1, 0, 0))]  # L = -V for row 0
    out = ref.shade_cloth(mat, lights, P, N, T, B, V, np.zeros((4, 2)), lambda R: np.zeros_like(R))
    assert np.isfinite(out).all()
    table = ref.sheen_albedo_table()
    Ev = ref.sheenAlbedo(table, np.array([ref.MIN_NOV]), 0.0)[0]
    El = ref.sheenAlbedo(table, np.array([0.8]), 0.0)[0]
    scale = max(min(1 - Ev, 1 - El), 0.0)
    assert np.allclose(out[0], scale * np.asarray(mat.base_color_factor[:3]) / ref.PI * 0.8)


# --------------------------------------------------------------------------- generated maps and the config


@pytest.mark.parametrize("make", [textures.leather_grain_normals, textures.weave_normals])
def test_generated_maps_are_unit_tileable_and_deterministic(make):
    """Unit normals facing out (z > 0), the same on every call, and seamless: the step across
    the tile's edge (last column to first, last row to first) is no larger than the largest
    step inside the tile, and on average like the steps inside it at the same period."""
    n = make()
    assert np.array_equal(n, make())
    assert np.abs(np.linalg.norm(n, axis=-1) - 1).max() < 1e-12 and (n[..., 2] > 0.5).all()
    tilt = np.degrees(np.arccos(n[..., 2]))
    assert 5 < np.sqrt((tilt ** 2).mean()) < 40
    for axis in (0, 1):
        inside = np.abs(np.diff(n, axis=axis))
        seam = np.abs(np.take(n, 0, axis=axis) - np.take(n, -1, axis=axis))
        assert seam.max() <= inside.max() + 1e-12
        # The maps repeat with the cell / thread period: the seam is one step of that period.
        period = n.shape[0] // 8
        same_phase = np.abs(np.take(n, period, axis=axis) - np.take(n, period - 1, axis=axis))
        if make is textures.weave_normals:
            assert np.allclose(seam, same_phase)
        else:
            assert seam.mean() < 3 * inside.mean()


def _job(tmp_path, body: str):
    (tmp_path / "in").mkdir(exist_ok=True)
    p = tmp_path / "job.yaml"
    p.write_text("inputs: [in]\noutput: out\n" + textwrap.dedent(body), encoding="utf-8")
    return p


def test_config_cloth_presets(tmp_path):
    """A user preset over fabric with its own pattern and sheen; bad values are one-line errors."""
    s = load_job(_job(tmp_path, """
        materials:
          presets:
            suede: {base: fabric, cloth_pattern: leather, cloth_tile_mm: 4, sheen_color: "#806040",
                    sheen_roughness: 0.8}
        material: suede
        """)).settings
    p = s.preset_table()["suede"]
    assert (p.model, p.cloth_pattern, p.cloth_tile_mm, p.sheen_roughness) == ("cloth", "leather", 4.0, 0.8)
    assert p.needs.texcoord and p.needs.tangent_source == "atlas"
    for body, message in (("cloth_pattern: knit", "'knit' is not a cloth pattern; use 'leather' or 'weave'"),
                          ("sheen_roughness: 1.5", "sheen_roughness: 1.5 is out of range [0, 1]"),
                          ("cloth_tile_mm: 0", "cloth_tile_mm: 0 is out of range")):
        path = _job(tmp_path, f"materials:\n  presets:\n    p: {{base: fabric, {body}}}\n")
        with pytest.raises(ConfigError, match=re.escape(message)):
            load_job(path)


# --------------------------------------------------------------------------- prep's own files


@pytest.fixture(scope="module")
def cloth_files(tmp_path_factory):
    """sample_cad/body_panel.step converted once with each cloth preset, 100 mm per texture
    repeat: leather with quantized texture coordinates (the default: uv / R written, every
    tiling times R), fabric with float ones (quantize off)."""
    out = tmp_path_factory.mktemp("cloth")
    files = {}
    for preset, quantize in (("leather", True), ("fabric", False)):
        path = out / f"panel_{preset}.glb"
        entry = convert_file(str(SAMPLES / "body_panel.step"), str(path),
                             Settings.from_options(chord_tolerance_mm=1.0, material=preset, quantize=quantize))
        assert entry["status"] == "ok", entry["error"]
        files[preset] = path
    return files


def _surface_mm_per_uv(path) -> float:
    """mm of surface per TEXCOORD_0 unit of the file's first textured primitive, measured:
    sqrt(3D area / uv area) over its triangles (positions placed by their node, in mm)."""
    g = read_gltf(path)
    for _, mesh, world in mesh_instances(g):
        for prim in g.document["meshes"][mesh]["primitives"]:
            a = prim["attributes"]
            if "TEXCOORD_0" not in a:
                continue
            p = g.accessors[a["POSITION"]].astype(float) @ world[:3, :3].T * 1000.0
            uv = g.accessors[a["TEXCOORD_0"]].astype(float)
            t = g.accessors[prim["indices"]].reshape(-1, 3)
            area3 = 0.5 * np.linalg.norm(np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]]), axis=1)
            e1, e2 = uv[t[:, 1]] - uv[t[:, 0]], uv[t[:, 2]] - uv[t[:, 0]]
            area_uv = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
            return float(np.sqrt(area3.sum() / area_uv.sum()))
    raise AssertionError(f"{path}: no textured primitive")


@pytest.mark.parametrize("preset", ["leather", "fabric"])
def test_written_cloth_validates_tiles_at_the_texel_density_and_loads(cloth_files, validator, preset):
    """The file validates (0 errors, 0 warnings); its material is the core dielectric with the
    generated map as normalTexture, whose KHR_texture_transform scale puts one tile on
    cloth_tile_mm of surface (measured from the written positions and texture coordinates);
    fabric carries KHR_materials_sheen in its own colour, leather none; PREP_materials_shading
    names model "cloth"; and the renderer loads it as model "cloth" with that map and tiling,
    and draws it."""
    path = cloth_files[preset]
    assert_valid(validator, [path])
    doc, binary = read_glb(path)
    p = PRESETS[preset]
    (mat,) = [m for m in doc["materials"] if m["name"].startswith(preset)]
    assert mat["extensions"][codes.PREP_MATERIALS_SHADING] == {"model": "cloth", "cloth": {"tileSize_mm": p.cloth_tile_mm}}
    pbr = mat["pbrMetallicRoughness"]
    assert pbr["metallicFactor"] == 0.0 and pbr["roughnessFactor"] == p.roughness
    info = mat["normalTexture"]
    assert info["texCoord"] == 0 and info["scale"] == p.cloth_normal_scale
    scale = info["extensions"][codes.KHR_TEXTURE_TRANSFORM]["scale"]
    tile_mm = _surface_mm_per_uv(path) / scale[0]
    print(f"{preset}: KHR_texture_transform scale {scale}, one tile = {tile_mm:.3f} mm of surface "
          f"(preset: {p.cloth_tile_mm} mm)")
    assert scale[0] == scale[1] and tile_mm == pytest.approx(p.cloth_tile_mm, rel=0.01)
    # The map is the generator's, in glTF's normal-map encoding, sampled with REPEAT.
    tex = doc["textures"][info["index"]]
    img = doc["images"][tex["source"]]
    view = doc["bufferViews"][img["bufferView"]]
    png = binary[view.get("byteOffset", 0):view.get("byteOffset", 0) + view["byteLength"]]
    made = (textures.leather_grain_normals(256) if p.cloth_pattern == "leather" else textures.weave_normals(128))
    assert np.array_equal(np.rint(textures.decode_png(png) * 255), textures.normals_to_rgb8(made))
    sampler = doc["samplers"][tex["sampler"]]
    assert (sampler["wrapS"], sampler["wrapT"]) == (codes.REPEAT, codes.REPEAT)
    sheen = mat["extensions"].get(codes.KHR_MATERIALS_SHEEN)
    if preset == "fabric":
        assert sheen == {"sheenColorFactor": pbr["baseColorFactor"][:3], "sheenRoughnessFactor": p.sheen_roughness}
    else:
        assert sheen is None
    scene = load_gltf(path)
    (m,) = [x for x in scene.materials if x.name == mat["name"]]
    assert m.model == "cloth" and m.normal_map.shape == made.shape
    assert m.normal_tiling == tuple(scale) and m.sheen_color == tuple(sheen["sheenColorFactor"] if sheen else (0, 0, 0))
    from prep.render import render_file

    picture = render_file(path, size=(48, 32))
    assert picture.shape == (32, 48, 3) and picture.std() > 2.0
