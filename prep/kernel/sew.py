"""Close the cracks between B-rep faces before meshing: sew them with OCCT and fix the result.

In:  an OCCT shape (a prototype's `CadPrototype.shape`), a sewing tolerance in mm, and the
     prototype itself when the sewn shape is to be meshed (`prototype_with_shape`).
Out: `SewResult` (the sewn and fixed shape, what sewing found: free boundary, multiple
     edges, time) and a `CadPrototype` of the sewn shape whose faces keep their colours.
Units: mm, seconds.

Why at the B-rep level: OCCT meshes every face on its own and shares boundary nodes only
along topologically shared edges. Designers' surface models (IGES especially) arrive as
separate patches whose edges merely coincide within a tolerance, so the mesh cracks along
every patch boundary. Sewing replaces coincident edges by one shared edge, which BRepMesh
then discretises once for both faces: the crack is closed by construction, not patched.
What sewing leaves free is the part's true boundary (the outer edge of a panel) or a gap
wider than the tolerance; `SewResult.free_boundary_length_mm` measures it, so the mesh
stage can tell cracks from real boundaries.

Like `prep.kernel.read` and `prep.kernel.tessellate`, this module works on the exact B-rep, through OCP.
"""

from __future__ import annotations

import io
import math
import multiprocessing
import time
from dataclasses import dataclass

import numpy as np

from OCP.BRep import BRep_Tool
from OCP.BinTools import BinTools
from OCP.BRepBuilderAPI import BRepBuilderAPI_Sewing
from OCP.BRepGProp import BRepGProp
from OCP.GProp import GProp_GProps
from OCP.ShapeExtend import ShapeExtend_Status
from OCP.ShapeFix import ShapeFix_Shape
from OCP.TopAbs import TopAbs_EDGE, TopAbs_FACE
from OCP.TopExp import TopExp, TopExp_Explorer
from OCP.TopoDS import TopoDS, TopoDS_Shape
from OCP.TopTools import TopTools_IndexedDataMapOfShapeListOfShape, TopTools_IndexedMapOfShape

from prep.kernel.read import CadPrototype

# Bounds of the default sewing tolerance, mm (see default_sewing_tolerance).
MIN_SEWING_TOLERANCE_MM = 1e-4
MAX_SEWING_TOLERANCE_MM = 1.0
# The relative part of the default: a fraction of the bounding-box diagonal.
SEWING_TOLERANCE_REL = 3e-4
# The file's own tolerance is multiplied by this: a gap the exporter allowed is at most
# its tolerance on each of the two edges that meet there.
FILE_TOLERANCE_FACTOR = 2.0


def default_sewing_tolerance(diagonal_mm: float, file_tolerance_mm: float) -> float:
    """The sewing tolerance prep uses when the config gives none, mm.

        clamp(max(2 * file_tolerance, 3e-4 * diagonal), 1e-4 mm, 1 mm)

    Why this rule:
    * The gaps between patches come from the exporting system's modelling tolerance
      (0.001 mm in CATIA, 0.01 mm in Alias, 0.001 in in many IGES writers). OCCT's reader
      widens each edge's tolerance to cover the gaps it finds between the edge's 3D curve
      and its curves on the faces, so the worst edge tolerance of the file is the best
      measure of the exporter's tolerance there is. Two edges, each within it of the true
      boundary, may lie twice that far apart: hence the factor 2.
    * Many files state a tolerance far below their real gaps (1e-7 mm is OCCT's default
      when the file says nothing). The relative floor 3e-4 of the diagonal sews gaps up to
      0.05 mm on a 100 mm part (0.2 mm on a 1 m body), the order designers' gaps have,
      while staying under the size of features that sewing must not merge: edges closer
      than the tolerance are sewn together, so a 0.3 mm slot in a 1 m part would close.
      Measured on the crack subset of the corpus, the free boundary reached its final
      length at 1e-5 .. 3e-4 of the diagonal on every file but one (trj3_s1-al, whose
      open shells go on sewing up to 1e-3: gaps of ~0.5 mm, as its 0.66 mm edge
      tolerance says).
    * Clamped to [1e-4 mm, 1 mm]: below 0.1 um sewing only repeats what the file holds
      already (OCCT's confusion is 1e-4 um); above 1 mm it starts to sew geometry a viewer
      would see as separate (and the mesh then deviates from a face by up to the
      tolerance along its sewn edges).
    """
    assert diagonal_mm >= 0 and file_tolerance_mm >= 0
    tol = max(FILE_TOLERANCE_FACTOR * file_tolerance_mm, SEWING_TOLERANCE_REL * diagonal_mm)
    return float(min(max(tol, MIN_SEWING_TOLERANCE_MM), MAX_SEWING_TOLERANCE_MM))


