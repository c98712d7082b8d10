"""The renderer's side of the shader library: chrome, glass and emissive lamps.

In:  a `prep.render.renderer.Renderer` (its context, programs, targets and uniform writers),
     a `GpuScene`, the view's camera (a Camera or a `camera.Stereo` pair) and lights.
Out: the programs' sources, the materials' uniforms and textures, and the transparent pass.
Units: metres; radiance in the lights' units.

Models (prep.render.scene._library_model says which core glTF material gets which):
  * chrome (chrome.frag), lamp (lamp.frag): opaque, drawn like every other model.
  * glass (glass.frag): transparent. Kept out of the depth pre-pass and of the opaque
    shading pass (`split_transparent`), then drawn by `draw_transparent` after every opaque
    part of the view: depth test on (against the opaque depth), depth writes off, one draw
    per part, parts sorted back to front by the distance from the eye (the midpoint of a
    stereo pair's eyes) to the centre of the part's world box (`Batch.part_bounds`); a
    double-sided part draws its back faces first (front faces culled), then its front faces
    (back faces culled), so a closed convex body composites in order; a single-sided one draws
    its front faces only (glTF: back faces of a single-sided material are culled). Each draw
    composites by dual-source blending (GL 3.3 core): rgb = src0 + src1 * dst (ONE,
    SRC1_COLOR), alpha = src0.a + src1.a * dst.a (ONE, SRC1_ALPHA); glass.frag says what the
    two sources hold. The blend runs per sample, so glass keeps MSAA's coverage.

Debug geometry (the reference tests): Mesa aliases the blend's second source with colour
location 1, where the debug attachments start, and dual-source blending allows a single draw
buffer. So with debug_geometry the "glass" program is compiled without PREP_DEBUG_GEOMETRY and
blends into a framebuffer of the colour attachment alone (sharing the depth buffer), and a
second program, "glass_geometry" (with PREP_DEBUG_GEOMETRY, no second source), draws the same
part again, blending off and colour attachment 0 masked, into the debug attachments: they hold
the nearest transparent surface's inputs (the last drawn, back to front), the colour holds the
composite.

Limits: the transparent pass culls and sorts whole parts (intersecting or interleaved glass
parts composite in part order); the glass casts shadows like an opaque part (the shadow pass
draws every part); the diffuse benchmark override draws glass as an opaque part.
"""

from __future__ import annotations

import numpy as np

MODELS = ("chrome", "glass", "lamp")
TRANSPARENT = ("glass",)
GEOMETRY = "_geometry"  # suffix of the debug-geometry variant of a transparent model's program
UNIT_EMISSIVE = 8       # lamp.frag's u_emissive_tex, clear of the other material units
# glBlendFunc factors of ARB_blend_func_extended (core in GL 3.3); moderngl names none of them.
GL_SRC1_COLOR = 0x88F9
GL_SRC1_ALPHA = 0x8589


def program_sources(vertex: str, debug_geometry: bool) -> dict:
    """{key: (vertex, fragment)} that replace or add to the renderer's: every transparent
    model compiled without PREP_DEBUG_GEOMETRY (it blends with two sources), and with
    debug_geometry its "MODEL_geometry" variant with it."""
    from prep.render.renderer import shader_source

    out = {}
    for model in TRANSPARENT:
        out[model] = (vertex, shader_source(f"{model}.frag"))
        if debug_geometry:
            out[model + GEOMETRY] = (vertex, shader_source(f"{model}.frag", defines=("PREP_DEBUG_GEOMETRY",)))
    return out


def material_textures(r, m) -> dict:
    """{unit: texture} of the library's own units (the base colour texture is the
    renderer's); lamp: the emissive texture."""
    if m.model == "lamp" and m.emissive_tex is not None:
        return {UNIT_EMISSIVE: r.texture(m.emissive_tex, lookup=False)}
    return {}


def bind_material(r, key: str, m, textures: dict) -> None:
    """The uniforms of a chrome, glass or lamp material for program `key` (the renderer's
    `_bind_material` adds u_double_sided and the shared texture units)."""
    base = tuple(float(x) for x in m.base_color_factor)
    r._set(key, "u_env_scale", float(m.env_scale))
    if m.model == "lamp":
        r._set(key, "u_base_color", base)
        r._set(key, "u_has_base_tex", m.base_tex is not None)
        r._set(key, "u_emissive", tuple(float(x) for x in m.emissive))
        r._set(key, "u_emissive_strength", float(max(m.emissive_strength, 0.0)))
        r._set(key, "u_has_emissive_tex", m.emissive_tex is not None)
        textures.get(UNIT_EMISSIVE, r.dummy2d).use(UNIT_EMISSIVE)
        return
    r._set(key, "u_roughness", float(m.roughness))
    r._set(key, "u_env_max_lod", r.env_max_lod)
    if m.model == "chrome":
        r._set(key, "u_base_color", base[:3])
        return
    r._set(key, "u_base_color", base)
    r._set(key, "u_has_base_tex", m.base_tex is not None)
    r._set(key, "u_ior", float(max(m.ior, 1.0)))
    r._set(key, "u_transmission", float(np.clip(m.transmission, 0.0, 1.0)))
    r._set(key, "u_thickness", float(max(m.thickness, 0.0)))
    r._set(key, "u_attenuation_color", tuple(float(x) for x in m.attenuation_color))
    r._set(key, "u_inv_attenuation_distance", 1.0 / float(m.attenuation_distance))


