"""The inspection sidecar: where each written mesh deviates from the exact surfaces and where
it is open, in a file beside its glTF, for report.html's 3D view.

In:  a `prep.mesh.part.Scene` as written (parts in mm, part frame, each with its
     `triangle_deviation`), the writer's `prep.gltf.write.MeshLayout` of each full-resolution
     mesh, the file's `prep.report.records.FileReport` (tolerance and measured maximum per
     part) and the glTF's path.
Out: OUT/<stem>.inspect.json (`sidecar_path`), UTF-8 JSON, written atomically; its JSON Schema
     is prep/schema/inspect.schema.json (`SCHEMA_PATH`):

         {"format": "prep-inspect", "version": 1, "output": "<the glTF's file name>",
          "meshes": [{"mesh", "name", "part", "tolerance_mm", "max_deviation_mm", "triangles",
                      "triangle_deviation_mm", "worst_m", "open_edges_m",
                      "non_manifold_edges_m"}, ...]}

     Arrays are {"dtype": "float32", "shape": [...], "base64": little-endian raw bytes}.
     Also `worst_triangle` / `worst_centroid_mm`, which report.json's worst_deviation_at_mm
     takes, so that the report and the sidecar name the same triangle.
Units: deviations in mm; positions (worst_m, the edge segments) in each mesh's POSITION frame,
     as the accessors hold them, before any node transform or the Y-up turn: glTF metres
     relative to the part's origin (`MeshLayout.origin_mm`), or, where the positions are
     quantized integers, their normalized values from that origin (grid step x 32767 or
     x 127 each, `MeshLayout.position_unit_m`); the node's scale makes either metres.

Per-triangle values are in the glTF's own triangle order (primitive 0's triangles first, in
its index order, then primitive 1's, ...), so a viewer indexes them with the triangle it
picked; NaN where a face has no exact surface to measure against.
"""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path

import numpy as np

from prep.atomic import write_atomically

FORMAT = "prep-inspect"
VERSION = 1
SUFFIX = ".inspect.json"
SCHEMA_PATH = Path(__file__).resolve().parent.parent / "schema" / "inspect.schema.json"


def sidecar_path(output: str | os.PathLike) -> Path:
    """OUT/<stem>.inspect.json for the glTF output OUT/<stem>.glb (or .gltf)."""
    out = Path(output)
    return out.with_name(out.stem + SUFFIX)


def worst_triangle(part) -> int | None:
    """Index into `part.triangles` of its worst measured triangle that the writer keeps
    (degenerate index triples are not written); among equal values the first. None where
    the part carries no deviation or no triangle was measured."""
    from prep.gltf.write import _nondegenerate  # the writer's own test, so both drop the same

    dev = part.triangle_deviation
    if dev is None or not len(dev):
        return None
    candidates = np.flatnonzero(_nondegenerate(np.asarray(part.triangles)) & ~np.isnan(dev))
    if not len(candidates):
        return None
    return int(candidates[np.argmax(dev[candidates])])  # argmax: the first of equals


def worst_centroid_mm(part) -> tuple[float, float, float] | None:
    """The centroid of `worst_triangle(part)`, mm, part frame; None where there is none."""
    w = worst_triangle(part)
    if w is None:
        return None
    c = np.asarray(part.positions)[part.triangles[w]].mean(axis=0)
    return tuple(float(v) + 0.0 for v in c)


def array_field(values: np.ndarray) -> dict:
    """A float32 array as the sidecar holds it: dtype, shape and base64 of the raw
    little-endian bytes."""
    a = np.ascontiguousarray(values, dtype="<f4")
    return {"dtype": "float32", "shape": list(a.shape), "base64": base64.b64encode(a.tobytes()).decode("ascii")}


def read_array(field: dict) -> np.ndarray:
    """The array an `array_field` dict holds (float32, its shape)."""
    assert field["dtype"] == "float32", field["dtype"]
    raw = base64.b64decode(field["base64"], validate=True)
    return np.frombuffer(raw, dtype="<f4").reshape(field["shape"])


def mesh_entry(part, layout, record) -> dict:
    """The sidecar's entry for one full-resolution mesh: `part` as written, its
    `MeshLayout`, its `prep.report.records.MeshRecord`."""
    from prep.mesh.edges import coincidence_eps, edge_segments

    positions = np.asarray(part.positions, dtype=np.float64)

    # The frame the POSITION accessors are in (prep.gltf.write._add_mesh): float32 metres
    # from the part origin, or the normalized integers' values.
    position_frame = layout.position_frame

    written = layout.triangles
    if part.triangle_deviation is None:
        per_triangle = np.full(len(written), np.nan, dtype=np.float32)
    else:
        per_triangle = np.asarray(part.triangle_deviation, dtype=np.float64)[written]
        if layout.position_step_mm is not None:
            # Positions on a grid: each triangle as written, bounded as the report bounds
            # the part (measured plus the most any vertex moved, prep.gltf.quantize).
            per_triangle = per_triangle + layout.position_error_mm
        per_triangle = per_triangle.astype(np.float32)
    w = worst_triangle(part)
    worst = None
    if w is not None:
        corners = position_frame(positions[part.triangles[w]]).astype(np.float64)
        worst = [float(v) + 0.0 for v in corners.mean(axis=0)]
    # Seam copies (UV charts, tangent splits) sit at the same point: merging at the
    # coincidence distance leaves only the edges the mesh really has open.
    open_, non_manifold = edge_segments(positions, np.asarray(part.triangles), coincidence_eps(positions))
    return {
        "mesh": int(layout.mesh), "name": layout.name, "part": int(layout.part),
        "tolerance_mm": float(record.tolerance_mm), "max_deviation_mm": float(record.max_deviation_mm),
        "triangles": int(len(written)),
        "triangle_deviation_mm": array_field(per_triangle),
        "worst_m": worst,
        "open_edges_m": array_field(position_frame(positions[open_.reshape(-1)]).reshape(-1, 2, 3)),
        "non_manifold_edges_m": array_field(position_frame(positions[non_manifold.reshape(-1)]).reshape(-1, 2, 3)),
    }


def sidecar(scene, layout: list, report, output: str | os.PathLike) -> dict:
    """The sidecar document of `scene` written to `output` (`layout`: the writer's
    MeshLayouts; `report`: the file's FileReport, whose meshes are in part order)."""
    meshes = [mesh_entry(scene.parts[m.part], m, report.meshes[m.part]) for m in sorted(layout, key=lambda m: m.mesh)]
    return {"format": FORMAT, "version": VERSION, "output": Path(output).name, "meshes": meshes}


def write_sidecar(scene, layout: list, report, output: str | os.PathLike) -> Path:
    """Write `sidecar(...)` atomically to `sidecar_path(output)`; returns that path.
    Raises PrepError where it cannot be written."""
    path = sidecar_path(output)
    text = json.dumps(sidecar(scene, layout, report, output), ensure_ascii=False, allow_nan=False,
                      separators=(",", ":"))
    write_atomically(path, [text.encode("utf-8") + b"\n"], what="inspection sidecar")
    return path


def remove_sidecar(output: str | os.PathLike) -> None:
    """Delete the sidecar of `output`, if any: one left from an earlier run must not stand
    beside a glTF it does not describe."""
    from prep.errors import PrepError

    path = sidecar_path(output)
    try:
        path.unlink()
    except FileNotFoundError:
        pass
    except OSError as err:
        raise PrepError(f"cannot remove the last run's inspection sidecar: {err.strerror}", path=str(path)) from None