@dataclass(frozen=True, eq=False)
class SewResult:
    """What `sew` did to one shape.

    Attributes:
        shape: the sewn and fixed shape; the input shape itself when sewing was skipped.
        seconds: wall time of the analysis, sewing and fixing, s.
        faces: faces of `shape`.
        faces_in: faces of the input shape.
        tolerance_mm: the sewing tolerance used.
        free_edges: edges of `shape` with exactly one adjacent face (degenerated edges at
            poles and apexes not counted): its true boundary plus any gap wider than the
            tolerance.
        free_boundary_length_mm: their total length, mm.
        free_edges_in, free_boundary_length_in_mm: the same for the input shape.
        multiple_edges: edges sewing found shared by more than two faces (left unsewn:
            non-manifold mode is off).
        deleted_faces: faces sewing dropped as degenerate (smaller than the tolerance).
        skipped_reason: why the shape was passed through unsewn, or None. A bound hit
            (`bound_hit`): 'face count over max_faces (N > M)', 'time limit (S s)'.
            Benign: 'no free edges' (nothing to sew). A failure: 'sewing failed: ...'
            (OCCT raised or returned no shape, or the sewing process died).
        fixed: ShapeFix changed something.
        fix_failed: ShapeFix reported a failure on some sub-shape (its result is used
            anyway: a partly fixed shape is no worse than the unfixed one).
        face_origin: (faces,) int64, for each face of `shape` in TopExp.MapShapes order,
            the index of the input face it came from (input faces in MapShapes order), or
            -1 where it cannot be traced.
    """

    shape: TopoDS_Shape
    seconds: float
    faces: int
    faces_in: int
    tolerance_mm: float
    free_edges: int
    free_boundary_length_mm: float
    free_edges_in: int
    free_boundary_length_in_mm: float
    multiple_edges: int
    deleted_faces: int
    skipped_reason: str | None
    fixed: bool
    fix_failed: bool
    face_origin: np.ndarray

    @property
    def bound_hit(self) -> bool:
        """The shape needed sewing but was passed through because it hit a bound
        (max_faces or max_seconds): the report must say so."""
        return self.skipped_reason is not None and self.skipped_reason.startswith((REASON_FACES, REASON_TIME))


def face_map(shape) -> TopTools_IndexedMapOfShape:
    """The shape's unique faces in TopExp.MapShapes order: the order `prep.kernel.read` gives
    `CadPrototype.faces` and every later stage indexes them by."""
    fmap = TopTools_IndexedMapOfShape()
    TopExp.MapShapes_s(shape, TopAbs_FACE, fmap)
    return fmap


def free_edges(shape) -> list:
    """The edges of `shape` with exactly one adjacent face (degenerated edges excluded)."""
    emap = TopTools_IndexedDataMapOfShapeListOfShape()
    TopExp.MapShapesAndAncestors_s(shape, TopAbs_EDGE, TopAbs_FACE, emap)
    out = []
    for i in range(1, emap.Extent() + 1):
        edge = TopoDS.Edge_s(emap.FindKey(i))
        if BRep_Tool.Degenerated_s(edge):
            continue
        # A seam edge appears twice in its one face's wire but once in the ancestor list:
        # it is closed topologically, so it is no free edge.
        if emap.FindFromIndex(i).Size() == 1 and not _is_seam(edge, emap.FindFromIndex(i).First()):
            out.append(edge)
    return out


def _is_seam(edge, face) -> bool:
    return BRep_Tool.IsClosed_s(edge, TopoDS.Face_s(face))


