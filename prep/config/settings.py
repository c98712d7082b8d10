"""Settings for a conversion, from YAML files and command-line flags, validated up front.

In:  a YAML file, either a job (`load_job`: inputs, output and settings, e.g.
     configs/nightly.yaml) or settings only (`load_settings`, e.g. configs/draft.yaml), an
     optional profile name, and command-line flags (`apply_cli`).
Out: one frozen `Settings` (plus, for a job, a `Job` with resolved paths). Per part,
     `Settings.for_part(name)` applies the matching override and
     `Settings.mesh_settings(diagonal_mm)` gives the `prep.kernel.tessellate.MeshSettings` the
     tessellation stage takes.
Units: lengths in mm, angles in degrees, times in seconds; `chord_tolerance_rel` is a
     fraction of the part's bounding-box diagonal.

Every mistake in a file is a `ConfigError` raised before any work starts, one line naming
the file, the line, the key path and the cause:

    configs/nightly.yaml:12: tessellation.angle_deg: 120 is out of range (0, 90]

YAML layout (every key optional unless marked; unknown keys are errors at every level):

    inputs: [../sample_cad, "../more/*.step"]  # job files only, required: dirs, files, globs
    output: ../out                             # job files only, required: a directory
    profile: review              # the profile used when the caller names none (or null)
    profiles:                    # named sets of settings; a profile may set any key of
      draft:  {chord_tolerance_mm: 0.5, angle_deg: 30}        # tessellation: and the
      review: {chord_tolerance_mm: 0.1, angle_deg: 20}        # top-level settings below,
      final:  {chord_tolerance_mm: 0.02, angle_deg: 10}       # overrides included
    tessellation:
      chord_tolerance_mm: 0.1    # absolute chord error, mm, > 0          } give one;
      chord_tolerance_rel: null  # fraction of the bbox diagonal, (0, 1)  } it clears the other
      angle_deg: 20              # (0, 90]
      max_edge_length_mm: null   # > 0, or null for no limit
      guarantee: true            # measure every face and refine the ones over tolerance
      max_triangles: 5000000     # per part, > 0
      max_seconds: 300           # per part, > 0
      mesh_algo: delabella       # delabella | watson
    healing:
      sew: true                  # sew coincident B-rep edges with OCCT before meshing
      sewing_tolerance_mm: null  # > 0, or null: derived per part (prep.kernel.sew)
      sew_max_faces: 20000       # parts with more faces are meshed unsewn (reported)
      sew_max_seconds: 120       # sewing time bound per part, s (reported when hit)
      weld: true                 # zip T-junctions and gaps, weld vertices after meshing
      crease_deg: 30             # normals of faces meeting at more than this stay split
    uv:                          # only for parts whose material samples a texture
      uv_mode: null              # null: the material's | atlas (xatlas) | surface (face (u, v))
      tangent_source: null       # null: the material's | atlas | surface_u | surface_v | axis
      mm_per_repeat: 100         # texel density of the whole scene: mm per texture repeat
      atlas_resolution: 1024     # xatlas packing, texels (>= 16)
      atlas_padding: 2           # texels between charts
      atlas_max_cost: 2          # xatlas chart cost; lower: more, flatter charts
      atlas_max_chart_area_mm2: null  # largest chart, or null for no limit
      uv_max_seconds: 60         # xatlas bound per part; past it, surface UVs (reported)
    overrides:                   # per part name; the first match wins
      - match: "rim*"            # fnmatch glob, case-insensitive, or a list of globs
        chord_tolerance_mm: 0.05 # any tessellation key except mesh_algo, and
                                 # sew, sewing_tolerance_mm, weld, crease_deg,
        material: brushed_aluminium  # material, uv_mode, tangent_source
    material: null               # preset name (prep.materials.presets: what it needs from the mesh)
    jobs: 1                      # >= 1
    part_timeout_s: 900          # per input file, s: a worker running longer is killed
    name_codepage: auto          # "auto" or a Python text codec (cp1252, shift_jis, ...)
    validate_gltf: false
    gltf_format: glb             # glb | gltf (JSON + .bin)
    up_axis: z                   # the CAD data's up axis (z | y); glTF is written Y-up
    executor: local              # local (jobs processes) | dask (a Dask cluster)
    scheduler: null              # Dask scheduler address, tcp://host:8786 (implies dask)
    memory_limit_mb: null        # per worker process, >= 64; a file needing more fails
    cache: true                  # skip inputs unchanged since the last run (OUT/.prep-cache)
    preview_images: false        # a preview PNG per output (OUT/previews/)
    preview_width: 640
    preview_height: 480
    report_html: true            # OUT/report.html beside report.json
    lods: [0.5, 0.1]             # coarser levels (MSFT_lod), fractions of the triangles; [] none
    materials:                   # top level only (not in profiles)
      presets:                   # the user's, over prep.materials.presets.PRESETS
        blue_paint: {base: metallic_paint, color: "#1030a0", specular_exponent: 90}
      rules:                     # in order, the first that matches a face wins
        - {name: ["*rim*", "*felge*"], preset: brushed_aluminium}  # part/instance names
        - {color: "#101010", preset: rubber}     # CAD colour, sRGB (or [r, g, b] linear)
        - {layer: "GLAS*", preset: glass}        # CAD layers (IGES levels by number)
        - {preset: plain}                        # the catch-all, last

Precedence, lowest first: the `Settings` defaults, `tessellation:` and the top-level keys,
the chosen profile (a key it sets replaces the value below, an `overrides:` list the whole
list), then command-line flags through `apply_cli`. Setting either chord tolerance at one
level clears the other one from the levels below. Overrides apply per part on top of all
that, except for the fields a command-line flag sets: a flag is the user's last word, so
it also strips those fields from the overrides.

Number syntax: YAML 1.1 (PyYAML) reads `1e-3` as a string; tolerances are naturally
written that way, so number keys also accept an unquoted scalar that is a number in
YAML 1.2. Merge keys (`<<: *anchor`) work as in `yaml.safe_load`; other tags are refused.
"""

from __future__ import annotations

import codecs
import dataclasses
import difflib
import fnmatch
import glob
import hashlib
import json
import math
import os
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Iterable, NoReturn

import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from prep.errors import ConfigError, TessellationError
from prep.materials.presets import (DEFAULT_PRESET, DEFAULT_RULES, MODELS, PRESET_FIELDS, PRESETS, TANGENT_SOURCES,
                        Preset, Rule, derive, parse_color)

if TYPE_CHECKING:  # prep.kernel.tessellate imports OCP, which a config check should not need
    from prep.kernel.tessellate import MeshSettings

MESH_ALGOS = ("delabella", "watson")  # the keys of prep.kernel.tessellate._ALGOS (a test checks)

# The fields an override may set: the ones that change how one part is meshed. The mesher
# and the run-wide keys stay the same for every part of a run.
TESSELLATION_OVERRIDES = ("chord_tolerance_mm", "chord_tolerance_rel", "angle_deg",
                          "max_edge_length_mm", "guarantee", "max_triangles", "max_seconds")
