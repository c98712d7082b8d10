"""Tangent frames (`prep.mesh.tangents`) on real OCCT meshes, against the exact geometry and the
reference MikkTSpace: no mocks, every assertion on a measured quantity.

Parts are built with cadquery, written to STEP in a temporary folder and read back with
`prep.kernel.read.read_cad`, then meshed with `prep.kernel.tessellate.mesh_prototype`; the rim comes from
sample_cad/ (meshed once per session, conftest.sample_mesh). The reference is the npm package `mikktspace` (WebAssembly build of
gltf-rs/mikktspace, pinned in prep/gltf/validator/package.json, installed into .tools by the
Makefile), run through Node by tests/mikk.mjs on unindexed per-corner arrays.

Texture coordinates are the surface parameters: mesh_prototype's output is not welded
across faces, so part.surface_uv is per face, and MikkTSpace's tangent then follows the
u direction, which makes its output meaningful to compare with the exact surface too.

Run with -s to see the measured numbers.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
from pathlib import Path

import cadquery as cq
import numpy as np
import pytest
from conftest import REPO, step_proto

from prep.mesh.part import Part
from prep.kernel.surface import FaceSurfaces  # noqa: E402
from prep.mesh.tangents import (TangentSplit, axis_tangents, frame_errors, surface_tangents,
                           uv_tangents, with_tangents)
from prep.kernel.tessellate import MeshSettings, mesh_prototype

MIKK_SCRIPT = Path(__file__).resolve().parent / "mikk.mjs"
MIKK_PACKAGE = REPO / ".tools" / "node_modules" / "mikktspace"
ACCEPT = 1e-3  # the bound on each frame error


# --------------------------------------------------------------------------- helpers

SHAPES = {
    "torus": (lambda: cq.Solid.makeTorus(20.0, 5.0), 0.02),
    "sphere": (lambda: cq.Workplane().sphere(10.0), 0.02),
    "cone": (lambda: cq.Solid.makeCone(10.0, 0.0, 20.0), 0.02),
    "cylinder": (lambda: cq.Workplane().cylinder(20.0, 8.0), 0.02),
    "box": (lambda: cq.Workplane().box(10.0, 20.0, 30.0), 0.05),
}
# Texture scale per shape (radians to mm where the parameter is an angle); a uniform scale
# per axis does not change any tangent direction, it only makes the UVs plausible.
UV_SCALE = {"torus": (20.0, 5.0), "sphere": (10.0, 10.0), "cone": (10.0, 1.0),
            "cylinder": (8.0, 1.0), "box": (1.0, 1.0), "rim": (1.0, 1.0)}


@pytest.fixture(scope="module")
def meshed(tmp_path_factory, sample_mesh):
    """name -> (Part, faces); meshed once per module, the rim (at 0.1 mm) once per session."""
    folder = tmp_path_factory.mktemp("tangents")
    cache: dict[str, tuple[Part, tuple]] = {}

    def get(name: str):
        if name not in cache:
            if name == "rim":
                proto, part, _ = sample_mesh("rim.step", 0.1)
            else:
                make, tol = SHAPES[name]
                proto = step_proto(make(), folder, name)
                part, _ = mesh_prototype(proto, MeshSettings(chord_tolerance_mm=tol))
            cache[name] = (part, proto.faces)
        return cache[name]

    return get


def texcoord_of(part: Part, name: str) -> np.ndarray:
    return (part.surface_uv * np.array(UV_SCALE[name])).astype(np.float32)


def angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between rows, degrees; atan2 keeps small angles exact."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1),
                                 np.einsum("ij,ij->i", a, b)))


def assert_frames(normals, tangent, label: str) -> dict:
    err = frame_errors(normals, tangent)
    print(f"\n  {label}: n={err['count']} | |T|-1 | {err['max_length_error']:.2e}  "
          f"|T.N| {err['max_normal_dot']:.2e}  | |w|-1 | {err['max_w_error']:.2e}")
    assert err["finite"], label
    assert err["max_length_error"] <= ACCEPT, (label, err)
    assert err["max_normal_dot"] <= ACCEPT, (label, err)
    assert err["max_w_error"] <= ACCEPT, (label, err)
    return err


def mikk_problem() -> str | None:
    if shutil.which("node") is None:
        return "node is not on PATH (needed to run the reference MikkTSpace)"
    if not (MIKK_PACKAGE / "package.json").is_file():
        return (f"npm package mikktspace not installed under {MIKK_PACKAGE.parent}; run "
                f"`rm -f .tools/.installed && make .tools/.installed` in {REPO}")
    return None


def reference_mikk(positions, normals, texcoord, triangles, tmp_path: Path) -> np.ndarray:
    """MikkTSpace per corner (3m, 4) float32, its own w sign, from the npm package."""
    corners = np.asarray(triangles).ravel()
    pos = np.asarray(positions)[corners].astype("<f4")
    nor = np.asarray(normals)[corners].astype("<f4")
    uv = np.asarray(texcoord)[corners].astype("<f4")
    src, dst = tmp_path / "mikk_in.bin", tmp_path / "mikk_out.bin"
    src.write_bytes(np.uint32(len(corners)).tobytes() + pos.tobytes() + nor.tobytes() + uv.tobytes())
    env = dict(os.environ, PREP_MIKKTSPACE_MODULE=str(MIKK_PACKAGE.resolve()))
    proc = subprocess.run([shutil.which("node"), str(MIKK_SCRIPT), str(src), str(dst)],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = np.frombuffer(dst.read_bytes(), dtype="<f4").reshape(-1, 4)
    assert len(out) == len(corners)
    return out


def per_corner(tangent: np.ndarray, split: TangentSplit) -> np.ndarray:
    return tangent[split.triangles.ravel()]


# --------------------------------------------------------------------------- exact surface

def test_torus_surface_tangent_follows_analytic_d_ds(meshed):
    """x = (R + r cos t) cos s, y = (R + r cos t) sin s, z = r sin t: d/ds is along
    (-sin s, cos s, 0). OCCT's torus has u = s, so surface_tangents("u") must match it."""
    part, faces = meshed("torus")
    t = surface_tangents(part, FaceSurfaces(faces), "u")
    s = np.arctan2(part.positions[:, 1], part.positions[:, 0])
    analytic = np.column_stack([-np.sin(s), np.cos(s), np.zeros_like(s)])
    ang = angles_deg(t[:, :3], analytic)
    print(f"\n  torus: {len(ang)} vertices, angle to d/ds max {ang.max():.2e} deg, "
          f"median {np.median(ang):.2e} deg")
    assert ang.max() <= 1.0
    assert_frames(part.normals, t, "torus surface_u")
    assert np.array_equal(with_tangents(part, "surface_u", FaceSurfaces(faces)).tangent, t)
    # v runs around the tube: d/dt is along (-sin t cos s, -sin t sin s, cos t).
    tv = surface_tangents(part, FaceSurfaces(faces), "v")
    p = part.positions
    rho = np.hypot(p[:, 0], p[:, 1])
    tt = np.arctan2(p[:, 2], rho - 20.0)
    d_dt = np.column_stack([-np.sin(tt) * np.cos(s), -np.sin(tt) * np.sin(s), np.cos(tt)])
    ang_v = angles_deg(tv[:, :3], d_dt)
    print(f"  torus: angle of surface_v to d/dt max {ang_v.max():.2e} deg")
    assert ang_v.max() <= 1.0