def edge_length(edge) -> float:
    props = GProp_GProps()
    BRepGProp.LinearProperties_s(edge, props)
    return float(props.Mass())


def free_boundary(shape) -> tuple[int, float]:
    """(count, total length mm) of the shape's free edges."""
    edges = free_edges(shape)
    return len(edges), float(sum(edge_length(e) for e in edges))


def free_edge_points(shape, spacing_mm: float, max_points_per_edge: int = 20000) -> np.ndarray:
    """(k, 3) float64 points along the shape's free edges, about `spacing_mm` apart by arc
    length (each edge's ends included): the B-rep's own word on where its true boundary is,
    for the mesh stage (`prep.mesh.heal.heal_mesh`'s boundary_points)."""
    from OCP.BRepAdaptor import BRepAdaptor_Curve
    from OCP.GCPnts import GCPnts_QuasiUniformAbscissa

    pts = []
    for edge in free_edges(shape):
        curve = BRepAdaptor_Curve(edge)
        n = int(min(max(3, math.ceil(edge_length(edge) / max(spacing_mm, 1e-12)) + 1), max_points_per_edge))
        sampler = GCPnts_QuasiUniformAbscissa(curve, n)
        if sampler.IsDone() and sampler.NbPoints() >= 2:
            params = [sampler.Parameter(i) for i in range(1, sampler.NbPoints() + 1)]
        else:  # parameter-uniform as a fallback (a curve the sampler cannot measure)
            params = np.linspace(curve.FirstParameter(), curve.LastParameter(), n).tolist()
        pts.extend(curve.Value(float(t)).Coord() for t in params)
    return np.array(pts, dtype=np.float64).reshape(-1, 3)


def _status(fixer, kind) -> bool:
    return bool(fixer.Status(kind))


# skipped_reason prefixes of a bound hit (`SewResult.bound_hit`): the shape needed sewing
# and did not get it. 'no free edges' is benign, 'sewing failed: ...' is OCCT's failure.
REASON_FACES = "face count over max_faces"
REASON_TIME = "time limit"
REASON_NO_FREE_EDGES = "no free edges"
REASON_FAILED = "sewing failed"


class _SewFailure(Exception):
    """Sewing gave no shape; the message is the skipped_reason's detail."""


def _sewn(shape, tolerance_mm: float, cutting: bool):
    """(BRepBuilderAPI_Sewing after Perform, its sewn shape). Raises _SewFailure."""
    sewer = BRepBuilderAPI_Sewing(
        float(tolerance_mm),
        True,     # option1: sewing mode (sew edges, not only analyse)
        True,     # option2: analysis of degenerated shapes (drop faces/edges below tolerance)
        cutting,  # option3: cutting mode (split edges at vertices, so partly coincident
                  #          edges and T-junctions of the B-rep sew too)
        False,    # option4: non-manifold mode off (an edge is never shared by > 2 faces)
    )
    sewer.Add(shape)
    try:
        sewer.Perform()
        sewn = sewer.SewedShape()
    except Exception as err:  # Standard_Failure from inside the sewing
        raise _SewFailure(" ".join(str(err).split()) or type(err).__name__) from err
    if sewn is None or sewn.IsNull():
        raise _SewFailure("OCCT returned no shape")
    return sewer, sewn


# Samples per free edge at most, for the test whether cutting mode could sew more.
CUT_TEST_SAMPLES = 64


