"""The scene stage: what hidden removal and instancing take out, what it costs, and that
the pictures stay.

In:  sample_cad/gearbox.step (the test assembly: housing, gears and shafts inside, eight
     separate identical bolts outside), sample_cad/wheel_assembly.step and, where
     ../shared/cad_corpus is there, its assemblies; each converted once (chord tolerance
     --tolerance-rel of its diagonal, no levels of detail), then the stage alone over the
     converted scene for each mode: parts, faces, triangles, and triangles with
     instance_shapes.
Out: a table on stdout (per file and mode: placements and triangles drawn before and
     after, triangles written (each mesh once), GLB bytes before and after and their ratio,
     the stage's seconds, the worst fraction of changed pixels over 64 views the stage did
     not use) and bench/results/scene.json.
Units: triangles, bytes, seconds, fractions of an image's pixels.

Run: .venv/bin/python bench/scene.py [--tolerance-rel R] [--views N] [--resolution PX]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT.parent / "shared" / "cad_corpus"
FILES = [ROOT / "sample_cad" / "gearbox.step", ROOT / "sample_cad" / "wheel_assembly.step"] + [
    CORPUS / n for n in ("occt/as1-oc-214-mat.stp", "occt/as1_motor.step", "occt/trj5_s1-in-214.stp",
                         "gmsh/presse_asm.step", "trimesh/box_sides.STEP", "occt/trj4_pm2-ec-214.stp",
                         "occt/bug31670_russian.stp")]
MODES = {"parts": dict(hidden_removal="parts"), "faces": dict(hidden_removal="faces"),
         "triangles": dict(hidden_removal="triangles"),
         "triangles+instances": dict(hidden_removal="triangles", instance_shapes=True)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tolerance-rel", type=float, default=0.001)
    ap.add_argument("--views", type=int, default=128)
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "scene.json"))
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import prep
    from prep.gltf.write import write_scene
    from prep.scene import stage
    from prep.scene.compare import view_differences

    rows = []
    print(f"{'file':28} {'mode':20} {'placed':>11} {'drawn':>17} {'written':>15} {'bytes':>21} "
          f"{'ratio':>6} {'stage s':>8} {'changed':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        for path in FILES:
            if not path.is_file():
                continue
            t0 = time.perf_counter()
            full = prep.convert(path, chord_tolerance_rel=args.tolerance_rel, lods=[])
            convert_s = time.perf_counter() - t0
            full_glb = Path(tmp) / "full.glb"
            full_bytes = full.save(full_glb).bytes.total
            tolerances = [m.tolerance_mm for m in full.report.meshes]
            for mode, options in MODES.items():
                settings = full.settings.with_options(views=args.views, resolution=args.resolution, **options)
                t1 = time.perf_counter()
                scene, rec = stage.run(full.scene, settings, tolerances)
                seconds = time.perf_counter() - t1
                glb = Path(tmp) / f"{mode}.glb"
                sizes = write_scene(scene, glb)
                diff = float(view_differences(full_glb, glb, views=64, size=160).max())
                placed_before = sum(p.instances_before for p in rec.parts)
                placed_after = sum(p.instances_after for p in rec.parts)
                row = dict(file=path.name, mode=mode, placements_before=placed_before, placements_after=placed_after,
                           triangles_drawn_before=rec.triangles_drawn_before,
                           triangles_drawn_after=rec.triangles_drawn_after,
                           triangles_written_before=rec.triangles_before, triangles_written_after=rec.triangles_after,
                           bytes_before=full_bytes, bytes_after=sizes["total"],
                           bytes_ratio=sizes["total"] / full_bytes, stage_seconds=seconds,
                           visibility_seconds=rec.seconds_visibility, instancing_seconds=rec.seconds_instancing,
                           convert_seconds=convert_s, instanced_parts=rec.instanced_parts,
                           parts_removed=rec.parts_removed, faces_removed=rec.faces_removed,
                           views=rec.views, max_changed_pixels=diff)
                rows.append(row)
                print(f"{path.name[:28]:28} {mode:20} {placed_before:>5}>{placed_after:<5} "
                      f"{rec.triangles_drawn_before:>8}>{rec.triangles_drawn_after:<8} "
                      f"{rec.triangles_before:>7}>{rec.triangles_after:<7} {full_bytes:>10}>{sizes['total']:<10} "
                      f"{row['bytes_ratio']:6.3f} {seconds:8.2f} {diff:8.5f}", flush=True)
    result = {"command": "bench/scene.py " + " ".join(argv or sys.argv[1:]), "machine": platform.node(),
              "python": platform.python_version(), "tolerance_rel": args.tolerance_rel, "views": args.views,
              "resolution": args.resolution, "renderer": "prep visibility pass on the default EGL device",
              "rows": rows}
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