@pytest.mark.parametrize("name", ["sphere", "cone", "box", "rim", "torus", "cylinder"])
def test_acceptance_maxima(meshed, name):
    """The three frame errors stay <= 1e-3 for every source, poles and apexes included."""
    part, faces = meshed(name)
    tangent, split = uv_tangents(part.positions, part.normals, texcoord_of(part, name),
                                 part.triangles)
    assert split.n_added == 0, "surface UVs are consistent per face: nothing to split"
    assert_frames(split.take(part.normals), tangent, f"{name} uv_tangents")
    for d in ("u", "v"):
        assert_frames(part.normals, surface_tangents(part, FaceSurfaces(faces), d), f"{name} surface_{d}")
    for axis in ((0, 1, 0), (0, 0, 1), (1, 1, 1)):
        assert_frames(part.normals, axis_tangents(part.normals, axis), f"{name} axis {axis}")


def test_singular_points_are_finite_and_in_plane(meshed):
    """At the sphere poles and the cone apex ∂S/∂u vanishes; the frames there must still
    be finite, unit and orthogonal to the (pooled) normal."""
    for name in ("sphere", "cone"):
        part, faces = meshed(name)
        p = part.positions
        tip = np.flatnonzero(np.isclose(np.abs(p[:, 2]), np.abs(p[:, 2]).max(), atol=1e-9))
        if name == "cone":  # apex at z = 20 (the top); the base circle is at z = 0
            tip = np.flatnonzero(np.abs(p[:, 2] - p[:, 2].max()) < 1e-9)
        assert len(tip) >= 1
        for d in ("u", "v"):
            t = surface_tangents(part, FaceSurfaces(faces), d)[tip]
            dots = np.abs(np.einsum("ij,ij->i", t[:, :3].astype(float), part.normals[tip]))
            print(f"\n  {name} {d}: {len(tip)} singular vertices, |T|-1 "
                  f"{np.abs(np.linalg.norm(t[:, :3], axis=1) - 1).max():.1e}, |T.N| {dots.max():.1e}")
            assert np.isfinite(t).all()
            assert dots.max() <= ACCEPT


