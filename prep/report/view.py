"""The files report.html's 3D view loads, and the colours it draws with.

In:  the report dict (report.json's content), the output directory OUT holding each
     converted file's glTF (`output` of its entry) and, where the run wrote one, its
     inspection sidecar OUT/<stem>.inspect.json (prep/schema/inspect.schema.json: per glTF
     mesh the per-triangle deviation in mm, the worst triangle's centroid and the open /
     non-manifold edge segments, all in the mesh's POSITION frame, metres); the three.js
     bundle (`prep.report.bundle.BUNDLE`).
Out: `write_view_assets` writes, atomically and only where the bytes change,
       OUT/report-assets/lib/three.js   a copy of the bundle;
       OUT/report-assets/<stem>.js      per converted file a classic script that sets
                                        `PREP_PARTS[<stem>] = {glb, inspect, inspect_problem}`
                                        (the GLB as base64, .gltf + .bin packed into one;
                                        the sidecar as parsed JSON, or null and why not);
     and returns a `ViewAssets`: the page-relative URLs, and for each report entry its key
     or the reason it has no 3D view. Scripts, not data files, because a page opened from
     file:// may not fetch() anything: each part's script is added to the page only when
     that part is opened, so a run of 500 parts loads one at a time.
     Colours: `deviation_rgb` (the perceptual map, viridis sampled at 17 stops, linear in
     sRGB between them) and the flat colours of `COLORS`, all sRGB 0..255; the page and the
     tests take them from here.
Units: deviations relative to each mesh's tolerance (1.0 = the tolerance) for the map.
"""

from __future__ import annotations

import base64
import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

from prep.atomic import write_atomically
from prep.report.bundle import BUNDLE, bundle_problem

ASSETS_DIR = "report-assets"
BUNDLE_REL = f"{ASSETS_DIR}/lib/three.js"  # a folder of its own: no part stem can clash with it
INSPECT_SUFFIX = ".inspect.json"
INSPECT_FORMAT, INSPECT_VERSION = "prep-inspect", 1

# matplotlib's viridis at t = 0, 1/16, ..., 1 (sRGB, rounded): perceptually uniform, ordered
# in lightness, and readable with the common colour-vision deficiencies.
VIRIDIS = (
    (68, 1, 84), (72, 24, 106), (71, 45, 123), (66, 64, 134), (59, 82, 139), (51, 99, 141),
    (44, 114, 142), (38, 130, 142), (33, 145, 140), (31, 160, 136), (40, 174, 128),
    (63, 188, 115), (94, 201, 98), (132, 212, 75), (173, 220, 48), (216, 226, 25),
    (253, 231, 37),
)
# Flat colours, each far (> 100 in some channel) from every viridis colour and from the
# others, so a pixel says which it is: edges on top of the deviation colours stay legible.
COLORS = {
    "background": (46, 52, 64),
    "open_edge": (255, 0, 255),
    "non_manifold_edge": (255, 140, 0),
    "over_tolerance": (230, 20, 30),
    "unmeasured": (150, 150, 150),
    "plain": (160, 160, 160),
}
EDGE_WIDTH_PX = 3  # fat lines (three's LineSegments2): WebGL's own lines are one pixel wide


def deviation_rgb(relative: float) -> tuple[float, ...]:
    """sRGB 0..255 of a triangle whose deviation is `relative` x its tolerance: the map for
    [0, 1], COLORS["over_tolerance"] above, COLORS["unmeasured"] for NaN. viewer.js
    computes the same."""
    if not math.isfinite(relative):
        return COLORS["unmeasured"] if math.isnan(relative) else COLORS["over_tolerance"]
    if relative > 1.0:
        return COLORS["over_tolerance"]
    x = max(relative, 0.0) * (len(VIRIDIS) - 1)
    lo = min(int(x), len(VIRIDIS) - 2)
    f = x - lo
    return tuple(a + (b - a) * f for a, b in zip(VIRIDIS[lo], VIRIDIS[lo + 1]))


