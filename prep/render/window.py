"""`prep view FILE.glb`: the renderer in an interactive window.

In:  a glTF path, a window size (w, h) pixels, the up axis, an environment spec.
Out: a window until closed. Left-drag orbits, the wheel zooms, space toggles the turntable,
     Escape quits.
Needs a display and the optional `glfw` package (pip install 'prep[view]', or pip install glfw); without them it raises
PrepError with one line saying what is missing (prep itself stays headless-only).
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from prep.errors import PrepError


def _glfw():
    try:
        import glfw  # optional: only `prep view` needs a windowing library
    except ImportError:
        raise PrepError("prep view needs the optional package 'glfw' (pip install 'prep[view]', or pip install glfw) and a display; "
                        "use prep preview for headless pictures") from None
    if os.name == "posix" and os.uname().sysname == "Linux" and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise PrepError("prep view needs a display (DISPLAY or WAYLAND_DISPLAY is not set); "
                        "use prep preview for headless pictures")
    return glfw


def view(path, size=(1280, 1024), *, up="y", env=None, samples: int = 4) -> None:
    import moderngl

    from prep.render import camera as cammod
    from prep.render import environment as envmod
    from prep.render.api import _up
    from prep.render.lights import studio_rig
    from prep.render.renderer import Renderer
    from prep.render.scene import load_gltf

    scene = load_gltf(path)  # fail on a bad file before opening a window
    glfw = _glfw()
    if not glfw.init():
        raise PrepError("cannot initialise GLFW (no display?)")
    try:
        glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 3)
        glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
        glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
        glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
        win = glfw.create_window(int(size[0]), int(size[1]), f"prep view {path}", None, None)
        if not win:
            raise PrepError("cannot open an OpenGL 3.3 window")
        glfw.make_context_current(win)
        glfw.swap_interval(1)
        ctx = moderngl.create_context(require=330)
        r = Renderer(size, samples=samples, ctx=ctx)
        upv = _up(up)
        r.set_environment(envmod.load(env, up=upv))
        gpu = r.upload(scene)
        state = {"az": 35.0, "el": 25.0, "zoom": 1.0, "spin": False, "drag": None}

        def on_button(w, button, action, mods):
            if button == glfw.MOUSE_BUTTON_LEFT:
                state["drag"] = glfw.get_cursor_pos(w) if action == glfw.PRESS else None

        def on_move(w, x, y):
            if state["drag"] is not None:
                x0, y0 = state["drag"]
                state["az"] -= (x - x0) * 0.3
                state["el"] = float(np.clip(state["el"] + (y - y0) * 0.3, -89.0, 89.0))
                state["drag"] = (x, y)

        def on_scroll(w, dx, dy):
            state["zoom"] = float(np.clip(state["zoom"] * math.pow(0.9, dy), 0.05, 20.0))

        def on_key(w, key, sc, action, mods):
            if action == glfw.PRESS and key == glfw.KEY_ESCAPE:
                glfw.set_window_should_close(w, True)
            if action == glfw.PRESS and key == glfw.KEY_SPACE:
                state["spin"] = not state["spin"]

        glfw.set_mouse_button_callback(win, on_button)
        glfw.set_cursor_pos_callback(win, on_move)
        glfw.set_scroll_callback(win, on_scroll)
        glfw.set_key_callback(win, on_key)
        first = cammod.fit(scene.bounds_min, scene.bounds_max, up=upv, aspect=size[0] / size[1])
        radius = float(np.linalg.norm(scene.bounds_max - scene.bounds_min)) / 2.0 or 1.0
        lights = studio_rig(first.eye, first.target, first.up, radius)
        last = time.perf_counter()
        while not glfw.window_should_close(win):
            now = time.perf_counter()
            if state["spin"]:
                state["az"] += 30.0 * (now - last)  # 12 s per turn
            last = now
            fw, fh = glfw.get_framebuffer_size(win)
            if fw and fh:
                r.resize((fw, fh))
                cam = cammod.fit(scene.bounds_min, scene.bounds_max, up=upv, aspect=fw / fh,
                                 azimuth_deg=state["az"], elevation_deg=state["el"], margin=1.1 * state["zoom"])
                r.draw(gpu, cam, lights)
                r.finish_frame()
                ctx.copy_framebuffer(ctx.screen, r.out_fbo)
            glfw.swap_buffers(win)
            glfw.poll_events()
        gpu.release()
    finally:
        glfw.terminate()
