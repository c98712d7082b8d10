"""Integer vertex attributes for glTF (KHR_mesh_quantization), inside the deviation guarantee.

In:  one part's used vertex positions (n, 3) float64 mm in the part frame, its origin (3,) mm
     (`prep.gltf.write`: the bounding-box centre rounded to whole mm) and the deviation
     budget it has left (tolerance minus measured deviation, mm); unit normals (n, 3),
     glTF tangents (n, 4) and texture coordinates (n, 2) of a primitive.
Out: `Grid`: the type and grid step of the positions (integers, or float32 where no integer
     type fits the budget), their values, and the largest distance any vertex moved, mm; int8
     normals and tangents; the file-wide scale of the texture coordinates and their int16 /
     uint16 values.
Units: mm for positions and steps; normals, tangents and texture coordinates unitless.

Why the guarantee survives: every point of a triangle is a convex combination of its three
corners, so moving each corner by at most d moves every point of the triangle by at most d,
and its distance from the exact surface grows by at most d. `Grid.error_mm` is that d,
computed from the integers actually written (not the bound sqrt(3)/2 * step), and the
writer adds it to the part's measured maximum: the deviation reported is that of the file
as written. A part whose budget the mesh has spent keeps float32, whose rounding is
counted the same way.

Why the writer and not meshoptimizer's quantisation helpers: those quantise to a fixed
number of bits over a normalized range; prep picks the step from each part's budget, so
that no part's file moves a vertex further than that part can afford.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from prep.gltf import codes
from prep.gltf.codes import MM_TO_M

# The signed types' symmetric range: glTF normalizes BYTE / SHORT by 127 / 32767, and prep
# keeps the non-normalized positions in the same range so that both signs have equal room.
_LIMITS = ((codes.BYTE, "<i1", 127), (codes.SHORT, "<i2", 32767))


@dataclass(frozen=True)
class Grid:
    """How one part's positions are written.

    Attributes:
        component: codes.BYTE, codes.SHORT (both written normalized) or codes.FLOAT.
        step_mm: the grid step, mm: integers are q = round((p - origin) / step_mm), which a
            reader sees as q / 127 or q / 32767 (normalized: tools that requantize a file,
            gltfpack and gltf-transform, misread non-normalized integers under a node
            scale, measured in bench/ecosystem.py);
            float32 POSITION is metres from the origin, rounded to a step of a power of two
            metres where compression gains from it, else float32's own (step_mm None).
        values: (n, 3) the POSITION values to write (int8 / int16, or float32).
        error_mm: the largest distance a vertex moved by being written so, mm.
        exponent_words: for float32 on a grid, the same values as the EXPONENTIAL filter of
            EXT_meshopt_compression codes them ((n, 3) int32), else None.
    """

    component: int
    step_mm: float | None
    values: np.ndarray
    error_mm: float
    exponent_words: np.ndarray | None = None

    @property
    def top(self) -> int:
        """The integer that normalized reads as 1 (127 for BYTE, 32767 for SHORT; 1 for
        FLOAT): POSITION, as a reader dequantizes it, is q / top."""
        return {codes.BYTE: 127, codes.SHORT: 32767}.get(self.component, 1)

    @property
    def scale_m(self) -> float:
        """Metres per POSITION unit (as read: q / top for integers): the uniform scale the
        placing nodes carry."""
        return 1.0 if self.component == codes.FLOAT else self.step_mm * MM_TO_M * self.top


def float_positions(p_mm: np.ndarray, origin: np.ndarray) -> Grid:
    """The float32 metre frame every part had before quantization (and keeps without it)."""
    values = ((p_mm - origin) * MM_TO_M).astype("<f4")
    back = values.astype(np.float64) / MM_TO_M + origin
    return Grid(codes.FLOAT, None, values, _moved(p_mm, back))


def position_grid(p_mm: np.ndarray, origin: np.ndarray, budget_mm: float, *, coarse: bool) -> Grid:
    """The positions of `p_mm` (n, 3) float64 mm on the integer grid that moves no vertex
    further than `budget_mm`, in the smallest type that holds them; float32 where none does.

    `coarse`: take the largest step the budget allows (a power of two in mm, which is what
    a compressor gains most from); otherwise the finest step the type holds, since the
    bytes are then the same and the deviation added the least.
    """
    p_mm = np.asarray(p_mm, dtype=np.float64)
    if not len(p_mm) or not math.isfinite(budget_mm) or budget_mm <= 0:
        return float_positions(p_mm, origin)
    reach = float(np.abs(p_mm - origin).max())
    # A grid step s moves a vertex by at most sqrt(3) / 2 * s (half a step on each axis).
    allowed = 2.0 * budget_mm / math.sqrt(3.0)
    allowed = 2.0 ** math.floor(math.log2(allowed))  # also keeps a margin below the budget
    for component, dtype, top in _LIMITS:
        finest = reach / top if reach > 0 else allowed
        if finest > allowed:
            continue  # this type cannot hold the part at a step the budget allows
        step = allowed if coarse else min(allowed, 2.0 ** math.ceil(math.log2(finest)) if finest > 0 else allowed)
        q = np.rint((p_mm - origin) / step)
        if np.abs(q).max() > top:  # rounding of the power of two above: take the next step
            continue
        moved = _moved(p_mm, q * step + origin)
        if moved > budget_mm:  # never by the bound above; kept as the guarantee's own check
            continue
        return Grid(component, step, q.astype(dtype), moved)
    if coarse:
        # No integer type holds the part at a step its budget allows (a large part, a small
        # budget). Compressed, float32 values on a grid of a power of two metres still pay:
        # EXT_meshopt_compression's EXPONENTIAL filter stores each as a 24-bit integer and
        # an exponent, here the same for all, so the codec sees the grid's integers (up to
        # 24 bits, where glTF's integer types stop at 16). The file's accessor stays core
        # float32; only the vertices move, within the budget.
        step_m = 2.0 ** math.floor(math.log2(allowed * MM_TO_M))
        q = np.rint((p_mm - origin) * MM_TO_M / step_m)
        if np.abs(q).max() < 2**23:  # a signed 24-bit mantissa; q * step_m exact in float32
            values = (q * step_m).astype("<f4")
            moved = _moved(p_mm, values.astype(np.float64) / MM_TO_M + origin)
            if moved <= budget_mm:
                return Grid(codes.FLOAT, step_m / MM_TO_M, values, moved,
                            exponent_words=exponent_words(q, int(math.log2(step_m))))
    return float_positions(p_mm, origin)  # only where no grid fits: it costs a pass of its own


def exponent_words(q: np.ndarray, exponent: int) -> np.ndarray:
    """(n, k) little-endian int32 of EXT_meshopt_compression's EXPONENTIAL filter: the
    integers `q` (|q| < 2^23) as 24-bit mantissas under one 8-bit `exponent`, so that each
    decodes to q * 2^exponent exactly."""
    assert -100 <= exponent <= 100, exponent  # the filter's spec range
    m = np.asarray(q, dtype=np.int64)
    words = ((exponent & 0xFF) << 24) | (m & 0xFFFFFF)
    return words.astype(np.uint32).view("<i4")


def _moved(p_mm: np.ndarray, back_mm: np.ndarray) -> float:
    """The largest distance between corresponding rows, mm."""
    if not len(p_mm):
        return 0.0
    d = p_mm - back_mm
    return float(np.sqrt((d * d).sum(axis=1)).max())


def snorm8(v: np.ndarray) -> np.ndarray:
    """(n, k) float in [-1, 1] as glTF normalized BYTE (value = max(c / 127, -1))."""
    return np.clip(np.rint(np.asarray(v, dtype=np.float64) * 127.0), -127, 127).astype("<i1")


def unit_snorm8(n: np.ndarray) -> np.ndarray:
    """(n, 3) unit vectors as normalized BYTE, each the one of the integer vectors next to
    it (the 8 roundings up and down per component) whose length is closest to 127, so that
    readers that do not renormalize (and the validator's unit-length check) see unit vectors
    to within about 0.2%, while the direction moves by less than one step."""
    x = np.asarray(n, dtype=np.float64) * 127.0
    lo = np.floor(x)
    best, best_err = None, None
    for mask in range(8):
        c = lo + np.array([(mask >> k) & 1 for k in range(3)], dtype=np.float64)
        c = np.clip(c, -127, 127)
        length = np.sqrt((c * c).sum(axis=1))
        # Length first; among equal lengths the direction nearer the exact one.
        err = np.abs(length - 127.0) + 1e-3 * np.abs(c - x).sum(axis=1)
        if best is None:
            best, best_err = c, err
        else:
            take = err < best_err
            best[take], best_err[take] = c[take], err[take]
    return best.astype("<i1")


def texcoord_range(uv_max_abs: float) -> float:
    """The power of two R >= the largest |u|, |v| of the file: its texture coordinates are
    written as uv / R, in [-1, 1] (glTF's normalized types), and every texture tiling is
    multiplied by R, so that what a texture shows is unchanged."""
    if not math.isfinite(uv_max_abs) or uv_max_abs <= 0:
        return 1.0
    return 2.0 ** math.ceil(math.log2(uv_max_abs))


def texcoords(uv: np.ndarray, uv_range: float) -> np.ndarray:
    """(n, 2) texture coordinates over `texcoord_range`'s R, to be written normalized: uint16
    (UNSIGNED_SHORT, core glTF, 16 bits over [0, 1]) where none is negative, else int16
    (SHORT, KHR_mesh_quantization, 15 bits and a sign); the writer takes the component type
    from the dtype. 1 / 65535 of R is at most a 65536th of the file's largest coordinate."""
    u = np.asarray(uv, dtype=np.float64) / uv_range
    if (u >= 0).all():
        return np.clip(np.rint(u * 65535.0), 0, 65535).astype("<u2")
    return np.clip(np.rint(u * 32767.0), -32767, 32767).astype("<i2")