def css_gradient() -> str:
    """The map as a CSS linear-gradient, left = 0, right = the tolerance (the legend)."""
    n = len(VIRIDIS) - 1
    stops = ", ".join(f"rgb({r},{g},{b}) {100 * i / n:.2f}%" for i, (r, g, b) in enumerate(VIRIDIS))
    return f"linear-gradient(to right, {stops})"


def page_colors() -> dict:
    """The colour constants viewer.js reads (the page's JSON block)."""
    return {"viridis": [list(c) for c in VIRIDIS], **{k: list(v) for k, v in COLORS.items()},
            "edge_width_px": EDGE_WIDTH_PX}


@dataclass
class ViewAssets:
    """What report.html needs to offer a 3D view: `bundle` (page-relative URL) or None and
    `problem`, why the page has no 3D view; per report entry index, `parts[i]` = (key,
    script URL) of its data, or `missing[i]` = why that entry has none."""

    bundle: str | None = None
    problem: str | None = None
    parts: dict[int, tuple[str, str]] = field(default_factory=dict)
    missing: dict[int, str] = field(default_factory=dict)


def inspect_path(output: Path) -> Path:
    """OUT/<stem>.inspect.json beside the glTF `output`."""
    output = Path(output)
    return output.with_name(output.stem + INSPECT_SUFFIX)


def write_view_assets(report: dict, out_dir: Path) -> ViewAssets:
    """Write OUT/report-assets/ for `report` (see the module docstring) and say what the
    page can show. A run with `report_3d` off gets no 3D view and no files."""
    out_dir = Path(out_dir)
    settings = report.get("settings") if isinstance(report.get("settings"), dict) else {}
    if settings.get("report_3d") is False:
        return ViewAssets(problem="the run was made with --no-report-3d (setting report_3d: false)")
    problem = bundle_problem(BUNDLE)
    if problem:
        return ViewAssets(problem=problem)
    parts = report.get("parts") if isinstance(report.get("parts"), list) else []
    view = ViewAssets(bundle=BUNDLE_REL)
    for i, entry in enumerate(parts):
        why = _no_view(entry, out_dir)
        if why:
            view.missing[i] = why
    shown = [i for i in range(len(parts)) if i not in view.missing]
    if not shown:  # nothing to look at: no folder either
        return ViewAssets(problem="no file of this run converted", missing=view.missing)
    assets = out_dir / ASSETS_DIR
    (assets / "lib").mkdir(parents=True, exist_ok=True)
    _write_if_changed(assets / "lib" / "three.js", BUNDLE.read_bytes(), "three.js bundle")
    written: set[str] = set()
    for i in shown:
        entry = parts[i]
        output = _output_path(entry["output"], out_dir)
        key = output.stem
        if key in written:  # two entries, one file (should not happen: outputs are unique)
            view.parts[i] = (key, _script_url(key))
            continue
        try:
            glb = _glb_bytes(output)
        except (OSError, ValueError) as err:
            view.missing[i] = f"{output.name} unreadable ({err})"
            continue
        inspect, inspect_problem = _read_inspect(inspect_path(output), output.name)
        _write_if_changed(assets / (key + ".js"), _part_script(key, output.name, glb, inspect,
                                                               inspect_problem), "report 3D data")
        written.add(key)
        view.parts[i] = (key, _script_url(key))
    _remove_stale(assets, written)
    return view


def _script_url(key: str) -> str:
    return f"{ASSETS_DIR}/{quote(key + '.js')}"


def _output_path(output: str, out_dir: Path) -> Path:
    """The entry's glTF; a report moved with its folder still finds its files beside it."""
    p = Path(output)
    return p if p.is_file() else out_dir / p.name


