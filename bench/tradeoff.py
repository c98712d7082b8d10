"""Speed against accuracy: prep and the peer converter cascadio over a chord-tolerance sweep.

In:  the sample parts (sample_cad/) and a subset of ../shared/cad_corpus (skipped, with a
     message, when it is absent); chord tolerances in mm (default 1, 0.3, 0.1, 0.03, 0.01).
Out: a table on stdout per file and setting, then the ratios prep / cascadio side by side;
     bench/results/tradeoff.json, bench/results/tradeoff_triangles.png (triangles against
     measured deviation) and bench/results/tradeoff_time.png (seconds against measured
     deviation), both converters on the same log-log axes.
Units: mm for tolerances, deviations and lengths; seconds; bytes; triangles as drawn (every
     instance of an assembly counted, since cascadio's output is compared in world space).

Run: .venv/bin/python bench/tradeoff.py [--tolerance MM ...] [--max-triangles N] [--quick]

What is measured, per file and requested tolerance t:
  * prep: the batch's own per-file path (`prep.pipeline`'s stage functions, called one by
    one in a worker process like the batch's, guarantee mode on, no texture material:
    cascadio writes no UVs or tangents either). Its typed report gives triangles, bytes per
    attribute, seconds per stage (read, sew, mesh, measure, weld, write) and its own
    measured deviation. The healing stage's time is split, outside the end-to-end time,
    into "weld" (`prep.mesh.heal.weld` run alone on each unhealed mesh: vertex welding) and
    "heal" (the rest: degenerate removal, T-junction zipping, hole filling); "uv" and
    "tangents" by running prep's stages for a brushed-metal material (`prep.mesh.uv.texcoords`
    in surface mode, `prep.mesh.tangents.with_tangents` along the exact surface's u) on the
    very parts prep wrote, and writing that textured GLB to get the TEXCOORD_0 / TANGENT
    bytes. prep runs with material "plain" (no UVs or tangents, which cascadio does not
    write either), and that untextured end-to-end time is the one in the ratios; the
    textured total is in the JSON (seconds_textured).
  * cascadio: `cascadio.load(bytes, tol_linear=t, tol_angular=20 degrees)` (prep's angle),
    timed from reading the file to the GLB on disk, in its own worker process (it links its
    own OCCT 8.0, kept out of the measuring process).
  * both GLBs are then read back here into world space (mm) and measured the same way:
    triangle centroids and edge midpoints, each projected onto the exact B-rep surfaces
    with prep's own `prep.kernel.tessellate.distances` (analytic distance for planes, cylinders,
    cones, spheres and tori, OCCT Newton projection otherwise); see `ShapeDistance` for how
    a sample finds its face when the mesh carries no face ids. Open edges are counted with
    prep's `prep.mesh.edges.edge_stats` at the coincidence distance (`coincidence_eps`).
  * N / N_ideal: see `prep.kernel.ideal.IdealCount` for the formula and its constants;
    N_ideal at the mesh's max deviation, and beside it "by face" with each face at the
    deviation the mesh holds it to (`_ideal_by_face`: they differ where faces stall).

Per-part limits: a file's sweep goes from coarse to fine and stops before a tolerance at
which the triangles measured at the previous one, scaled by the tolerance ratio (the growth
of doubly curved surfaces, N ~ 1/t), would pass --max-triangles (default 400 k drawn). That
keeps the whole run to about 10-15 minutes on the shared 2-core machine; the wheel assembly
(four rim and tyre instances plus a 4 m body, 220 k triangles at 0.3 mm) stops at 0.3 mm,
the parts of a few hundred mm and less go to 0.01 mm.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import json
import math
import multiprocessing
import os
import struct
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from prep.kernel.ideal import C_ELLIPTIC, C_HYPERBOLIC, C_STRIP, IdealCount  # noqa: E402

CORPUS = ROOT.parent / "shared" / "cad_corpus"
RESULTS = ROOT / "bench" / "results"
SAMPLES = ["sample_cad/rim.step", "sample_cad/body_panel.step", "sample_cad/patches.igs",
           "sample_cad/wheel_assembly.step"]
# One or two of each kind SOURCES.md describes: analytic solids, rational B-spline solids,
# unsewn IGES quilts, an assembly with instances, machined parts. Left out: the largest
# (gmsh/tough_second_order, 929 faces: minutes per setting at the fine end), the invalid
# BRepCheck inputs and the tessellated-only AP242 file (no exact surface to measure against).
CORPUS_FILES = ["occt/screw.step", "occt/linkrods.step", "gmsh/wrenchnut.stp",
                "occt/trj2_io1-ca-214.stp", "gmsh/SampleCrankshaft4A.stp", "occt/bearing.iges",
                "occt/hammer.iges", "occt/as1-oc-214-mat.stp", "trimesh/featuretype.STEP",
                "gmsh/917_fusee.stp", "occt/bug27693_cornetta-step.stp", "gmsh/U_Joint_2.stp"]
TOLERANCES = (1.0, 0.3, 0.1, 0.03, 0.01)
ANGLE_DEG = 20.0  # prep's default angular deflection, given to both converters
STAGES = ("read", "sew", "mesh", "optimize", "measure", "heal", "weld", "uv", "tangents", "write")
ATTRS = ("POSITION", "NORMAL", "TEXCOORD_0", "TANGENT", "indices")


# =========================================================================== workers

def _prep_job(source: str, tol: float, out_dir: str, optimize: bool = True,
              angle_interior: float | None = None) -> dict:
    """Convert one file with prep at chord tolerance `tol` (runs in a worker process):
    prep's stage functions called one by one, as `prep.pipeline.convert_scene` calls them,
    then the measurements its report cannot give, outside the end-to-end time."""
    from prep import pipeline
    from prep.config.settings import Settings
    from prep.gltf.write import write_glb
    from prep.kernel.surface import FaceSurfaces
    from prep.mesh.heal import weld
    from prep.mesh.tangents import with_tangents
    from prep.mesh.uv import UVSettings, texcoords

    out = os.path.join(out_dir, f"prep_{tol:g}.glb")
    # "plain" replaces the material rules (which give rims and bodies textured presets by
    # name): the untextured output is what cascadio writes.
    settings = Settings.from_options(chord_tolerance_mm=tol, angle_deg=ANGLE_DEG, material="plain",
                                     optimize=optimize, angle_interior_deg=angle_interior)
    t0 = time.perf_counter()
    try:
        read = pipeline.read_model(source, settings)
        t_s = time.perf_counter()
        sewn = [pipeline.sew_prototype(proto, ps, read.model.max_edge_tolerance_mm)
                for proto, ps in zip(read.model.prototypes, read.part_settings)]
        t_sew = time.perf_counter() - t_s
        meshed, unhealed = [], []
        for k, (s, ps) in enumerate(zip(sewn, read.part_settings)):
            presets = pipeline.face_presets(s.proto, read.names[k], ps)
            part, mesh = pipeline.mesh_part(s, ps)
            unhealed.append(part)
            part, healing = pipeline.heal_part(part, s, ps, mesh)
            part, uv = pipeline.surface_data(part, s.proto, ps, presets)
            meshed.append(pipeline.MeshedPrototype(name=s.proto.name, part=part, presets=tuple(presets),
                                                   mesh=mesh, healing=healing, uv=uv))
        scene, report = pipeline.assemble_scene(read, settings, meshed, sew_seconds=t_sew)
        report = pipeline.write_output(scene, report, out, "glb")
        entry = dataclasses.replace(report, seconds=time.perf_counter() - t0).to_dict()
    except Exception as err:  # bad data or a prep bug: a failed row, and the sweep goes on
        return {"entry": {"status": "failed", "error": f"{type(err).__name__}: {err}"}, "extra": None, "glb": None}
    # Vertex welding alone, on each unhealed mesh: the part of the healing stage's time
    # ("weld" in the report) that is welding; the rest is "heal".
    weld_seconds = sum(weld(p, tolerance_mm=s.tolerance_mm, crease_deg=ps.healing.crease_deg)[1].seconds
                       for p, s, ps in zip(unhealed, sewn, read.part_settings) if ps.healing.weld)
    extra = {"weld": weld_seconds, "uv": 0.0, "tangents": 0.0, "textured_bytes": None, "textured_write": 0.0}
    # The textured variant, on the parts just written: surface UVs and exact surface-u
    # tangents (the brushed-metal stages). xatlas, the paint's UVs, is left out: its cost
    # is bounded per part by uv_max_seconds and in the README.
    textured = []
    for s, m, ps in zip(sewn, meshed, read.part_settings):
        t1 = time.perf_counter()
        surfaces = FaceSurfaces(s.proto.faces)
        p2, _ = texcoords(m.part, surfaces, UVSettings(mode="surface", mm_per_repeat=ps.uv.mm_per_repeat))
        t2 = time.perf_counter()
        p2 = with_tangents(p2, "surface_u", surfaces)
        extra["uv"] += t2 - t1
        extra["tangents"] += time.perf_counter() - t2
        textured.append(p2)
    t1 = time.perf_counter()
    extra["textured_bytes"] = write_glb(dataclasses.replace(scene, parts=tuple(textured)),
                                        os.path.join(out_dir, "textured.glb"))
    extra["textured_write"] = time.perf_counter() - t1
    return {"entry": entry, "extra": extra, "glb": out}


def _cascadio_job(source: str, fmt: str, tol: float, out_dir: str) -> dict:
    """Convert one file with cascadio at `tol` (runs in a worker process)."""
    import cascadio

    out = os.path.join(out_dir, f"cascadio_{tol:g}.glb")
    t0 = time.perf_counter()
    data = Path(source).read_bytes()
    glb = cascadio.load(data, file_type=fmt, tol_linear=tol, tol_angular=math.radians(ANGLE_DEG))
    Path(out).write_bytes(glb)
    seconds = time.perf_counter() - t0
    return {"seconds": seconds, "glb": out if glb else None, "bytes_total": len(glb)}


# =========================================================================== GLB reading

_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
               5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _accessor(doc, binary: bytes, index: int) -> np.ndarray:
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = np.dtype(_COMPONENTS[acc["componentType"]])
    n = _NCOMP[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    stride = view.get("byteStride", dtype.itemsize * n)
    raw = np.frombuffer(binary, dtype=np.uint8, count=stride * (acc["count"] - 1) + dtype.itemsize * n,
                        offset=start)
    rows = np.lib.stride_tricks.as_strided(raw, shape=(acc["count"], dtype.itemsize * n), strides=(stride, 1))
    values = np.ascontiguousarray(rows).view(dtype).reshape(acc["count"], n)
    if acc.get("normalized") and dtype.kind in "iu":
        # KHR_mesh_quantization's normalized integers (prep's quantized positions): the
        # glTF rule, max(c / (2^(b-1) - 1), -1) signed, c / (2^b - 1) unsigned. Missed
        # before, every prep deviation here since quantization (issue 16) was off.
        top = float(np.iinfo(dtype).max)
        return np.maximum(values.astype(np.float64) / top, -1.0)
    return values


def _node_matrix(node) -> np.ndarray:
    if "matrix" in node:
        return np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T
    m = np.eye(4)
    x, y, z, w = node.get("rotation", (0.0, 0.0, 0.0, 1.0))
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m[:3, :3] = r * np.array(node.get("scale", (1.0, 1.0, 1.0)))
    m[:3, 3] = node.get("translation", (0.0, 0.0, 0.0))
    return m


def read_glb(path: str, to_mm: float) -> dict:
    """World-space triangles of a GLB: {"positions": (n, 3) float64 mm, "triangles": (m, 3),
    "bytes": per attribute {"POSITION", ..., "indices", "json", "total"}}. Read here rather
    than with trimesh so that nothing is merged, dropped or re-oriented on the way: both
    converters' files go through exactly this code."""
    data = Path(path).read_bytes()
    n_json = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + n_json])
    binary = data[20 + n_json + 8:] if len(data) > 20 + n_json else b""
    sizes = {a: 0 for a in ATTRS}
    counted = set()

    def count(index: int, key: str) -> None:
        if index in counted:
            return  # an accessor shared by primitives is stored once
        counted.add(index)
        acc = doc["accessors"][index]
        sizes[key] = sizes.get(key, 0) + acc["count"] * _NCOMP[acc["type"]] * \
            np.dtype(_COMPONENTS[acc["componentType"]]).itemsize

    for mesh in doc.get("meshes", []):
        for prim in mesh["primitives"]:
            for name, index in prim["attributes"].items():
                count(index, name if name in ATTRS else "other")
            if "indices" in prim:
                count(prim["indices"], "indices")
    sizes["json"] = n_json
    sizes["total"] = len(data)
    pos_out, tri_out, offset = [], [], 0
    cache = {}

    def visit(i: int, parent: np.ndarray) -> None:
        nonlocal offset
        node = doc["nodes"][i]
        m = parent @ _node_matrix(node)
        if "mesh" in node:
            for prim in doc["meshes"][node["mesh"]]["primitives"]:
                if prim.get("mode", 4) != 4:
                    continue
                key = (prim["attributes"]["POSITION"], prim.get("indices"))
                if key not in cache:
                    p = _accessor(doc, binary, key[0]).astype(np.float64)
                    t = (_accessor(doc, binary, key[1]).reshape(-1, 3).astype(np.int64) if key[1] is not None
                         else np.arange(len(p)).reshape(-1, 3))
                    cache[key] = (p, t)
                p, t = cache[key]
                pos_out.append((p @ m[:3, :3].T + m[:3, 3]) * to_mm)
                tri_out.append(t + offset)
                offset += len(p)
        for c in node.get("children", []):
            visit(c, m)

    scene = doc["scenes"][doc.get("scene", 0)] if doc.get("scenes") else {"nodes": range(len(doc["nodes"]))}
    for r in scene["nodes"]:
        visit(r, np.eye(4))
    pos = np.concatenate(pos_out) if pos_out else np.zeros((0, 3))
    tri = np.concatenate(tri_out) if tri_out else np.zeros((0, 3), dtype=np.int64)
    return {"positions": pos, "triangles": tri, "bytes": sizes}


