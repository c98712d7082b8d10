"""report.html: the batch report as one page a person reads in a browser.

In:  the report dict that `prep.jobs.batch.run_batch` writes as report.json (schema:
     prep/schema/report.schema.json), the output directory (for preview thumbnails in
     OUT/previews/<output stem>.png, where the run made them, and each file's glTF and
     OUT/<stem>.inspect.json for the 3D view) and, when it exists, the speed/accuracy plot
     of `bench/tradeoff.py`.
Out: OUT/report.html, written atomically: the parts table (scrolling inside its own box),
     this run's trade-off plots (inline SVG, `prep.report.plots`), the benchmark's plot with
     its age, and a 3D view of each converted file (three.js; prep/report/viewer.js),
     whose data `prep.report.view` writes into OUT/report-assets/ and the page loads a
     part at a time, only when that part is opened; it works from file:// with no
     network. Without the three.js bundle (or with report_3d off) the page has the
     tables and plots only, and says why. Thumbnails and plots are embedded as data URIs.
Units: mm, seconds, bytes, as in report.json.
"""

from __future__ import annotations

import base64
import datetime
import html
import json
import subprocess
from pathlib import Path

from prep.atomic import write_atomically
from prep.errors import PrepError
from prep.report import plots
from prep.report.view import ViewAssets, css_gradient, page_colors, write_view_assets

REPO = Path(__file__).resolve().parents[2]
# The trade-off study's plot (issue: speed/accuracy trade), shown where the checkout has it.
TRADEOFF_PLOT = REPO / "bench" / "results" / "tradeoff_triangles.png"
PREVIEW_DIR = "previews"
_HERE = Path(__file__).resolve().parent


def preview_path(out_dir: Path, output: str) -> Path:
    """Where the preview thumbnail of the output file `output` goes."""
    return Path(out_dir) / PREVIEW_DIR / (Path(output).stem + ".png")