def _no_view(entry, out_dir: Path) -> str | None:
    if not isinstance(entry, dict):
        return "malformed entry"
    if entry.get("status") != "ok":
        return "not converted"
    output = entry.get("output")
    if not isinstance(output, str) or not output:
        return "no output file in the entry"
    p = _output_path(output, out_dir)
    if p.suffix.lower() not in (".glb", ".gltf"):
        return f"{p.name} is not glTF"
    if not p.is_file():
        return f"{p.name} not found"
    return None


def _glb_bytes(path: Path) -> bytes:
    """The file as one GLB: a .glb as it is; a .gltf with its one external buffer packed
    into the BIN chunk (a file:// page cannot load the .bin beside it)."""
    if path.suffix.lower() == ".glb":
        return path.read_bytes()
    doc = json.loads(path.read_text(encoding="utf-8"))
    buffers = doc.get("buffers") or []
    if len(buffers) > 1:
        raise ValueError("more than one buffer")
    if any("uri" in img for img in doc.get("images") or []):
        raise ValueError("images outside the buffer")
    blob = b""
    if buffers:
        uri = buffers[0].pop("uri", None)
        if not isinstance(uri, str) or uri.startswith("data:") or "/" in uri or "\\" in uri:
            raise ValueError(f"buffer uri {uri!r} is not a file beside it")
        blob = (path.parent / uri).read_bytes()
    js = json.dumps(doc, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    js += b" " * (-len(js) % 4)  # JSON chunk padded with spaces, BIN with zeros (glTF 2.0, GLB)
    blob += b"\0" * (-len(blob) % 4)
    chunks = struct.pack("<II", len(js), 0x4E4F534A) + js
    if blob:
        chunks += struct.pack("<II", len(blob), 0x004E4942) + blob
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


def _read_inspect(path: Path, output_name: str) -> tuple[dict | None, str | None]:
    """(the sidecar, None), or (None, why the view has no deviation data)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None, f"no {path.name} beside {output_name}"
    except (OSError, ValueError) as err:
        return None, f"{path.name} unreadable ({type(err).__name__})"
    if not (isinstance(doc, dict) and doc.get("format") == INSPECT_FORMAT
            and doc.get("version") == INSPECT_VERSION and isinstance(doc.get("meshes"), list)):
        return None, f"{path.name} is not a {INSPECT_FORMAT} version {INSPECT_VERSION} file"
    if doc.get("output") not in (None, output_name):
        return None, f"{path.name} describes {doc.get('output')!r}, not {output_name}"
    return doc, None


def _part_script(key: str, output_name: str, glb: bytes, inspect: dict | None,
                 inspect_problem: str | None) -> bytes:
    payload = {"glb": base64.b64encode(glb).decode("ascii"), "inspect": _finite(inspect),
               "inspect_problem": inspect_problem}
    body = json.dumps(payload, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    head = f"/* prep report.html 3D data for {json.dumps(output_name)[1:-1].replace('*/', '* /')} */\n"
    return (head + f"(window.PREP_PARTS = window.PREP_PARTS || {{}})[{json.dumps(key)}] = {body};\n").encode("ascii")


def _finite(value):
    """`value` with NaN / infinity (Python's json reads them) as null: JSON.parse has none.
    The per-triangle NaNs of a sidecar live inside its base64 arrays, untouched."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def _write_if_changed(path: Path, data: bytes, what: str) -> None:
    # `prep report` rewrites the page of a run of hundreds of parts: files that already
    # hold these bytes are left alone (and keep their dates).
    try:
        if path.stat().st_size == len(data) and path.read_bytes() == data:
            return
    except OSError:
        pass
    write_atomically(path, [data], what=what)


def _remove_stale(assets: Path, keep: set[str]) -> None:
    """Part scripts of files no longer in the report (report-assets/ is prep's own)."""
    for p in assets.glob("*.js"):
        if p.stem not in keep and p.is_file():
            p.unlink(missing_ok=True)
