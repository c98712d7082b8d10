"""Stereo, frustum culling and level-of-detail selection in prep's renderer, on a real
OpenGL context (Mesa llvmpipe through EGL here).

Stereo: the eyes' off-axis frusta against their definition (points on the convergence
plane land on the same pixel in both eyes, nearer ones cross, the parallax is the formula's),
and the double-wide stereo frame against two mono renders of the same eye cameras: the
two-pass path's left eye is the very mono picture; every other half matches it up to float
rounding of the window coordinates (a pixel or two in a hundred thousand, by one level).
Culling and LOD: which parts `Renderer.visible_ranges` keeps, and that drawing only those
leaves the picture unchanged (culling) or draws the level MSFT_screencoverage selects.
Every assertion is on a measured quantity.
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO
from test_render import LIGHTS, look, ndf_material, paint_material, plane, sphere

from prep.render.camera import Camera, boxes_in_frustum, frustum_planes, stereo
from prep.render.renderer import Renderer, create_context, lod_levels
from prep.render.scene import Material, build_scene


@pytest.fixture(scope="module")
def ctx():
    c = create_context()
    yield c
    c.release()


def _scene():
    mats = [paint_material(), ndf_material()]
    back = np.array([[2.0, 0, 0, 0], [0, 2.0, 0, 0], [0, 0, 1.0, -1.2], [0, 0, 0, 1.0]])
    return build_scene(mats, [dict(sphere(), material=0), dict(plane(tilt_deg=20), material=1, matrix=back)])


def _project(cam: Camera, aspect: float, p) -> np.ndarray:
    c = cam.view_projection(aspect) @ np.append(np.asarray(p, float), 1.0)
    return c[:3] / c[3]


def test_off_axis_frusta_converge_and_cross():
    cam = look((0.0, -4.0, 0.0))  # looking along +y at the origin, 4 m away
    ipd, conv, aspect = 0.064, 4.0, 1.25
    pair = stereo(cam, ipd, conv)
    assert np.allclose(pair.right.eye - pair.left.eye, [ipd, 0, 0])          # right vector is +x here
    assert np.allclose(pair.left.target - pair.left.eye, cam.target - cam.eye)  # parallel axes, no toe-in
    on_plane = [0.3, 0.0, 0.2]   # y = 0: on the convergence plane
    assert np.allclose(_project(pair.left, aspect, on_plane)[:2], _project(pair.right, aspect, on_plane)[:2],
                       atol=1e-12)
    t = 1.0 / math.tan(math.radians(cam.fov_y_deg) / 2)
    for z in (1.0, 2.0, 8.0, 40.0):  # distance from the eyes
        p = [0.0, -4.0 + z, 0.0]
        dx = _project(pair.left, aspect, p)[0] - _project(pair.right, aspect, p)[0]
        # Screen parallax in NDC: (t / aspect) ipd (1/z - 1/conv): positive (crossed) in front.
        assert dx == pytest.approx((t / aspect) * ipd * (1 / z - 1 / conv), rel=1e-9, abs=1e-12)
    with pytest.raises(ValueError):
        stereo(cam, -1.0)
    with pytest.raises(ValueError):
        stereo(cam, 0.064, 0.0)


def _stereo_and_mono(ctx, scene, pair, size, samples, passes):
    w, h = size
    r = Renderer((2 * w, h), samples=samples, ctx=ctx, strict=True)
    gpu = r.upload(scene)
    try:
        ctx.error  # reading clears what earlier renderers on this context left pending
        r.draw(gpu, pair, LIGHTS, stereo_passes=passes)
        r.finish_frame()
        assert ctx.error == "GL_NO_ERROR"
        both = np.frombuffer(r.out_tex.read(), np.uint8).reshape(h, 2 * w, 4)[::-1]
        r.resize((w, h))
        mono = [r.render(gpu, eye, LIGHTS).image for eye in pair.eyes]
    finally:
        gpu.release()
        r.release()
    return both[:, :w], both[:, w:], mono


@pytest.mark.parametrize("passes", [1, 2])
@pytest.mark.parametrize("samples", [0, 4])
def test_stereo_eyes_against_mono_renders(ctx, passes, samples):
    scene = _scene()
    pair = stereo(look((0.5, -4.0, 1.5)), ipd_m=0.3)  # a wide baseline: the eyes differ a lot
    left, right, (mono_l, mono_r) = _stereo_and_mono(ctx, scene, pair, (160, 120), samples, passes)
    assert (mono_l[..., 3] > 0).mean() > 0.9 and np.abs(mono_l.astype(int) - mono_r).max() > 50
    if passes == 2:  # the left eye's viewport is the mono one: the very same pixels
        assert np.array_equal(left, mono_l)
    for got, want in ((left, mono_l), (right, mono_r)):
        d = np.abs(got.astype(int) - want).max(axis=2)
        # Float rounding of the window coordinates moves a sample by far less than a pixel:
        # a level here and there, more only where a flake texel boundary passes a pixel
        # centre (the flakes are per-texel sparkles).
        assert (d > 0).mean() < 2e-3 and (d > 1).mean() < 5e-4, ((d > 0).sum(), (d > 1).sum())


def test_stereo_needs_an_even_width(ctx):
    r = Renderer((101, 64), samples=0, ctx=ctx)
    gpu = r.upload(_scene())
    try:
        with pytest.raises(Exception, match="even target width"):
            r.draw(gpu, stereo(look((0.5, -4.0, 1.5))), LIGHTS)
    finally:
        gpu.release()
        r.release()


def _grid_scene(n=5, spacing=3.0):
    """n x n small spheres in the z = 0 plane, one material: n^2 parts of one batch."""
    items = []
    for i in range(n):
        for j in range(n):
            m = np.eye(4)
            m[:3, 3] = [(i - (n - 1) / 2) * spacing, (j - (n - 1) / 2) * spacing, 0.0]
            items.append(dict(sphere(8, 16), material=0, matrix=m))
    return build_scene([ndf_material()], items)


def test_frustum_planes_and_boxes():
    cam = Camera(eye=np.array([0.0, -10.0, 0.0]), target=np.zeros(3), up=np.array([0.0, 0.0, 1.0]),
                 fov_y_deg=30.0, near=0.1, far=50.0)
    planes = frustum_planes(cam.view_projection(1.0))
    pts = np.random.default_rng(1).uniform(-30, 30, (4000, 3))
    c = (cam.view_projection(1.0) @ np.c_[pts, np.ones(len(pts))].T).T
    inside = np.all(np.abs(c[:, :3]) <= c[:, 3:4], axis=1) & (c[:, 3] > 0)
    got = boxes_in_frustum(planes, pts, pts)  # zero-size boxes: exact point tests
    assert np.array_equal(got, inside)
    # A box straddling a plane is kept, one wholly behind the eye is not.
    assert boxes_in_frustum(planes, np.array([[-1.0, -1, -1]]), np.array([[30.0, 1, 1]]))[0]
    assert not boxes_in_frustum(planes, np.array([[-1.0, -30, -1]]), np.array([[1.0, -20, 1]]))[0]


def test_culling_keeps_the_picture_and_drops_unseen_parts(ctx):
    scene = _grid_scene()
    # Close to the middle sphere, looking down: most of the grid is outside the view.
    cam = Camera(eye=np.array([0.0, -1.0, 6.0]), target=np.zeros(3), up=np.array([0.0, 1.0, 0.0]),
                 fov_y_deg=30.0, near=0.1, far=40.0)
    r = Renderer((96, 96), samples=0, ctx=ctx, strict=True)
    gpu = r.upload(scene)
    try:
        kept = r.visible_ranges(gpu, cam, batched=False)
        everything = r.visible_ranges(gpu, cam, batched=False, cull=False)
        assert len(everything[0]) == 25 and 1 <= len(kept[0]) < 10
        merged = r.visible_ranges(gpu, cam)
        assert sum(c for _, c in merged[0]) == sum(c for _, c in kept[0])
        assert len(merged[0]) <= len(kept[0])
        # Every part that shows a pixel is kept: the pictures are the same.
        r.draw(gpu, cam, LIGHTS, cull=True)
        r.finish_frame()
        a = np.frombuffer(r.out_tex.read(), np.uint8).copy()
        r.draw(gpu, cam, LIGHTS, cull=False)
        r.finish_frame()
        b = np.frombuffer(r.out_tex.read(), np.uint8)
        assert np.array_equal(a, b)
        assert (a.reshape(-1, 4)[:, 3] > 0).mean() > 0.05
        # Seen from far away, every part is kept.
        far = Camera(eye=np.array([0.0, -60.0, 30.0]), target=np.zeros(3), up=np.array([0.0, 0.0, 1.0]),
                     fov_y_deg=30.0, near=1.0, far=200.0)
        assert len(r.visible_ranges(gpu, far, batched=False)[0]) == 25
        assert r.visible_ranges(gpu, far) == [[(0, len(scene.batches[0].indices))]]  # one draw call
    finally:
        gpu.release()
        r.release()


def _lod_scene(distances, thresholds=(0.5, 0.1, 0.0)):
    """One group per distance along +y: level 0 a fine sphere, level 1 a coarse one, level 2 a
    coarser one, each level its own material so a picture tells which was drawn."""
    mats = [Material(name=f"level {k}", model="pbr", base_color_factor=(c, 0.2, 1 - c, 1.0))
            for k, c in enumerate((1.0, 0.5, 0.0))]
    items = []
    for g, d in enumerate(distances):
        m = np.eye(4)
        m[:3, 3] = [0.0, d, 0.0]
        for level, res in enumerate(((24, 48), (8, 16), (4, 8))):
            items.append(dict(sphere(*res), material=level, matrix=m, lod=(g, level)))
    return build_scene(mats, items, lod_thresholds=[list(thresholds)] * len(distances))


def test_lod_levels_follow_screen_coverage(ctx):
    # Sphere diameter 2 m, box diagonal 2 sqrt(3); coverage = diag / (2 d tan(15 deg)).
    distances = [4.0, 20.0, 200.0]
    scene = _lod_scene(distances)
    cam = Camera(eye=np.array([0.0, 0.0, 0.0]), target=np.array([0.0, 1.0, 0.0]), up=np.array([0.0, 0.0, 1.0]),
                 fov_y_deg=30.0, near=0.1, far=500.0)
    diag = 2 * math.sqrt(3)
    cover = [diag / (2 * d * math.tan(math.radians(15))) for d in distances]
    want = [0 if c >= 0.5 else (1 if c >= 0.1 else 2) for c in cover]
    assert want == [0, 1, 2]
    assert list(lod_levels(scene, [cam], 1.0)) == want
    # Below the last threshold nothing is drawn (MSFT_lod), inside the sphere the finest.
    cut = _lod_scene(distances, thresholds=(0.5, 0.1, 0.05))
    assert list(lod_levels(cut, [cam], 1.0)) == [0, 1, -1]
    inside = Camera(eye=np.array([0.0, 4.2, 0.0]), target=np.array([0.0, 5.0, 0.0]), up=np.array([0.0, 0.0, 1.0]))
    assert lod_levels(scene, [inside], 1.0)[0] == 0
    r = Renderer((64, 64), samples=0, ctx=ctx, strict=True)
    gpu = r.upload(scene)
    try:
        ranges = r.visible_ranges(gpu, cam, batched=False, cull=False)
        # Batch k holds level k of every group: group g's part is drawn only in batch want[g].
        assert [len(x) for x in ranges] == [want.count(k) for k in range(3)]
        off = r.visible_ranges(gpu, cam, batched=False, cull=False, lod=False)
        assert [len(x) for x in off] == [3, 0, 0]
        assert scene.n_triangles == sum(b.n_triangles for b in scene.batches[:1])  # level 0 counts
    finally:
        gpu.release()
        r.release()


def test_lods_of_a_prep_file(tmp_path):
    """A prep file with MSFT_lod: the loader keeps every level, far away the renderer draws
    fewer triangles than up close, and lods=False reads the full meshes alone."""
    from conftest import RIM

    from prep.render import camera as cammod
    from prep.render.scene import load_gltf

    from prep.config.settings import Settings
    from prep.pipeline import convert_file

    glb = tmp_path / "rim.glb"
    entry = convert_file(str(RIM), str(glb), Settings.from_options(chord_tolerance_mm=0.5, lods=(0.25, 0.05),
                                                                   material="plain"))
    assert entry["status"] == "ok", entry["error"]
    scene, plain = load_gltf(glb), load_gltf(glb, lods=False)
    assert scene.lod_thresholds is not None and plain.lod_thresholds is None
    assert scene.n_triangles == plain.n_triangles
    cam = cammod.fit(scene.bounds_min, scene.bounds_max, up=np.array([0.0, 1.0, 0.0]))
    ctx = create_context()
    r = Renderer((64, 64), samples=0, ctx=ctx)
    gpu = r.upload(scene)
    try:
        def drawn(c):
            return sum(n for ranges in r.visible_ranges(gpu, c) for _, n in ranges) // 3
        near = drawn(cam)
        far_eye = cam.target + (cam.eye - cam.target) * 200.0
        far = drawn(Camera(eye=far_eye, target=cam.target, up=cam.up, near=1.0, far=1e4))
        assert near == plain.n_triangles and far < near / 4, (near, far)
    finally:
        gpu.release()
        r.release()
        ctx.release()


def test_preview_stereo_cli(tmp_path, capsys):
    from prep.cli import main

    glb = tmp_path / "s.glb"
    _write_sample(glb)
    png = tmp_path / "s.png"
    assert main(["preview", str(glb), "-o", str(png), "--size", "48x32", "--stereo", "--ipd", "80"]) == 0
    from PIL import Image

    img = np.asarray(Image.open(png))
    assert img.shape[:2] == (32, 96)
    assert np.abs(img[:, :48].astype(int) - img[:, 48:]).max() > 0  # the eyes differ
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["preview", str(glb), "-o", str(png), "--stereo", "--ipd", "-3"])
    assert e.value.code == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("prep: error:")]
    assert len(err) == 1 and "--ipd" in err[0] and ">= 0 mm" in err[0], err


def _write_sample(path):
    from test_render import _sample_glb

    _sample_glb(path)
