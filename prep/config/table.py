"""The settings table: one record per setting, the one place a setting is declared.

In:  nothing; the records below are literals.
Out: `TABLE` (every `Setting`, section by section), `BY_KEY`, `SECTION_KEYS`,
     `OVERRIDE_KEYS`, `check(setting, value)` and `markdown()`, the docs table that
     README.md's "Settings" section holds between its marker lines:

         python -m prep.config.table --markdown          # print it
         python -m prep.config.table --readme README.md  # rewrite README's section

Units: in the key's name (_mm, _deg, _s, _mb, _mm2); `chord_tolerance_rel` is a fraction
     of the part's bounding-box diagonal.

From this table come the section dataclasses and their checks (`prep.config.settings`),
the YAML keys and where each may be written (`prep.config.yaml_file`), the command-line
flags with their --help (`prep.config.cli_flags`) and the docs. Adding a setting is one
record here (and its test); then read it as `settings.<section>.<key>`.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Callable

from prep.config import checks
from prep.materials.presets import DEFAULT_RULES, PRESETS, TANGENT_SOURCES, Preset, Rule

SECTIONS = ("tessellation", "healing", "uv", "materials", "output", "delivery", "scene", "jobs")
HIDDEN_REMOVAL = ("off", "parts", "faces", "triangles")
MESH_ALGOS = ("delabella", "watson")  # the keys of prep.kernel.tessellate._ALGOS (a test checks)
UV_MODES = ("atlas", "surface")
GLTF_FORMATS = ("glb", "gltf")
COMPRESSIONS = ("none", "meshopt")
TOLERANCES = ("chord_tolerance_mm", "chord_tolerance_rel")  # exactly one is set; either clears the other


@dataclass(frozen=True)
class Setting:
    """One setting.

    Attributes:
        key: its name everywhere: the YAML key, the keyword of `Settings.from_options`, the
            field of its section (`settings.<section>.<key>`); unique over all sections.
        section: one of SECTIONS.
        type: the field's annotation, e.g. "float | None" (None allowed: null in YAML).
        default: the value when nothing sets it.
        help: one line for --help and the docs: what it does, in which unit.
        range: for "float"/"int" types the interval checked, e.g. "(0, 90]"; otherwise
            the docs' words for what `check` accepts.
        choices: the allowed strings, for a str type; `noun` names one in messages.
        check: for values no range or choice describes: value -> stored value, raising
            `checks.Invalid`.
        flags: the command-line flags (long name first), or () for none. A bool's flag
            sets the opposite of its default, so one that defaults true is "--no-...".
        metavar: the flag's value placeholder in --help.
        override: whether a per-part override may set it (it changes how one part is
            meshed, healed or shaded).
        run_only: changes how a run goes, not a byte it writes: left out of
            `Settings.key()`, the cache key.
        yaml: whether it is a plain YAML key; the material rules and the user's presets
            are read from `materials: {rules, presets}` instead.
    """

    key: str
    section: str
    type: str
    default: object
    help: str
    range: str = ""
    choices: tuple[str, ...] = ()
    noun: str = ""
    check: Callable[[object], object] | None = None
    flags: tuple[str, ...] = ()
    metavar: str | None = None
    override: bool = False
    run_only: bool = False
    yaml: bool = True

    @property
    def nullable(self) -> bool:
        return self.type.endswith("| None")


TABLE: tuple[Setting, ...] = (
    # --------------------------------------------------------------- tessellation
    Setting("chord_tolerance_mm", "tessellation", "float | None", 0.1, range="(0, inf)",
            help="absolute chord (sag) error allowed, mm; setting it clears the relative one",
            flags=("--tolerance",), metavar="MM", override=True),
    Setting("chord_tolerance_rel", "tessellation", "float | None", None, range="(0, 1)",
            help="chord error as a fraction of each part's bounding-box diagonal; setting it "
                 "clears the absolute one",
            flags=("--tolerance-rel",), metavar="R", override=True),
    Setting("angle_deg", "tessellation", "float", 20.0, range="(0, 90]",
            help="angular deflection between adjacent segments, degrees",
            flags=("--angle",), metavar="DEG", override=True),
    Setting("angle_interior_deg", "tessellation", "float | None", None, range="(0, 180]",
            help="angular deflection inside the faces (BRepMesh's interior angle), degrees; "
                 "null: angle_deg. OCCT's own default is twice its edge angle: coarser "
                 "interiors, fewer triangles where the angle and not the chord decides",
            flags=("--angle-interior",), metavar="DEG", override=True),
    Setting("max_edge_length_mm", "tessellation", "float | None", None, range="(0, inf)",
            help="longest triangle edge, mm; null for no limit",
            flags=("--max-edge",), metavar="MM", override=True),
    Setting("guarantee", "tessellation", "bool", True,
            help="measure every face's deviation and refine the faces over the tolerance",
            flags=("--no-guarantee",), override=True),
    Setting("optimize", "tessellation", "bool", True,
            help="after the guarantee, simplify each face's mesh where its exact surface allows "
                 "(fewer triangles, same tolerance; prep.kernel.optimize)",
            flags=("--no-optimize",), override=True),
    Setting("ideal", "tessellation", "bool", False,
            help="report each part's N_ideal, the fewest triangles an ideal mesher would need for "
                 "its measured deviation, and N / N_ideal (prep.kernel.ideal; a stage of its own, "
                 "about 3x the meshing's time on curved parts)",
            flags=("--ideal",)),
    Setting("max_triangles", "tessellation", "int", 5_000_000, range="[1, inf)",
            help="triangle budget per part; a request predicted to need more fails with a "
                 "suggested tolerance",
            flags=("--max-triangles",), metavar="N", override=True),
    Setting("max_seconds", "tessellation", "float", 300.0, range="(0, inf)",
            help="refinement time budget per part, s", override=True),
    Setting("mesh_algo", "tessellation", "str", "delabella", choices=MESH_ALGOS, noun="mesher",
            help="OCCT's 2D mesher, one per run"),
    # --------------------------------------------------------------- healing
    Setting("sew", "healing", "bool", True,
            help="sew the B-rep's faces with OCCT before meshing, so coincident edges become "
                 "one edge meshed once",
            flags=("--no-sew",), override=True),
    Setting("sewing_tolerance_mm", "healing", "float | None", None, range="(0, inf)",
            help="sewing and crack-closing tolerance, mm; null: derived per part from its size "
                 "and the file's tolerance (prep.kernel.sew)",
            flags=("--sewing-tolerance",), metavar="MM", override=True),
    Setting("sew_max_faces", "healing", "int", 20_000, range="[1, inf)",
            help="parts with more faces are meshed unsewn (reported)"),
    Setting("sew_max_seconds", "healing", "float", 120.0, range="(0, inf)",
            help="sewing time bound per part, s; a part that hits it is meshed unsewn (reported)"),
    Setting("weld", "healing", "bool", True,
            help="after meshing, zip T-junctions and gaps within the sewing tolerance and weld "
                 "coincident vertices",
            flags=("--no-weld",), override=True),
    Setting("crease_deg", "healing", "float", 30.0, range="[0, 180]",
            help="vertex normals of faces meeting at more than this stay split (a hard edge), "
                 "degrees",
            flags=("--crease",), metavar="DEG", override=True),
    # --------------------------------------------------------------- uv
    Setting("uv_mode", "uv", "str | None", None, choices=UV_MODES, noun="UV mode",
            help="texture coordinates for parts whose material samples a texture: atlas "
                 "(xatlas charts) or surface (each face's (u, v) by arc length); null: the "
                 "material's choice",
            override=True),
    Setting("tangent_source", "uv", "str | None", None, choices=TANGENT_SOURCES, noun="tangent source",
            help="what TANGENT follows where the material needs one: atlas (MikkTSpace), "
                 "surface_u, surface_v (the exact surface) or axis; null: the material's",
            override=True),
    Setting("mm_per_repeat", "uv", "float", 100.0, range="(0, inf)",
            help="texel density of the whole scene: mm of surface per texture repeat, the same "
                 "on every part"),
    Setting("atlas_resolution", "uv", "int", 1024, range="[16, inf)", help="xatlas packing size, texels"),
    Setting("atlas_padding", "uv", "int", 2, range="[0, inf)", help="texels between xatlas charts"),
    Setting("atlas_max_cost", "uv", "float", 2.0, range="(0, inf)",
            help="xatlas chart cost (normal deviation, roundness, seams); lower gives more, "
                 "flatter charts"),
    Setting("atlas_max_chart_area_mm2", "uv", "float | None", None, range="(0, inf)",
            help="largest xatlas chart, mm^2; null for no limit"),
    Setting("uv_max_seconds", "uv", "float", 60.0, range="(0, inf)",
            help="xatlas time bound per part, s; past it the part gets surface UVs (reported)"),
    # --------------------------------------------------------------- materials
    Setting("material", "materials", "str | None", None, check=checks.preset_name,
            range="a preset name",
            help=f"give every part this material preset, replacing the material rules "
                 f"({', '.join(PRESETS)}, or one of the config's materials.presets); null: the "
                 f"rules decide",
            flags=("--material",), metavar="PRESET", override=True),
    Setting("material_rules", "materials", "tuple[Rule, ...]", DEFAULT_RULES,
            check=lambda v: checks.sequence_of(v, Rule), range="a list of rules", yaml=False,
            help="YAML materials.rules: in order, the first rule that matches a face (part or "
                 "instance name, CAD colour, CAD layer) gives its preset"),
    Setting("presets", "materials", "tuple[Preset, ...]", (),
            check=lambda v: checks.sequence_of(v, Preset), range="a mapping of presets", yaml=False,
            help="YAML materials.presets: the user's presets (any preset field over a base: "
                 "preset), added to the built-in ones"),
    # --------------------------------------------------------------- output
    Setting("gltf_format", "output", "str", "glb", choices=GLTF_FORMATS, noun="glTF format",
            help="glb: one binary file per input; gltf: JSON plus a .bin beside it",
            flags=("--format",)),
    Setting("up_axis", "output", "str", "z", choices=("z", "y"), noun="up axis",
            help="the CAD data's up axis; glTF is written Y-up"),
    Setting("lods", "output", "tuple[float, ...]", (), check=checks.lods,
            range="each in (0, 1), decreasing, at most 8",
            help="coarser levels of detail per part (MSFT_lod), as fractions of its triangles; "
                 "[] for none"),
    Setting("name_codepage", "output", "str", "auto", check=checks.codepage,
            range="auto or a text codec",
            help="the text codec of the names in the CAD files (cp1252, shift_jis, ...), or auto"),
    Setting("validate_gltf", "output", "bool", False, run_only=True,
            help="run the Khronos glTF-Validator on every file written (counts in the report)"),
    Setting("preview_images", "output", "bool", False, run_only=True,
            help="render a preview PNG of every output (OUT/previews/)"),
    Setting("preview_width", "output", "int", 640, range="[16, inf)", run_only=True,
            help="preview width, pixels"),
    Setting("preview_height", "output", "int", 480, range="[16, inf)", run_only=True,
            help="preview height, pixels"),
    Setting("preview_stereo", "output", "bool", False, run_only=True,
            help="previews show both eyes side by side (twice preview_width), off-axis frusta"),
    Setting("stereo_ipd_mm", "output", "float", 64.0, range="[0, inf)", run_only=True,
            help="stereo previews: interpupillary distance, mm"),
    Setting("stereo_convergence_mm", "output", "float | None", None, range="(0, inf)", run_only=True,
            help="stereo previews: distance of the zero-parallax plane, mm; null: the scene centre's"),
    Setting("report_html", "output", "bool", True, run_only=True,
            help="write OUT/report.html beside report.json"),
    Setting("report_3d", "output", "bool", True,
            help="write OUT/<name>.inspect.json beside each glTF: per-triangle deviation (mm) "
                 "and open edges, for report.html's 3D view (prep.report.inspect)",
            flags=("--no-report-3d",)),
    # --------------------------------------------------------------- delivery
    Setting("deviation_attribute", "delivery", "bool", False,
            help="give the glTF's full-resolution primitives a _DEVIATION vertex attribute: "
                 "per vertex the largest measured deviation of its triangles, mm (-1: not "
                 "measured)",
            flags=("--deviation-attribute",)),
    Setting("quantize", "delivery", "bool", True,
            help="integer vertex attributes (KHR_mesh_quantization): positions on the grid "
                 "each part's deviation budget (tolerance minus measured deviation) allows, "
                 "float32 where none is left; 8-bit normals and tangents; 16-bit texture "
                 "coordinates. The report's deviation is of the file as written",
            flags=("--no-quantize",)),
    Setting("compress", "delivery", "str", "none", choices=COMPRESSIONS, noun="compression",
            help="code vertex and index data with meshoptimizer (EXT_meshopt_compression, "
                 "then required by the file unless compress_fallback)",
            flags=("--compress",), metavar="CODEC"),
    Setting("compress_fallback", "delivery", "bool", False,
            help="with compress, also write the plain data, for viewers without "
                 "EXT_meshopt_compression (the file grows by it)",
            flags=("--compress-fallback",)),
    # --------------------------------------------------------------- scene
    Setting("hidden_removal", "scene", "str", "off", choices=HIDDEN_REMOVAL, noun="hidden-removal mode",
            help="remove what no view sees (prep.scene): whole placed parts, B-rep faces or "
                 "triangles; off keeps everything",
            flags=("--hidden-removal",), metavar="MODE"),
    Setting("views", "scene", "int", 128, range="[1, inf)",
            help="viewpoints on a sphere around the scene that hidden removal renders from"),
    Setting("resolution", "scene", "int", 512, range="[16, inf)",
            help="pixels per side of each visibility view: detail narrower than a pixel may be missed"),
    Setting("view_fov_deg", "scene", "float", 30.0, range="(0, 120]",
            help="field of view of the sphere's views, degrees (each holds the whole scene)"),
    Setting("viewpoints", "scene", "tuple", (), check=checks.viewpoints,
            range="a list of {position, direction, fov_deg}",
            help="places whose view must stay, e.g. the driver's eye: position [x, y, z] mm in "
                 "the CAD frame, optional direction (without one: all round) and fov_deg"),
    Setting("adjacency", "scene", "int", 1, range="[0, inf)",
            help="rings of neighbours kept around every visible face or triangle, so removal "
                 "opens no crack between views"),
    Setting("transparent_occludes", "scene", "bool", False,
            help="let transparent materials (glass) hide what is behind them"),
    Setting("instance_shapes", "scene", "bool", False,
            help="parts that are one shape under a rigid motion share one mesh (checked to the "
                 "chord tolerance)",
            flags=("--instance-shapes",)),
    Setting("allow_mirror", "scene", "bool", False,
            help="instance_shapes also matches mirror images"),
    Setting("gpu_instancing_min", "scene", "int", 0, range="[0, inf)",
            help="a mesh placed this many times or more is written with EXT_mesh_gpu_instancing; 0: never"),
    Setting("min_screen_fraction", "scene", "float", 0.0, range="[0, 1)",
            help="a part smaller than this fraction of the view height at view_distance_mm gets "
                 "tiny_parts' treatment; 0: off",
            flags=("--min-screen-fraction",), metavar="F"),
    Setting("view_distance_mm", "scene", "float", 5000.0, range="(0, inf)",
            help="the review distance for min_screen_fraction, mm (seen with view_fov_deg)"),
    Setting("tiny_parts", "scene", "str", "coarsest", choices=("coarsest", "drop"), noun="tiny-part action",
            help="what a tiny part gets: its coarsest level of detail (the last of lods, or 10% "
                 "without lods), or dropped"),
    Setting("merge", "scene", "bool", False,
            help="prep batch also writes OUT/scene.glb: every input file's parts placed in one "
                 "scene, the scene stage run over all of them at once",
            flags=("--merge",)),
    # --------------------------------------------------------------- jobs
    Setting("jobs", "jobs", "int", 1, range="[1, inf)", run_only=True,
            help="input files converted at once (worker processes, or Dask workers of a local "
                 "cluster)",
            flags=("--jobs", "-j"), metavar="N"),
    Setting("part_timeout_s", "jobs", "float", 900.0, range="(0, inf)", run_only=True,
            help="per input file, s: a worker running longer is killed and its file fails",
            flags=("--part-timeout",), metavar="S"),
    Setting("executor", "jobs", "str", "local", choices=("local", "dask"), noun="executor",
            run_only=True,
            help="local: worker processes here; dask: a Dask cluster (scheduler, or a local "
                 "cluster of jobs workers)"),
    Setting("scheduler", "jobs", "str | None", None, check=checks.address,
            range="[scheme://]host:port", run_only=True,
            help="run the files on this Dask scheduler (tcp://host:8786) instead of locally",
            flags=("--scheduler",), metavar="ADDRESS"),
    Setting("memory_limit_mb", "jobs", "float | None", None, range="[64, inf)", run_only=True,
            help="memory per worker process, MB: a file needing more fails (out of memory); "
                 "null for no limit",
            flags=("--memory-limit",), metavar="MB"),
    Setting("cache", "jobs", "bool", True, run_only=True,
            help="skip inputs unchanged since the last run (OUT/.prep-cache)"),
    Setting("allow_partial", "jobs", "bool", False,
            help="accept files that OCCT transferred only in part (entities lost); their report "
                 "entry says what was lost",
            flags=("--allow-partial",)),
)

BY_KEY: dict[str, Setting] = {s.key: s for s in TABLE}
SECTION_KEYS: dict[str, tuple[str, ...]] = {
    section: tuple(s.key for s in TABLE if s.section == section) for section in SECTIONS}
# In table order, which is the order Override keeps its fields in.
OVERRIDE_KEYS = tuple(s.key for s in TABLE if s.override)
assert len(BY_KEY) == len(TABLE), "a key is declared twice"
assert all(s.section in SECTIONS for s in TABLE)
assert all(SECTION_KEYS[section] for section in SECTIONS)


def check(setting: Setting, v: object) -> object:
    """The value to store for `setting`, checked; raises checks.Invalid."""
    if v is None and setting.nullable:
        return None
    if setting.check is not None:
        return setting.check(v)
    if setting.choices:
        return checks.choice(v, setting.choices, setting.noun)
    if setting.type == "bool":
        return checks.flag(v)
    low, high, low_open, high_open = checks.interval(setting.range)
    if setting.type == "int":
        assert not low_open and high == math.inf, setting  # counts are [low, inf)
        return checks.count(v, int(low))
    # A chord tolerance's null means "the other one is used", not a value to offer.
    offer_null = setting.nullable and setting.key not in TOLERANCES
    return checks.number(v, low, high, low_open, high_open, offer_null)


# --------------------------------------------------------------------------- docs

BEGIN = "<!-- settings:begin -->"
END = "<!-- settings:end -->"


def yaml_text(v: object) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, int):  # 5_000_000, as YAML reads it
        return f"{v:_}" if abs(v) >= 10_000 else str(v)
    if isinstance(v, tuple):
        if v and not all(isinstance(x, (int, float)) for x in v):
            return "built-in"  # the default material rules (prep.materials.presets)
        return "[" + ", ".join(yaml_text(x) for x in v) + "]"
    return str(v)


def default_text(setting: Setting) -> str:
    return yaml_text(setting.default)


def range_text(setting: Setting) -> str:
    if setting.choices:
        return " | ".join(setting.choices)
    return setting.range or ("true | false" if setting.type == "bool" else "")


def _cell(text: str) -> str:
    return text.replace("|", "\\|")  # a bare | would end the cell


def markdown() -> str:
    """The Markdown table of every setting (README.md's "Settings" section), one row each."""
    rows = ["| key | section | type | default | range | flag | notes | help |",
            "|---|---|---|---|---|---|---|---|"]
    for s in TABLE:
        notes = ", ".join(n for n, on in (("per part", s.override), ("run only", s.run_only)) if on)
        flag = ", ".join(f"`{f}`" for f in s.flags)
        rows.append(f"| `{s.key}` | {s.section} | {_cell(s.type)} | `{default_text(s)}` | "
                    f"{_cell(range_text(s))} | {flag} | {notes} | {_cell(s.help)} |")
    return "\n".join(rows) + "\n"


def readme_section(text: str) -> str | None:
    """What README text holds between the marker lines (the lines themselves excluded),
    or None without them."""
    if BEGIN not in text or END not in text:
        return None
    return text.split(BEGIN, 1)[1].split(END, 1)[0].lstrip("\n")


def _main(argv: list[str]) -> int:
    if argv == ["--markdown"]:
        sys.stdout.write(markdown())
        return 0
    if len(argv) == 2 and argv[0] == "--readme":
        with open(argv[1], encoding="utf-8") as fh:
            text = fh.read()
        if readme_section(text) is None:
            print(f"{argv[1]}: no {BEGIN} ... {END} lines", file=sys.stderr)
            return 2
        head, rest = text.split(BEGIN, 1)
        tail = rest.split(END, 1)[1]
        with open(argv[1], "w", encoding="utf-8") as fh:
            fh.write(f"{head}{BEGIN}\n{markdown()}{END}{tail}")
        return 0
    print("usage: python -m prep.config.table --markdown | --readme README.md", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(_main(sys.argv[1:]))