def _data_uri(path: Path) -> str | None:
    try:
        data = path.read_bytes()
    except OSError:
        return None
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def _num(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def _validation(v: dict | None) -> str:
    if not isinstance(v, dict) or not v:
        return "-"
    if v.get("skipped"):
        return "not run"
    return f"{v.get('errors', '-')} / {v.get('warnings', '-')}"


def _count(d: dict, key: str, fmt: str = ",") -> str:
    """A number of an entry or the totals, "-" where an older or edited report lacks it."""
    v = d.get(key)
    return format(v, fmt) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"


def render_html(report: dict, out_dir: Path, view: ViewAssets | None = None) -> str:
    """The page's HTML text. `view`: what `write_view_assets` wrote for the 3D view (None:
    no 3D view)."""
    view = view if view is not None else ViewAssets(problem="no 3D data was written with this page")
    viewer_js = _source_text("viewer.js")
    if view.bundle and viewer_js is None:
        view = ViewAssets(problem=f"{_HERE / 'viewer.js'} is missing from this install of prep")
    t = report.get("totals") or {}
    rows = []
    for i, p in enumerate(report["parts"]):
        if not isinstance(p, dict):
            rows.append(f'<tr class="malformed"><td></td><td></td><td class="name">parts[{i}]</td>'
                        f'<td colspan="12">malformed entry ({html.escape(type(p).__name__)}, not an object)'
                        '</td></tr>')
            continue
        ok = p.get("status") == "ok"
        name = html.escape(Path(str(p.get("source", "?"))).name)
        thumb = _data_uri(preview_path(out_dir, p["output"])) if ok and p.get("output") else None
        img = f'<img src="{thumb}" alt="{name}" width="160">' if thumb else ""
        if ok:
            status = html.escape(p.get("guarantee", "ok")) + (" (cached)" if p.get("cached") else "")
            cells = [_count(p, "triangles"), _num(p.get("max_deviation_mm"), ".4f"),
                     _num(p.get("p99_deviation_mm"), ".4f"), _num(p.get("tolerance_mm"), "g"),
                     str(p.get("open_edges", "-")), _num(p.get("open_edge_length_mm"), ".1f"),
                     html.escape(", ".join(p.get("materials") or [])),
                     _count(p["bytes"], "total") if isinstance(p.get("bytes"), dict) else "-",
                     _validation(p.get("validation"))]
            error = ""
        else:
            status = "<b>SKIPPED</b>" if p.get("status") == "skipped" else "<b>FAILED</b>"
            cells = ["-"] * 9
            error = html.escape(p.get("error") or "")
        seconds = _num(p.get("seconds"), ".1f")
        rows.append("<tr class=\"{}\"><td>{}</td><td>{}</td><td class=\"name\">{}</td><td>{}</td>{}<td>{}</td>"
                    "<td class=\"error\">{}</td></tr>".format(
                        "ok" if ok else "failed", _view_cell(i, view), img, name, status,
                        "".join(f"<td>{c}</td>" for c in cells), seconds, error))
    settings = report.get("settings") if isinstance(report.get("settings"), dict) else {}
    tol = settings.get("chord_tolerance_mm")
    css = _source_text("page.css") or ""  # unstyled rather than no page
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>prep report</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<link rel="icon" href="data:,">
<style>
{css}</style></head><body>
<header>
<h1>prep {html.escape(str(report.get("prep_version", "")))}: {_count(t, "ok")} of {_count(t, "files")} files converted</h1>
<p>{_count(t, "failed")} failed ({t.get('skipped', 0)} skipped), {t.get('cached', 0)} unchanged since the last run
(cached); {_count(t, "triangles")} triangles; {_count(t, "seconds", ".1f")} s; chord tolerance {html.escape(str(tol))} mm
(per-part overrides apply).</p>
</header>
{_view_section(view)}
<section>
<h2>Parts</h2>
<div class="table-box">
<table>
<thead><tr><th>3D</th><th></th><th>file</th><th>status</th><th>triangles</th><th>max dev mm</th><th>p99 mm</th>
<th>tolerance mm</th><th>open edges</th><th>open mm</th><th>materials</th><th>bytes</th>
<th>validator errors / warnings</th>
<th>seconds</th><th>error</th></tr></thead>
<tbody>
{chr(10).join(rows)}
</tbody>
</table>
</div>
</section>
{_tradeoff_section(report, tol)}
<footer></footer>
{_view_scripts(report, view, viewer_js)}
</body></html>
"""


def _view_cell(i: int, view: ViewAssets) -> str:
    if i in view.parts:
        key = html.escape(view.parts[i][0], quote=True)
        return f'<button type="button" class="view" data-part="{key}" title="open in the 3D view">3D</button>'
    why = view.missing.get(i) or view.problem or "no 3D view"
    return f'<span title="{html.escape(why, quote=True)}">-</span>'


def _swatch(key: str) -> str:
    r, g, b = page_colors()[key]
    return f'<span class="swatch" style="background: rgb({r}, {g}, {b})"></span>'


def _view_section(view: ViewAssets) -> str:
    if not view.bundle:
        return (f'<section id="view" class="off"><p class="note">3D view unavailable: '
                f'{html.escape(view.problem or "unknown reason")}. The tables and plots below are '
                'complete.</p></section>')
    return f"""<section id="view" aria-label="3D view">
<div id="view-box"><canvas id="view-canvas"></canvas>
<div id="view-hint">Open a file with its 3D button in the parts table. Drag to orbit, scroll to
zoom, right-drag to pan.</div></div>
<aside id="view-panel">
<h3 id="view-title">no part open</h3>
<p id="view-status" role="status"></p>
<fieldset><legend>Shading</legend>
<label><input type="radio" name="view-overlay" value="materials" checked> materials as written</label><br>
<label><input type="radio" name="view-overlay" value="plain"> plain (no materials)</label><br>
<label><input type="radio" name="view-overlay" value="deviation"> measured deviation</label>
</fieldset>
<div id="view-legend" hidden>
<div class="bar" style="background: {css_gradient()}"></div>
<div class="ticks"><span id="legend-lo">0 mm</span><span id="legend-mid"></span><span id="legend-hi"></span></div>
<div>{_swatch("over_tolerance")}over the tolerance &nbsp; {_swatch("unmeasured")}not measured</div>
</div>
<fieldset><legend>Edges</legend>
<label><input type="checkbox" id="view-edges" checked> drawn on top</label><br>
{_swatch("open_edge")}<span id="legend-open">open edges</span><br>
{_swatch("non_manifold_edge")}<span id="legend-nm">non-manifold edges</span>
</fieldset>
<fieldset><legend>Level of detail</legend>
<select id="view-lod"><option value="0">full resolution</option></select>
</fieldset>
<p><button type="button" id="view-worst">Show worst triangle</button>
<button type="button" id="view-reset">Reset view</button></p>
<p id="view-note" class="note"></p>
<fieldset><legend>Nodes (uncheck to hide)</legend><div id="view-tree"></div></fieldset>
</aside>
</section>"""


def _source_text(name: str) -> str | None:
    """A file of the page's own (prep/report/), or None where the install lacks it."""
    try:
        return (_HERE / name).read_text(encoding="utf-8")
    except OSError:
        return None


def _view_scripts(report: dict, view: ViewAssets, js: str | None) -> str:
    """The view's data block and viewer.js; none without a bundle."""
    if not view.bundle:
        return ""
    settings = report.get("settings") if isinstance(report.get("settings"), dict) else {}
    parts = {}
    for i, (key, script) in sorted(view.parts.items()):
        p = report["parts"][i]
        meshes = [{"name": m.get("name"), "tolerance_mm": m.get("tolerance_mm"),
                   "max_deviation_mm": m.get("max_deviation_mm")}
                  for m in p.get("meshes") or [] if isinstance(m, dict)]
        parts[key] = {"name": Path(str(p.get("source", key))).name, "script": script, "meshes": meshes}
    data = {"bundle": view.bundle, "problem": view.problem, "colors": page_colors(),
            "up_axis": settings.get("up_axis", "z"), "parts": parts}
    # "</" would end the script element early; "<\/" is the same string to JSON.
    text = json.dumps(data, ensure_ascii=False, sort_keys=True, allow_nan=False).replace("</", "<\\/")
    assert js is not None
    assert "</script" not in js.lower(), "viewer.js must not close its own script element"
    return (f'<script type="application/json" id="prep-view-data">{text}</script>\n'
            f"<script>\n{js}</script>")


def _tradeoff_section(report: dict, tolerance_mm) -> str:
    svgs = plots.run_tradeoff_svgs(report.get("parts"), tolerance_mm)
    captions = ("This run: triangles per file against its max measured deviation.",
                "This run: seconds per file against its max measured deviation.")
    figures = [f"<figure>{svg}<figcaption>{caption} Red: over its tolerance; hollow: cached "
               "(seconds of the cache check, not a conversion).</figcaption></figure>"
               for svg, caption in zip(svgs or [], captions)]
    bench = _bench_figure()
    if bench:
        figures.append(bench)
    if not figures:
        return ""
    return '<section><h2>Speed and accuracy</h2><div class="plots">' + "".join(figures) + "</div></section>"


def _bench_figure() -> str:
    """The benchmark's plot (bench/tradeoff.py) where the checkout has one, with its age."""
    plot = _data_uri(TRADEOFF_PLOT)
    if not plot:
        return ""
    made, how = _made_at(TRADEOFF_PLOT)
    # The age in days is filled in by the reader's browser: written here it would change the
    # page with the clock (`prep report` rewrites the same bytes); the date stands without it.
    return (f'<figure><img src="{plot}" alt="triangles against measured deviation (bench/tradeoff.py)" '
            'width="440"><figcaption>The benchmark, not this run: bench/tradeoff.py on the sample '
            f'parts, prep against cascadio over five tolerances; {how} {made:%Y-%m-%d}'
            f'<span class="age" data-made="{int(made.timestamp())}"></span>.</figcaption></figure>'
            "<script>for (const e of document.querySelectorAll('.age[data-made]')) {"
            " const d = Math.floor((Date.now() / 1000 - Number(e.dataset.made)) / 86400);"
            " e.textContent = d >= 0 ? `, ${d} days ago` : ''; }</script>")


def _made_at(path: Path) -> tuple[datetime.datetime, str]:
    """When the plot was made: its last commit where git knows it and it is unchanged since,
    else the file's date (a fresh clone dates every file at the clone)."""
    try:
        git = ["git", "-C", str(REPO)]
        changed = subprocess.run(git + ["status", "--porcelain", "--", str(path)],
                                 capture_output=True, text=True, timeout=5)
        log = subprocess.run(git + ["log", "-1", "--format=%ct", "--", str(path)],
                             capture_output=True, text=True, timeout=5)
        if changed.returncode == 0 and not changed.stdout.strip() and log.returncode == 0 and log.stdout.strip():
            return datetime.datetime.fromtimestamp(int(log.stdout.strip()), datetime.timezone.utc), "committed"
    except (OSError, ValueError, subprocess.SubprocessError):
        pass
    return datetime.datetime.fromtimestamp(path.stat().st_mtime, datetime.timezone.utc), "file dated"


def write_html(report: dict, path: Path) -> None:
    """Write report.html for `report` to `path`, and the 3D view's files beside it
    (OUT/report-assets/); thumbnails and glTF files are looked up beside it too. A 3D view
    whose files cannot be written leaves the page without one, saying why."""
    path = Path(path)
    try:
        view = write_view_assets(report, path.parent)
    except (PrepError, OSError) as err:
        view = ViewAssets(problem=f"its files in {path.parent / 'report-assets'} were not written ({err})")
    write_atomically(path, [render_html(report, path.parent, view).encode("utf-8")], what="HTML report")
