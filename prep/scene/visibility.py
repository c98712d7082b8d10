"""What any view of a scene can see: triangle ID buffers rendered from viewpoints around it.

In:  placements, (part index, world matrix (4, 4) float64, mm) each; per part its positions
     ((n, 3) float64, mm, part frame), triangles ((m, 3) int) and which triangles are
     transparent ((m,) bool); cameras (`prep.render.camera.Camera`, mm), one pixel size.
Out: per placement an (m,) bool array: the triangles that some view saw in at least one
     pixel. Transparent triangles do not hide what is behind them (every layer of them in
     front of the nearest opaque surface counts as seen: depth peeling), unless the caller
     draws them as opaque.
Units: mm; the GL side works relative to the scene's centre, in float32.

Visibility is rendered, not guessed (prep's renderer's OpenGL 3.3 context: Mesa llvmpipe
on a CPU, the GPU's driver where there is one): every triangle of every placement is drawn
into an R32UI target holding 1 + its global index (gl_PrimitiveID plus the draw's base),
without back-face culling, since an open panel shows its back. An ID in the image is a
triangle some view sees; depth precision comes from placing near and far planes at the
scene's bounding sphere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from prep.render.camera import Camera

_VERT = """#version 330 core
uniform mat4 u_mvp;
in vec3 in_pos;
void main() { gl_Position = u_mvp * vec4(in_pos, 1.0); }
"""
_FRAG = """#version 330 core
uniform uint u_base;
out uint id;
void main() { id = u_base + uint(gl_PrimitiveID) + 1u; }
"""
# A peeling layer: keep only fragments in front of the nearest opaque surface and behind
# the layer peeled before (its depth texture; a cleared one, 0, on the first layer).
_PEEL_FRAG = """#version 330 core
uniform uint u_base;
uniform sampler2D u_opaque;
uniform sampler2D u_prev;
out uint id;
void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    float z = gl_FragCoord.z;
    if (z >= texelFetch(u_opaque, p, 0).r || z <= texelFetch(u_prev, p, 0).r) discard;
    id = u_base + uint(gl_PrimitiveID) + 1u;
}
"""
# Transparent layers peeled per view at most; a scene with more nested glass than this
# keeps the rest (counted as seen), so removal stays on the safe side.
MAX_PEEL_LAYERS = 8


@dataclass(frozen=True)
class Mesh:
    """One part as the visibility pass draws it.

    Attributes:
        positions: (n, 3) float64, mm, part frame.
        triangles: (m, 3) int, indices into positions.
        transparent: (m,) bool, triangles that do not occlude (glass).
    """

    positions: np.ndarray
    triangles: np.ndarray
    transparent: np.ndarray


def sphere_directions(n: int) -> np.ndarray:
    """(n, 3) float64 unit vectors spread evenly over the sphere (a Fibonacci lattice):
    the directions the views look from."""
    k = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def exterior_cameras(centre, radius: float, directions: np.ndarray, fov_deg: float,
                     margin: float = 1.05) -> list[Camera]:
    """A camera per direction ((k, 3) unit, from the centre towards the eye), each at the
    distance where its field of view holds the bounding sphere (centre (3,) mm, radius mm)."""
    centre = np.asarray(centre, dtype=np.float64)
    radius = max(float(radius), 1e-6)
    dist = margin * radius / math.sin(math.radians(fov_deg) / 2.0)
    out = []
    for d in np.asarray(directions, dtype=np.float64):
        up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        out.append(Camera(eye=centre + dist * d, target=centre, up=up, fov_y_deg=fov_deg,
                          near=max(dist - radius * 1.01, dist * 1e-4), far=dist + radius * 1.01))
    return out


_CUBE = ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))


def interior_cameras(viewpoints, centre, radius: float) -> list[Camera]:
    """Cameras for the config's viewpoints (`scene.viewpoints`: (position (3,) mm,
    direction (3,) or None, field of view in degrees) each): one view along the direction,
    or, without one, the six 90-degree faces of a cube around the point (all it sees)."""
    centre = np.asarray(centre, dtype=np.float64)
    out = []
    for position, direction, fov_deg in viewpoints:
        eye = np.asarray(position, dtype=np.float64)
        reach = float(np.linalg.norm(eye - centre)) + radius
        near, far = max(reach * 1e-5, 1e-6), reach * 1.01
        dirs = [direction] if direction is not None else _CUBE
        fov = fov_deg if direction is not None else 90.0
        for d in dirs:
            d = np.asarray(d, dtype=np.float64) / np.linalg.norm(d)
            up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
            # A cube face's 90 degrees are its full height; diagonals stay inside the next face.
            out.append(Camera(eye=eye, target=eye + d, up=up, fov_y_deg=fov, near=near, far=far))
    return out


def visible_triangles(meshes: list[Mesh], placements: list[tuple[int, np.ndarray]], cameras: list[Camera],
                      resolution: int, *, ctx=None) -> list[np.ndarray]:
    """Per placement ((part index into meshes, world (4, 4) mm) each) an (m,) bool array of
    the part's triangles that some camera sees. `resolution`: pixels per side of each square
    view. `ctx`: a moderngl context (default: a headless one, `prep.render.renderer`)."""
    import moderngl

    from prep.render.renderer import create_context

    counts = [len(meshes[p].triangles) for p, _ in placements]
    first = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    if not placements or not cameras:
        return [np.zeros(n, dtype=bool) for n in counts]
    own = ctx is None
    ctx = create_context() if own else ctx
    try:
        centre, _ = scene_sphere(meshes, placements)
        opaque_prog = ctx.program(vertex_shader=_VERT, fragment_shader=_FRAG)
        peel_prog = ctx.program(vertex_shader=_VERT, fragment_shader=_PEEL_FRAG)
        draws, lut = _upload(ctx, meshes, placements, centre, first, opaque_prog, peel_prog)
        size = (int(resolution), int(resolution))
        fbo = ctx.framebuffer([ctx.renderbuffer(size, components=1, dtype="u4")], ctx.depth_texture(size))
        peel = _Peel(ctx, size, peel_prog) if any(d.kind == "glass" for d in draws) else None
        hits = np.zeros(len(lut), dtype=bool)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        for cam in cameras:
            view = cam.projection(1.0) @ _translated(cam.view(), centre)
            fbo.use()
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            _draw(draws, view, "opaque")
            hits[_ids(fbo)] = True
            if peel is not None:
                for layer in peel.layers(draws, view, fbo.depth_attachment):
                    hits[layer] = True
        seen = np.zeros(int(first[-1]), dtype=bool)
        seen[lut[1:][hits[1:]]] = True
        return [seen[first[i]:first[i + 1]] for i in range(len(placements))]
    finally:
        if own:
            ctx.release()


class _Peel:
    """Depth peeling of the transparent triangles in front of the opaque depth: layer k
    keeps, per pixel, the nearest glass fragment behind layer k - 1."""

    def __init__(self, ctx, size, prog):
        self.prog = prog
        self.depth = [ctx.depth_texture(size), ctx.depth_texture(size)]
        self.fbos = [ctx.framebuffer([ctx.renderbuffer(size, components=1, dtype="u4")], d) for d in self.depth]
        self.zero = ctx.depth_texture(size)
        zero_fbo = ctx.framebuffer(depth_attachment=self.zero)
        zero_fbo.use()
        zero_fbo.clear(depth=0.0)
        for d in self.depth + [self.zero]:
            d.compare_func = ""  # sampled as depth values, not compared
        prog["u_opaque"].value = 0
        prog["u_prev"].value = 1

    def layers(self, draws, view, opaque_depth):
        opaque_depth.compare_func = ""
        opaque_depth.use(location=0)
        prev = self.zero
        for k in range(MAX_PEEL_LAYERS):
            fbo = self.fbos[k % 2]
            fbo.use()
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            prev.use(location=1)
            _draw(draws, view, "glass")
            layer = _ids(fbo)
            if not (layer > 0).any():
                return
            yield layer
            prev = self.depth[k % 2]
        # Deeper glass than the layers peeled: count all of it as seen (removal stays safe).
        for d in draws:
            if d.kind == "glass":
                yield np.arange(d.base + 1, d.base + 1 + d.count)


@dataclass
class _Draw:
    """One draw call: a placement's opaque or glass triangles."""

    kind: str              # "opaque" or "glass"
    model: np.ndarray      # (4, 4) float64: part frame (about its own origin) to world - centre
    vao: object
    base: int              # IDs base + 1 .. base + count are this draw's primitives
    count: int