# =========================================================================== the exact shape

def read_shape(path: str, fmt: str):
    """The file's B-rep in world placement, mm (OCCT's readers convert to mm by default),
    with every assembly instance as located faces: what cascadio meshes."""
    if fmt == "step":
        from OCP.STEPControl import STEPControl_Reader as Reader
    else:
        from OCP.IGESControl import IGESControl_Reader as Reader
    from OCP.IFSelect import IFSelect_RetDone

    reader = Reader()
    if reader.ReadFile(str(path)) != IFSelect_RetDone:
        raise RuntimeError(f"{path}: OCCT could not read the file")
    reader.TransferRoots()
    return reader.OneShape()


def _faces(shape) -> list:
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    out = []
    exp = TopExp_Explorer(shape, TopAbs_FACE)
    while exp.More():
        out.append(TopoDS.Face_s(exp.Current()))
        exp.Next()
    return out


def _face_triangulation(face):
    """(positions (k, 3) world mm, uv (k, 2), triangles (t, 3)) of the face's stored
    triangulation, or None."""
    from OCP.BRep import BRep_Tool
    from OCP.TopLoc import TopLoc_Location

    loc = TopLoc_Location()
    tri = BRep_Tool.Triangulation_s(face, loc)
    if tri is None or tri.NbTriangles() == 0 or not tri.HasUVNodes():
        return None
    n = tri.NbNodes()
    trsf = loc.Transformation()
    pts = []
    for i in range(1, n + 1):
        p = tri.Node(i)
        pts.append(p.Transformed(trsf).Coord())
    uv = np.array([tri.UVNode(i).Coord() for i in range(1, n + 1)])
    t = np.array([tri.Triangle(i).Get() for i in range(1, tri.NbTriangles() + 1)], dtype=np.int64) - 1
    return np.array(pts), uv, t