HEALING_OVERRIDES = ("sew", "sewing_tolerance_mm", "weld", "crease_deg")
UV_OVERRIDES = ("uv_mode", "tangent_source")
OVERRIDE_FIELDS = TESSELLATION_OVERRIDES + HEALING_OVERRIDES + UV_OVERRIDES + ("material",)
TESSELLATION_KEYS = TESSELLATION_OVERRIDES + ("mesh_algo",)
HEALING_KEYS = HEALING_OVERRIDES + ("sew_max_faces", "sew_max_seconds")
# mm_per_repeat is scene-wide on purpose: one texel density for every part of a scene.
UV_KEYS = UV_OVERRIDES + ("mm_per_repeat", "atlas_resolution", "atlas_padding", "atlas_max_cost",
                          "atlas_max_chart_area_mm2", "uv_max_seconds")
UV_MODES = ("atlas", "surface")
# The YAML sections and the keys each holds; every other settings key is top-level.
SECTIONS = {"tessellation": TESSELLATION_KEYS, "healing": HEALING_KEYS, "uv": UV_KEYS}
TOP_SETTING_KEYS = ("overrides", "material", "jobs", "part_timeout_s", "name_codepage", "validate_gltf",
                    "gltf_format", "up_axis", "executor", "scheduler", "memory_limit_mb", "cache",
                    "preview_images", "preview_width", "preview_height", "report_html", "lods")
# Keys that change how a run goes, not a byte of what it writes: left out of the cache key.
RUN_ONLY_KEYS = ("jobs", "part_timeout_s", "executor", "scheduler", "memory_limit_mb", "cache",
                 "preview_images", "preview_width", "preview_height", "report_html", "validate_gltf")
GLTF_FORMATS = ("glb", "gltf")
_TOLERANCES = ("chord_tolerance_mm", "chord_tolerance_rel")

# Bumped whenever the meaning of a field changes, so that old cache entries stop matching.
_KEY_SCHEMA = 2


# --------------------------------------------------------------------------- field checks

class _Invalid(Exception):
    """A value failed its check; the message names the value, not the key or the file."""


class _Shape:
    """Stands for a list or mapping given where a scalar belongs, so checks can name it."""

    def __init__(self, text: str):
        self.text = text


def _describe(v: object) -> str:
    if isinstance(v, _Shape):
        return v.text
    if isinstance(v, bool):
        return f"{'true' if v else 'false'} (a boolean)"
    if v is None:
        return "null"
    if isinstance(v, str):
        return f"the string {_show(v)}"
    if isinstance(v, (int, float)):
        return _show(v)
    return f"{_show(v)} (a {type(v).__name__})"