def _bounds(meshes, placements):
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for p, world in placements:
        pts = meshes[p].positions
        if not len(pts):
            continue
        a, b = pts.min(axis=0), pts.max(axis=0)
        corners = np.array([[x, y, z] for x in (a[0], b[0]) for y in (a[1], b[1]) for z in (a[2], b[2])])
        w = corners @ world[:3, :3].T + world[:3, 3]
        lo, hi = np.minimum(lo, w.min(axis=0)), np.maximum(hi, w.max(axis=0))
    if not np.isfinite(lo).all():
        lo = hi = np.zeros(3)
    return lo, hi


def scene_sphere(meshes: list[Mesh], placements) -> tuple[np.ndarray, float]:
    """(centre (3,) mm, radius mm) of the placed meshes' world bounding box."""
    lo, hi = _bounds(meshes, placements)
    return (lo + hi) / 2.0, float(np.linalg.norm(hi - lo)) / 2.0


def _translated(view: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """view @ T(centre): the GL side holds world coordinates relative to the centre, so
    float32 keeps its precision far from the origin."""
    out = view.copy()
    out[:, 3] = view[:, :3] @ centre + view[:, 3]
    return out


def _upload(ctx, meshes, placements, centre, first, opaque_prog, peel_prog):
    """The draws (one vertex buffer per part, shared by its placements; an index buffer
    per part and kind) and the lookup from an ID to its global triangle index
    ((n_ids + 1,) int64; entry 0, the background, unused)."""
    buffers: dict = {}
    draws, lut, next_id = [], [np.zeros(1, dtype=np.int64)], 0
    for i, (p, world) in enumerate(placements):
        m = meshes[p]
        if p not in buffers:
            # Each part about its own bounding-box centre: float32 keeps the detail of a
            # small part far from the scene's centre.
            origin = (m.positions.min(axis=0) + m.positions.max(axis=0)) / 2.0 if len(m.positions) else np.zeros(3)
            vbo = ctx.buffer(np.ascontiguousarray(m.positions - origin, dtype="f4").tobytes())
            tri = np.asarray(m.triangles, dtype=np.int64).reshape(-1, 3)
            kinds = {}
            for kind, prog, sel in (("opaque", opaque_prog, ~m.transparent), ("glass", peel_prog, m.transparent)):
                index = np.flatnonzero(sel)
                if len(index):
                    ibo = ctx.buffer(np.ascontiguousarray(tri[index], dtype="u4").tobytes())
                    vao = ctx.vertex_array(prog, [(vbo, "3f", "in_pos")], index_buffer=ibo, index_element_size=4)
                    kinds[kind] = (vao, index)
            buffers[p] = (origin, kinds)
        origin, kinds = buffers[p]
        model = world.copy()
        model[:3, 3] = world[:3, :3] @ origin + world[:3, 3] - centre
        for kind, (vao, index) in kinds.items():
            draws.append(_Draw(kind, model, vao, next_id, len(index)))
            lut.append(first[i] + index)
            next_id += len(index)
    return draws, np.concatenate(lut)


def _draw(draws, view, kind: str) -> None:
    for d in draws:
        if d.kind != kind:
            continue
        prog = d.vao.program
        prog["u_mvp"].write((view @ d.model).T.astype("f4").tobytes())
        prog["u_base"].value = d.base
        d.vao.render()


def _ids(fbo) -> np.ndarray:
    """The IDs in the image, sorted, with 0 (background) where any pixel shows none."""
    return np.unique(np.frombuffer(fbo.read(components=1, dtype="u4"), dtype=np.uint32)).astype(np.int64)