class ShapeDistance:
    """Deviation of any triangle mesh (world mm, no face ids) from the exact B-rep.

    Why this and not prep's per-face measurement directly: prep knows which B-rep face
    each of its triangles came from and projects the samples onto that face's surface
    (`prep.kernel.tessellate.measure`, via `distances`). cascadio's GLB merges all faces of a
    part into one primitive, so that mapping is gone. Projecting every sample onto every
    face (BRepExtrema_DistShapeShape per point) would be exact but costs milliseconds per
    point, hours for a sweep. So each sample looks up its candidate faces among the nearest
    points of a dense reference sampling of the trimmed faces (each reference point knows
    its face and (u, v)), and is projected with prep's own `distances` onto each candidate
    face's surface, from the (u, v) of that face's nearest reference point; the smallest
    distance counts. The reference is dense in area (spacing `spacing_mm`, a few hundred per
    part diagonal), not only at OCCT's vertices: a large planar face has a few vertices
    only, and a sample in its middle would otherwise find its candidates on the small
    fillets around it. Near an edge both faces are candidates, and the smaller distance
    is the one to the shape there, so no sample is charged to the wrong face. The one
    bias, towards smaller numbers: a surface is projected onto untrimmed, so a sample
    beside an edge may measure to the neighbour's extension; that needs it within a
    reference spacing of that edge, where its distance to the edge itself is about as
    small. Candidates are the faces among the 32 nearest reference points: every point of a
    face lies within about a spacing of one of its own, so a narrow face (a chamfer, a
    cone strip between fillets) is not outvoted by a wide neighbour's points. Finally the
    worst samples are measured exactly against the trimmed faces (BRepExtrema) until the
    max is an exact one, so neither bias can move the max. The same code measures prep's
    GLB too; prep's own report (face known) is kept beside it in the JSON: they agree.
    """

    def __init__(self, shape, diagonal_mm: float, k: int = 32, check: int = 200):
        from OCP.BRepMesh import BRepMesh_IncrementalMesh
        from OCP.BRepTools import BRepTools
        from scipy.spatial import cKDTree

        self.faces = _faces(shape)
        self.face_diag = np.zeros(len(self.faces))  # bounding-box diagonal of each face's mesh
        self.k = k
        self.check = check
        self.spacing_mm = diagonal_mm / 150.0
        # The exact check measures to the faces, not the solid: BRepExtrema calls a point
        # inside a solid 0 away from it, and chord samples of convex faces lie inside.
        from OCP.BRep import BRep_Builder
        from OCP.TopoDS import TopoDS_Compound
        self.shape = TopoDS_Compound()
        builder = BRep_Builder()
        builder.MakeCompound(self.shape)
        for f in self.faces:
            builder.Add(self.shape, f)
        self.corrected = 0  # worst samples whose exact distance differed (see measure)
        # Coarse reference mesh: it only has to put points on every trimmed face.
        BRepTools.Clean_s(shape)
        BRepMesh_IncrementalMesh(shape, diagonal_mm * 2e-3, False, 0.5, True)
        pts, uvs, fid = [], [], []
        for i, f in enumerate(self.faces):
            tr = _face_triangulation(f)
            if tr is None:
                continue
            p, uv, t = tr
            q, w = self._dense(p[t], uv[t])
            pts.append(q)
            uvs.append(w)
            fid.append(np.full(len(q), i))
            self.face_diag[i] = _diag(p)
        BRepTools.Clean_s(shape)
        self.ref_p = np.concatenate(pts)
        self.ref_uv = np.concatenate(uvs)
        self.ref_f = np.concatenate(fid)
        self.tree = cKDTree(self.ref_p)

    def _dense(self, tp: np.ndarray, tuv: np.ndarray):
        """Points on the reference triangles (t, 3, 3) with their (u, v), so that every point
        of every triangle lies within about `spacing_mm` of one: a barycentric grid of
        n = longest edge / spacing steps on triangles wider than the spacing, and on the
        slivers OCCT makes along revolved and swept faces (long and thin) only points along
        the longest edge and the opposite vertex, which cover them as well at a fraction
        of the count."""
        h = self.spacing_mm
        ed = np.linalg.norm(tp[:, [1, 2, 0]] - tp, axis=2)          # edge i: vertex i -> i+1
        longest = ed.argmax(axis=1)
        length = ed.max(axis=1)
        area = 0.5 * np.linalg.norm(np.cross(tp[:, 1] - tp[:, 0], tp[:, 2] - tp[:, 0]), axis=1)
        width = 2 * area / np.maximum(length, 1e-300)
        levels = np.clip(np.ceil(length / h).astype(int), 1, 400)
        out_p, out_uv = [], []
        thin = width <= h
        for n in np.unique(levels[~thin]):
            sel = (~thin) & (levels == n)
            a, b = np.meshgrid(np.arange(n + 1), np.arange(n + 1))
            keep = a + b <= n
            lam = np.stack([n - a[keep] - b[keep], a[keep], b[keep]], axis=1) / n  # (g, 3)
            out_p.append(np.einsum("gk,tkd->tgd", lam, tp[sel]).reshape(-1, 3))
            out_uv.append(np.einsum("gk,tkd->tgd", lam, tuv[sel]).reshape(-1, 2))
        for n in np.unique(levels[thin]):
            sel = np.flatnonzero(thin & (levels == n))
            i0 = longest[sel]
            i1 = (i0 + 1) % 3
            i2 = (i0 + 2) % 3
            s = np.linspace(0.0, 1.0, n + 1)
            for P, out in ((tp, out_p), (tuv, out_uv)):
                a, b, c = P[sel, i0], P[sel, i1], P[sel, i2]
                out.append((a[:, None] * (1 - s)[None, :, None] + b[:, None] * s[None, :, None]).reshape(-1, P.shape[2]))
                out.append(c)
        return np.concatenate(out_p), np.concatenate(out_uv)

    def measure(self, positions: np.ndarray, triangles: np.ndarray, faces: bool = False):
        """Deviation (s,) mm of every triangle centroid and unique edge midpoint; with
        `faces`, also (s,) int: the index (in `self.faces`) of the face each sample is
        nearest (the candidate that gave its distance; an exact re-check keeps it)."""
        from prep.kernel.tessellate import distances

        p = positions
        t = triangles
        e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
        e = np.unique(e, axis=0)
        samples = np.concatenate([p[t].mean(axis=1), p[e].mean(axis=1)])
        if not len(samples):
            return (np.zeros(0), np.zeros(0, dtype=int)) if faces else np.zeros(0)
        k = min(self.k, len(self.ref_p))
        _, nn = self.tree.query(samples, k=k)
        nn = nn.reshape(len(samples), k)
        cand_f = self.ref_f[nn]                                   # (s, k)
        nf = len(self.faces)
        # First (nearest) reference point of each (sample, face) pair: its (u, v) is the
        # Newton start on that face.
        key = (np.arange(len(samples))[:, None] * nf + cand_f).reshape(-1)
        _, first = np.unique(key, return_index=True)
        s_idx = first // k
        ref_idx = nn.reshape(-1)[first]
        f_idx = cand_f.reshape(-1)[first]
        best = np.full(len(samples), np.inf)
        best_f = np.full(len(samples), -1)
        order = np.argsort(f_idx, kind="stable")
        f_sorted = f_idx[order]
        starts = np.flatnonzero(np.r_[True, f_sorted[1:] != f_sorted[:-1]])
        for a, b in zip(starts, np.r_[starts[1:], len(order)]):
            rows = order[a:b]
            d = distances(self.faces[int(f_sorted[a])], samples[s_idx[rows]], self.ref_uv[ref_idx[rows]],
                          close_guesses=False)
            if d is None:
                continue
            np.minimum.at(best, s_idx[rows], d)
            si = s_idx[rows]  # each sample once per face (the keys are unique)
            best_f[si[d == best[si]]] = int(f_sorted[a])
        # The worst sample decides the max: check it against the whole trimmed shape
        # exactly (BRepExtrema, milliseconds each) and keep the exact value, until the
        # worst one is a checked one. So a sample whose right face was missed among the
        # candidates cannot fake the max (capped at `check` tries; `corrected` counts
        # the samples whose value changed).
        from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeVertex
        from OCP.BRepExtrema import BRepExtrema_DistShapeShape
        from OCP.gp import gp_Pnt

        checked = set()
        work = np.where(np.isfinite(best), best, -1.0)
        for _ in range(self.check):
            i = int(work.argmax())
            if i in checked or work[i] < 0:
                break
            checked.add(i)
            ex = BRepExtrema_DistShapeShape(BRepBuilderAPI_MakeVertex(gp_Pnt(*samples[i])).Vertex(), self.shape)
            if ex.IsDone():
                exact = float(ex.Value())
                if abs(exact - best[i]) > 1e-6 * max(1.0, best[i]):
                    self.corrected += 1
                best[i] = work[i] = exact
        # A sample whose candidates are all surface-less faces has no exact distance.
        fin = np.isfinite(best)
        return (best[fin], best_f[fin]) if faces else best[fin]