def _show(v: object) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    text = repr(v) if isinstance(v, (str, float)) else str(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _number(v: object, low: float, high: float, low_open: bool = True, high_open: bool = False,
            nullable: bool = False) -> float | None:
    if v is None and nullable:
        return None
    if not _is_number(v):
        raise _Invalid(f"expected a number{' or null' if nullable else ''}, got {_describe(v)}")
    f = float(v)
    above = f > low if low_open else f >= low
    below = f < high if high_open else f <= high
    if not (above and below and math.isfinite(f)):
        interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise _Invalid(f"{_show(v)} is out of range {interval}")
    return f


def _count(v: object, low: int) -> int:
    if not isinstance(v, int) or isinstance(v, bool):
        raise _Invalid(f"expected an integer, got {_describe(v)}")
    if v < low:
        raise _Invalid(f"{v} is out of range [{low}, inf)")
    return v


def _flag(v: object) -> bool:
    if not isinstance(v, bool):
        raise _Invalid(f"expected true or false, got {_describe(v)}")
    return v


def _choice(v: object, choices: tuple[str, ...], what: str) -> str:
    if not isinstance(v, str):
        raise _Invalid(f"expected one of {', '.join(choices)}, got {_describe(v)}")
    if v not in choices:
        raise _Invalid(f"{_show(v)} is not a {what}; use {' or '.join(map(repr, choices))}"
                       + _did_you_mean(v, choices))
    return v


def _material(v: object) -> str | None:
    if v is None:
        return None
    if not isinstance(v, str) or not v.strip():
        raise _Invalid(f"expected a preset name or null, got {_describe(v)}")
    return v


def _lods(v: object) -> tuple[float, ...]:
    if v is None:
        return ()
    if isinstance(v, str):  # --lods 0.5,0.1
        try:
            v = [float(x) for x in v.split(",") if x.strip()]
        except ValueError:
            raise _Invalid(f"expected fractions such as 0.5,0.1, got {_show(v)}") from None
    if not isinstance(v, (list, tuple)):
        raise _Invalid(f"expected a list of triangle fractions such as [0.5, 0.1], got {_describe(v)}")
    out = tuple(_number(x, 0, 1, high_open=True) for x in v)
    if len(out) > 8:
        raise _Invalid(f"{len(out)} levels; at most 8")
    if any(b >= a for a, b in zip(out, out[1:])):
        raise _Invalid(f"{list(out)} must decrease: each level has fewer triangles than the one before")
    return out


def _address(v: object) -> str:
    if not isinstance(v, str) or not v.strip() or any(c.isspace() for c in v.strip()):
        raise _Invalid(f"expected a Dask scheduler address such as 'tcp://host:8786', got {_describe(v)}")
    return v.strip()


def _codepage(v: object) -> str:
    if _is_number(v):  # `name_codepage: 1252` is the Windows code page, unquoted
        raise _Invalid(f"expected a codec name, got {_describe(v)} (write 'cp{v}')")
    if not isinstance(v, str):
        raise _Invalid(f"expected 'auto' or a codec name, got {_describe(v)}")
    if v == "auto":
        return v
    try:
        info = codecs.lookup(v)
        # codecs.lookup also finds bytes-to-bytes codecs (base64, zlib) that cannot decode
        # a name; decode() refuses them, though only for non-empty input.
        b"a".decode(info.name, errors="replace")
    except (LookupError, UnicodeError):
        raise _Invalid(f"{_show(v)} is not a known text codec; use 'auto' or a Python codec "
                       f"name such as 'cp1252', 'cp1251', 'shift_jis', 'gbk'") from None
    return info.name  # canonical, so 'latin-1' and 'iso8859_1' give the same key()


_CHECKS: dict[str, Callable[[object], object]] = {
    "chord_tolerance_mm": lambda v: _number(v, 0, math.inf, high_open=True),
    "chord_tolerance_rel": lambda v: _number(v, 0, 1, high_open=True),
    "angle_deg": lambda v: _number(v, 0, 90),
    "max_edge_length_mm": lambda v: _number(v, 0, math.inf, high_open=True, nullable=True),
    "guarantee": _flag,
    "max_triangles": lambda v: _count(v, 1),
    "max_seconds": lambda v: _number(v, 0, math.inf, high_open=True),
    "mesh_algo": lambda v: _choice(v, MESH_ALGOS, "mesher"),
    "sew": _flag,
    "sewing_tolerance_mm": lambda v: _number(v, 0, math.inf, high_open=True, nullable=True),
    "sew_max_faces": lambda v: _count(v, 1),
    "sew_max_seconds": lambda v: _number(v, 0, math.inf, high_open=True),
    "weld": _flag,
    "crease_deg": lambda v: _number(v, 0, 180, low_open=False),
    "uv_mode": lambda v: None if v is None else _choice(v, UV_MODES, "UV mode"),
    "tangent_source": lambda v: None if v is None else _choice(v, TANGENT_SOURCES, "tangent source"),
    "mm_per_repeat": lambda v: _number(v, 0, math.inf, high_open=True),
    "atlas_resolution": lambda v: _count(v, 16),
    "atlas_padding": lambda v: _count(v, 0),
    "atlas_max_cost": lambda v: _number(v, 0, math.inf, high_open=True),
    "atlas_max_chart_area_mm2": lambda v: _number(v, 0, math.inf, high_open=True, nullable=True),
    "uv_max_seconds": lambda v: _number(v, 0, math.inf, high_open=True),
    "material": _material,
    "jobs": lambda v: _count(v, 1),
    "part_timeout_s": lambda v: _number(v, 0, math.inf, high_open=True),
    "name_codepage": _codepage,
    "validate_gltf": _flag,
    "gltf_format": lambda v: _choice(v, GLTF_FORMATS, "glTF format"),
    "up_axis": lambda v: _choice(v, ("z", "y"), "up axis"),
    "executor": lambda v: _choice(v, ("local", "dask"), "executor"),
    "scheduler": lambda v: None if v is None else _address(v),
    "memory_limit_mb": lambda v: _number(v, 64, math.inf, low_open=False, high_open=True, nullable=True),
    "cache": _flag,
    "preview_images": _flag,
    "preview_width": lambda v: _count(v, 16),
    "preview_height": lambda v: _count(v, 16),
    "report_html": _flag,
    "lods": lambda v: _lods(v),
}


def _did_you_mean(word: str, known: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(known), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _layer(base: dict[str, object], top: dict[str, object]) -> dict[str, object]:
    """`top` over `base`; a chord tolerance in `top` clears the other one from `base`."""
    out = dict(base)
    for a, b in (_TOLERANCES, _TOLERANCES[::-1]):
        if a in top:
            out[b] = None
    out.update(top)
    return out


def _check_fields(values: dict[str, object], prefix: str) -> dict[str, object]:
    """Check each value; raise ConfigError('<prefix>key: why') for the first bad one."""
    out = {}
    for name, v in values.items():
        try:
            out[name] = _CHECKS[name](v)
        except _Invalid as err:
            raise ConfigError(f"{prefix}{name}: {err}") from None
    return out


# --------------------------------------------------------------------------- the settings

@dataclass(frozen=True)
class Override:
    """Tessellation and healing fields for the parts whose name matches a glob.

    Attributes:
        match: fnmatch glob (* ? [seq]) matched case-insensitively against the whole part
            name, e.g. "rim*" matches "Rim_FL" but not "front_rim".
        fields: (name, value) pairs, names from OVERRIDE_FIELDS, at most one of the two
            chord tolerances; kept in OVERRIDE_FIELDS order so equal overrides compare equal.
    """

    match: str
    fields: tuple[tuple[str, object], ...]

    def __post_init__(self):
        if not isinstance(self.match, str) or not self.match:
            raise ConfigError(f"override match: expected a name glob, got {_describe(self.match)}")
        given = dict(self.fields)
        if len(given) != len(self.fields):
            raise ConfigError(f"override {self.match!r}: a field is given twice")
        unknown = sorted(set(given) - set(OVERRIDE_FIELDS))
        if unknown:
            raise ConfigError(f"override {self.match!r}: cannot set {unknown[0]!r}; "
                              f"overrides set only {', '.join(OVERRIDE_FIELDS)}")
        if not given:
            raise ConfigError(f"override {self.match!r}: sets no field")
        if all(t in given for t in _TOLERANCES):
            raise ConfigError(f"override {self.match!r}: give only one of {' and '.join(_TOLERANCES)}")
        checked = _check_fields(given, f"override {self.match!r}: ")
        object.__setattr__(self, "fields", tuple((k, checked[k]) for k in OVERRIDE_FIELDS if k in checked))

    def matches(self, name: str) -> bool:
        return fnmatch.fnmatchcase(name.casefold(), self.match.casefold())


@dataclass(frozen=True)
class Settings:
    """Everything a conversion run is told, one typed object.

    Attributes:
        chord_tolerance_mm: absolute chord (sag) error allowed, mm, > 0; or None when
            chord_tolerance_rel is used. Exactly one of the two is set.
        chord_tolerance_rel: chord error as a fraction of the part's bounding-box diagonal,
            (0, 1); or None.
        angle_deg: angular deflection between adjacent segments, degrees, (0, 90].
        max_edge_length_mm: longest triangle edge, mm, > 0; None for no limit.
        guarantee: measure every face and refine those over the tolerance.
        max_triangles: triangle budget per part, > 0.
        max_seconds: refinement time budget per part, s, > 0.
        mesh_algo: OCCT 2D mesher, "delabella" or "watson".
        sew: sew the B-rep's faces with OCCT before meshing, so faces whose edges
            coincide within the sewing tolerance share one edge (and one edge mesh).
        sewing_tolerance_mm: the sewing and crack-closing tolerance, mm, > 0; None derives
            it per part from its size and the file's tolerance
            (`prep.kernel.sew.default_sewing_tolerance`).
        sew_max_faces: parts with more faces are not sewn (sewing time grows faster than
            the face count); the report says so.
        sew_max_seconds: wall-clock bound on one part's sewing, s; a part that hits it is
            meshed unsewn and the report says so.
        weld: heal the mesh after meshing: zip T-junctions and gaps within the sewing
            tolerance and merge coincident vertices (`prep.mesh.heal.heal_mesh`).
        crease_deg: vertex normals of two faces meeting at a point are kept apart where
            they differ by more than this, degrees, [0, 180]; shared (smooth) below.
        uv_mode: how texture coordinates are made for parts whose material samples a
            texture (`prep.materials.presets`): "atlas" (xatlas charts), "surface" (each face's
            (u, v) scaled by arc length), or None for the material's own choice. Other
            parts get none.
        tangent_source: the direction TANGENT follows where the material needs one, or
            None for the material's own: "atlas" (MikkTSpace from the UVs), "surface_u" /
            "surface_v" (the exact surface's derivative), "axis" (global Y projected).
        mm_per_repeat: texel density for the whole scene: one texture repeat covers this
            many mm of surface on every part, mm, > 0.
        atlas_resolution, atlas_padding: xatlas packing, texels.
        atlas_max_cost: xatlas charts stop growing past this cost (normal deviation,
            roundness, seams; xatlas's default 2): lower gives more, flatter charts.
        atlas_max_chart_area_mm2: largest chart, mm^2, or None for no limit.
        uv_max_seconds: time bound on xatlas per part, s; past it the part falls back to
            surface UVs (reported).
        material: a preset name that replaces the material rules (for every part, or per
            override for the parts it matches), or None to let the rules decide.
        material_rules: `prep.materials.presets.Rule`s in order; the first that matches a face
            gives its preset (by part/instance name, CAD colour, CAD layer); faces no rule
            matches get "plain".
        presets: the user's presets (YAML `materials.presets`), added to the built-in
            ones (`prep.materials.presets.PRESETS`); a user preset may shadow a built-in one.
        gltf_format: "glb" (one binary file) or "gltf" (JSON + one .bin beside it).
        up_axis: the CAD data's up axis, "z" (CATIA, ICEM Surf, most CAD) or "y"; glTF's up
            is +Y, so Z-up data is turned -90 degrees about X at the roots of the tree.
        executor: "local" (`jobs` worker processes here) or "dask" (a Dask distributed
            cluster: `scheduler`, or a local cluster of `jobs` workers when None).
        scheduler: a Dask scheduler address ("tcp://host:8786"); giving one means "dask".
        memory_limit_mb: per worker process, MB (>= 64), or None: a file whose conversion
            needs more fails (out of memory) instead of swapping the machine to a halt.
        cache: skip inputs whose content, settings and prep version match the last run's
            and whose outputs are unchanged (OUT/.prep-cache).
        preview_images: render a preview PNG of every output (OUT/previews/).
        preview_width, preview_height: their size, pixels.
        report_html: write OUT/report.html beside report.json.
        lods: coarser levels of detail to write per part (MSFT_lod), as fractions of the
            full triangle count, decreasing, each in (0, 1); () for none.
        jobs: parts converted in parallel, >= 1.
        part_timeout_s: wall-clock limit per input file, s, > 0: a file whose worker runs
            longer (OCCT can hang on bad data) is killed and reported as failed.
        name_codepage: "auto" or the Python text codec of the names in the CAD files
            (stored under the codec's canonical name).
        overrides: per-part tessellation overrides; the first whose glob matches wins.
        validate_gltf: run the Khronos validator on every file written.

    Constructing one checks every field (ConfigError). Ints given for float fields are
    stored as floats so that key() does not depend on how a number was written.
    """

    chord_tolerance_mm: float | None = 0.1
    chord_tolerance_rel: float | None = None
    angle_deg: float = 20.0
    max_edge_length_mm: float | None = None
    guarantee: bool = True
    max_triangles: int = 5_000_000
    max_seconds: float = 300.0
    mesh_algo: str = "delabella"
    sew: bool = True
    sewing_tolerance_mm: float | None = None
    sew_max_faces: int = 20_000
    sew_max_seconds: float = 120.0
    weld: bool = True
    crease_deg: float = 30.0
    uv_mode: str | None = None
    tangent_source: str | None = None
    mm_per_repeat: float = 100.0
    atlas_resolution: int = 1024
    atlas_padding: int = 2
    atlas_max_cost: float = 2.0
    atlas_max_chart_area_mm2: float | None = None
    uv_max_seconds: float = 60.0
    material: str | None = None
    jobs: int = 1
    part_timeout_s: float = 900.0
    name_codepage: str = "auto"
    overrides: tuple[Override, ...] = ()
    validate_gltf: bool = False
    material_rules: tuple[Rule, ...] = DEFAULT_RULES
    presets: tuple[Preset, ...] = ()
    gltf_format: str = "glb"
    up_axis: str = "z"
    executor: str = "local"
    scheduler: str | None = None
    memory_limit_mb: float | None = None
    cache: bool = True
    preview_images: bool = False
    preview_width: int = 640
    preview_height: int = 480
    report_html: bool = True
    lods: tuple[float, ...] = ()

    def __post_init__(self):
        mm, rel = self.chord_tolerance_mm, self.chord_tolerance_rel
        if mm is not None and rel is not None:
            raise ConfigError("give only one of chord_tolerance_mm and chord_tolerance_rel "
                              "(pass chord_tolerance_mm=None with chord_tolerance_rel)")
        if mm is None and rel is None:
            raise ConfigError("no chord tolerance: set chord_tolerance_mm or chord_tolerance_rel")
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if f.name not in ("overrides", "material_rules", "presets")}
        values = {k: v for k, v in values.items() if not (k in _TOLERANCES and v is None)}
        for name, v in _check_fields(values, "").items():
            object.__setattr__(self, name, v)
        overrides = tuple(self.overrides) if isinstance(self.overrides, (list, tuple)) else None
        if overrides is None or not all(isinstance(o, Override) for o in overrides):
            raise ConfigError(f"overrides: expected a sequence of Override, got {_describe(self.overrides)}")
        object.__setattr__(self, "overrides", overrides)
        for name, kind in (("material_rules", Rule), ("presets", Preset)):
            v = getattr(self, name)
            if not (isinstance(v, (list, tuple)) and all(isinstance(x, kind) for x in v)):
                raise ConfigError(f"{name}: expected a sequence of {kind.__name__}, got {_describe(v)}")
            object.__setattr__(self, name, tuple(v))
        known = self.preset_table()
        asked = [("material", self.material)] + [
            (f"override {o.match!r}: material", dict(o.fields).get("material")) for o in overrides] + [
            (f"material rule {i + 1}: preset", r.preset) for i, r in enumerate(self.material_rules)]
        for where, name in asked:
            if name is not None and name not in known:
                raise ConfigError(f"{where}: {_show(name)} is not a material preset"
                                  + _did_you_mean(name, known) + f"; known: {', '.join(known)}")

    def preset_table(self) -> dict[str, Preset]:
        """Every preset by name: the built-in ones, then the user's over them."""
        out = dict(PRESETS)
        out.update({p.name: p for p in self.presets})
        return out

    def presets_of(self, names: tuple[str, ...], face_rgb: list, face_layers: list) -> list[Preset]:
        """The preset of each face of a part (call on for_part()'s result): `material`
        when set, else the first matching rule (`prep.materials.presets.assign`)."""
        from prep.materials.presets import assign

        table = self.preset_table()
        if self.material is not None:
            return [table[self.material]] * len(face_rgb)
        return [table[n] for n in assign(self.material_rules, names, face_rgb, face_layers)]

    def for_part(self, name: str) -> Settings:
        """The settings for the part called `name`: the first override whose glob matches
        applied. The result carries no overrides (it is resolved), so its key() depends
        only on what applies to this part."""
        for ov in self.overrides:
            if ov.matches(name):
                current = {k: getattr(self, k) for k in _TOLERANCES}
                return dataclasses.replace(self, **_layer(current, dict(ov.fields)), overrides=())
        return dataclasses.replace(self, overrides=())

    def mesh_settings(self, diagonal_mm: float) -> MeshSettings:
        """The tessellation stage's settings for a part whose bounding-box diagonal is
        `diagonal_mm` (only used to resolve chord_tolerance_rel). Call on for_part()'s
        result: overrides are not looked at here. Raises TessellationError when a
        relative tolerance meets a part of zero (or unknown) size."""
        from prep.kernel.tessellate import MeshSettings

        tol = self.chord_tolerance_mm
        if self.chord_tolerance_rel is not None:
            if not (math.isfinite(diagonal_mm) and diagonal_mm > 0):
                raise TessellationError(
                    f"part has zero size (bounding-box diagonal {diagonal_mm:g} mm), so the relative "
                    f"chord tolerance {self.chord_tolerance_rel:g} gives no length; use chord_tolerance_mm")
            tol = self.chord_tolerance_rel * diagonal_mm
        return MeshSettings(chord_tolerance_mm=tol, angle_deg=self.angle_deg,
                            max_edge_length_mm=self.max_edge_length_mm, guarantee=self.guarantee,
                            max_triangles=self.max_triangles, max_seconds=self.max_seconds,
                            algo=self.mesh_algo)

    def key(self) -> str:
        """sha256 hex of the fields that can change what is written, for a cache: equal
        settings give equal keys in every process and on every platform. RUN_ONLY_KEYS are
        left out (how many parts run at once, and where, changes no output byte)."""
        payload: dict[str, Any] = {"schema": _KEY_SCHEMA}
        for f in dataclasses.fields(self):
            if f.name in RUN_ONLY_KEYS:
                continue
            v = getattr(self, f.name)
            if f.name == "overrides":
                # Order is kept: the first match wins, so it is part of the meaning.
                v = [[o.match, dict(o.fields)] for o in v]
            elif f.name in ("material_rules", "presets"):
                v = [dataclasses.asdict(x) for x in v]
            payload[f.name] = v
        # json writes floats with repr() (shortest round-trip form): the text is stable.
        text = json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()


# Which YAML scalars read as numbers of which kind, from the field types themselves (the
# annotations are strings under `from __future__ import annotations`).
_FLOAT_FIELDS = tuple(f.name for f in dataclasses.fields(Settings) if f.type in ("float", "float | None"))
_INT_FIELDS = tuple(f.name for f in dataclasses.fields(Settings) if f.type == "int")


def apply_cli(settings: Settings, /, **flags: object) -> Settings:
    """`settings` with the command-line values in `flags` (keyword = Settings field name)
    applied; None values are ignored, so argparse defaults of None mean "not given".

    Values are checked like YAML values; errors read "--angle-deg: 120 is out of range
    (0, 90]" (the field name with dashes, so name the flags that way). Giving one chord
    tolerance clears the other; giving both is an error. A flag also removes its field
    from the overrides (the flag wins for every part)."""
    unknown = sorted(set(flags) - set(_CHECKS))
    if unknown:  # a CLI wiring mistake, not a user error
        raise TypeError(f"apply_cli() got unexpected settings {', '.join(unknown)}")
    given = {k: v for k, v in flags.items() if v is not None}
    if not given:
        return settings
    if all(t in given for t in _TOLERANCES):
        raise ConfigError("--chord-tolerance-mm and --chord-tolerance-rel: give only one")
    out = {}
    for name, v in given.items():
        try:
            out[name] = _CHECKS[name](v)
        except _Invalid as err:
            raise ConfigError(f"--{name.replace('_', '-')}: {err}") from None
    current = {k: getattr(settings, k) for k in _TOLERANCES}
    out = _layer(current, out)
    stripped = set(given) | (set(_TOLERANCES) if set(given) & set(_TOLERANCES) else set())
    overrides = []
    for ov in settings.overrides:
        kept = tuple((k, v) for k, v in ov.fields if k not in stripped)
        if kept:
            overrides.append(Override(ov.match, kept))
    return dataclasses.replace(settings, **out, overrides=tuple(overrides))


# --------------------------------------------------------------------------- the job

@dataclass(frozen=True)
class Job:
    """A conversion run described by a YAML file (the nightly build).

    Attributes:
        inputs: absolute, normalised directories, files or globs (globs kept as globs:
            expand them with expand_inputs()); each matched something when loaded.
        output: absolute, normalised output directory (may not exist yet).
        settings: the settings with the chosen profile applied.
        profile: the chosen profile's name, or None.
        source: the YAML file's path as given.
    """

    inputs: tuple[str, ...]
    output: str
    settings: Settings
    profile: str | None
    source: str


def _has_magic(s: str) -> bool:
    return any(c in s for c in "*?[")


def expand_inputs(inputs: Iterable[str]) -> list[str]:
    """Globs replaced by the paths they match (sorted; `**` recurses); other entries kept.
    Feed the result to prep.kernel.read.find_cad_files, which expands directories."""
    out: list[str] = []
    for item in inputs:
        out.extend(sorted(glob.glob(item, recursive=True)) if _has_magic(item) else [item])
    return out


# --------------------------------------------------------------------------- YAML reading

_MAP = "tag:yaml.org,2002:map"
_SEQ = "tag:yaml.org,2002:seq"
_STR = "tag:yaml.org,2002:str"
_MERGE = "tag:yaml.org,2002:merge"
# YAML 1.2 floats that YAML 1.1 leaves as strings (1e-3, 5E+2, 1.e-3).
_FLOAT_12 = re.compile(r"[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?")


class _Doc:
    """One YAML file being read: its name for messages and a constructor for scalars."""

    def __init__(self, label: str, loader: yaml.SafeLoader):
        self.label = label
        self.loader = loader
        self.presets: dict[str, Preset] = dict(PRESETS)  # grows by the file's `materials.presets`

    def fail(self, node: Node | None, keypath: str, message: str) -> NoReturn:
        where = f"{self.label}:{node.start_mark.line + 1}" if node is not None else self.label
        reason = f"{keypath}: {message}" if keypath else message
        err = ConfigError(f"{where}: {reason}")
        # str(err) must read "file:line: ...", so the attributes are set afterwards.
        err.path, err.reason = self.label, reason
        err.line = node.start_mark.line + 1 if node is not None else None
        err.key = keypath
        raise err

    def scalar(self, node: Node, keypath: str) -> object:
        """The Python value of a scalar node; lists and mappings come back as _Shape."""
        if isinstance(node, (SequenceNode, MappingNode)):
            self.is_a(node, MappingNode, keypath)  # refuses !!python/object/apply and kin
            return _Shape("a list" if isinstance(node, SequenceNode) else "a mapping")
        try:
            return self.loader.construct_object(node, deep=True)
        except yaml.constructor.ConstructorError as err:
            self.fail(node, keypath, f"unsupported YAML tag {node.tag!r} ({err.problem})")
        except (ValueError, TypeError, yaml.YAMLError) as err:
            self.fail(node, keypath, f"cannot read the value {node.value!r} ({err})")

    def is_a(self, node: Node, kind: type, keypath: str) -> bool:
        """Whether node is a plain list or mapping of `kind`; !!set, !!omap and the like
        are refused, as safe_load would build types no check here expects."""
        if isinstance(node, (MappingNode, SequenceNode)) and node.tag not in (_MAP, _SEQ):
            self.fail(node, keypath, f"unsupported YAML tag {node.tag!r}")
        return isinstance(node, kind)

    def value(self, node: Node, keypath: str, name: str) -> object:
        v = self.scalar(node, keypath)
        if (name in _FLOAT_FIELDS and isinstance(v, str) and node.style is None
                and _FLOAT_12.fullmatch(v)):
            v = float(v)
        if (name in _INT_FIELDS and isinstance(v, str) and node.style is None
                and _FLOAT_12.fullmatch(v)):
            self.fail(node, keypath, f"expected an integer, got {v} (write the digits out, "
                      "e.g. 5_000_000)")
        try:
            v = _CHECKS[name](v)
        except _Invalid as err:
            self.fail(node, keypath, str(err))
        if name == "material" and v is not None and v not in self.presets:
            self.fail(node, keypath, f"{_show(v)} is not a material preset" + _did_you_mean(v, self.presets)
                      + f"; known: {', '.join(self.presets)}")
        return v

    def entries(self, node: Node, keypath: str, what: str = "a mapping",
                _merging: tuple[int, ...] = ()) -> dict[str, tuple[Node, Node, bool]]:
        """A mapping's entries: name -> (key node, value node, explicit). Duplicate and
        non-string keys are errors; merge keys are resolved (explicit keys win, then the
        earlier merged mapping)."""
        if not self.is_a(node, MappingNode, keypath):
            self.fail(node, keypath, f"expected {what}, got {_describe(self.scalar(node, keypath))}")
        explicit: dict[str, tuple[Node, Node, bool]] = {}
        inherited: dict[str, tuple[Node, Node, bool]] = {}
        for k, v in node.value:
            if k.tag == _MERGE:
                if id(v) in _merging:
                    self.fail(k, keypath, "a merge key (<<) includes the mapping itself")
                sources = v.value if isinstance(v, SequenceNode) else [v]
                for src in sources:
                    for name, (kn, vn, _) in self.entries(src, keypath, "a mapping to merge (<<)",
                                                          _merging + (id(node), id(v))).items():
                        inherited.setdefault(name, (kn, vn, False))
                continue
            if not isinstance(k, ScalarNode) or k.tag != _STR:
                shown = _describe(self.scalar(k, keypath))
                self.fail(k, keypath, f"keys must be strings, got {shown} (quote it)")
            if k.value in explicit:
                first = explicit[k.value][0].start_mark.line + 1
                self.fail(k, _join(keypath, k.value), f"duplicate key (first given on line {first})")
            explicit[k.value] = (k, v, True)
        out = {**inherited, **explicit}
        # A mapping that merges one tolerance and sets the other switches kinds; only two
        # explicit ones (or two merged ones) contradict each other.
        if all(t in out for t in _TOLERANCES):
            mm, rel = (out[t][2] for t in _TOLERANCES)
            if mm != rel:
                del out[_TOLERANCES[1] if mm else _TOLERANCES[0]]
        return out

    def check_keys(self, entries: dict[str, tuple[Node, Node, bool]], allowed: Iterable[str],
                   keypath: str, elsewhere: dict[str, str] | None = None) -> None:
        allowed = tuple(allowed)
        for name, (kn, _, _) in entries.items():
            if name in allowed:
                continue
            hint = (elsewhere or {}).get(name)
            if hint:
                self.fail(kn, keypath, f"'{name}' {hint}")
            tip = _did_you_mean(name, allowed) or f" (known keys: {', '.join(allowed)})"
            self.fail(kn, keypath, f"unknown key {name!r}{tip}")


def _join(keypath: str, name: str) -> str:
    return f"{keypath}.{name}" if keypath else name


def _read(path: str | os.PathLike) -> tuple[_Doc, dict[str, tuple[Node, Node, bool]], MappingNode]:
    label = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except FileNotFoundError:
        raise ConfigError(f"{label}: no such config file") from None
    except IsADirectoryError:
        raise ConfigError(f"{label}: is a directory, not a YAML config file") from None
    except OSError as err:
        raise ConfigError(f"{label}: cannot read the config file ({err.strerror or err})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = data[:err.start].count(b"\n") + 1
        raise ConfigError(f"{label}:{line}: not UTF-8 text (byte 0x{data[err.start]:02x})") from None
    try:
        loader = yaml.SafeLoader(text)  # the reader checks for unprintable characters here
        root = loader.get_single_node()
    except yaml.MarkedYAMLError as err:
        mark = err.problem_mark or err.context_mark
        where = f"{label}:{mark.line + 1}" if mark else label
        what = err.problem or err.context or "syntax error"
        if err.problem and err.context:  # "expected a single document" + "but found another"
            what = f"{err.context}, {err.problem}" if err.problem.startswith("but ") else err.problem
        notes = [f"column {mark.column + 1}"] if mark else []
        if err.context and not what.startswith(err.context):
            started = err.context_mark
            notes.append(err.context + (f" from line {started.line + 1}" if started else ""))
        tail = f" ({'; '.join(notes)})" if notes else ""
        raise ConfigError(f"{where}: invalid YAML: {what}{tail}") from None
    except yaml.reader.ReaderError as err:
        line = text[:err.position].count("\n") + 1
        ch = err.character if isinstance(err.character, int) else ord(err.character)
        raise ConfigError(f"{label}:{line}: invalid YAML: control character U+{ch:04X} is not "
                          "allowed (quote it as an escape, e.g. \"\\x07\")") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{label}: invalid YAML: {err}") from None
    doc = _Doc(label, loader)
    if root is None:
        raise ConfigError(f"{label}: the config file is empty (expected a mapping of settings)")
    top = doc.entries(root, "", "a mapping of settings at the top level")
    return doc, top, root


_SECTION_KEYS = tuple(k for keys in SECTIONS.values() for k in keys)


def _in(section: str) -> str:
    return f"goes under '{section}:' (or in a profile)"


def _elsewhere() -> dict[str, str]:
    """Hints for section keys given at the top level."""
    return {k: _in(section) for section, keys in SECTIONS.items() for k in keys}


def _settings_mapping(doc: _Doc, entries, keypath: str, allowed: tuple[str, ...],
                      elsewhere: dict[str, str]) -> dict[str, object]:
    """Checked values of a mapping of settings keys (tessellation:, a profile)."""
    doc.check_keys(entries, allowed, keypath, elsewhere)
    out: dict[str, object] = {}
    for name, (kn, vn, _) in entries.items():
        path = _join(keypath, name)
        if name == "overrides":
            out[name] = _overrides(doc, vn, path)
            continue
        if name == "lods" and isinstance(vn, SequenceNode):
            items = []
            for j, n in enumerate(vn.value):
                x = doc.scalar(n, f"{path}[{j}]")
                items.append(float(x) if isinstance(x, str) and _FLOAT_12.fullmatch(x) else x)
            try:
                out[name] = _lods(items)
            except _Invalid as err:
                doc.fail(vn, path, str(err))
            continue
        if name in _TOLERANCES and isinstance(vn, ScalarNode) and doc.scalar(vn, path) is None:
            doc.fail(vn, path, "expected a number, got null (set the other chord tolerance "
                     "instead: it clears this one)")
        out[name] = doc.value(vn, path, name)
    if all(t in entries for t in _TOLERANCES):
        second = max((entries[t][0] for t in _TOLERANCES), key=lambda n: n.start_mark.index)
        first = next(t for t in _TOLERANCES if entries[t][0] is not second)
        doc.fail(second, _join(keypath, second.value),
                 f"cannot be given together with {first} (line {entries[first][0].start_mark.line + 1}); "
                 "give one chord tolerance")
    return out


def _overrides(doc: _Doc, node: Node, keypath: str) -> tuple[Override, ...]:
    if isinstance(node, ScalarNode) and doc.scalar(node, keypath) is None:
        return ()
    if not doc.is_a(node, SequenceNode, keypath):
        doc.fail(node, keypath, f"expected a list of overrides, got {_describe(doc.scalar(node, keypath))}")
    out: list[Override] = []
    allowed = ("match",) + OVERRIDE_FIELDS
    for i, item in enumerate(node.value):
        path = f"{keypath}[{i}]"
        entries = doc.entries(item, path, "a mapping (match: glob, then the fields to set)")
        doc.check_keys(entries, allowed, path,
                       {"mesh_algo": "cannot be overridden per part (one mesher per run)"})
        if "match" not in entries:
            doc.fail(item, path, "missing 'match' (the part-name glob)")
        globs = _globs(doc, entries["match"][1], _join(path, "match"))
        fields = {k: v for k, v in entries.items() if k != "match"}
        if not fields:
            doc.fail(item, path, f"sets nothing; give some of {', '.join(OVERRIDE_FIELDS)}")
        values = _settings_mapping(doc, fields, path, OVERRIDE_FIELDS, {})
        out.extend(Override(g, tuple(values.items())) for g in globs)
    return tuple(out)


def _globs(doc: _Doc, node: Node, keypath: str) -> list[str]:
    items = node.value if doc.is_a(node, SequenceNode, keypath) else [node]
    if isinstance(node, SequenceNode) and not items:
        doc.fail(node, keypath, "expected a name glob or a list of them, got an empty list")
    out = []
    for j, n in enumerate(items):
        path = f"{keypath}[{j}]" if isinstance(node, SequenceNode) else keypath
        v = doc.scalar(n, path)
        if not isinstance(v, str) or not v:
            doc.fail(n, path, f"expected a part-name glob, got {_describe(v)}")
        out.append(v)
    return out


# Preset fields by kind, for checking YAML presets (ranges where a value outside makes
# no physical sense).
_UNIT_FIELDS = ("metallic", "roughness", "transmission", "clearcoat", "clearcoat_roughness",
                "flake_coverage", "ambient", "diffuse")


def _preset_value(doc: _Doc, node: Node, path: str, name: str, base_dir: str) -> object:
    kind = PRESET_FIELDS[name]
    if name == "model":
        v = doc.scalar(node, path)
        try:
            return _choice(v, MODELS, "material model")
        except _Invalid as err:
            doc.fail(node, path, str(err))
    if kind.startswith("tuple[float"):  # a colour: "#rrggbb" (sRGB) or [r, g, b] (linear)
        if isinstance(node, ScalarNode):
            v = doc.scalar(node, path)
            if v is None and kind.endswith("None"):
                return None
            if not isinstance(v, str):
                doc.fail(node, path, f"expected a colour '#rrggbb' or [r, g, b], got {_describe(v)}")
            try:
                return parse_color(v)
            except ValueError as err:
                doc.fail(node, path, str(err))
        if not doc.is_a(node, SequenceNode, path) or len(node.value) != 3:
            doc.fail(node, path, "expected a colour '#rrggbb' (sRGB) or [r, g, b] (linear, 0..1)")
        out = []
        for j, n in enumerate(node.value):
            v = doc.scalar(n, f"{path}[{j}]")
            try:
                out.append(_number(float(v) if isinstance(v, str) and _FLOAT_12.fullmatch(v) else v,
                                   0, 1, low_open=False))
            except _Invalid as err:
                doc.fail(n, f"{path}[{j}]", str(err))
        return tuple(out)
    v = doc.scalar(node, path)
    if isinstance(v, str) and node.style is None and _FLOAT_12.fullmatch(v) and "float" in kind:
        v = float(v)
    try:
        if name == "ndf_texture":
            if v is None:
                return None
            if not isinstance(v, str) or not v.strip():
                raise _Invalid(f"expected the path of a PNG, got {_describe(v)}")
            full = os.path.normpath(os.path.join(base_dir, os.path.expanduser(v)))
            if not os.path.isfile(full):
                raise _Invalid(f"{_show(v)} does not exist (resolved to {full})")
            return full
        if kind == "int":
            return _count(v, 8)
        if name == "ior":
            return _number(v, 1, 3, low_open=False, nullable=True)
        if name == "specular_exponent":
            return _number(v, 0, 256, low_open=False)
        if name in _UNIT_FIELDS:
            return _number(v, 0, 1, low_open=False)
        if name in ("ndf_sigma_t", "ndf_sigma_b"):
            return _number(v, 0, 1)
        if name == "ndf_angle_deg":
            return _number(v, -360, 360, low_open=False)
        if name in ("environment_scale", "specular"):
            return _number(v, 0, math.inf, low_open=False, high_open=True)
        return _number(v, 0, math.inf, high_open=True)
    except _Invalid as err:
        doc.fail(node, path, str(err))


def _materials(doc: _Doc, node: Node, base_dir: str) -> dict[str, object]:
    """{"presets": ..., "material_rules": ...} from the `materials:` section."""
    entries = doc.entries(node, "materials")
    doc.check_keys(entries, ("presets", "rules"), "materials")
    out: dict[str, object] = {}
    table = doc.presets  # the built-in presets, then the file's as they are read
    if "presets" in entries:
        user = []
        for name, (kn, vn, _) in doc.entries(entries["presets"][1], "materials.presets").items():
            path = f"materials.presets.{name}"
            fields = doc.entries(vn, path, "a mapping of preset fields")
            doc.check_keys(fields, ("base",) + tuple(PRESET_FIELDS), path)
            base = DEFAULT_PRESET
            if "base" in fields:
                base = doc.scalar(fields["base"][1], f"{path}.base")
                if base not in table:
                    doc.fail(fields["base"][1], f"{path}.base", f"{_show(base)} is not a preset"
                             + _did_you_mean(str(base), table) + f"; known: {', '.join(table)}")
            values = {k: _preset_value(doc, v, _join(path, k), k, base_dir)
                      for k, (_, v, _) in fields.items() if k != "base"}
            preset = derive(name, table[base], values)
            table[name] = preset
            user.append(preset)
        out["presets"] = tuple(user)
    if "rules" in entries:
        kn, vn, _ = entries["rules"]
        if not doc.is_a(vn, SequenceNode, "materials.rules") or not vn.value:
            doc.fail(vn, "materials.rules", "expected a non-empty list of rules "
                     "({name: globs, color: ..., layer: globs, preset: NAME}, a catch-all last)")
        rules = []
        for i, item in enumerate(vn.value):
            path = f"materials.rules[{i}]"
            fields = doc.entries(item, path, "a mapping (name/color/layer conditions and a preset)")
            doc.check_keys(fields, ("name", "color", "color_tolerance", "layer", "preset"), path)
            if rules and rules[-1].catch_all:
                doc.fail(item, path, f"never used: rule {i - 1} before it has no condition and matches "
                         "everything (the catch-all must be the last rule)")
            if "preset" not in fields:
                doc.fail(item, path, "missing 'preset' (the material preset this rule gives)")
            preset = doc.scalar(fields["preset"][1], f"{path}.preset")
            if preset not in table:
                doc.fail(fields["preset"][1], f"{path}.preset", f"{_show(preset)} is not a preset"
                         + _did_you_mean(str(preset), table) + f"; known: {', '.join(table)}")
            kw: dict[str, object] = {}
            if "name" in fields:
                kw["names"] = tuple(_globs(doc, fields["name"][1], f"{path}.name"))
            if "layer" in fields:
                kw["layers"] = tuple(_globs(doc, fields["layer"][1], f"{path}.layer"))
            if "color" in fields:
                cn = fields["color"][1]
                # One colour ("#rrggbb" or [r, g, b]) or a list of them.
                many = (isinstance(cn, SequenceNode) and cn.value
                        and (isinstance(cn.value[0], SequenceNode)
                             or isinstance(doc.scalar(cn.value[0], path), str)))
                items = cn.value if many else [cn]
                kw["colors"] = tuple(_preset_value(doc, c, f"{path}.color", "color", base_dir)
                                     for c in items)
            if "color_tolerance" in fields:
                tn = fields["color_tolerance"][1]
                try:
                    kw["color_tolerance"] = _number(doc.scalar(tn, f"{path}.color_tolerance"), 0, 1,
                                                    low_open=False)
                except _Invalid as err:
                    doc.fail(tn, f"{path}.color_tolerance", str(err))
            rules.append(Rule(preset, **kw))
        out["material_rules"] = tuple(rules)
    return out


def _build_settings(doc: _Doc, top, profile: str | None, allowed_top: tuple[str, ...],
                    elsewhere: dict[str, str]) -> tuple[Settings, str | None]:
    """Settings from the top-level entries and the chosen profile (the caller's, else the
    file's `profile:`). Every profile is checked, chosen or not."""
    doc.check_keys(top, allowed_top, "", elsewhere)
    base: dict[str, object] = {}
    if "materials" in top:
        base.update(_materials(doc, top["materials"][1], os.path.dirname(os.path.abspath(doc.label))))
    for section, keys in SECTIONS.items():
        if section not in top:
            continue
        kn, vn, _ = top[section]
        entries = doc.entries(vn, section)
        hints = {k: f"is a top-level key, not a {section} one" for k in TOP_SETTING_KEYS}
        hints.update({k: _in(other) for other, ks in SECTIONS.items() if other != section for k in ks})
        base = _layer(base, _settings_mapping(doc, entries, section, keys, hints))
    run_wide = {k: v for k, v in top.items() if k in TOP_SETTING_KEYS}
    base = _layer(base, _settings_mapping(doc, run_wide, "", TOP_SETTING_KEYS, {}))

    profiles: dict[str, dict[str, object]] = {}
    profiles_key = None
    if "profiles" in top:
        profiles_key, vn, _ = top["profiles"]
        for name, (pk, pv, _) in doc.entries(vn, "profiles").items():
            path = _join("profiles", name)
            profiles[name] = _settings_mapping(doc, doc.entries(pv, path), path,
                                               _SECTION_KEYS + TOP_SETTING_KEYS, {})
    chosen = None
    if "profile" in top:
        pk, pv, _ = top["profile"]
        chosen = doc.scalar(pv, "profile")
        if chosen is not None and not isinstance(chosen, str):
            doc.fail(pv, "profile", f"expected a profile name or null, got {_describe(chosen)}")
        if chosen is not None and chosen not in profiles:
            doc.fail(pv, "profile", _no_profile(chosen, profiles))
    if profile is not None:
        if profile not in profiles:
            doc.fail(profiles_key, "profiles" if profiles_key else "",
                     _no_profile(profile, profiles) + " (asked for by the caller)")
        chosen = profile

    try:
        for name, values in profiles.items():  # a bad combination fails tonight, not at release
            Settings(**_layer(base, values))
        settings = Settings(**_layer(base, profiles[chosen] if chosen else {}))
    except ConfigError as err:  # every field was checked with its line; this is a fallback
        raise ConfigError(f"{doc.label}: {err}") from None
    return settings, chosen


def _no_profile(name: object, profiles: dict) -> str:
    if not profiles:
        return f"no profile {name!r}: the file defines no profiles"
    return (f"no profile {name!r}" + _did_you_mean(str(name), profiles)
            + f"; known: {', '.join(profiles)}")


def _resolve(doc: _Doc, node: Node, keypath: str, base: str) -> tuple[str, str]:
    """(the path as written, the path resolved against base)."""
    v = doc.scalar(node, keypath)
    if not isinstance(v, str) or not v.strip():
        doc.fail(node, keypath, f"expected a path, got {_describe(v)}")
    return v, os.path.normpath(os.path.join(base, os.path.expanduser(v)))


def load_settings(path: str | os.PathLike, *, profile: str | None = None) -> Settings:
    """Settings from a YAML file that holds settings only: the job-file layout without
    `inputs:` and `output:`. `profile` (e.g. from --profile) wins over the file's
    `profile:`. Raises ConfigError."""
    doc, top, _ = _read(path)
    job_hint = "belongs in a job file (load_job); this file is read as settings only"
    elsewhere = _elsewhere()
    elsewhere.update(inputs=job_hint, output=job_hint)
    settings, _ = _build_settings(doc, top, profile, tuple(SECTIONS) + ("profile", "profiles", "materials")
                                  + TOP_SETTING_KEYS, elsewhere)
    return settings


def load_job(path: str | os.PathLike, *, profile: str | None = None) -> Job:
    """A job from a YAML file; paths in it are relative to the file's directory and must
    exist (a glob must match something). `profile` (e.g. from --profile) wins over the
    file's `profile:`. Raises ConfigError, before any work."""
    doc, top, root = _read(path)
    elsewhere = _elsewhere()
    settings, chosen = _build_settings(doc, top, profile, ("inputs", "output", "materials") + tuple(SECTIONS)
                                  + ("profile", "profiles") + TOP_SETTING_KEYS, elsewhere)
    base = os.path.dirname(os.path.abspath(path))
    for key in ("inputs", "output"):
        if key not in top:
            doc.fail(None, "", f"missing '{key}' (a job file names its inputs and its output)")

    kn, vn, _ = top["inputs"]
    if not doc.is_a(vn, SequenceNode, "inputs"):
        doc.fail(vn, "inputs", f"expected a list of paths, got {_describe(doc.scalar(vn, 'inputs'))}")
    if not vn.value:
        doc.fail(vn, "inputs", "the list is empty; name at least one file, directory or glob")
    inputs = []
    for i, item in enumerate(vn.value):
        raw, p = _resolve(doc, item, f"inputs[{i}]", base)
        if not (expand_inputs([p]) if _has_magic(p) else os.path.exists(p)):
            what = "matches nothing" if _has_magic(p) else "does not exist"
            doc.fail(item, f"inputs[{i}]", f"{_show(raw)} {what} (resolved to {p})")
        inputs.append(p)

    kn, vn, _ = top["output"]
    _, output = _resolve(doc, vn, "output", base)
    if os.path.exists(output) and not os.path.isdir(output):
        doc.fail(vn, "output", f"{output} exists and is not a directory")
    return Job(tuple(inputs), output, settings, chosen, os.fspath(path))
