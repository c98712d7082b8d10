"""The moderngl renderer: a RenderScene, a camera, lights and an environment in; pixels out.

In:  `prep.render.scene.RenderScene` (world space, m), `prep.render.camera.Camera`,
     `prep.render.lights.Light`s, a cube environment (6, s, s, 3) float32 linear radiance.
Out: `Frame`: `image` (h, w, 4) uint8, sRGB-encoded after the tone map (tonemap.frag:
     exposure, ACES fit, sRGB), alpha = coverage over the background; `linear` (h, w, 4)
     float32, the MSAA-resolved linear radiance before the tone map (alpha = coverage);
     with debug_geometry also the raw interpolated position / normal / tangent / uv.
     Row 0 of every array is the top of the image.
Units: metres, linear radiance in the lights' units.

Passes per frame: (0) where a light casts shadows (`Light.shadows`, the key light of
`lights.studio_rig`) and the renderer's `shadows` is on, the shadow pass: the scene's depth
from that light (shadow.vert + depth.frag) into one shadow map (`Renderer._shadow_pass`,
shadow.glsl reads it); (1) depth pre-pass of every batch with depth.frag, so that (2) the shading
pass (GL_LEQUAL, depth writes off) runs each pixel's material shader once, for the
front-most surface only; both into a 4x MSAA RGBA32F + depth target (the fragment shader runs
once per pixel per primitive, the coverage is per sample); (2b) the transparent parts
(glass, kept out of (1) and (2)) back to front, depth test on, depth writes off, blended onto
what is behind by dual-source blending (`prep.render.library.draw_transparent`); (3) resolve (blit) to a
single-sample float texture; (4) tone map into RGBA8. Draw calls: one per material (the scene
is batched by material on load), or one per part with `batched=False` (the benchmark's
comparison).

Shader sources: each program is mesh.vert (or fullscreen.vert) plus a fragment shader;
`shader_source` puts the #version line and the #defines first (MAX_LIGHTS always, from
`prep.render.lights.MAX_LIGHTS`), brdf.glsl, surface.glsl and shadow.glsl before the material shaders,
and expands `#include "FILE"` lines (lightloop.glsl, the one light loop of the ndf, paint and
pbr shaders). Uniforms are written by name; a name the program's source does not declare is
a renderer bug: `strict=True` (the tests) raises for it, otherwise it is skipped, as are
declared uniforms the compiler dropped because the shader never reads them.

OpenGL 3.3 core; headless through EGL unless the caller passes a context (a window).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from prep.errors import PrepError

from prep.render import environment as envmod
from prep.render import library
from prep.render import lights as lightmod
from prep.render import shadowmap
from prep.render.camera import Camera, Stereo, boxes_in_frustum, frustum_planes
from prep.render.scene import Material, RenderScene

SHADER_DIR = Path(__file__).parent
_MODELS = ("ndf", "paint", "pbr", "cloth")
_UNIT_LUT, _UNIT_FLAKE, _UNIT_PEEL, _UNIT_ENV, _UNIT_BASE = 0, 1, 2, 3, 4
# The texture unit of every sampler uniform any program declares.
_SAMPLER_UNITS = {"u_ndf": _UNIT_LUT, "u_base_lut": _UNIT_LUT, "u_flake_map": _UNIT_FLAKE,
                  "u_peel_map": _UNIT_PEEL, "u_env": _UNIT_ENV, "u_base_tex": _UNIT_BASE}
_UNIT_SHADOW = 10  # the shadow map (shadow.glsl): clear of the material units
_SAMPLER_UNITS["u_shadow_map"] = _UNIT_SHADOW
# cloth.frag: its normal map on a unit of its own, the sheen albedo table on the look-up unit.
_UNIT_NORMAL = 5
_SAMPLER_UNITS.update(u_normal_map=_UNIT_NORMAL, u_sheen_lut=_UNIT_LUT)
# The shader library (prep/render/library.py): chrome, glass (transparent), lamp.
_MODELS += library.MODELS
_SAMPLER_UNITS["u_emissive_tex"] = library.UNIT_EMISSIVE
_GL_TEXTURE_CUBE_MAP_SEAMLESS = 0x884F
_GL_CLIP_DISTANCE0 = 0x3000
STEREO = "+stereo"  # suffix of a program key: the instanced-stereo variant (mesh.vert)
_INCLUDE = re.compile(r'^[ \t]*#include[ \t]+"([\w.]+)"[ \t]*$', re.MULTILINE)
_UNIFORM = re.compile(r"\buniform\s+\w+\s+(\w+)\s*(?:\[[^\]]*\])?\s*;")
_COMMENT = re.compile(r"//[^\n]*|/\*.*?\*/", re.DOTALL)


def create_context(backend: str = "egl"):
    """A headless OpenGL >= 3.3 core context (EGL: the GPU's driver, or Mesa llvmpipe)."""
    import moderngl

    try:
        return moderngl.create_standalone_context(backend=backend, require=330)
    except Exception as e:  # moderngl/glcontext raise bare Exceptions for a missing libEGL
        raise PrepError(f"cannot create a headless OpenGL 3.3 context through {backend.upper()} "
                        f"({' '.join(str(e).split())[:160]}); on Debian install libegl1 libegl-mesa0 "
                        "libgl1-mesa-dri") from None


def shader_source(frag: str, *, defines: tuple[str, ...] = (), with_surface: bool = True) -> str:
    """GLSL 330 source: version line, MAX_LIGHTS and `defines`, brdf.glsl, surface.glsl and
    shadow.glsl, then `frag` with its `#include "FILE"` lines (files beside it) expanded."""
    parts = ["#version 330 core\n"] + [f"#define {d}\n" for d in (f"MAX_LIGHTS {lightmod.MAX_LIGHTS}",) + defines]
    if with_surface:
        parts += [(SHADER_DIR / "brdf.glsl").read_text(), (SHADER_DIR / "surface.glsl").read_text(),
                  (SHADER_DIR / "shadow.glsl").read_text()]
    parts.append(_INCLUDE.sub(lambda m: (SHADER_DIR / m.group(1)).read_text(), (SHADER_DIR / frag).read_text()))
    return "\n".join(parts)


def _vertex_source() -> str:
    return "#version 330 core\n" + (SHADER_DIR / "mesh.vert").read_text()


def declared_uniforms(*sources: str) -> frozenset[str]:
    """Names of the uniforms the GLSL `sources` declare (arrays by their name alone), comments
    ignored: what a renderer may write, whether or not the compiler kept them."""
    return frozenset(m.group(1) for src in sources for m in _UNIFORM.finditer(_COMMENT.sub(" ", src)))


def max_image_side(ctx) -> int:
    """The largest width or height in pixels this context renders: the least of its
    renderbuffer, texture and viewport limits."""
    info = ctx.info
    return int(min(info["GL_MAX_RENDERBUFFER_SIZE"], info["GL_MAX_TEXTURE_SIZE"], *info["GL_MAX_VIEWPORT_DIMS"]))


def lod_levels(scene: RenderScene, eyes, aspect: float) -> np.ndarray:
    """(G,) int: the level of detail each of the scene's MSFT_lod groups draws from `eyes`
    (cameras; the finest level any eye asks for), -1 for a group drawn at no level.

    MSFT_lod: level i is drawn while the group covers at least MSFT_screencoverage[i] of the
    window, the first such level winning; below the last threshold nothing is drawn. The
    coverage is what prep's writer computed its thresholds for (prep.mesh.lod): the
    projected length of the group's box diagonal as a fraction of the window height,
    diag / (2 d tan(fov_y / 2)) at distance d from the eye to the box centre (infinite
    from inside the box's sphere: the finest level)."""
    if scene.lod_thresholds is None or len(scene.lod_thresholds) == 0:
        return np.zeros(0, np.int64)
    thr = scene.lod_thresholds                     # (G, L), +inf past a group's own levels
    lo, hi = scene.lod_bounds[:, 0], scene.lod_bounds[:, 1]
    centre, diag = (lo + hi) / 2.0, np.linalg.norm(hi - lo, axis=1)
    cover = np.zeros(len(thr))
    for e in eyes:
        d = np.linalg.norm(centre - np.asarray(e.eye, np.float64)[None, :], axis=1)
        half_h = 2.0 * np.tan(np.radians(e.fov_y_deg) / 2.0)
        with np.errstate(divide="ignore"):
            c = np.where(d > diag / 2.0, diag / np.maximum(d * half_h, 1e-300), np.inf)
        cover = np.maximum(cover, c)
    ok = cover[:, None] >= thr
    return np.where(ok.any(axis=1), ok.argmax(axis=1), -1)


@dataclass(eq=False)
class Frame:
    image: np.ndarray
    linear: np.ndarray
    debug: dict | None = None


def _color_mask(fbo, on: bool) -> None:
    """Colour writes on or off for every attachment (moderngl wants one mask per attachment)."""
    n = len(fbo.color_attachments)
    fbo.color_mask = (on,) * 4 if n == 1 else tuple([(on,) * 4] * n)


def _cloth_textures(r: Renderer, m: Material) -> dict:
    """cloth.frag's textures: the normal map (a surface texture: repeat, filtered as the
    renderer's surface textures) and the sheen's directional albedo table (a look-up)."""
    from prep.render.reference import sheen_albedo_table

    tex = {_UNIT_LUT: r.texture(sheen_albedo_table(), lookup=True)}
    if m.normal_map is not None:
        tex[_UNIT_NORMAL] = r.texture(m.normal_map, lookup=False)
    return tex


class GpuScene:
    """A RenderScene's buffers, vertex arrays and textures on one context."""

    def __init__(self, renderer: Renderer, scene: RenderScene):
        ctx = renderer.ctx
        self.scene = scene
        self.renderer = renderer
        self.batches = []
        self.textures = []
        self._content = []  # per batch (attribute buffers, index buffer): vaos made on demand
        # Per batch (first index, index count) arrays of its parts: what culling selects from.
        # A batch built without parts is one part.
        self.part_ranges = [(np.array([p[0] for p in b.parts] or [0], np.int64),
                             np.array([p[1] for p in b.parts] or [len(b.indices)], np.int64))
                            for b in scene.batches]
        for b in scene.batches:
            mat = scene.materials[b.material]
            content = [(ctx.buffer(np.ascontiguousarray(b.positions, np.float32)), "3f", "in_position"),
                       (ctx.buffer(np.ascontiguousarray(b.normals, np.float32)), "3f", "in_normal")]
            if b.tangents is not None:
                content.append((ctx.buffer(np.ascontiguousarray(b.tangents, np.float32)), "4f", "in_tangent"))
            if b.uvs is not None:
                content.append((ctx.buffer(np.ascontiguousarray(b.uvs, np.float32)), "2f", "in_uv"))
            if b.colors is not None:
                content.append((ctx.buffer(np.ascontiguousarray(b.colors, np.float32)), "4f", "in_color"))
            ibo = ctx.buffer(np.ascontiguousarray(b.indices, np.uint32))
            self._content.append((content, ibo))
            vaos = {}
            for key in ("depth", "diffuse", mat.model):
                prog = renderer.programs[key]
                vaos[key] = ctx.vertex_array(prog, content, index_buffer=ibo, index_element_size=4,
                                             skip_errors=True)
            self.batches.append((b, mat, vaos, self._material_textures(mat)))

    def _material_textures(self, m: Material) -> dict:
        r = self.renderer
        tex = {}
        if m.model == "ndf":
            tex[_UNIT_LUT] = r.texture(m.ndf, lookup=True)
        elif m.model == "paint":
            if m.base_lut is not None:
                tex[_UNIT_LUT] = r.texture(m.base_lut, lookup=True)
            if m.flake_map is not None:
                tex[_UNIT_FLAKE] = r.texture(m.flake_map, lookup=False)
            if m.peel_map is not None:
                tex[_UNIT_PEEL] = r.texture(m.peel_map, lookup=False)
        elif m.model == "cloth":
            tex.update(_cloth_textures(r, m))
        elif m.base_tex is not None:
            tex[_UNIT_BASE] = r.texture(m.base_tex, lookup=False)
        tex.update(library.material_textures(r, m))
        self.textures += list(tex.values())
        return tex

    def vao(self, i: int, key: str):
        """Batch i's vertex array for program `key`, made on first use (the stereo programs
        are compiled only when a stereo frame is drawn)."""
        vaos = self.batches[i][2]
        if key not in vaos:
            content, ibo = self._content[i]
            if key.endswith(STEREO):  # mesh.vert's per-instance eye index
                content = content + [(self.renderer.eye_index_buffer(), "1f/i", "in_eye")]
            vaos[key] = self.renderer.ctx.vertex_array(self.renderer.program(key), content, index_buffer=ibo,
                                                       index_element_size=4, skip_errors=True)
        return vaos[key]

    def release(self):
        for _, _, vaos, _ in self.batches:
            for v in vaos.values():
                v.release()
        for t in self.textures:
            t.release()


class Renderer:
    """Programs, render targets and the environment on one OpenGL context.

    size: (w, h) pixels; samples: MSAA samples (4; 0 for none, as the reference tests use:
    without MSAA every covered pixel is one fragment, shaded at the pixel centre, exactly
    what the reference evaluates); debug_geometry: also output the interpolated inputs
    (needs samples=0); filtering: "trilinear" (mipmaps, 8x anisotropic) for surface textures,
    or "bilinear" (no mipmaps: what the numpy reference samples); anisotropy: the surface
    textures' maximum anisotropic filtering, None for 8 on hardware and 1 on Mesa's software
    rasterisers (llvmpipe spends about 8x longer on the paint shader's normal maps with 8x);
    two_sided: light back faces with the flipped normal for every material, as if all were
    doubleSided (for files that leave open shells single-sided); False, the default, keeps
    each material's own flag, as glTF says: prep marks its open surfaces doubleSided, and a
    closed solid's back faces never show (where they do, they shade with a normal facing
    away, N.V < 0, the case the numerical guards exist for); strict: writing a uniform that
    the program's source does not declare raises AssertionError instead of being skipped,
    and `written` records, per program, the uniforms written (the tests' check that renderer
    and shaders agree); shadows: the light flagged `Light.shadows` (one at most) casts through
    a shadow map (True, the default; an attribute, switchable between frames; False: every
    light unoccluded, no shadow pass); shadow_map_size: its side in texels (2048: about 1/2000
    of the scene's extent across the light a texel).

    A size over the context's limit (`max_image_side`) or one whose render targets the
    driver cannot allocate raises PrepError, here and in `resize`.
    """

    def __init__(self, size=(800, 600), *, samples: int = 4, ctx=None, debug_geometry: bool = False,
                 filtering: str = "trilinear", anisotropy: float | None = None, two_sided: bool = False,
                 strict: bool = False, shadows: bool = True, shadow_map_size: int = 2048):
        import moderngl

        self.moderngl = moderngl
        self.ctx = ctx if ctx is not None else create_context()
        self.owns_ctx = ctx is None
        self.debug_geometry = debug_geometry
        self.strict = strict
        self.written: dict[str, set[str]] = {}
        self.max_side = max_image_side(self.ctx)
        assert not (debug_geometry and samples), "debug_geometry reads single-sample targets"
        assert filtering in ("trilinear", "bilinear"), filtering
        self.filtering = filtering
        self.two_sided = two_sided
        software = any(k in self.ctx.info.get("GL_RENDERER", "") for k in ("llvmpipe", "softpipe", "swrast"))
        self.anisotropy = float(anisotropy if anisotropy is not None else (1.0 if software else 8.0))
        self.samples = min(int(samples), self.ctx.max_samples) if samples else 0
        self.ctx.enable_direct(_GL_TEXTURE_CUBE_MAP_SEAMLESS)  # no seams between cube faces
        defines = ("PREP_DEBUG_GEOMETRY",) if debug_geometry else ()
        vs = _vertex_source()
        sources = {model: (vs, shader_source(f"{model}.frag", defines=defines)) for model in _MODELS}
        sources.update(library.program_sources(vs, debug_geometry))  # glass: two-source blend variants
        sources["depth"] = (vs, shader_source("depth.frag", with_surface=False))
        sources["diffuse"] = (vs, shader_source("diffuse.frag", with_surface=False))
        sources["shadow"] = ("#version 330 core\n" + (SHADER_DIR / "shadow.vert").read_text(),
                             shader_source("depth.frag", with_surface=False))
        sources["tonemap"] = ("#version 330 core\n" + (SHADER_DIR / "fullscreen.vert").read_text(),
                              "#version 330 core\n" + (SHADER_DIR / "tonemap.frag").read_text())
        self.programs = {}
        self.sources = sources  # mono sources; program() derives the stereo ones from them
        self.declared = {key: declared_uniforms(*src) for key, src in sources.items()}
        try:
            for key, (v, f) in sources.items():
                self.programs[key] = self.ctx.program(vertex_shader=v, fragment_shader=f)
        except self.moderngl.Error as e:  # a driver without GLSL 3.30, or a shader bug
            raise PrepError(f"shader compilation failed: {' '.join(str(e).split())[:300]}") from None
        for key in self.programs:
            for name, unit in _SAMPLER_UNITS.items():
                if name in self.declared[key]:
                    self._set(key, name, unit)
        self.fullscreen = self.ctx.vertex_array(self.programs["tonemap"], [])
        # 1x1 stand-ins so that every sampler has a complete texture of its type bound.
        self.dummy2d = self.ctx.texture((1, 1), 4, np.array([0.5, 0.5, 1.0, 1.0], np.float32).tobytes(), dtype="f4")
        self._init_shadow(shadows, shadow_map_size)
        self.env = None
        self.env_max_lod = 0.0
        self.set_environment(envmod.studio())
        self.size = None
        self._targets = []
        self._half_width = False  # drawing one eye of a two-pass stereo frame (eye_aspect)
        self._eye_index = None    # eye_index_buffer
        try:
            self.resize(size)
        except PrepError:
            self.release()
            raise

    def eye_index_buffer(self):
        """The stereo programs' per-instance attribute: (0, 1) float32, the eye of instance i."""
        if self._eye_index is None:
            self._eye_index = self.ctx.buffer(np.array([0.0, 1.0], np.float32).tobytes())
        return self._eye_index

    def program(self, key: str):
        """Program `key`: a mono one compiled at start, or "MODEL+stereo" (mesh.vert's
        instanced stereo, PREP_STEREO defined in both stages), compiled on first use."""
        if key in self.programs:
            return self.programs[key]
        assert key.endswith(STEREO) and key[:-len(STEREO)] in self.sources, key
        v, f = (src.replace("#version 330 core\n", "#version 330 core\n#define PREP_STEREO\n", 1)
                for src in self.sources[key[:-len(STEREO)]])
        try:
            self.programs[key] = self.ctx.program(vertex_shader=v, fragment_shader=f)
        except self.moderngl.Error as e:
            raise PrepError(f"shader compilation failed: {' '.join(str(e).split())[:300]}") from None
        self.declared[key] = declared_uniforms(v, f)
        for name, unit in _SAMPLER_UNITS.items():
            if name in self.declared[key]:
                self._set(key, name, unit)
        return self.programs[key]

    # --- uniforms --------------------------------------------------------------------------

    def _uniform(self, key: str, name: str):
        """Program `key`'s uniform `name`, or None where the compiler dropped it (declared
        but never read). An undeclared name: AssertionError when strict, else None."""
        if key not in self.declared:
            self.program(key)  # a stereo variant not compiled yet
        if name not in self.declared[key]:
            if self.strict:
                raise AssertionError(f"the renderer writes uniform {name!r}, which the {key} program "
                                     "does not declare")
            return None
        if self.strict:
            self.written.setdefault(key, set()).add(name)
        try:
            return self.programs[key][name]
        except KeyError:
            return None

    def _set(self, key: str, name: str, value) -> None:
        u = self._uniform(key, name)
        if u is not None:
            u.value = value

    def _write(self, key: str, name: str, data) -> None:
        """Write `data` (bytes, or an array of float32 elements) into uniform `name`."""
        u = self._uniform(key, name)
        if u is None:
            return
        if isinstance(data, bytes):
            u.write(data)
            return
        # The compiler may shorten an array to the elements the shader reads.
        n = getattr(u, "array_length", len(data)) or 1
        u.write(np.ascontiguousarray(data[:n], dtype=np.float32).tobytes())

    # --- resources -------------------------------------------------------------------------

    def texture(self, a: np.ndarray, *, lookup: bool):
        """A float texture of `a` (h, w) or (h, w, c), row 0 at t = 0. lookup=True: a table
        (clamp to edge, bilinear, no mipmaps); else a surface texture (repeat, filtering as
        configured)."""
        a = np.asarray(a, np.float32)
        if a.ndim == 2:
            a = a[..., None]
        h, w, c = a.shape
        t = self.ctx.texture((w, h), c, np.ascontiguousarray(a).tobytes(), dtype="f4")
        lin = self.moderngl.LINEAR
        if lookup:
            t.repeat_x = t.repeat_y = False
            t.filter = (lin, lin)
        elif self.filtering == "trilinear":
            t.build_mipmaps()
            t.filter = (self.moderngl.LINEAR_MIPMAP_LINEAR, lin)
            t.anisotropy = self.anisotropy
        else:
            t.filter = (lin, lin)
        return t

    def set_environment(self, faces: np.ndarray):
        """Use `faces` (6, s, s, 3) float32 linear radiance, OpenGL face order, as the cube map."""
        faces = np.asarray(faces, np.float32)
        assert faces.ndim == 4 and faces.shape[0] == 6 and faces.shape[1] == faces.shape[2], faces.shape
        if self.env is not None:
            self.env.release()
        s = faces.shape[1]
        self.env = self.ctx.texture_cube((s, s), 3, np.ascontiguousarray(faces).tobytes(), dtype="f4")
        self.env.build_mipmaps()
        self.env.filter = (self.moderngl.LINEAR_MIPMAP_LINEAR, self.moderngl.LINEAR)
        self.env_max_lod = float(np.log2(s))

    def resize(self, size):
        """Render targets of `size` (w, h) pixels; PrepError for a size the context cannot
        render (over `max_side`, or targets the driver cannot allocate)."""
        w, h = int(size[0]), int(size[1])
        if self.size == (w, h):
            return
        if not (1 <= w <= self.max_side and 1 <= h <= self.max_side):
            raise PrepError(f"image size {w}x{h} is over this OpenGL's limit of {self.max_side} pixels "
                            f"a side ({self.ctx.info.get('GL_RENDERER', 'unknown renderer')})")
        for o in self._targets:
            o.release()
        self._targets = []
        self.size = None
        ctx = self.ctx
        # In creation order: what exists when an allocation fails is released. Every target is
        # attached to a framebuffer, and moderngl checks each for completeness, which is where a
        # failed allocation shows (glGetError is no help: moderngl's rebinding of a released
        # framebuffer leaves GL_INVALID_OPERATION pending in ordinary use).
        targets = []
        try:
            if self.samples:
                targets.append(ctx.renderbuffer((w, h), 4, samples=self.samples, dtype="f4"))
                targets.append(ctx.depth_renderbuffer((w, h), samples=self.samples))
                self.scene_fbo = ctx.framebuffer([targets[0]], targets[1])
                targets.append(self.scene_fbo)
                self.resolved = ctx.texture((w, h), 4, dtype="f4")
                targets.append(self.resolved)
                self.resolve_fbo = ctx.framebuffer([self.resolved])
                targets.append(self.resolve_fbo)
            else:
                self.resolved = ctx.texture((w, h), 4, dtype="f4")
                targets.append(self.resolved)
                attachments = [self.resolved]
                if self.debug_geometry:
                    self.debug_textures = [ctx.texture((w, h), 4, dtype="f4") for _ in range(4)]
                    attachments += self.debug_textures
                    targets += self.debug_textures
                targets.append(ctx.depth_renderbuffer((w, h)))
                self.scene_fbo = ctx.framebuffer(attachments, targets[-1])
                targets.append(self.scene_fbo)
                self.resolve_fbo = None
            self.resolved.filter = (self.moderngl.NEAREST, self.moderngl.NEAREST)
            self.out_tex = ctx.texture((w, h), 4)
            targets.append(self.out_tex)
            self.out_fbo = ctx.framebuffer([self.out_tex])
            targets.append(self.out_fbo)
        except self.moderngl.Error as e:
            for o in targets:
                o.release()
            samples = f"{self.samples}x MSAA " if self.samples else ""
            gib = w * h * 16 * max(self.samples, 1) / 2**30
            raise PrepError(f"cannot allocate render targets of {w}x{h} pixels ({samples}RGBA32F, "
                            f"{gib:.1f} GiB for the colour alone): {' '.join(str(e).split())[:120]}; "
                            f"this OpenGL allows {self.max_side} pixels a side and may have less memory: "
                            "render smaller or with fewer samples") from None
        self.size = (w, h)
        self._targets = targets

    def upload(self, scene: RenderScene) -> GpuScene:
        return GpuScene(self, scene)

    def release(self):
        self._release_shadow()
        library.release(self)
        extra = [self._eye_index] if self._eye_index is not None else []
        for o in self._targets + list(self.programs.values()) + [self.fullscreen, self.dummy2d, self.env] + extra:
            o.release()
        if self.owns_ctx:
            self.ctx.release()

    # --- drawing ---------------------------------------------------------------------------

    def _bind_material(self, key: str, m: Material, textures: dict):
        if m.model == "ndf":
            self._set(key, "u_ndf_scale", float(m.ndf_scale))
            self._set(key, "u_f0", tuple(m.f0))
            self._set(key, "u_ambient", tuple(m.ambient))
            self._set(key, "u_diffuse", tuple(m.diffuse))
            self._set(key, "u_specular", tuple(m.specular))
        elif m.model == "paint":
            mode = 0 if m.base_lut is not None else (2 if m.use_vertex_color else 1)
            self._set(key, "u_base_mode", mode)
            self._set(key, "u_base_color", tuple(m.base_color))
            self._set(key, "u_specular_color", tuple(m.specular_color))
            self._set(key, "u_specular_exponent", float(m.specular_exponent))
            self._set(key, "u_has_flakes", m.flake_map is not None)
            self._set(key, "u_flake_tiling", float(m.flake_tiling))
            self._set(key, "u_flake_scale", float(m.flake_scale))
            self._set(key, "u_flake_color", tuple(m.flake_color))
            self._set(key, "u_flake_exponent", float(m.flake_exponent))
            self._set(key, "u_flake_fade_start", float(m.flake_fade_start))
            self._set(key, "u_flake_fade_end", float(m.flake_fade_end))
            self._set(key, "u_clearcoat_f0", float(m.clearcoat_f0))
            self._set(key, "u_has_peel", m.peel_map is not None)
            self._set(key, "u_peel_tiling", float(m.peel_tiling))
            self._set(key, "u_peel_scale", float(m.peel_scale))
            self._set(key, "u_env_scale", float(m.env_scale))
        elif m.model == "cloth":
            self._bind_cloth(key, m)
        elif m.model in library.MODELS:
            library.bind_material(self, key, m, textures)
        else:
            self._set(key, "u_base_color", tuple(m.base_color_factor))
            self._set(key, "u_has_base_tex", m.base_tex is not None)
            self._set(key, "u_metallic", float(m.metallic))
            self._set(key, "u_roughness", float(m.roughness))
            self._set(key, "u_anisotropy", float(np.clip(m.anisotropy, 0.0, 1.0)))
            self._set(key, "u_aniso_dir", (float(np.cos(m.anisotropy_rotation)),
                                           float(np.sin(m.anisotropy_rotation))))
            self._set(key, "u_clearcoat", float(np.clip(m.clearcoat, 0.0, 1.0)))
            self._set(key, "u_clearcoat_roughness", float(m.clearcoat_roughness))
            self._set(key, "u_env_scale", 1.0)
            self._set(key, "u_env_max_lod", self.env_max_lod)
        self._set(key, "u_double_sided", bool(m.double_sided or self.two_sided))
        for unit in (_UNIT_LUT, _UNIT_FLAKE, _UNIT_PEEL, _UNIT_BASE, _UNIT_NORMAL):
            textures.get(unit, self.dummy2d).use(unit)

    def _bind_cloth(self, key: str, m: Material) -> None:
        """cloth.frag's material uniforms (leather, fabric)."""
        self._set(key, "u_base_color", tuple(float(x) for x in m.base_color_factor[:3]))
        self._set(key, "u_roughness", float(m.roughness))
        self._set(key, "u_has_normal_map", m.normal_map is not None)
        self._set(key, "u_normal_tiling", tuple(float(x) for x in m.normal_tiling))
        self._set(key, "u_normal_scale", float(m.normal_scale))
        self._set(key, "u_sheen_color", tuple(float(x) for x in m.sheen_color))
        self._set(key, "u_sheen_roughness", float(m.sheen_roughness))
        self._set(key, "u_env_max_lod", self.env_max_lod)

    def draw(self, gpu: GpuScene, camera, lights, *, depth_prepass: bool = True, batched: bool = True,
             shader: str | None = None, cull: bool = True, lod: bool = True, stereo_passes: int = 1):
        """Render into the scene target (no read-back, no tone map): what the benchmark times.

        camera: a Camera, or a `camera.Stereo` pair: both eyes into the double-wide target,
        left eye in the left half (size the renderer (2 w, h) for eyes of w x h), in one pass
        over the geometry (stereo_passes=1: two instances per draw call, mesh.vert) or in two
        (stereo_passes=2: each eye drawn as a mono camera into its half's viewport: the very
        pixels of a mono render of that eye, which the one-pass squeeze matches only to float
        rounding of the window coordinates).
        shader: None (each material's own), or "diffuse" for every batch (the benchmark's
        minimal shader). cull: skip parts whose world box lies outside every eye's frustum;
        lod: draw each MSFT_lod group at the level its screen coverage selects (else level 0
        always). See `visible_ranges`."""
        ctx, mgl = self.ctx, self.moderngl
        w, h = self.size
        lights = list(lights)
        stereo = isinstance(camera, Stereo)
        if stereo and w % 2:
            raise PrepError(f"a stereo frame needs an even target width (two eyes side by side), got {w}")
        assert stereo_passes in (1, 2), stereo_passes
        eyes = camera.eyes if stereo else (camera,)
        levels = lod_levels(gpu.scene, eyes, self.eye_aspect(camera)) if lod else None
        selected = self.visible_ranges(gpu, camera, batched=batched, cull=cull, levels=levels)
        # Before the camera's passes; the diffuse override reads no shadow.
        self._shadow_pass(gpu, camera, lights, enabled=shader is None, batched=batched, levels=levels)
        self.scene_fbo.use()
        ctx.viewport = (0, 0, w, h)
        self.scene_fbo.depth_mask = True
        _color_mask(self.scene_fbo, True)
        self.scene_fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(mgl.DEPTH_TEST)
        ctx.disable(mgl.CULL_FACE | mgl.BLEND)  # CAD shells are often open: draw both sides
        ctx.depth_func = "<="
        self.env.use(_UNIT_ENV)
        try:
            if stereo and stereo_passes == 2:
                self._half_width = True
                for e, eye in enumerate(camera.eyes):
                    ctx.viewport = (e * (w // 2), 0, w // 2, h)
                    self._draw_view(gpu, eye, lights, selected, shader=shader, depth_prepass=depth_prepass)
            else:
                if stereo:
                    ctx.enable_direct(_GL_CLIP_DISTANCE0)
                self._draw_view(gpu, camera, lights, selected, shader=shader, depth_prepass=depth_prepass)
        finally:
            if stereo:
                ctx.disable_direct(_GL_CLIP_DISTANCE0)
            self._half_width = False
            ctx.viewport = (0, 0, w, h)
            self.scene_fbo.depth_mask = True

    def _draw_view(self, gpu: GpuScene, camera, lights: list, selected, *, shader, depth_prepass: bool):
        """The camera passes of `draw` for one view (a Camera, or a Stereo pair drawn instanced)
        into the current viewport: the depth pre-pass, then every batch's shading pass, then
        the transparent parts (glass: `library.draw_transparent`, back to front)."""
        mgl = self.moderngl
        stereo = isinstance(camera, Stereo)
        suffix = STEREO if stereo else ""
        instances = 2 if stereo else 1
        selected, transparent = library.split_transparent(gpu, selected, shader)
        if depth_prepass:
            key = "depth" + suffix
            self._bind_view(key, camera)
            _color_mask(self.scene_fbo, False)
            self.scene_fbo.depth_mask = True
            for i, ranges in enumerate(selected):
                vao = gpu.vao(i, key) if ranges else None
                for first, count in ranges:
                    vao.render(mgl.TRIANGLES, vertices=count, first=first, instances=instances)
            _color_mask(self.scene_fbo, True)
            self.scene_fbo.depth_mask = False  # depth is final: shade the front-most surface only
        for i, (b, mat, _, textures) in enumerate(gpu.batches):
            ranges = selected[i]
            if not ranges:
                continue
            model = shader or mat.model
            assert model in ("diffuse", mat.model), "shader override: diffuse only"
            key = model + suffix
            self._bind_view(key, camera)
            self._bind_lights(key, lights)
            if model != "diffuse":  # the benchmark's one-line shader reads the first light's direction only
                self._bind_material(key, mat, textures)
                if mat.model == "paint" and mat.base_lut is None and b.colors is not None:
                    self._set(key, "u_base_mode", 2)  # no LUT: COLOR_0 beats the constant
            vao = gpu.vao(i, key)
            for first, count in ranges:
                vao.render(mgl.TRIANGLES, vertices=count, first=first, instances=instances)
        library.draw_transparent(self, gpu, camera, lights, transparent)

    def eye_aspect(self, camera) -> float:
        """Width / height of one eye's picture: the target's, or half of it for a Stereo pair
        (and for each eye of a two-pass stereo frame)."""
        w, h = self.size
        return (w / 2 if isinstance(camera, Stereo) or self._half_width else w) / h

    def visible_ranges(self, gpu: GpuScene, camera, *, batched: bool = True, cull: bool = True,
                       lod: bool = True, levels: np.ndarray | None = None) -> list[list[tuple[int, int]]]:
        """Per batch, the (first index, index count) ranges to draw from `camera` (a Camera or
        a Stereo pair): the parts of the selected level of detail (`lod_levels`, or `levels`
        where the caller has them; level 0 of every group with lod=False and no levels) whose
        world box meets some eye's frustum (every part with cull=False). batched=True merges
        neighbouring parts into one range (one draw call for a batch whose parts are all
        drawn), else one range per part."""
        eyes = camera.eyes if isinstance(camera, Stereo) else (camera,)
        aspect = self.eye_aspect(camera)
        scene = gpu.scene
        if levels is None and lod:
            levels = lod_levels(scene, eyes, aspect)
        planes = [frustum_planes(e.view_projection(aspect)) for e in eyes] if cull else []
        out = []
        for i, b in enumerate(scene.batches):
            first, count = gpu.part_ranges[i]
            keep = np.ones(len(first), bool)
            if b.part_lods is not None and len(b.part_lods) == len(first):
                group, level = b.part_lods[:, 0], b.part_lods[:, 1]
                want = (levels[np.maximum(group, 0)] if levels is not None and len(levels)
                        else np.zeros(len(first), np.int64))
                keep &= np.where(group >= 0, level == want, True)
            if planes and b.part_bounds is not None and len(b.part_bounds) == len(first):
                seen = np.zeros(len(first), bool)
                for pl in planes:
                    seen |= boxes_in_frustum(pl, b.part_bounds[:, 0], b.part_bounds[:, 1])
                keep &= seen
            idx = np.flatnonzero(keep)
            if not batched:
                out.append([(int(first[k]), int(count[k])) for k in idx])
                continue
            if len(idx) == 0:
                out.append([])
                continue
            # Runs of consecutive parts are contiguous index ranges (build_scene appends).
            breaks = np.flatnonzero(np.diff(idx) != 1)
            starts = idx[np.concatenate([[0], breaks + 1])]
            ends = idx[np.concatenate([breaks, [len(idx) - 1]])]
            out.append([(int(first[a]), int(first[e] + count[e] - first[a])) for a, e in zip(starts, ends)])
        return out

    def _bind_view(self, key: str, camera) -> None:
        """The camera's uniforms for program `key`: view-projection and eye position (both
        eyes' for a Stereo pair and a "+stereo" program). Every pass that draws scene geometry
        from the camera binds through here."""
        aspect = self.eye_aspect(camera)
        eyes = camera.eyes if isinstance(camera, Stereo) else (camera,)
        assert (len(eyes) == 2) == key.endswith(STEREO), (key, len(eyes))
        mats = np.concatenate([e.view_projection(aspect).T.reshape(-1) for e in eyes]).astype(np.float32)
        self._write(key, "u_view_projs" if len(eyes) == 2 else "u_view_proj", mats.tobytes())
        if key.partition(STEREO)[0] not in ("depth", "diffuse"):
            if len(eyes) == 2:
                self._write(key, "u_eyes", np.array([e.eye for e in eyes], np.float32))
            else:
                self._set(key, "u_eye", tuple(float(x) for x in camera.eye))

    def _bind_lights(self, key: str, lights: list) -> None:
        """The lights' uniforms for program `key` (the diffuse shader reads the first light's
        direction only), and with them this frame's shadow map's (`_bind_shadow`)."""
        n, lvec, lrad = lightmod.pack(lights)
        self._write(key, "u_light_vec", lvec)
        if key != "diffuse":
            self._set(key, "u_num_lights", n)
            self._write(key, "u_light_radiance", lrad)
        self._bind_shadow(key)

    # --- shadows: shadow.vert, shadow.glsl, prep.render.shadowmap -----------------------------

    def _init_shadow(self, shadows: bool, size: int) -> None:
        """Shadow state: on or off, the map's side (at most the context's texture limit), the
        map itself made on the first frame that casts, and a 1x1 depth texture that stands in
        for it (never read: u_shadow_light is -1 then) so the shadow sampler always has a
        complete texture of its type bound."""
        assert int(size) >= 1, size
        self.shadows = bool(shadows)
        self.shadow_map_size = min(int(size), self.max_side)
        self.shadow_map = None
        self.shadow_fbo = None
        self.shadow_frustum = None   # this frame's shadowmap.LightFrustum, None where none casts
        self._shadow_light = -1
        self._shadow_dummy = self._depth_texture((1, 1), np.ones(1, np.float32).tobytes())

    def _depth_texture(self, size, data=None):
        """A depth texture for sampler2DShadow: GL_LEQUAL comparison, GL_LINEAR (a 2x2
        percentage-closer filter per look-up), clamped to its edge."""
        t = self.ctx.depth_texture(size, data)
        t.compare_func = "<="
        t.filter = (self.moderngl.LINEAR, self.moderngl.LINEAR)
        t.repeat_x = t.repeat_y = False
        return t

    def _release_shadow(self) -> None:
        for o in (self.shadow_fbo, self.shadow_map, self._shadow_dummy):
            if o is not None:
                o.release()
        self.shadow_fbo = self.shadow_map = self._shadow_dummy = None

    def _shadow_pass(self, gpu: GpuScene, camera, lights: list, *, enabled: bool = True, batched: bool = True,
                     levels: np.ndarray | None = None) -> None:
        """The scene's depth from the shadow-casting light (`lights.shadow_caster`) into the
        shadow map, bound to its unit for the passes that follow; nothing where no light casts,
        shadows are off or `enabled` is False (then u_shadow_light = -1: all lit).

        The light's orthographic box is fitted to the corners of the parts' world boxes
        (`shadowmap.fit`). Every part is drawn, none culled by the camera's frustum (what the
        camera cannot see still casts into its view), at the level of detail the camera draws
        (draw's `levels`, level 0 where None; `visible_ranges` with cull=False): the surfaces in the map are the ones shaded, or a
        coarser level would shadow the finer one it covers. The camera enters only through
        that choice, never the light's matrices."""
        i = lightmod.shadow_caster(lights)
        self._shadow_light, self.shadow_frustum = -1, None
        if not (enabled and self.shadows and i >= 0 and gpu.scene.batches):
            self._shadow_dummy.use(_UNIT_SHADOW)
            return
        ctx, mgl = self.ctx, self.moderngl
        s = self.shadow_map_size
        if self.shadow_map is None:
            self.shadow_map = self._depth_texture((s, s))
            self.shadow_fbo = ctx.framebuffer(depth_attachment=self.shadow_map)
        fr = shadowmap.fit(lights[i].direction_to_light(), shadowmap.scene_points(gpu.scene), s)
        ranges = self.visible_ranges(gpu, camera, batched=batched, cull=False, lod=levels is not None, levels=levels)
        self.shadow_fbo.use()
        ctx.viewport = (0, 0, s, s)
        self.shadow_fbo.depth_mask = True
        self.shadow_fbo.clear(depth=1.0)
        ctx.enable(mgl.DEPTH_TEST)
        ctx.disable(mgl.CULL_FACE | mgl.BLEND)  # both sides of open shells cast
        ctx.depth_func = "<"
        self._write("shadow", "u_shadow_view_proj", fr.view_proj.T.astype(np.float32).tobytes())
        for k, rr in enumerate(ranges):
            vao = gpu.vao(k, "shadow") if rr else None
            for first, count in rr:
                vao.render(mgl.TRIANGLES, vertices=count, first=first)
        self.shadow_map.use(_UNIT_SHADOW)
        self._shadow_light, self.shadow_frustum = i, fr

    def _bind_shadow(self, key: str) -> None:
        """This frame's shadow uniforms for program `key` (those with shadow.glsl: every
        material shader; others are skipped): the casting light's index (-1: none), the
        world -> shadow-map matrix and the world size of a texel."""
        if "u_shadow_light" not in self.declared[key]:
            return
        fr = self.shadow_frustum
        self._set(key, "u_shadow_light", self._shadow_light)
        self._write(key, "u_shadow_matrix", (fr.matrix if fr else np.eye(4)).T.astype(np.float32).tobytes())
        self._set(key, "u_shadow_texel_m", float(fr.texel_m) if fr else 0.0)

    def finish_frame(self, exposure: float = 1.0, background=(0.18, 0.18, 0.2, 1.0)) -> None:
        """Resolve and tone map into the RGBA8 output target."""
        if self.resolve_fbo is not None:
            self.ctx.copy_framebuffer(self.resolve_fbo, self.scene_fbo)
        self.out_fbo.use()
        self.ctx.disable(self.moderngl.DEPTH_TEST)
        self._set("tonemap", "u_image", 0)
        self._set("tonemap", "u_exposure", float(exposure))
        self._set("tonemap", "u_background", tuple(float(x) for x in background))
        self.resolved.use(0)
        self.fullscreen.render(self.moderngl.TRIANGLES, vertices=3)

    def render(self, gpu: GpuScene, camera: Camera, lights, *, exposure: float = 1.0,
               background=(0.18, 0.18, 0.2, 1.0), depth_prepass: bool = True) -> Frame:
        """One frame, read back (see the module docstring for `Frame`)."""
        self.draw(gpu, camera, lights, depth_prepass=depth_prepass)
        self.finish_frame(exposure, background)
        w, h = self.size

        def read(tex, dtype="f4"):
            a = np.frombuffer(tex.read(), dtype=np.float32 if dtype == "f4" else np.uint8)
            return a.reshape(h, w, 4)[::-1].copy()  # OpenGL's row 0 is the bottom

        debug = None
        if self.debug_geometry:
            debug = dict(zip(("position", "normal", "tangent", "uv"), (read(t) for t in self.debug_textures)))
        return Frame(image=read(self.out_tex, "u1"), linear=read(self.resolved), debug=debug)