# =========================================================================== ideal count

# =========================================================================== the sweep

def _fmt_of(path: Path) -> str:
    from prep.kernel.formats import sniff_format
    return sniff_format(path)


def _scale_to_mm(fmt: str, glb_diag: float, shape_diag: float) -> tuple[float, str | None]:
    """cascadio writes STEP in metres and IGES in millimetres (NOTES.md); checked here
    against the B-rep's size, since a unit slip would fake a deviation."""
    s = 1000.0 if fmt == "step" else 1.0
    if glb_diag > 0 and shape_diag > 0:
        ratio = shape_diag / (glb_diag * s)
        if not 0.8 < ratio < 1.25:
            best = min((1.0, 1000.0, 25.4, 0.001, 1 / 25.4), key=lambda c: abs(math.log(shape_diag / (glb_diag * c))))
            return best, f"cascadio output scale {s:g} disagreed with the B-rep size (x{ratio:.3g}); used {best:g}"
    return s, None


def _diag(p: np.ndarray) -> float:
    return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0))) if len(p) else 0.0


def _mesh_numbers(mesh: dict, dist: ShapeDistance) -> dict:
    from prep.mesh.edges import coincidence_eps, edge_stats

    t0 = time.perf_counter()
    d, face = dist.measure(mesh["positions"], mesh["triangles"], faces=True)
    face_dev = np.zeros(len(dist.faces))
    np.maximum.at(face_dev, face[face >= 0], d[face >= 0])
    st = edge_stats(mesh["positions"], mesh["triangles"], coincidence_eps(mesh["positions"]))
    return {"triangles": int(len(mesh["triangles"])),
            "max_deviation_mm": float(d.max()) if len(d) else None,
            "p99_deviation_mm": float(np.percentile(d, 99)) if len(d) else None,
            "samples": int(len(d)), "open_edges": st.open_edges,
            "open_length_mm": st.open_length_mm, "non_manifold_edges": st.non_manifold_edges,
            "bytes": mesh["bytes"], "measure_seconds": time.perf_counter() - t0,
            "_face_deviation_mm": face_dev}