def _cutting_may_help(shape, tolerance_mm: float) -> bool:
    """Whether a free edge of `shape` passes within the tolerance of another free edge
    away from its own ends: a partly coincident edge or a T-junction, which only sewing's
    cutting mode can sew. Edges sewn without cutting leave neither where their free edges
    meet only at their ends (a panel's boundary loop), and then cutting would sew nothing
    more.

    Conservative by construction: each free edge is sampled at up to CUT_TEST_SAMPLES
    points uniform in arc length, s apart at most, and a contact is any sample within
    tolerance + s of a sample of another edge (a point within the tolerance of an edge
    lies within s / 2 of one of its samples), unless that sample lies that close to one of
    the first edge's ends (the two edges share a corner there). Why by hand: OCCT has no
    query for it, and scipy's k-d tree would cost its import (0.3 s) in the sewing child.
    """
    from OCP.BRepAdaptor import BRepAdaptor_Curve
    from OCP.GCPnts import GCPnts_QuasiUniformAbscissa

    edges = free_edges(shape)
    if len(edges) < 2:
        return False
    pts, lab, spacing = [], [], 0.0
    for k, edge in enumerate(edges):
        curve = BRepAdaptor_Curve(edge)
        length = edge_length(edge)
        n = int(min(max(2, math.ceil(length / tolerance_mm)), CUT_TEST_SAMPLES)) + 1
        sampler = GCPnts_QuasiUniformAbscissa(curve, n)
        if sampler.IsDone() and sampler.NbPoints() >= 2:
            params = [sampler.Parameter(i) for i in range(1, sampler.NbPoints() + 1)]
        else:
            params = np.linspace(curve.FirstParameter(), curve.LastParameter(), n).tolist()
        spacing = max(spacing, length / max(len(params) - 1, 1))
        pts.extend(curve.Value(float(t)).Coord() for t in params)
        lab.extend([k] * len(params))
    p = np.array(pts, dtype=np.float64)
    lab = np.array(lab, dtype=np.int64)
    first = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    last = np.r_[first[1:], len(lab)] - 1
    r = float(tolerance_mm) + spacing
    # Pairs within r: points hashed to cells of size r, each checked against its own
    # and the 26 neighbouring cells.
    cell = np.floor((p - p.min(axis=0)) / r).astype(np.int64)
    dims = cell.max(axis=0) + 3
    key = ((cell[:, 0] + 1) * dims[1] + cell[:, 1] + 1) * dims[2] + cell[:, 2] + 1
    order = np.argsort(key, kind="stable")
    sk = key[order]
    ends = np.stack([p[first], p[last]], axis=1)  # (edges, 2, 3)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                q = key + (dx * dims[1] + dy) * dims[2] + dz
                lo, hi = np.searchsorted(sk, q, "left"), np.searchsorted(sk, q, "right")
                cnt = hi - lo
                if not cnt.any():
                    continue
                i = np.repeat(np.arange(len(p)), cnt)
                j = order[np.repeat(lo, cnt) + (np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt))]
                other = lab[i] != lab[j]
                i, j = i[other], j[other]
                near = np.linalg.norm(p[i] - p[j], axis=1) <= r
                i, j = i[near], j[near]
                if len(i) == 0:
                    continue
                # Not at a corner: j's point away from both ends of i's edge.
                d_end = np.linalg.norm(p[j][:, None, :] - ends[lab[i]], axis=2).min(axis=1)
                if (d_end > r).any():
                    return True
    return False


def _sew_and_fix(shape, fmap_in, tolerance_mm: float):
    """Sew and fix in this process. Returns (shape, fields): fields holds every SewResult
    field but shape, seconds, faces_in and the input's free boundary. Raises _SewFailure.

    Sewing runs without cutting mode first, and again with it only where free edges are
    left that cutting could sew (`_cutting_may_help`): cutting is 3.8x the time on
    bearing.iges (0.78 s against 0.21 s) and sewed nothing more there."""
    n_in = fmap_in.Extent()
    sewer, sewn = _sewn(shape, tolerance_mm, cutting=False)
    if _cutting_may_help(sewn, tolerance_mm):
        sewer, sewn = _sewn(shape, tolerance_mm, cutting=True)

    fixer = ShapeFix_Shape(sewn)
    # ShapeFix must work at the scale sewing did: with its default precision (1e-7 mm) it
    # would treat the sewn gaps as defects and try to rebuild the edges.
    fixer.SetPrecision(float(tolerance_mm))
    fixer.SetMinTolerance(min(1e-7, float(tolerance_mm)))
    fixer.SetMaxTolerance(float(tolerance_mm))
    fix_failed = False
    try:
        fixer.Perform()
        fixed_shape = fixer.Shape()
    except Exception:
        fixed_shape, fix_failed = None, True
    if fixed_shape is None or fixed_shape.IsNull():
        fixed_shape, fix_failed = sewn, True
    fixed = _status(fixer, ShapeExtend_Status.ShapeExtend_DONE) and not fixed_shape.IsSame(sewn)
    fix_failed = fix_failed or _status(fixer, ShapeExtend_Status.ShapeExtend_FAIL)
    context = fixer.Context()

    result = fixed_shape
    fmap_out = face_map(result)
    origin = np.full(fmap_out.Extent(), -1, dtype=np.int64)
    for i in range(1, n_in + 1):
        old = fmap_in.FindKey(i)
        new = sewer.ModifiedSubShape(old) if sewer.IsModifiedSubShape(old) else old
        if context is not None and not fix_failed:
            new = context.Value(new)
        exp = TopExp_Explorer(new, TopAbs_FACE)
        while exp.More():
            j = fmap_out.FindIndex(exp.Current())
            if j > 0 and origin[j - 1] < 0:
                origin[j - 1] = i - 1
            exp.Next()
    n_free, len_free = free_boundary(result)
    fields = dict(faces=fmap_out.Extent(), tolerance_mm=float(tolerance_mm), free_edges=n_free,
                  free_boundary_length_mm=len_free, multiple_edges=int(sewer.NbMultipleEdges()),
                  deleted_faces=int(sewer.NbDeletedFaces()), skipped_reason=None, fixed=bool(fixed),
                  fix_failed=bool(fix_failed), face_origin=origin)
    return result, fields


