"""Benchmark (not a test): frame rate of prep's renderer against triangle count, shader,
resolution and part count, headless through EGL (Mesa llvmpipe on CPU machines, the GPU
driver where there is one).

In:  command-line options (see --help); nothing else: the meshes are generated spheres.
Out: a side-by-side table on stdout, and bench/results/render_fps.json (or --out): one entry
     per device in "runs", keyed by the OpenGL renderer string, so runs on different machines
     merge into one file (--merge FILE adds another machine's run file).
Units: fps = frames / wall seconds, with glFinish before the clock stops; frame time in ms.

A frame is what `prep preview` renders minus the read-back: depth pre-pass, shading pass
(one fragment shader run per pixel), 4x MSAA resolve, tone map. The scene is one sphere fitted
to the view (about 45% of the pixels covered), tessellated to the triangle count, with the
material of the shader measured; "diffuse" is the one-line Lambert shader (diffuse.frag) on
the same geometry, the floor that the fragment work is compared against. The study's
reference point: 198,637 paint triangles at 6.6 fps at 1280x1024 (Quadro FX 2000, 2004).

Part count: a grid of n small spheres (about 200 triangles each) in two materials (NDF and
paint), drawn batched (one draw call per material) and unbatched (one per part).

Stereo (--stereo-files, prep GLBs): the headset's frame, two eyes of 1832x1920 side by side
with 4x MSAA, camera fitted to the file, eyes 64 mm apart, in one pass (instanced stereo) and
in two (one viewport per eye), with frustum culling and LOD selection on (and culling off for
comparison); the goal is 90 fps.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from prep.render import camera as cammod  # noqa: E402
from prep.render.lights import studio_rig  # noqa: E402
from prep.render.renderer import Renderer  # noqa: E402
from prep.render.scene import Material, build_scene  # noqa: E402
from prep.materials.textures import (flake_normals, ndf_gaussian, normals_to_rgb8,  # noqa: E402
                           orange_peel_normals, paint_lut)

STUDY_FPS = 6.6
STUDY_TRIANGLES = 198_637


def sphere(n_triangles: int, radius: float = 1.0, centre=(0.0, 0.0, 0.0)) -> dict:
    """A longitude-latitude sphere of about n_triangles triangles (n_lon = 2 n_lat)."""
    n_lat = max(3, int(round(math.sqrt(n_triangles / 4.0))))
    n_lon = 2 * n_lat
    th = np.linspace(0.0, np.pi, n_lat + 1, dtype=np.float32)
    ph = np.linspace(0.0, 2 * np.pi, n_lon + 1, dtype=np.float32)
    st, ct, sp, cp = np.sin(th)[:, None], np.cos(th)[:, None], np.sin(ph)[None, :], np.cos(ph)[None, :]
    nrm = np.stack(np.broadcast_arrays(st * cp, st * sp, ct), axis=-1).reshape(-1, 3)
    tan = np.stack(np.broadcast_arrays(-sp + 0 * st, cp + 0 * st, 0 * st * cp, 1 + 0 * st * cp), axis=-1).reshape(-1, 4)
    uv = np.stack(np.broadcast_arrays(ph[None, :] / (2 * np.pi) * 8 + 0 * th[:, None],
                                      th[:, None] / np.pi * 4 + 0 * ph[None, :]), axis=-1).reshape(-1, 2)
    i = (np.arange(n_lat, dtype=np.uint32)[:, None] * (n_lon + 1) + np.arange(n_lon, dtype=np.uint32)[None, :])
    a, b, c, d = i, i + 1, i + n_lon + 1, i + n_lon + 2
    tri = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return {"positions": nrm * radius + np.asarray(centre, np.float32), "normals": nrm, "tangents": tan,
            "uvs": uv, "indices": tri.reshape(-1)}


def materials() -> list[Material]:
    texel, scale = ndf_gaussian(64, 0.05, 0.3)
    flakes = normals_to_rgb8(flake_normals(256)).astype(np.float32) / 255.0
    peel = normals_to_rgb8(orange_peel_normals(128)).astype(np.float32) / 255.0
    return [
        Material(name="brushed", model="ndf", ndf=texel.astype(np.float32), ndf_scale=scale,
                 f0=(0.91, 0.92, 0.92), ambient=(0.02, 0.02, 0.02), diffuse=(0.1, 0.1, 0.1), specular=(0.9, 0.9, 0.9)),
        Material(name="paint", model="paint", base_lut=paint_lut((0.5, 0.03, 0.02)).astype(np.float32),
                 specular_color=(0.4, 0.4, 0.4), specular_exponent=80.0, flake_map=flakes, flake_tiling=30.0,
                 flake_color=(0.6, 0.6, 0.6), flake_exponent=40.0, flake_fade_start=3.0, flake_fade_end=10.0,
                 peel_map=peel, peel_tiling=2.0, clearcoat_f0=0.04),
    ]


def time_frames(r: Renderer, gpu, cam, lights, *, shader=None, batched=True, prepass=True,
                min_frames: int, max_seconds: float, **draw) -> tuple[float, int]:
    """(fps, frames): warm up 2 frames, then render until max_seconds or min_frames."""
    for _ in range(2):
        r.draw(gpu, cam, lights, shader=shader, batched=batched, depth_prepass=prepass, **draw)
        r.finish_frame()
    r.ctx.finish()
    n, t0 = 0, time.perf_counter()
    while True:
        r.draw(gpu, cam, lights, shader=shader, batched=batched, depth_prepass=prepass, **draw)
        r.finish_frame()
        n += 1
        if n % 4 == 0 or n >= min_frames:
            r.ctx.finish()
            dt = time.perf_counter() - t0
            if n >= min_frames and dt >= max_seconds or dt >= 3 * max_seconds:
                return n / dt, n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--triangles", default="200000,1000000,10000000")
    ap.add_argument("--sizes", default="1280x1024,1920x1080")
    ap.add_argument("--parts", default="1000,10000")
    ap.add_argument("--stereo-files", default="", help="comma-separated GLBs for the headset rows")
    ap.add_argument("--eye", default="1832x1920", help="one eye's size for the stereo rows")
    ap.add_argument("--seconds", type=float, default=1.0, help="timed seconds per configuration")
    ap.add_argument("--min-frames", type=int, default=30)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "render_fps.json"))
    ap.add_argument("--merge", help="add the runs of another results file (another machine) and exit")
    ap.add_argument("--note", default="", help="free text stored with the run (machine, card)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    old = json.loads(out.read_text()) if out.exists() else {"runs": {}}
    if args.merge:
        old["runs"].update(json.loads(Path(args.merge).read_text())["runs"])
        out.write_text(json.dumps(old, indent=1) + "\n")
        print_table(old)
        return 0

    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",") if s]
    tris = [int(t) for t in args.triangles.split(",") if t]
    parts = [int(p) for p in args.parts.split(",") if p]
    r = Renderer(sizes[0], samples=4)
    info = {k: r.ctx.info.get(k) for k in ("GL_RENDERER", "GL_VENDOR", "GL_VERSION")}
    run = {"device": info, "host": platform.node(), "machine": platform.machine(), "note": args.note,
           "samples": r.samples, "seconds_per_config": args.seconds, "triangle_rows": [], "part_rows": []}
    print(f"# {info['GL_RENDERER']} | {info['GL_VERSION']}", flush=True)
    mats = materials()
    for n_tri in tris:
        t0 = time.perf_counter()
        geo = sphere(n_tri)
        scenes = {model: build_scene(mats, [dict(geo, material=k)]) for k, model in enumerate(("ndf", "paint"))}
        gpus = {model: r.upload(s) for model, s in scenes.items()}
        actual = scenes["ndf"].n_triangles
        setup = time.perf_counter() - t0
        for w, h in sizes:
            r.resize((w, h))
            cam = cammod.fit((-1, -1, -1), (1, 1, 1), aspect=w / h, margin=1.6)
            lights = studio_rig(cam.eye, cam.target, cam.up, 1.7)
            for label, model, shader, prepass in (("diffuse", "ndf", "diffuse", True), ("ndf", "ndf", None, True),
                                                  ("paint", "paint", None, True),
                                                  ("paint, no pre-pass", "paint", None, False)):
                fps, frames = time_frames(r, gpus[model], cam, lights, shader=shader, prepass=prepass,
                                          min_frames=args.min_frames, max_seconds=args.seconds)
                row = {"shader": label, "triangles": actual, "size": f"{w}x{h}", "fps": round(fps, 2),
                       "ms": round(1000 / fps, 3), "frames": frames}
                run["triangle_rows"].append(row)
                print(f"{label:20s} {actual:>10,} tris {w}x{h}: {fps:9.2f} fps  {1000 / fps:8.3f} ms  "
                      f"({frames} frames; setup {setup:.1f} s)", flush=True)
        for g in gpus.values():
            g.release()
    for n_parts in parts:
        side = int(math.ceil(n_parts ** (1 / 3)))
        items = []
        small = sphere(200, radius=0.35 / side)
        for k in range(n_parts):
            ix, iy, iz = k % side, (k // side) % side, k // (side * side)
            c = (np.array([ix, iy, iz]) + 0.5) / side * 2 - 1
            items.append(dict(small, positions=small["positions"] + c.astype(np.float32), material=k % 2))
        scene = build_scene(mats, items)
        gpu = r.upload(scene)
        w, h = sizes[-1]
        r.resize((w, h))
        cam = cammod.fit((-1, -1, -1), (1, 1, 1), aspect=w / h)
        lights = studio_rig(cam.eye, cam.target, cam.up, 1.7)
        for batched in (True, False):
            fps, frames = time_frames(r, gpu, cam, lights, batched=batched, min_frames=max(4, args.min_frames // 4),
                                      max_seconds=args.seconds)
            draws = len(scene.batches) if batched else scene.n_parts
            row = {"parts": n_parts, "triangles": scene.n_triangles, "materials": 2, "draw_calls": 2 * draws,
                   "batched": batched, "size": f"{w}x{h}", "fps": round(fps, 2), "ms": round(1000 / fps, 3),
                   "frames": frames}
            run["part_rows"].append(row)
            print(f"{n_parts:>6} parts {'batched' if batched else 'per part':9s} ({2 * draws} draws incl. pre-pass)"
                  f" {w}x{h}: {fps:9.2f} fps", flush=True)
        gpu.release()
    run["stereo_rows"] = stereo_rows(r, [f for f in args.stereo_files.split(",") if f],
                                     tuple(int(v) for v in args.eye.split("x")), args)
    r.release()
    old["runs"][info["GL_RENDERER"] or "unknown"] = run
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(old, indent=1) + "\n")
    print_table(old)
    return 0


def stereo_rows(r: Renderer, files: list[str], eye: tuple[int, int], args) -> list[dict]:
    """The headset rows: each file at two eyes of `eye` pixels, 4x MSAA."""
    from prep.render.scene import load_gltf

    rows = []
    w, h = eye
    for f in files:
        scene = load_gltf(f)
        r.resize((2 * w, h))
        mono = cammod.fit(scene.bounds_min, scene.bounds_max, up=np.array([0.0, 1.0, 0.0]), aspect=w / h)
        pair = cammod.stereo(mono, 0.064)
        radius = float(np.linalg.norm(scene.bounds_max - scene.bounds_min)) / 2.0
        lights = studio_rig(mono.eye, mono.target, mono.up, radius)
        gpu = r.upload(scene)
        for label, kw in (("one pass", {}), ("two passes", {"stereo_passes": 2}),
                          ("one pass, no culling", {"cull": False})):
            fps, frames = time_frames(r, gpu, pair, lights, min_frames=args.min_frames, max_seconds=args.seconds, **kw)
            row = {"file": Path(f).name, "mode": label, "triangles": scene.n_triangles, "parts": scene.n_parts,
                   "materials": len(scene.batches), "size": f"2x{w}x{h}", "samples": r.samples,
                   "fps": round(fps, 2), "ms": round(1000 / fps, 3), "frames": frames}
            rows.append(row)
            print(f"stereo {row['file']:28s} {label:22s} {row['triangles']:>9,} tris 2x{w}x{h}: "
                  f"{fps:9.2f} fps {1000 / fps:8.3f} ms", flush=True)
        gpu.release()
    return rows


def print_table(results: dict) -> None:
    """Side by side: one column per device, rows (shader, triangles, size)."""
    runs = results["runs"]
    names = list(runs)
    short = [n.split("(")[0].strip()[:24] for n in names]
    keys = []
    for run in runs.values():
        for row in run["triangle_rows"]:
            k = (row["shader"], row["triangles"], row["size"])
            if k not in keys:
                keys.append(k)
    print()
    print(f"{'shader':20s} {'triangles':>11s} {'size':>10s} " + " ".join(f"{s:>24s}" for s in short))
    for k in keys:
        cells = []
        for run in runs.values():
            hit = [r for r in run["triangle_rows"] if (r["shader"], r["triangles"], r["size"]) == k]
            cells.append(f"{hit[0]['fps']:10.1f} fps {hit[0]['ms']:7.2f} ms" if hit else f"{'-':>24s}")
        print(f"{k[0]:20s} {k[1]:>11,} {k[2]:>10s} " + " ".join(f"{c:>24s}" for c in cells))
    pk = []
    for run in runs.values():
        for row in run["part_rows"]:
            k = (row["parts"], row["batched"], row["size"])
            if k not in pk:
                pk.append(k)
    for k in pk:
        cells = []
        for run in runs.values():
            hit = [r for r in run["part_rows"] if (r["parts"], r["batched"], r["size"]) == k]
            cells.append(f"{hit[0]['fps']:10.1f} fps {hit[0]['draw_calls']:>6d} dc" if hit else f"{'-':>24s}")
        label = f"{k[0]} parts, {'batched' if k[1] else 'per part'}"
        print(f"{label:20s} {'':>11s} {k[2]:>10s} " + " ".join(f"{c:>24s}" for c in cells))
    for run in runs.values():
        for row in run.get("stereo_rows", []):
            print(f"stereo {row['file']:28s} {row['mode']:22s} {row['size']:>14s} {row['fps']:10.1f} fps "
                  f"{row['ms']:7.2f} ms  ({run['device']['GL_RENDERER'].split('(')[0].strip()[:24]})")
    print(f"\nstudy: {STUDY_TRIANGLES:,} paint triangles at {STUDY_FPS} fps, 1280x1024; "
          f"goal on an H100: >= {50 * STUDY_FPS:.0f} fps")


if __name__ == "__main__":
    raise SystemExit(main())