def run_file(path: Path, name: str, tolerances, max_triangles: int, prep_pool, casc_pool,
             optimize: bool = True, angle_interior: float | None = None) -> dict:
    fmt = _fmt_of(path)
    t0 = time.perf_counter()
    shape = read_shape(path, fmt)
    from prep.kernel.tessellate import shape_diagonal
    diag = shape_diagonal(shape)
    dist = ShapeDistance(shape, diag)
    ideal = IdealCount(_faces(shape), dist.face_diag)
    setup = time.perf_counter() - t0
    rec = {"file": name, "format": fmt, "diagonal_mm": diag, "faces": len(dist.faces),
           "reference_points": int(len(dist.ref_p)), "setup_seconds": setup, "settings": [],
           "stopped_before": None, "notes": []}
    last_tri, last_tol = None, None
    with tempfile.TemporaryDirectory() as tmp:
        for tol in sorted(tolerances, reverse=True):
            if last_tri is not None and last_tri * (last_tol / tol) > max_triangles:
                rec["stopped_before"] = tol
                break
            row = {"tolerance_mm": tol}
            pr = prep_pool.submit(_prep_job, str(path), tol, tmp, optimize, angle_interior).result()
            entry, extra = pr["entry"], pr["extra"]
            if entry["status"] != "ok":
                row["prep"] = {"error": entry["error"]}
            else:
                sbs = entry["seconds_by_stage"]
                stages = {s: sbs.get(s, 0.0) for s in STAGES}
                stages["weld"] = extra["weld"]
                stages["heal"] = max(sbs["weld"] - extra["weld"], 0.0)
                stages["uv"], stages["tangents"] = extra["uv"], extra["tangents"]
                mesh = read_glb(pr["glb"], 1000.0)  # prep writes metres
                # and turns the CAD's Z up to glTF's Y up (cascadio does not): turn it back,
                # into the B-rep's frame. (Missed before, every prep deviation here was off.)
                p = mesh["positions"]
                mesh["positions"] = np.column_stack([p[:, 0], -p[:, 2], p[:, 1]])
                m = _mesh_numbers(mesh, dist)
                m["bytes"] = entry["bytes"]
                m["bytes_textured"] = extra["textured_bytes"]
                row["prep"] = dict(m, seconds=entry["seconds"],
                                   seconds_textured=entry["seconds"] + extra["uv"] + extra["tangents"]
                                   + extra["textured_write"] - sbs["write"],
                                   seconds_by_stage=stages,
                                   report_max_deviation_mm=entry["max_deviation_mm"],
                                   report_p99_deviation_mm=entry["p99_deviation_mm"],
                                   report_open_edges=entry["open_edges"], guarantee=entry["guarantee"],
                                   triangles_stored=entry["triangles"],
                                   triangles_removed=sum(m.get("triangles_removed", 0) for m in entry["meshes"]),
                                   model_tolerance_mm=entry["model_tolerance_mm"])
                last_tri, last_tol = len(mesh["triangles"]), tol
            cr = casc_pool.submit(_cascadio_job, str(path), fmt, tol, tmp).result()
            if cr["glb"] is None:
                row["cascadio"] = {"error": "cascadio returned no GLB", "seconds": cr["seconds"]}
            else:
                raw = read_glb(cr["glb"], 1.0)
                s, note = _scale_to_mm(fmt, _diag(raw["positions"]), diag)
                if note and note not in rec["notes"]:
                    rec["notes"].append(note)
                raw["positions"] = raw["positions"] * s
                m = _mesh_numbers(raw, dist)
                row["cascadio"] = dict(m, seconds=cr["seconds"])
                if last_tri is None or len(raw["triangles"]) > last_tri:
                    last_tri, last_tol = len(raw["triangles"]), tol
            for who in ("prep", "cascadio"):
                r = row[who]
                face_dev = r.pop("_face_deviation_mm", None)
                if "max_deviation_mm" in r and r["max_deviation_mm"]:
                    r["ideal_triangles"] = ideal(r["max_deviation_mm"])
                    r["n_over_ideal"] = r["triangles"] / r["ideal_triangles"] if r["ideal_triangles"] else None
                    r["ideal_triangles_by_face"] = _ideal_by_face(ideal, face_dev, tol)
                    r["n_over_ideal_by_face"] = (r["triangles"] / r["ideal_triangles_by_face"]
                                                 if r["ideal_triangles_by_face"] else None)
            rec["settings"].append(row)
            _print_row(name, row)
    return rec


