"""The scene stage: after every part is meshed, model only what the scene requires.

In:  a `prep.mesh.part.Scene` (mm, the CAD frame), the run's `Settings` (its `scene`
     section), per part its chord tolerance (mm).
Out: the Scene with (in this order)
       1. parts that are one shape under a rigid motion sharing one mesh (`instance_shapes`,
          `prep.scene.instances`): the nodes of a copy place the kept mesh instead;
       2. tiny parts (`min_screen_fraction` of the view height at `view_distance_mm`) at
          their coarsest level of detail, or dropped;
       3. what no view sees removed (`hidden_removal`: placed parts, B-rep faces or
          triangles; `prep.scene.visibility` renders the views), keeping `adjacency` rings
          of neighbours around everything seen;
     and a `prep.report.records.SceneRecord` saying what each step did, part by part.
Units: mm, seconds.

Parts are never renumbered: a part no node places any more stays in `Scene.parts` and the
glTF writer leaves it out, so the report's mesh entries keep their indices. A part that
loses triangles keeps its vertex arrays (the writer writes only the vertices a primitive
uses), and its levels of detail are rebuilt from what is left where the scene has any.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from prep.mesh.part import Node, Part, Scene

# The tiny-part level when the config asks for no levels of detail: a tenth of the
# triangles, which a part a few pixels high cannot show the difference of.
TINY_RATIO = 0.1


def active(scene_settings) -> bool:
    """Whether the stage has anything to do under these `scene` settings."""
    s = scene_settings
    return (s.hidden_removal != "off" or s.instance_shapes or s.min_screen_fraction > 0
            or s.gpu_instancing_min > 0)


def placements(scene: Scene) -> list[tuple[int, int, np.ndarray]]:
    """(node index, part index, world (4, 4) float64 mm) of every node that places a part,
    depth first from the roots; a node reached along two paths is listed twice."""
    out = []
    stack = [(r, np.eye(4)) for r in reversed(scene.roots)]
    while stack:
        ni, parent = stack.pop()
        node = scene.nodes[ni]
        world = parent @ np.asarray(node.matrix, dtype=np.float64)
        if node.part is not None:
            out.append((ni, node.part, world))
        for c in reversed(node.children):
            stack.append((c, world))
    return out


def run(scene: Scene, settings, tolerances_mm, *, lods: tuple = ()):
    """The stage over `scene` (see the module docstring): (Scene, SceneRecord).
    `tolerances_mm`: (n_parts,) each part's chord tolerance, mm. `lods`: the level ratios
    to rebuild for parts that lose triangles where `scene.part_lods` has levels."""
    from prep.report.records import ScenePart, SceneRecord

    s = settings.scene
    t0 = time.perf_counter()
    n = len(scene.parts)
    parts = list(scene.parts)
    nodes = list(scene.nodes)
    part_lods = list(scene.part_lods) if scene.part_lods else [()] * n
    before_tris = [p.n_triangles for p in parts]
    before_faces = [_faces_used(p) for p in parts]
    before_places = _place_counts(scene, n)
    instance_of: list = [None] * n
    distance: list = [None] * n
    tiny: list = [None] * n
    fraction: list = [None] * n

    t_i = time.perf_counter()
    if s.instance_shapes:
        from prep.scene.instances import find_matches

        used = sorted({p for _, p, _ in placements(scene)})
        sub = [parts[k] for k in used]
        moved = {}  # member -> (prototype, matrix): the nodes re-pointed in one pass below
        for m in find_matches(sub, [float(tolerances_mm[k]) for k in used], allow_mirror=s.allow_mirror):
            proto, member = used[m.prototype], used[m.member]
            instance_of[member], distance[member] = proto, float(m.distance_mm)
            moved[member] = (proto, m.matrix)
        nodes = [dataclasses.replace(nd, part=moved[nd.part][0], matrix=np.asarray(nd.matrix) @ moved[nd.part][1])
                 if nd.part in moved else nd for nd in nodes]
    t_instancing = time.perf_counter() - t_i

    scene = dataclasses.replace(scene, nodes=tuple(nodes))
    if s.min_screen_fraction > 0:
        view_height = 2.0 * s.view_distance_mm * math.tan(math.radians(s.view_fov_deg) / 2.0)
        dropped = set()
        for k in sorted({p for _, p, _ in placements(scene)}):
            pos = np.asarray(parts[k].positions)[np.unique(np.asarray(parts[k].triangles))]
            size = float(np.linalg.norm(pos.max(axis=0) - pos.min(axis=0))) if len(pos) else 0.0
            fraction[k] = size / view_height
            if fraction[k] >= s.min_screen_fraction:
                continue
            tiny[k] = s.tiny_parts
            if s.tiny_parts == "drop":
                dropped.add(k)
            else:
                ratio = settings.output.lods[-1] if settings.output.lods else TINY_RATIO
                parts[k] = _coarsest(parts[k], part_lods[k], ratio)
                part_lods[k] = ()
        if dropped:
            scene = _without_parts(scene, dropped)

    t_v = time.perf_counter()
    views = 0
    if s.hidden_removal != "off":
        scene = dataclasses.replace(scene, parts=tuple(parts))
        keep, views = _visible(scene, s)
        if s.hidden_removal == "parts":
            nodes = [dataclasses.replace(nd, part=None) if i in keep else nd for i, nd in enumerate(scene.nodes)]
            scene = _pruned(scene, nodes)
        else:
            gone = set()
            for k, tri_keep in keep.items():
                if not tri_keep.any():
                    gone.add(k)
                elif not tri_keep.all():
                    parts[k] = _subset(parts[k], tri_keep)
                    if part_lods[k] and lods:
                        part_lods[k] = _rebuilt_lods(parts[k], lods)
            if gone:
                scene = _without_parts(scene, gone)
    t_visibility = time.perf_counter() - t_v

    scene = dataclasses.replace(scene, parts=tuple(parts),
                                part_lods=tuple(part_lods) if any(part_lods) else ())
    if s.gpu_instancing_min > 0:
        scene = dataclasses.replace(scene, gpu_instancing_min=int(s.gpu_instancing_min))
    after_places = _place_counts(scene, n)
    rows = []
    for k in range(n):
        placed = after_places[k] > 0
        rows.append(ScenePart(
            name=parts[k].name, part=k, instances_before=int(before_places[k]), instances_after=int(after_places[k]),
            triangles_before=int(before_tris[k]), triangles_after=int(parts[k].n_triangles if placed else 0),
            faces_before=int(before_faces[k]), faces_after=int(_faces_used(parts[k]) if placed else 0),
            instance_of=None if instance_of[k] is None else parts[instance_of[k]].name,
            instance_distance_mm=distance[k], screen_fraction=fraction[k], tiny=tiny[k]))
    record = SceneRecord.of(settings=s, views=views, parts=tuple(rows), seconds=time.perf_counter() - t0,
                            seconds_instancing=t_instancing, seconds_visibility=t_visibility)
    return scene, record


def _subset(part: Part, keep: np.ndarray) -> Part:
    """The part with the triangles `keep` ((m,) bool) selects; its vertex arrays stay."""
    dev = part.triangle_deviation
    return dataclasses.replace(part, triangles=np.asarray(part.triangles)[keep],
                               triangle_face=np.asarray(part.triangle_face)[keep],
                               triangle_deviation=None if dev is None else np.asarray(dev)[keep])


def _faces_used(part: Part) -> int:
    return int(len(np.unique(np.asarray(part.triangle_face))))


def _place_counts(scene: Scene, n: int) -> np.ndarray:
    return np.bincount([p for _, p, _ in placements(scene)], minlength=n)[:n]


def _coarsest(part: Part, levels: tuple, ratio: float) -> Part:
    """The part's coarsest level: the last of its levels of detail, else one made now at
    `ratio` of its triangles."""
    if levels:
        return levels[-1][0]
    from prep.mesh.lod import simplify

    return simplify(part, ratio) if part.n_triangles > 4 else part


def _rebuilt_lods(part: Part, ratios: tuple) -> tuple:
    from prep.mesh.lod import build_lods

    return tuple((level, info.screen_coverage) for level, info in build_lods(part, ratios))


def _without_parts(scene: Scene, parts: set) -> Scene:
    """The scene with no node placing any of `parts` (their leaf nodes pruned: a node left
    with neither a part nor children goes too, up the tree)."""
    nodes = [dataclasses.replace(nd, part=None) if nd.part in parts else nd for nd in scene.nodes]
    return _pruned(scene, nodes)


def _pruned(scene: Scene, nodes: list[Node]) -> Scene:
    """Nodes that place nothing, directly or below, removed; indices renumbered."""
    alive = np.zeros(len(nodes), dtype=bool)
    order = []
    stack = list(scene.roots)
    seen = set()
    while stack:  # preorder, then decide bottom-up
        i = stack.pop()
        if i in seen:
            continue
        seen.add(i)
        order.append(i)
        stack.extend(nodes[i].children)
    for i in reversed(order):
        alive[i] = nodes[i].part is not None or any(alive[c] for c in nodes[i].children)
    new_index = np.cumsum(alive) - 1
    out = [dataclasses.replace(nd, children=tuple(int(new_index[c]) for c in nd.children if alive[c]))
           for i, nd in enumerate(nodes) if alive[i]]
    roots = tuple(int(new_index[r]) for r in scene.roots if alive[r])
    return dataclasses.replace(scene, nodes=tuple(out), roots=roots)


# --------------------------------------------------------------------------- visibility


def transparent_faces(part: Part, materials: tuple) -> np.ndarray:
    """(n_faces,) bool: faces whose material lets light through (a transmission, or a
    colour with alpha under 1)."""
    from prep.gltf.write import _face_colors

    alpha = np.asarray(_face_colors(part))[:, 3] < 1.0
    if part.face_material is not None and materials:
        transmits = np.array([getattr(m, "transmission", 0.0) > 0 for m in materials] + [False])
        alpha |= transmits[np.asarray(part.face_material)]
    return alpha


def _visible(scene: Scene, s) -> tuple[dict, int]:
    """(what to remove, the number of views rendered): in "parts" mode the set of node
    indices no view sees any triangle of; otherwise {part: (m,) bool triangles to keep}
    for every placed part."""
    from prep.scene import visibility as vis

    places = placements(scene)
    used = sorted({p for _, p, _ in places})
    meshes = {}
    for k in used:
        p = scene.parts[k]
        glass = (np.zeros(p.n_triangles, dtype=bool) if s.transparent_occludes
                 else transparent_faces(p, scene.materials)[np.asarray(p.triangle_face)])
        meshes[k] = vis.Mesh(np.asarray(p.positions), np.asarray(p.triangles), glass)
    index = {k: i for i, k in enumerate(used)}
    mesh_list = [meshes[k] for k in used]
    pl = [(index[p], world) for _, p, world in places]
    centre, radius = vis.scene_sphere(mesh_list, pl)
    cameras = vis.exterior_cameras(centre, radius, vis.sphere_directions(s.views), s.view_fov_deg)
    cameras += vis.interior_cameras(s.viewpoints, centre, radius)
    seen = vis.visible_triangles(mesh_list, pl, cameras, s.resolution)
    keep: dict = {}
    if s.hidden_removal == "parts":
        # Per node: a placement nobody sees goes, its part's other placements stay.
        node_seen: dict = {}
        for (ni, _, _), hit in zip(places, seen):
            node_seen[ni] = node_seen.get(ni, False) or bool(hit.any())
        return {ni for ni, v in node_seen.items() if not v}, len(cameras)
    union = {k: np.zeros(scene.parts[k].n_triangles, dtype=bool) for k in used}
    for (_, p, _), hit in zip(places, seen):
        union[p] |= hit
    for k in used:
        p = scene.parts[k]
        if s.hidden_removal == "faces":
            faces = np.zeros(p.n_faces, dtype=bool)
            faces[np.asarray(p.triangle_face)[union[k]]] = True
            faces = _face_rings(p, faces, s.adjacency)
            keep[k] = faces[np.asarray(p.triangle_face)]
        else:
            keep[k] = _triangle_rings(p, union[k], s.adjacency)
    return keep, len(cameras)


def _corners(part: Part) -> np.ndarray:
    """(m, 3) int64: each triangle's corners as indices of distinct positions, so that two
    faces whose vertices were split (a crease, a UV seam) still touch."""
    _, canon = np.unique(np.asarray(part.positions), axis=0, return_inverse=True)
    return canon.reshape(-1)[np.asarray(part.triangles)]


def _triangle_rings(part: Part, keep: np.ndarray, rings: int) -> np.ndarray:
    """`keep` grown by `rings` rings of triangles sharing a corner."""
    if rings <= 0 or not keep.any():
        return keep
    corners = _corners(part)
    out = keep.copy()
    for _ in range(rings):
        at = np.zeros(int(corners.max()) + 1, dtype=bool)
        at[corners[out].reshape(-1)] = True
        out = at[corners].any(axis=1)
    return out


def _face_rings(part: Part, faces: np.ndarray, rings: int) -> np.ndarray:
    """`faces` ((n_faces,) bool) grown by `rings` rings of B-rep faces sharing a vertex."""
    if rings <= 0 or not faces.any():
        return faces
    corners = _corners(part).reshape(-1)
    face_of = np.repeat(np.asarray(part.triangle_face), 3)
    out = faces.copy()
    for _ in range(rings):
        at = np.zeros(int(corners.max()) + 1, dtype=bool)
        at[corners[out[face_of]]] = True
        out = out.copy()
        out[face_of[at[corners]]] = True
    return out
