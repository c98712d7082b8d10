"""Levels of detail (`prep.mesh.lod`, MSFT_lod in `prep.gltf.write`): measured on real conversions.

Measured: triangles per level against the target, the Hausdorff distance the report gives
against an independent one-sided check (trimesh closest points), open boundaries before and
after, accessor sharing in the GLB, and the validator's verdict.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import SAMPLES, assert_valid, read_glb

from prep.pipeline import convert_file
from prep.config.settings import Settings
from prep.mesh.lod import build_lods
from prep.mesh.edges import edge_stats

RATIOS = (0.5, 0.1)


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    out = tmp_path_factory.mktemp("lod")
    res = {}
    for name in ("wheel_assembly.step", "body_panel.step"):
        glb = out / (Path(name).stem + ".glb")
        entry = convert_file(str(SAMPLES / name), str(glb),
                             Settings.from_options(chord_tolerance_mm=0.5, lods=RATIOS, material="plain"))
        assert entry["status"] == "ok", entry["error"]
        res[name] = (glb, entry)
    return res


def test_levels_reach_their_targets_and_errors_grow(converted):
    for name, (_, entry) in converted.items():
        for m in entry["meshes"]:
            levels = m["lods"]
            assert [lv["ratio"] for lv in levels] == list(RATIOS)
            for lv in levels:
                # The border lock can keep a little more than asked, never more than 1.5x.
                assert lv["ratio"] * m["triangles"] * 0.9 <= lv["triangles"] <= 1.5 * lv["ratio"] * m["triangles"] + 50, (name, m["name"], lv)
            h = [lv["hausdorff_mm"] for lv in levels]
            assert 0 < h[0] <= h[1], (name, m["name"], h)
            cov = [lv["screen_coverage"] for lv in levels]
            assert all(0 < c <= 1 for c in cov) and cov[0] >= cov[1]


def test_open_boundaries_and_vertices_are_kept(tmp_path):
    """The panel is an open shell: every level keeps its outer boundary, edge for edge,
    and its vertices are the full mesh's (only indices change)."""
    from prep.pipeline import face_presets, mesh_and_heal, sew_prototype
    from prep.kernel.read import read_cad

    model = read_cad(SAMPLES / "body_panel.step")
    s = Settings.from_options(chord_tolerance_mm=0.5)
    sewn = sew_prototype(model.prototypes[0], s, model.max_edge_tolerance_mm)
    part = mesh_and_heal(sewn, s, face_presets(sewn.proto, ("body_panel",), s)).part
    full = edge_stats(part.positions, part.triangles, 1e-6)
    assert full.open_edges > 0
    for level, lv in build_lods(part, RATIOS):
        assert level.positions is part.positions and level.normals is part.normals
        stats = edge_stats(level.positions, level.triangles, 1e-6)
        assert stats.open_length_mm == pytest.approx(full.open_length_mm, rel=1e-9), lv
        assert stats.non_manifold_edges == 0
        # Independent check of the reported Hausdorff distance, one way: full-mesh vertices
        # to the level's surface (trimesh), never more than the two-way figure reported.
        used = np.unique(part.triangles)
        sample = part.positions[used[:: max(1, len(used) // 1500)]]
        dist = _point_mesh_distance(sample, level.positions[level.triangles])
        assert dist.max() <= lv.hausdorff_mm * 1.01 + 1e-6, (dist.max(), lv.hausdorff_mm)
        assert dist.max() > 0.2 * lv.hausdorff_mm  # the report's figure is not inflated either


def _point_mesh_distance(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(n,) exact distance from each point to the nearest of the (m, 3, 3) triangles, by
    brute force (closest point on a triangle by its Voronoi regions); test-only, small n."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    out = np.empty(len(points))
    for i, p in enumerate(points):
        ab, ac, ap = b - a, c - a, p - a
        d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
        bp, cp = p - b, p - c
        d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
        d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
        va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
        with np.errstate(divide="ignore", invalid="ignore"):
            denom = va + vb + vc
            v, w = vb / denom, vc / denom
            q = a + ab * v[:, None] + ac * w[:, None]  # inside the face
            t_ab = np.clip(d1 / (d1 - d3), 0, 1)
            t_ac = np.clip(d2 / (d2 - d6), 0, 1)
            t_bc = np.clip((d4 - d3) / ((d4 - d3) + (d5 - d6)), 0, 1)
        edges = np.stack([a + ab * np.nan_to_num(t_ab)[:, None], a + ac * np.nan_to_num(t_ac)[:, None],
                          b + (c - b) * np.nan_to_num(t_bc)[:, None]])
        inside = (va >= 0) & (vb >= 0) & (vc >= 0) & np.isfinite(denom) & (denom > 0)
        d_face = np.where(inside, np.linalg.norm(q - p, axis=1), np.inf)
        d_edge = np.linalg.norm(edges - p, axis=2).min(axis=0)
        out[i] = min(d_face.min(), d_edge.min())
    return out


def test_msft_lod_in_the_glb(converted, validator):
    glb, entry = converted["wheel_assembly.step"]
    assert_valid(validator, [glb])
    doc, _ = read_glb(glb)
    assert "MSFT_lod" in doc["extensionsUsed"] and "MSFT_lod" not in doc.get("extensionsRequired", [])
    rim = next(i for i, m in enumerate(doc["meshes"]) if m.get("name") == "rim")
    rim_nodes = [n for n in doc["nodes"] if n.get("mesh") == rim]
    assert len(rim_nodes) == 4
    in_scene = set()
    stack = list(doc["scenes"][0]["nodes"])
    while stack:
        i = stack.pop()
        in_scene.add(i)
        stack.extend(doc["nodes"][i].get("children", []))
    for node in rim_nodes:
        ids = node["extensions"]["MSFT_lod"]["ids"]
        cov = node["extras"]["MSFT_screencoverage"]
        assert len(ids) == len(RATIOS) and len(cov) == len(ids) + 1
        assert all(a > b for a, b in zip(cov, cov[1:])), cov
        for k, i in enumerate(ids):
            lod = doc["nodes"][i]
            assert i not in in_scene  # levels are alternatives, not extra geometry
            assert {key: lod.get(key) for key in ("translation", "rotation", "scale")} == \
                {key: node.get(key) for key in ("translation", "rotation", "scale")}
            base, level = doc["meshes"][rim], doc["meshes"][lod["mesh"]]
            # A level reuses the full mesh's vertex accessors: it adds an index buffer only.
            assert [p["attributes"] for p in level["primitives"]] == [p["attributes"] for p in base["primitives"]]
            want = entry["meshes"][1]["lods"][k]["triangles"]
            assert sum(doc["accessors"][p["indices"]]["count"] // 3 for p in level["primitives"]) == want