def _sew_child(conn, shape, fmap_in, tolerance_mm: float) -> None:
    """The forked worker: sew, fix, and send back the fields and the shape as BinTools
    bytes (with its triangulations: tessellated-only faces have nothing else)."""
    try:
        try:
            result, fields = _sew_and_fix(shape, fmap_in, tolerance_mm)
        except _SewFailure as err:
            conn.send(("failed", str(err)))
            return
        buf = io.BytesIO()
        BinTools.Write_s(result, buf)
        conn.send(("ok", buf.getvalue(), fields))
    except BaseException as err:  # anything else: report it rather than die silently
        conn.send(("failed", f"{type(err).__name__}: {' '.join(str(err).split())}"))
    finally:
        conn.close()


def _sew_in_child(shape, fmap_in, tolerance_mm: float, seconds: float):
    """Run `_sew_and_fix` in a forked child, killed after `seconds`. Returns (shape,
    fields), or None when the time ran out. Raises _SewFailure.

    The overhead (fork, BinTools write, pipe, read) is measured in `sew`'s docstring.
    """
    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_sew_child, args=(send, shape, fmap_in, tolerance_mm), daemon=True)
    proc.start()
    send.close()  # the child holds the only writer: EOF when it dies
    try:
        if not recv.poll(max(seconds, 0.0)):
            proc.kill()
            return None
        try:
            msg = recv.recv()
        except EOFError:
            proc.join()
            raise _SewFailure(f"sewing process died (exit code {proc.exitcode})") from None
    finally:
        recv.close()
        proc.join()
    if msg[0] == "failed":
        raise _SewFailure(msg[1])
    _, data, fields = msg
    result = TopoDS_Shape()
    BinTools.Read_s(result, io.BytesIO(data))
    if result.IsNull() or face_map(result).Extent() != fields["faces"]:
        raise _SewFailure("the sewn shape did not survive serialisation")
    return result, fields