def unmirrored_texcoord(part: Part, name: str) -> np.ndarray:
    """Surface texcoords with t flipped per face where the texture would appear mirrored
    from outside (as prep.mesh.uv's surface mode does): glTF w = +1 everywhere."""
    tc = texcoord_of(part, name).astype(np.float64)
    q = tc[part.triangles]
    a, b = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    t_up_area = np.bincount(part.triangle_face, weights=a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
                            minlength=part.n_faces)
    flip = t_up_area[part.vertex_face] > 0
    tc[flip, 1] *= -1
    return tc.astype(np.float32)


def test_surface_frames_are_right_handed_about_the_outward_normal(meshed):
    """w = +1 on FORWARD and REVERSED faces alike (the stored normal carries the
    orientation), and surface_u matches uv_tangents, w included, on unmirrored surface
    texcoords (s along u): the frame of the texture prep.mesh.uv's surface mode makes."""
    from OCP.TopAbs import TopAbs_REVERSED
    n_reversed = 0
    for name in ("box", "cylinder", "torus", "sphere", "cone"):
        part, faces = meshed(name)
        n_reversed += sum(f.Orientation() == TopAbs_REVERSED for f in faces)
        su = surface_tangents(part, FaceSurfaces(faces), "u")
        assert np.all(su[:, 3] == 1) and np.all(surface_tangents(part, FaceSurfaces(faces), "v")[:, 3] == 1)
        tu, split = uv_tangents(part.positions, part.normals, unmirrored_texcoord(part, name),
                                part.triangles)
        assert split.n_added == 0
        agree = float(np.mean(tu[:, 3] == 1))
        ang = angles_deg(su[:, :3], tu[:, :3])
        print(f"\n  {name}: surface_u vs uv_tangents on unmirrored (u, v): w = +1 at {agree:.4f}, "
              f"angle median {np.median(ang):.2e} p99 {np.percentile(ang, 99):.2f} "
              f"max {ang.max():.2f} deg")
        assert agree == 1.0
        assert np.median(ang) < 1.0
    print(f"  REVERSED faces among them: {n_reversed}")
    assert n_reversed > 0, "the shapes should exercise REVERSED faces"