def _ideal_by_face(ideal: IdealCount, face_dev: np.ndarray | None, tol: float) -> float | None:
    """N_ideal with each face at the deviation the mesh holds it to, a second yardstick
    beside `ideal(max deviation)`: the faces within the request at the largest deviation
    among them, a face over it (a stall at a model gap, a coarse peer) at its own. The
    part's max alone prices every face at the worst face's deviation: on
    SampleCrankshaft4A at 0.01 mm, 277 triangles on faces stalled at 0.24 mm (edges off
    their faces) set N_ideal for all the others, which hold 0.01. Equal to `ideal(max)`
    where no face is over the request. `face_dev`: (faces,) mm, per face of
    `ShapeDistance.faces`, the largest deviation of the samples nearest it (0 where none)."""
    if face_dev is None or not len(face_dev):
        return None
    within = face_dev[face_dev <= tol]
    floor = float(within.max()) if len(within) else 0.0
    if not floor > 0:
        return None
    n = ideal(np.maximum(face_dev, floor))
    return float(n) if math.isfinite(n) and n > 0 else None


def _print_row(name: str, row: dict) -> None:
    def part(r):
        if "error" in r:
            return f"{'failed: ' + r['error'][:40]:>58s}"
        return (f"{r['seconds']:7.2f}s {r['triangles']:8d} {r['max_deviation_mm']:9.4f} "
                f"{r['p99_deviation_mm']:9.4f} {r['open_edges']:6d} {r['bytes']['total'] / 1e6:7.2f}MB "
                f"{r.get('n_over_ideal') or float('nan'):5.2f}")
    print(f"{name:32s} {row['tolerance_mm']:6g} | prep {part(row['prep'])} | cascadio {part(row['cascadio'])}",
          flush=True)


