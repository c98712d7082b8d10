"""Levels of detail: share the full mesh's vertices, or give each level its own compacted ones?

In:  sample_cad/rim.step converted at 0.1 mm with levels [0.5, 0.1] (prep.convert), written
     uncompressed and with meshopt compression (quantized, the defaults otherwise).
Out: per level and primitive, the bytes the level costs when it indexes the full mesh's
     vertices (what prep writes: its index buffer only) against a compacted copy (its own
     index buffer over only the vertices it uses, plus those vertex rows); printed.
     Compressed, the compacted rows are estimated as the full mesh's coded vertex bytes times
     the share of vertices the level uses (the codec's bytes per row barely depend on the
     subset), the indices coded for real.
Units: bytes.

Run: .venv/bin/python bench/lod_sharing.py
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    sys.path.insert(0, str(ROOT))
    import almeshopt

    import prep
    from prep.gltf.read import read_gltf
    from prep.gltf.write import write_glb

    c = prep.convert(str(ROOT / "sample_cad" / "rim.step"), chord_tolerance_mm=0.1, lods=[0.5, 0.1])
    print(f"{'codec':8} {'level':6} {'triangles':>9} {'vertices used':>14} {'shared B':>9} {'compacted B':>11}")
    with tempfile.TemporaryDirectory() as tmp:
        for compress in ("none", "meshopt"):
            path = Path(tmp) / f"rim-{compress}.glb"
            write_glb(dataclasses.replace(c.scene, compress=compress), path)
            g = read_gltf(path)
            doc = g.document
            full = doc["meshes"][0]
            for k, mesh in enumerate(doc["meshes"][1:], 1):
                for prim, fprim in zip(mesh["primitives"], full["primitives"]):
                    idx = np.asarray(g.accessors[prim["indices"]]).reshape(-1).astype(np.uint32)
                    n = doc["accessors"][fprim["attributes"]["POSITION"]]["count"]
                    used = np.unique(idx)
                    remap = np.zeros(n, np.uint32)
                    remap[used] = np.arange(len(used))
                    views = [doc["bufferViews"][doc["accessors"][a]["bufferView"]] for a in prim["attributes"].values()]
                    if compress == "none":
                        rows = sum(v.get("byteStride") or v["byteLength"] // n for v in views)
                        shared = len(idx) * (2 if n <= 65535 else 4)
                        compact = len(idx) * (2 if len(used) <= 65535 else 4) + len(used) * rows
                    else:
                        coded = sum(v["extensions"]["EXT_meshopt_compression"]["byteLength"] for v in views)
                        shared = len(almeshopt.encode_index_buffer(idx, n))
                        compact = (len(almeshopt.encode_index_buffer(np.ascontiguousarray(remap[idx]), len(used)))
                                   + round(coded * len(used) / n))
                    print(f"{compress:8} LOD{k:<3} {len(idx) // 3:9,} {len(used):>7,} of {n:<6,}{shared:9,} "
                          f"{compact:11,}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
