"""prep's real-time renderer: glTF from prep (or anywhere) to shaded pictures, headless or in a
window, with the study's two shaders (NDF brushed metal, metallic car paint) per pixel.

In:  a .glb / .gltf path (or a `RenderScene`), an image size (w, h) in pixels, optional
     camera angles (degrees), lights, environment.
Out: (h, w, 3) or (h, w, 4) uint8 sRGB images (`render_file`, `render_scene`), or PNG files
     (`preview_file`, written atomically).
Units: the file's metres; angles in degrees.

Entry points:
    render_file(path, size=(w, h), ...) -> (h, w, 3|4) uint8
    render_scene(scene, size=(w, h), ...) -> (h, w, 3|4) uint8
    render_stereo(scene, size=(w, h), ipd_mm=64, convergence_mm=None, ...) -> (left, right)
    preview_file(path, out_png, size=(w, h), turntable=0, env=None, ...) -> [written paths]
Modules: scene (glTF loading), renderer (moderngl passes), library (the chrome, glass and
lamp shaders' materials and the transparent pass), camera, lights, environment,
reference (numpy twin of the shaders), cli (`prep preview`, `prep view`), window.
"""

__all__ = ["render_file", "render_scene", "render_stereo", "preview_file", "turntable_paths"]


# Loaded on first use (PEP 562): `prep batch` registers `prep preview` and `prep view`
# (prep.render.cli), and must not pay for the renderer's numpy and GL stack to do so.
def __getattr__(name: str):
    if name in __all__:
        from prep.render import api

        return getattr(api, name)
    raise AttributeError(f"module 'prep.render' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