# =========================================================================== ratios

def _interp_loglog(x_dev: np.ndarray, y: np.ndarray, at: float) -> float | None:
    """y at deviation `at` on the curve (x_dev, y), linear in log-log; None outside the
    measured range. Points are taken in order of deviation; a converter whose deviation
    does not fall monotonically with the tolerance gets its curve sorted, not smoothed."""
    ok = (x_dev > 0) & (y > 0)
    x, y = np.log(x_dev[ok]), np.log(y[ok])
    if len(x) < 2:
        return None
    o = np.argsort(x)
    x, y = x[o], y[o]
    la = math.log(at)
    if la < x[0] - 1e-9 or la > x[-1] + 1e-9:
        return None
    return float(math.exp(np.interp(la, x, y)))


def _gmean(v) -> float | None:
    v = [x for x in v if x is not None and x > 0 and math.isfinite(x)]
    return float(math.exp(np.mean(np.log(v)))) if v else None


def ratios(files: list[dict]) -> dict:
    """prep / cascadio: per file and, over all, the geometric mean over (file, setting)."""
    out = {"per_file": {}, "overall": {}}
    acc = {k: [] for k in ("time_equal_request", "triangles_equal_request", "bytes_equal_request",
                           "triangles_equal_deviation", "time_equal_deviation",
                           "prep_n_over_ideal", "cascadio_n_over_ideal",
                           "prep_n_over_ideal_by_face", "cascadio_n_over_ideal_by_face")}
    for f in files:
        rows = [r for r in f["settings"] if "error" not in r["prep"] and "error" not in r["cascadio"]]
        if not rows:
            continue
        per = {k: [] for k in acc}
        for r in rows:
            p, c = r["prep"], r["cascadio"]
            per["time_equal_request"].append(p["seconds"] / c["seconds"])
            per["triangles_equal_request"].append(p["triangles"] / max(c["triangles"], 1))
            per["bytes_equal_request"].append(p["bytes"]["total"] / max(c["bytes"]["total"], 1))
            per["prep_n_over_ideal"].append(p.get("n_over_ideal"))
            per["cascadio_n_over_ideal"].append(c.get("n_over_ideal"))
            per["prep_n_over_ideal_by_face"].append(p.get("n_over_ideal_by_face"))
            per["cascadio_n_over_ideal_by_face"].append(c.get("n_over_ideal_by_face"))
        cd = np.array([r["cascadio"]["max_deviation_mm"] or 0 for r in rows])
        ct = np.array([r["cascadio"]["triangles"] for r in rows], dtype=float)
        cs = np.array([r["cascadio"]["seconds"] for r in rows])
        for r in rows:
            p = r["prep"]
            if not p["max_deviation_mm"]:
                continue
            tri = _interp_loglog(cd, ct, p["max_deviation_mm"])
            sec = _interp_loglog(cd, cs, p["max_deviation_mm"])
            per["triangles_equal_deviation"].append(None if tri is None else p["triangles"] / tri)
            per["time_equal_deviation"].append(None if sec is None else p["seconds"] / sec)
        out["per_file"][f["file"]] = {k: _gmean(v) for k, v in per.items()}
        for k in acc:
            acc[k].extend(per[k])
    out["overall"] = {k: _gmean(v) for k, v in acc.items()}
    out["overall"]["points_equal_deviation"] = sum(1 for v in acc["triangles_equal_deviation"] if v)
    tp = sum(r["prep"]["seconds"] for f in files for r in f["settings"] if "seconds" in r["prep"])
    tc = sum(r["cascadio"]["seconds"] for f in files for r in f["settings"] if "seconds" in r["cascadio"])
    out["overall"]["total_seconds_prep"] = tp
    out["overall"]["total_seconds_cascadio"] = tc
    stages = {s: 0.0 for s in STAGES}
    for f in files:
        for r in f["settings"]:
            for s, v in r["prep"].get("seconds_by_stage", {}).items():
                stages[s] += v
    out["overall"]["prep_seconds_by_stage"] = stages
    return out


def _plots(files: list[dict], path_tri: Path, path_time: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for path, key, ylabel in ((path_tri, "triangles", "triangles (drawn)"),
                              (path_time, "seconds", "seconds, end to end")):
        fig, ax = plt.subplots(figsize=(9, 6.5))
        cmap = plt.get_cmap("tab20")
        for i, f in enumerate(files):
            colour = cmap(i % 20)
            for who, style in (("prep", "-o"), ("cascadio", "--x")):
                # Joined in the order of the requested tolerance, so a converter whose
                # deviation does not fall as asked shows it as a turn, not a zigzag.
                pts = sorted((-r["tolerance_mm"], r[who]["max_deviation_mm"], r[who][key]) for r in f["settings"]
                             if r[who].get("max_deviation_mm"))
                if not pts:
                    continue
                _, x, y = zip(*pts)
                ax.plot(x, y, style, color=colour, ms=4, lw=1.2,
                        label=f["file"] if who == "prep" else None)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("measured max deviation from the exact B-rep, mm")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{ylabel} against measured deviation: prep (solid, o) and cascadio (dashed, x)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, ncol=2, loc="best")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)