def sew(shape, *, tolerance_mm: float, max_faces: int = 20000,
        max_seconds: float | None = None) -> SewResult:
    """Sew the faces of `shape` within `tolerance_mm`, then fix the result with ShapeFix.

    Faces whose edges coincide within the tolerance come out sharing one edge. A shape with
    no free edge (a valid closed solid, an already-sewn shell) is passed through untouched:
    sewing could only lose small features. Sewing time grows faster than linearly with the
    face count, so two bounds pass a shape through unsewn, with `bound_hit` set and the
    reason in `skipped_reason`:

    * more than `max_faces` faces: 'face count over max_faces (N > M)';
    * `max_seconds` (wall time of the whole call, analysis included) ran out:
      'time limit (S s)'.

    Sewing cannot be interrupted in-process (OCP's Message_ProgressIndicator cannot be
    subclassed from Python), so with `max_seconds` the sewing and fixing run in a child
    process forked from this one, killed at the deadline; the sewn shape comes back as
    BinTools bytes through a pipe. The caller must fork only while no OCCT thread is
    running (the batch sews before it meshes anything). Without `max_seconds`, or where the
    platform cannot fork (Windows), it all runs in-process, unbounded in time. A child that
    dies (a crash inside OCCT) gives 'sewing failed: sewing process died (exit code N)'
    and the shape passes through; the caller's process survives.

    Measured cost of the child (2-core development machine, shared, so noisy; best of 5):
    * 3x3 B-spline quilt, 9 faces: in-process 0.0085 s, in the child 0.027 s: +0.018 s,
      nearly all of it the fork (0.011 s); BinTools write + read 0.0004 s for 14 kB.
    * 32x32 quilt, 1024 faces: in-process 1.21 s, in the child 1.22 s (the sewing itself
      varies by +-0.1 s run to run); the parts: fork 0.026 s, BinTools write 0.020 s and
      read 0.017 s for 1.4 MB, so about 0.06 s, 5% of the sewing.
    The fork grows with the parent's memory (page tables are copied): a worker holding
    gigabytes pays tens of milliseconds more.
    """
    assert tolerance_mm > 0, tolerance_mm
    t0 = time.perf_counter()
    fmap_in = face_map(shape)
    n_in = fmap_in.Extent()
    n_free_in, len_free_in = free_boundary(shape)

    def passthrough(reason: str) -> SewResult:
        return SewResult(shape, time.perf_counter() - t0, n_in, n_in, float(tolerance_mm),
                         n_free_in, len_free_in, n_free_in, len_free_in, 0, 0, reason,
                         False, False, np.arange(n_in, dtype=np.int64))

    if n_in > max_faces:
        return passthrough(f"{REASON_FACES} ({n_in} > {max_faces})")
    if n_free_in == 0:
        return passthrough(REASON_NO_FREE_EDGES)
    time_reason = None if max_seconds is None else f"{REASON_TIME} ({max_seconds:g} s)"
    try:
        if max_seconds is None or "fork" not in multiprocessing.get_all_start_methods():
            out = _sew_and_fix(shape, fmap_in, tolerance_mm)
        else:
            left = max_seconds - (time.perf_counter() - t0)
            out = _sew_in_child(shape, fmap_in, tolerance_mm, left) if left > 0 else None
    except _SewFailure as err:
        return passthrough(f"{REASON_FAILED}: {err}")
    if out is None:
        return passthrough(time_reason)
    result, fields = out
    return SewResult(shape=result, seconds=time.perf_counter() - t0, faces_in=n_in,
                     free_edges_in=n_free_in, free_boundary_length_in_mm=len_free_in, **fields)


def prototype_with_shape(proto: CadPrototype, sewn) -> CadPrototype:
    """A prototype of the sewn shape, ready for `prep.kernel.tessellate.mesh_prototype`: its faces
    in TopExp.MapShapes order, each face keeping the colour of the input face it came from
    (NaN where it came from no traceable face). `sewn` is the `SewResult` (whose history
    maps the faces) or a bare shape (faces matched to the prototype's by identity only)."""
    if isinstance(sewn, SewResult):
        shape, origin = sewn.shape, sewn.face_origin
        if shape is proto.shape:
            return proto
    else:
        shape = sewn
        fmap_in = TopTools_IndexedMapOfShape()
        for f in proto.faces:
            fmap_in.Add(f)
        fmap = face_map(shape)
        origin = np.array([fmap_in.FindIndex(fmap.FindKey(i)) - 1 for i in range(1, fmap.Extent() + 1)],
                          dtype=np.int64)
    fmap = face_map(shape)
    faces = tuple(TopoDS.Face_s(fmap.FindKey(i)) for i in range(1, fmap.Extent() + 1))
    colors = np.full((len(faces), 4), np.nan, dtype=np.float32)
    ok = (origin >= 0) & (origin < len(proto.face_colors))
    colors[ok] = proto.face_colors[origin[ok]]
    layers = tuple(proto.face_layers[o] if k and proto.face_layers else ()
                   for o, k in zip(origin.tolist(), ok.tolist()))
    return CadPrototype(proto.name, shape, faces, colors, proto.color, layers)
