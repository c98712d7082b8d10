"""The moderngl renderer: a RenderScene, a camera, lights and an environment in; pixels out.

In:  `prep.render.scene.RenderScene` (world space, m), `prep.render.camera.Camera`,
     `prep.render.lights.Light`s, a cube environment (6, s, s, 3) float32 linear radiance.
Out: `Frame`: `image` (h, w, 4) uint8, sRGB-encoded after the tone map (tonemap.frag:
     exposure, ACES fit, sRGB), alpha = coverage over the background; `linear` (h, w, 4)
     float32, the MSAA-resolved linear radiance before the tone map (alpha = coverage);
     with debug_geometry also the raw interpolated position / normal / tangent / uv.
     Row 0 of every array is the top of the image.
Units: metres, linear radiance in the lights' units.

Passes per frame: (1) depth pre-pass of every batch with depth.frag, so that (2) the shading
pass (GL_LEQUAL, depth writes off) runs each pixel's material shader once, for the
front-most surface only; both into a 4x MSAA RGBA32F + depth target (the fragment shader runs
once per pixel per primitive, the coverage is per sample); (3) resolve (blit) to a
single-sample float texture; (4) tone map into RGBA8. Draw calls: one per material (the scene
is batched by material on load), or one per part with `batched=False` (the benchmark's
comparison).

Shader sources: each program is mesh.vert (or fullscreen.vert) plus a fragment shader;
`shader_source` puts the #version line and the #defines first (MAX_LIGHTS always, from
`prep.render.lights.MAX_LIGHTS`), brdf.glsl and surface.glsl before the material shaders,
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
from prep.render import lights as lightmod
from prep.render.camera import Camera
from prep.render.scene import Material, RenderScene

SHADER_DIR = Path(__file__).parent
_MODELS = ("ndf", "paint", "pbr")
_UNIT_LUT, _UNIT_FLAKE, _UNIT_PEEL, _UNIT_ENV, _UNIT_BASE = 0, 1, 2, 3, 4
# The texture unit of every sampler uniform any program declares.
_SAMPLER_UNITS = {"u_ndf": _UNIT_LUT, "u_base_lut": _UNIT_LUT, "u_flake_map": _UNIT_FLAKE,
                  "u_peel_map": _UNIT_PEEL, "u_env": _UNIT_ENV, "u_base_tex": _UNIT_BASE}
_GL_TEXTURE_CUBE_MAP_SEAMLESS = 0x884F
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
    """GLSL 330 source: version line, MAX_LIGHTS and `defines`, brdf.glsl and surface.glsl,
    then `frag` with its `#include "FILE"` lines (files beside it) expanded."""
    parts = ["#version 330 core\n"] + [f"#define {d}\n" for d in (f"MAX_LIGHTS {lightmod.MAX_LIGHTS}",) + defines]
    if with_surface:
        parts += [(SHADER_DIR / "brdf.glsl").read_text(), (SHADER_DIR / "surface.glsl").read_text()]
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


@dataclass(eq=False)
class Frame:
    image: np.ndarray
    linear: np.ndarray
    debug: dict | None = None


def _color_mask(fbo, on: bool) -> None:
    """Colour writes on or off for every attachment (moderngl wants one mask per attachment)."""
    n = len(fbo.color_attachments)
    fbo.color_mask = (on,) * 4 if n == 1 else tuple([(on,) * 4] * n)


class GpuScene:
    """A RenderScene's buffers, vertex arrays and textures on one context."""

    def __init__(self, renderer: Renderer, scene: RenderScene):
        ctx = renderer.ctx
        self.scene = scene
        self.renderer = renderer
        self.batches = []
        self.textures = []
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
        elif m.base_tex is not None:
            tex[_UNIT_BASE] = r.texture(m.base_tex, lookup=False)
        self.textures += list(tex.values())
        return tex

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
    and shaders agree).

    A size over the context's limit (`max_image_side`) or one whose render targets the
    driver cannot allocate raises PrepError, here and in `resize`.
    """

    def __init__(self, size=(800, 600), *, samples: int = 4, ctx=None, debug_geometry: bool = False,
                 filtering: str = "trilinear", anisotropy: float | None = None, two_sided: bool = False,
                 strict: bool = False):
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
        sources["depth"] = (vs, shader_source("depth.frag", with_surface=False))
        sources["diffuse"] = (vs, shader_source("diffuse.frag", with_surface=False))
        sources["tonemap"] = ("#version 330 core\n" + (SHADER_DIR / "fullscreen.vert").read_text(),
                              "#version 330 core\n" + (SHADER_DIR / "tonemap.frag").read_text())
        self.programs = {}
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
        self.env = None
        self.env_max_lod = 0.0
        self.set_environment(envmod.studio())
        self.size = None
        self._targets = []
        try:
            self.resize(size)
        except PrepError:
            self.release()
            raise

    # --- uniforms --------------------------------------------------------------------------

    def _uniform(self, key: str, name: str):
        """Program `key`'s uniform `name`, or None where the compiler dropped it (declared
        but never read). An undeclared name: AssertionError when strict, else None."""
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
        for o in self._targets + list(self.programs.values()) + [self.fullscreen, self.dummy2d, self.env]:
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
        for unit in (_UNIT_LUT, _UNIT_FLAKE, _UNIT_PEEL, _UNIT_BASE):
            textures.get(unit, self.dummy2d).use(unit)

    def draw(self, gpu: GpuScene, camera: Camera, lights, *, depth_prepass: bool = True, batched: bool = True,
             shader: str | None = None):
        """Render into the scene target (no read-back, no tone map): what the benchmark times.
        shader: None (each material's own), or "diffuse" for every batch (the benchmark's
        minimal shader)."""
        ctx, mgl = self.ctx, self.moderngl
        w, h = self.size
        lights = list(lights)
        self.scene_fbo.use()
        ctx.viewport = (0, 0, w, h)
        self.scene_fbo.depth_mask = True
        _color_mask(self.scene_fbo, True)
        self.scene_fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(mgl.DEPTH_TEST)
        ctx.disable(mgl.CULL_FACE | mgl.BLEND)  # CAD shells are often open: draw both sides
        ctx.depth_func = "<="
        self.env.use(_UNIT_ENV)

        def ranges(b):
            return [(0, len(b.indices))] if batched else list(b.parts)

        if depth_prepass:
            self._bind_view("depth", camera)
            _color_mask(self.scene_fbo, False)
            for b, _, vaos, _ in gpu.batches:
                for first, count in ranges(b):
                    vaos["depth"].render(mgl.TRIANGLES, vertices=count, first=first)
            _color_mask(self.scene_fbo, True)
            self.scene_fbo.depth_mask = False  # depth is final: shade the front-most surface only
        for b, mat, vaos, textures in gpu.batches:
            key = shader or mat.model
            assert key in ("diffuse", mat.model), "shader override: diffuse only"
            self._bind_view(key, camera)
            self._bind_lights(key, lights)
            if key != "diffuse":  # the benchmark's one-line shader reads the first light's direction only
                self._bind_material(key, mat, textures)
                if mat.model == "paint" and mat.base_lut is None and b.colors is not None:
                    self._set(key, "u_base_mode", 2)  # no LUT: COLOR_0 beats the constant
            for first, count in ranges(b):
                vaos[key].render(mgl.TRIANGLES, vertices=count, first=first)
        self.scene_fbo.depth_mask = True

    def _bind_view(self, key: str, camera: Camera) -> None:
        """The camera's uniforms for program `key`: view-projection and eye position. Every
        pass that draws scene geometry from the camera binds through here."""
        w, h = self.size
        self._write(key, "u_view_proj", camera.view_projection(w / h).T.astype(np.float32).tobytes())
        if key not in ("depth", "diffuse"):
            self._set(key, "u_eye", tuple(float(x) for x in camera.eye))

    def _bind_lights(self, key: str, lights: list) -> None:
        """The lights' uniforms for program `key` (the diffuse shader reads the first light's
        direction only)."""
        n, lvec, lrad = lightmod.pack(lights)
        self._write(key, "u_light_vec", lvec)
        if key != "diffuse":
            self._set(key, "u_num_lights", n)
            self._write(key, "u_light_radiance", lrad)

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