def _table(res: dict, files: list[dict]) -> None:
    print("\nprep / cascadio (geometric means; equal deviation = cascadio's curve interpolated "
          "in log-log at prep's measured max deviation)")
    head = (f"{'file':32s} {'time@req':>9s} {'tri@req':>8s} {'bytes@req':>9s} {'tri@dev':>8s} "
            f"{'time@dev':>8s} {'N/Nid prep':>10s} {'N/Nid casc':>10s} {'by face':>8s} {'casc':>8s}")
    print(head)

    def f_(v):
        return f"{v:8.2f}" if v is not None else f"{'-':>8s}"

    for name, r in list(res["per_file"].items()) + [("ALL", res["overall"])]:
        print(f"{name:32s} {f_(r['time_equal_request']):>9s} {f_(r['triangles_equal_request'])} "
              f"{f_(r['bytes_equal_request']):>9s} {f_(r['triangles_equal_deviation'])} "
              f"{f_(r['time_equal_deviation'])} {f_(r['prep_n_over_ideal']):>10s} "
              f"{f_(r['cascadio_n_over_ideal']):>10s} {f_(r['prep_n_over_ideal_by_face'])} "
              f"{f_(r['cascadio_n_over_ideal_by_face'])}")
    o = res["overall"]
    st = o["prep_seconds_by_stage"]
    total = sum(st.values()) or 1.0
    print(f"\nend-to-end seconds over the sweep: prep {o['total_seconds_prep']:.1f} s (untextured), "
          f"cascadio {o['total_seconds_cascadio']:.1f} s")
    print("prep's time by stage over the sweep (uv, tangents: the textured variant, not in the "
          "end-to-end time): " + ", ".join(f"{s} {v:.1f} s ({v / total:.0%})" for s, v in st.items()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tolerance", type=float, nargs="+", default=list(TOLERANCES))
    ap.add_argument("--max-triangles", type=int, default=400_000)
    ap.add_argument("--quick", action="store_true", help="three small files, for a smoke test")
    ap.add_argument("--files", nargs="+", metavar="NAME",
                    help="only the files whose path contains one of these (a subset: results go to --json only)")
    ap.add_argument("--json", type=Path, metavar="PATH",
                    help="write the results here (a subset run writes nothing without it)")
    ap.add_argument("--no-optimize", action="store_true", help="prep with tessellation.optimize off")
    ap.add_argument("--angle-interior", type=float, metavar="DEG",
                    help="prep's tessellation.angle_interior_deg (default: the angle, 20); cascadio "
                         "is given its 20 degrees as always (results go to --json only)")
    args = ap.parse_args()
    try:
        import cascadio  # noqa: F401
    except ImportError:
        print("cascadio is not installed: pip install -e '.[bench]'", file=sys.stderr)
        return 2
    files = [(ROOT / f, f) for f in SAMPLES]
    if CORPUS.is_dir():
        files += [(CORPUS / f, f) for f in CORPUS_FILES if (CORPUS / f).is_file()]
    else:
        print(f"note: {CORPUS} not found; the corpus part of the sweep is skipped, "
              "measuring sample_cad/ only", file=sys.stderr)
    if args.quick:
        files = [f for f in files if Path(f[1]).name in ("rim.step", "patches.igs", "screw.step")]
    if args.files:
        files = [f for f in files if any(s in f[1] for s in args.files)]
    ctx = multiprocessing.get_context("spawn")
    print(f"{'file':32s} {'tol mm':>6s} |      {'s':>7s} {'tris':>8s} {'max mm':>9s} {'p99 mm':>9s} "
          f"{'open':>6s} {'size':>9s} {'N/Nid':>5s}   (same columns for cascadio)")
    out_files = []
    t0 = time.perf_counter()
    with cf.ProcessPoolExecutor(1, mp_context=ctx) as prep_pool, \
            cf.ProcessPoolExecutor(1, mp_context=ctx) as casc_pool:
        for path, name in files:
            try:
                out_files.append(run_file(path, name, args.tolerance, args.max_triangles, prep_pool, casc_pool,
                                          optimize=not args.no_optimize, angle_interior=args.angle_interior))
            except Exception as err:  # one file failing to read must not end the sweep
                print(f"{name}: skipped ({type(err).__name__}: {err})", flush=True)
                out_files.append({"file": name, "error": f"{type(err).__name__}: {err}", "settings": []})
    res = ratios([f for f in out_files if f["settings"]])
    _table(res, out_files)
    RESULTS.mkdir(parents=True, exist_ok=True)
    import cascadio
    doc = {"tolerances_mm": args.tolerance, "angle_deg": ANGLE_DEG, "max_triangles": args.max_triangles,
           "optimize": not args.no_optimize, "angle_interior_deg": args.angle_interior,
           "files_selected": args.files,
           "cascadio_version": getattr(cascadio, "__version__", None),
           "ideal_constants": {"elliptic": C_ELLIPTIC, "hyperbolic": C_HYPERBOLIC, "strip": C_STRIP},
           "wall_seconds": time.perf_counter() - t0, "ratios": res, "files": out_files}
    if args.json:
        args.json.write_text(json.dumps(doc, indent=1, default=float) + "\n")
        print(f"wrote {args.json}")
    if not (args.quick or args.files or args.angle_interior is not None):
        (RESULTS / "tradeoff.json").write_text(json.dumps(doc, indent=1, default=float) + "\n")
        _plots([f for f in out_files if f["settings"]], RESULTS / "tradeoff_triangles.png",
               RESULTS / "tradeoff_time.png")
        print(f"wrote {', '.join(str(p.relative_to(ROOT)) for p in (RESULTS / 'tradeoff.json', RESULTS / 'tradeoff_triangles.png', RESULTS / 'tradeoff_time.png'))}")
    print(f"wall time {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