# --------------------------------------------------------------------------- UV special cases

def _mirrored_quad():
    """A 2 x 1 quad in z = 0 (normal +z), two triangles per half; the texture is mirrored
    at x = 1 (u = x on the left, u = 2 - x on the right), so the seam vertices 1 and 4
    carry the same texcoord for both halves."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0]], float)
    nor = np.tile(np.array([0, 0, 1], np.float32), (6, 1))
    uv = np.array([[0, 0], [1, 0], [0, 0], [0, 1], [1, 1], [0, 1]], np.float32)
    tri = np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]], np.int64)
    return pos, nor, uv, tri


def test_mirrored_uvs_split_the_seam(tmp_path):
    pos, nor, uv, tri = _mirrored_quad()
    tangent, split = uv_tangents(pos, nor, uv, tri)
    assert_frames(split.take(nor), tangent, "mirrored quad")
    corner = per_corner(tangent, split).reshape(4, 3, 4)
    left, right = corner[:2].reshape(-1, 4), corner[2:].reshape(-1, 4)
    print(f"  split added {split.n_added} vertices: sources {split.source[6:].tolist()}; "
          f"w left {np.unique(left[:, 3])}, right {np.unique(right[:, 3])}")
    assert split.n_added == 2 and sorted(split.source[6:].tolist()) == [1, 4]
    # glTF: v grows down the image, so with v = y the bitangent (image up) is -y.
    assert np.all(left[:, 3] == -1) and np.all(right[:, 3] == 1)
    assert angles_deg(left[:, :3], np.tile([1, 0, 0], (6, 1))).max() < 1e-4
    assert angles_deg(right[:, :3], np.tile([-1, 0, 0], (6, 1))).max() < 1e-4
    bitangent = np.cross(nor[0], corner[..., :3].reshape(-1, 3)) * corner[..., 3].reshape(-1, 1)
    assert np.allclose(bitangent, [0, -1, 0], atol=1e-6)
    # The two halves no longer share a vertex.
    assert not set(split.triangles[:2].ravel()) & set(split.triangles[2:].ravel())
    problem = mikk_problem()
    if problem is None:
        ref = reference_mikk(pos, nor, uv, tri, tmp_path)
        ours = per_corner(tangent, split)
        print(f"  MikkTSpace: angle max {angles_deg(ours[:, :3], ref[:, :3]).max():.2e} deg, "
              f"w = -w_mikk at {np.mean(ours[:, 3] == -ref[:, 3]):.0%} of corners")
        assert angles_deg(ours[:, :3], ref[:, :3]).max() < 0.01
        assert np.all(ours[:, 3] == -ref[:, 3])


def test_zero_area_triangles_at_a_mirror_seam_split_nothing_more():
    """Two zero-area UV triangles hung on the mirror seam (a vertex above it with the seam
    vertex's texcoord): they carry no handedness, so they must not split vertex 4 a third
    time, and their lone apex still gets a finite frame."""
    pos, nor, uv, tri = _mirrored_quad()
    pos = np.vstack([pos, [1, 2, 0]])
    nor = np.vstack([nor, [0, 0, 1]]).astype(np.float32)
    uv = np.vstack([uv, uv[4]]).astype(np.float32)
    tri = np.vstack([tri, [[3, 4, 6], [4, 5, 6]]])
    tangent, split = uv_tangents(pos, nor, uv, tri)
    assert_frames(split.take(nor), tangent, "mirrored quad with zero-area triangles")
    assert split.n_added == 2 and sorted(split.source[7:].tolist()) == [1, 4]


def test_split_applies_to_a_part():
    pos, nor, uv, tri = _mirrored_quad()
    part = Part(name="quad", positions=pos, normals=nor, surface_uv=uv.astype(float),
                vertex_face=np.zeros(6, np.int32), triangles=tri,
                triangle_face=np.zeros(4, np.int32), face_colors=np.full((1, 4), np.nan, np.float32),
                texcoord=uv)
    out = with_tangents(part, "atlas")
    assert len(out.positions) == 8 and out.tangent.shape == (8, 4)
    # Every corner still sees the same position and texcoord as before the split.
    assert np.array_equal(out.positions[out.triangles], pos[tri])
    assert np.array_equal(out.texcoord[out.triangles], uv[tri])
    assert np.array_equal(with_tangents(part, "axis", axis=(1, 0, 0)).tangent[:, :3],
                          np.tile(np.float32([1, 0, 0]), (6, 1)))


def test_zero_area_uv_triangles_give_finite_frames(meshed):
    """A wavy grid (z = 0.1 sin x) whose texture is clamped at x = 4 (u = min(x, 4): the
    triangles beyond are UV-collinear, zero area) and whose first row repeats the second
    row's v (zero area again), a grid with all texcoords equal, and a CAD mesh with one
    untextured face: finite, unit, orthogonal frames everywhere; the vertices without any
    contribution take their neighbours' direction, which here is d/dx."""
    k = 8
    x, y = np.meshgrid(np.arange(k + 1.0), np.arange(k + 1.0))
    pos = np.column_stack([x.ravel(), y.ravel(), 0.1 * np.sin(x.ravel())])
    idx = np.arange(len(pos)).reshape(k + 1, k + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    tri = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    # Exact normals of z = 0.1 sin x, and its exact d/dx.
    nor = np.column_stack([-0.1 * np.cos(pos[:, 0]), np.zeros(len(pos)), np.ones(len(pos))])
    nor = (nor / np.linalg.norm(nor, axis=1, keepdims=True)).astype(np.float32)
    d_dx = np.column_stack([np.ones(len(pos)), np.zeros(len(pos)), 0.1 * np.cos(pos[:, 0])])
    uv = np.column_stack([np.minimum(pos[:, 0], 4.0), pos[:, 1]]).astype(np.float32)
    uv[pos[:, 1] == 0, 1] = 1.0
    tangent, split = uv_tangents(pos, nor, uv, tri)
    assert_frames(split.take(nor), tangent, "zero-area UV grid")
    assert split.n_added == 0
    lonely = np.flatnonzero((pos[:, 0] >= 5) | (pos[:, 1] == 0))
    ang = angles_deg(tangent[lonely, :3], d_dx[lonely])
    print(f"  {len(lonely)} vertices with zero-area UV triangles only: angle to d/dx max "
          f"{ang.max():.2e} deg")
    assert ang.max() < 1.0

    none, split0 = uv_tangents(pos, nor, np.zeros_like(uv), tri)
    assert_frames(split0.take(nor), none, "all texcoords equal")

    part, _ = meshed("cylinder")
    tc = texcoord_of(part, "cylinder")
    tc[part.vertex_face == part.vertex_face[0]] = 0.0   # one whole face untextured
    t, s = uv_tangents(part.positions, part.normals, tc, part.triangles)
    assert_frames(s.take(part.normals), t, "cylinder with one zero-UV face")


def test_axis_fallback_is_stable(meshed):
    """Where the axis is parallel to the normal (box top and bottom for the z axis), every
    vertex gets the same fixed perpendicular (x, the axis least aligned with z), not noise;
    elsewhere the tangent is the axis projected."""
    part, _ = meshed("box")
    t = axis_tangents(part.normals, (0, 0, 1))
    n = part.normals.astype(float)
    parallel = np.abs(n[:, 2]) > 0.999
    assert parallel.any() and (~parallel).any()
    assert np.allclose(t[parallel, :3], [1, 0, 0], atol=1e-6)
    assert np.allclose(t[~parallel, :3], [0, 0, 1], atol=1e-6)
    assert np.all(t[:, 3] == 1)


def _grid_with_duplicated_column():
    """A curved 4 x 2 grid with non-affine UVs, once indexed and once with the x = 2
    column duplicated for the right half (same position, normal and texcoord)."""
    x, y = np.meshgrid(np.arange(5.0), np.arange(3.0))
    x, y = x.ravel(), y.ravel()
    pos = np.column_stack([x, y, 0.1 * x ** 2])
    nor = np.column_stack([-0.2 * x, np.zeros_like(x), np.ones_like(x)])
    nor = (nor / np.linalg.norm(nor, axis=1, keepdims=True)).astype(np.float32)
    uv = np.column_stack([x, y + 0.15 * x ** 2]).astype(np.float32)
    idx = np.arange(15).reshape(3, 5)
    quads = [(idx[j, i], idx[j, i + 1], idx[j + 1, i + 1], idx[j + 1, i]) for j in range(2) for i in range(4)]
    tri = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], np.int64)
    column = idx[:, 2]
    copies = 15 + np.arange(3)
    remap = np.arange(18)
    remap[column] = copies
    dup_tri = tri.copy()
    right = np.array([min(pos[t, 0]) >= 2 for t in tri])
    dup_tri[right] = remap[tri[right]]
    take = np.r_[np.arange(15), column]
    return (pos, nor, uv, tri), (pos[take], nor[take], uv[take], dup_tri), column, copies


