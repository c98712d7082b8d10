"""The visibility pass alone (`prep.scene.visibility`): seconds per view on this machine's
OpenGL device (llvmpipe here, a GPU on the device machine), for scenes saved from prep.

In:  `--save FILE.npz CAD...`: convert each CAD file (chord tolerance 0.2% of its diagonal)
     and save its placed meshes; `--run FILE.npz`: time `visible_triangles` on them at each
     of --views and --resolution, needing only numpy and moderngl (no OCCT: the GPU
     machine has neither cadquery nor room to carry it).
Out: a table on stdout, and with --out a JSON file (the OpenGL renderer named); appended
     to bench/results/visibility.json's "runs" by --merge.
Units: seconds, triangles, pixels.

Run: .venv/bin/python bench/visibility.py --save /tmp/vis.npz sample_cad/wheel_assembly.step ...
     python bench/visibility.py --run /tmp/vis.npz --out result.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def save(path: str, sources: list[str]) -> None:
    import prep
    from prep.scene.stage import placements

    data = {}
    for k, src in enumerate(sources):
        c = prep.convert(src, chord_tolerance_rel=0.002, lods=[])
        places = placements(c.scene)
        used = sorted({p for _, p, _ in places})
        data[f"s{k}_name"] = np.array(Path(src).name)
        for j, p in enumerate(used):
            part = c.scene.parts[p]
            data[f"s{k}_p{j}_pos"] = np.asarray(part.positions)
            data[f"s{k}_p{j}_tri"] = np.asarray(part.triangles, dtype=np.int32)
        data[f"s{k}_place_part"] = np.array([used.index(p) for _, p, _ in places], dtype=np.int32)
        data[f"s{k}_place_world"] = np.array([w for _, _, w in places])
    np.savez_compressed(path, **data)


def run(path: str, views: list[int], resolutions: list[int]) -> dict:
    import moderngl

    from prep.scene import visibility as vis

    d = np.load(path)
    ctx = moderngl.create_standalone_context(backend="egl", require=330)
    renderer = ctx.info["GL_RENDERER"]
    rows = []
    k = 0
    while f"s{k}_name" in d:
        meshes, j = [], 0
        while f"s{k}_p{j}_pos" in d:
            tri = d[f"s{k}_p{j}_tri"]
            meshes.append(vis.Mesh(d[f"s{k}_p{j}_pos"], tri, np.zeros(len(tri), dtype=bool)))
            j += 1
        places = [(int(p), w) for p, w in zip(d[f"s{k}_place_part"], d[f"s{k}_place_world"])]
        drawn = sum(len(meshes[p].triangles) for p, _ in places)
        centre, radius = vis.scene_sphere(meshes, places)
        for n in views:
            cams = vis.exterior_cameras(centre, radius, vis.sphere_directions(n), 30.0)
            for res in resolutions:
                vis.visible_triangles(meshes, places, cams[:2], res, ctx=ctx)  # compile, upload once
                t0 = time.perf_counter()
                seen = vis.visible_triangles(meshes, places, cams, res, ctx=ctx)
                s = time.perf_counter() - t0
                row = dict(file=str(d[f"s{k}_name"]), triangles_drawn=drawn, placements=len(places), views=n,
                           resolution=res, seconds=s, ms_per_view=1000 * s / n,
                           seen=int(sum(x.sum() for x in seen)))
                rows.append(row)
                print(f"{row['file'][:26]:26} {drawn:>9} {n:>5} {res:>5} {s:8.3f} s {row['ms_per_view']:8.2f} ms/view",
                      flush=True)
        k += 1
    return {"renderer": renderer, "rows": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--save", nargs="+", metavar=("NPZ", "CAD"))
    ap.add_argument("--run", metavar="NPZ")
    ap.add_argument("--views", default="128")
    ap.add_argument("--resolution", default="512")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    if args.save:
        save(args.save[0], args.save[1:])
        return 0
    result = run(args.run, [int(x) for x in args.views.split(",")], [int(x) for x in args.resolution.split(",")])
    result["command"] = "bench/visibility.py " + " ".join(argv or sys.argv[1:])
    print(result["renderer"])
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