def split_transparent(gpu, selected: list, shader) -> tuple[list, dict]:
    """(selected with the transparent batches' ranges emptied, {batch index: their ranges}):
    the opaque passes draw the first, `draw_transparent` the second. With a shader override
    (the benchmark's diffuse) nothing is transparent."""
    if shader is not None:
        return selected, {}
    out, transparent = list(selected), {}
    for i, (_, mat, _, _) in enumerate(gpu.batches):
        if mat.model in TRANSPARENT and selected[i]:
            transparent[i] = selected[i]
            out[i] = []
    return out, transparent


def sorted_parts(gpu, transparent: dict, eye) -> list[tuple[int, int, int]]:
    """(batch index, first index, index count) of every transparent part that the ranges in
    `transparent` draw, far to near: by the distance from `eye` (3,) to the centre of the
    part's world box (a part without a box: of the vertices it uses). Equal distances keep
    the scene's order."""
    eye = np.asarray(eye, np.float64)
    items = []
    for i, ranges in transparent.items():
        b = gpu.batches[i][0]
        first, count = gpu.part_ranges[i]
        drawn = np.zeros(len(first), bool)
        for a, n in ranges:  # merged ranges hold whole consecutive parts
            drawn |= (first >= a) & (first + count <= a + n)
        boxes = b.part_bounds if b.part_bounds is not None and len(b.part_bounds) == len(first) else None
        for k in np.flatnonzero(drawn):
            if boxes is not None:
                centre = (boxes[k, 0] + boxes[k, 1]) / 2.0
            else:
                used = b.positions[b.indices[first[k]:first[k] + count[k]]]
                centre = (used.min(axis=0) + used.max(axis=0)) / 2.0 if len(used) else np.zeros(3)
            items.append((-float(np.linalg.norm(centre - eye)), len(items), i, int(first[k]), int(count[k])))
    items.sort()
    return [(i, f, c) for _, _, i, f, c in items]


def _colour_target(r):
    """The framebuffer glass blends into: the scene target itself where it has one colour
    attachment, else (debug geometry) its colour attachment 0 with its depth buffer alone."""
    fbo = r.scene_fbo
    if len(fbo.color_attachments) == 1:
        return fbo
    cached = getattr(r, "_library_fbo", None)
    if cached is not None and cached[0] is fbo:
        return cached[1]
    release(r)
    colour = r.ctx.framebuffer([fbo.color_attachments[0]], fbo.depth_attachment)
    r._library_fbo = (fbo, colour)
    return colour


def release(r) -> None:
    """Release what this module made on renderer `r` (the debug colour framebuffer)."""
    cached = getattr(r, "_library_fbo", None)
    if cached is not None:
        cached[1].release()
    r._library_fbo = None


def draw_transparent(r, gpu, camera, lights: list, transparent: dict) -> None:
    """The transparent pass of one view into the current viewport of `r.scene_fbo` (see the
    module docstring); transparent: `split_transparent`'s second value."""
    if not transparent:
        return
    from prep.render.camera import Stereo
    from prep.render.renderer import STEREO, _color_mask

    ctx, mgl = r.ctx, r.moderngl
    stereo = isinstance(camera, Stereo)
    eyes = camera.eyes if stereo else (camera,)
    parts = sorted_parts(gpu, transparent, np.mean([e.eye for e in eyes], axis=0))
    suffix, instances = (STEREO, 2) if stereo else ("", 1)
    scene_fbo = r.scene_fbo
    colour_fbo = _colour_target(r)
    geometry = colour_fbo is not scene_fbo
    viewport, depth_mask = ctx.viewport, scene_fbo.depth_mask
    n = len(scene_fbo.color_attachments)
    bound = set()
    try:
        colour_fbo.depth_mask = False
        scene_fbo.depth_mask = False
        ctx.enable(mgl.DEPTH_TEST | mgl.CULL_FACE)
        for i, first, count in parts:
            _, mat, _, textures = gpu.batches[i]
            keys = [(mat.model + suffix, colour_fbo, True)]
            if geometry:
                keys.append((mat.model + GEOMETRY + suffix, scene_fbo, False))
            for key, _, _ in keys:
                if key not in bound:
                    r._bind_view(key, camera)
                    r._bind_lights(key, lights)
                    bound.add(key)
                r._bind_material(key, mat, textures)
            for culled in (("front", "back") if (mat.double_sided or r.two_sided) else ("back",)):
                ctx.cull_face = culled
                for key, fbo, blend in keys:
                    fbo.use()
                    ctx.viewport = viewport
                    if blend:
                        ctx.blend_func = (mgl.ONE, GL_SRC1_COLOR, mgl.ONE, GL_SRC1_ALPHA)
                        ctx.enable(mgl.BLEND)
                    else:  # Mesa rejects a draw to several buffers while the func reads SRC1, blending off or not
                        ctx.disable(mgl.BLEND)
                        ctx.blend_func = mgl.DEFAULT_BLENDING
                        fbo.color_mask = tuple([(False,) * 4] + [(True,) * 4] * (n - 1))
                    gpu.vao(i, key).render(mgl.TRIANGLES, vertices=count, first=first, instances=instances)
    finally:
        ctx.disable(mgl.BLEND | mgl.CULL_FACE)
        ctx.blend_func = mgl.DEFAULT_BLENDING
        ctx.cull_face = "back"
        _color_mask(scene_fbo, True)
        scene_fbo.depth_mask = depth_mask
        scene_fbo.use()
        ctx.viewport = viewport