def test_equal_attribute_vertices_are_one_vertex_as_in_mikktspace(tmp_path):
    (pos, nor, uv, tri), (dpos, dnor, duv, dtri), column, copies = _grid_with_duplicated_column()
    joined, _ = uv_tangents(pos, nor, uv, tri)
    welded, split = uv_tangents(dpos, dnor, duv, dtri)
    apart, _ = uv_tangents(dpos, dnor, duv, dtri, weld=False)
    assert split.n_added == 0
    assert angles_deg(welded[copies, :3], welded[column, :3]).max() < 1e-5
    assert angles_deg(welded[column, :3], joined[column, :3]).max() < 1e-5
    gap = angles_deg(apart[copies, :3], apart[column, :3]).max()
    print(f"\n  duplicated column: apart (weld=False) the two copies differ by {gap:.2f} deg")
    assert gap > 0.5
    if mikk_problem() is None:
        ref = reference_mikk(dpos, dnor, duv, dtri, tmp_path)
        ang = angles_deg(per_corner(welded, split)[:, :3], ref[:, :3])
        print(f"  MikkTSpace on the duplicated mesh: max angle to weld=True {ang.max():.2e} deg")
        assert ang.max() < 0.01


# --------------------------------------------------------------------------- reference MikkTSpace

@pytest.mark.parametrize("name", ["cylinder", "sphere", "torus", "cone", "rim"])
def test_agrees_with_reference_mikktspace(meshed, tmp_path, name):
    problem = mikk_problem()
    if problem:
        pytest.skip(problem)
    part, _ = meshed(name)
    tc = texcoord_of(part, name)
    # The same float32 mesh for both: on slivers (OCCT makes some at apexes) float32
    # rounding of the positions alone can turn a tangent by tens of degrees.
    pos = part.positions.astype(np.float32)
    tangent, split = uv_tangents(pos, part.normals, tc, part.triangles)
    ref = reference_mikk(pos, part.normals, tc, part.triangles, tmp_path)
    ours = per_corner(tangent, split)
    ang = angles_deg(ours[:, :3], ref[:, :3])
    w_agree = float(np.mean(ours[:, 3] == -ref[:, 3]))
    print(f"\n  {name}: {len(ang)} corners, angle to MikkTSpace median {np.median(ang):.2e} "
          f"p99 {np.percentile(ang, 99):.2e} max {ang.max():.3f} deg; "
          f"corners over 1 deg {int(np.sum(ang > 1))}; w = -w_mikk at {w_agree:.2%}")
    assert np.median(ang) < 1.0
    assert np.percentile(ang, 99) < 1.0
    assert w_agree == 1.0
