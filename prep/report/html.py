"""report.html: the batch report as one page a person reads in a browser.

In:  the report dict that `prep.jobs.batch.run_batch` writes as report.json (schema:
     prep/schema/report.schema.json), the output directory (for preview thumbnails in
     OUT/previews/<output stem>.png, where the run made them) and, when it exists, the
     speed/accuracy plot of `bench/tradeoff.py`.
Out: OUT/report.html, self-contained (thumbnails and the plot embedded as data URIs, so the
     page can be mailed or archived alone), written atomically.
Units: mm, seconds, bytes, as in report.json.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

from prep.atomic import write_atomically

# The trade-off study's plot (issue: speed/accuracy trade), shown where the checkout has it.
TRADEOFF_PLOT = Path(__file__).resolve().parent.parent / "bench" / "results" / "tradeoff_triangles.png"
PREVIEW_DIR = "previews"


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
    if not v:
        return "-"
    if v.get("skipped"):
        return "not run"
    return f"{v['errors']} / {v['warnings']}"


def render_html(report: dict, out_dir: Path) -> str:
    """The page's HTML text."""
    t = report["totals"]
    rows = []
    for p in report["parts"]:
        ok = p["status"] == "ok"
        name = html.escape(Path(p["source"]).name)
        thumb = _data_uri(preview_path(out_dir, p["output"])) if ok and p.get("output") else None
        img = f'<img src="{thumb}" alt="{name}" width="160">' if thumb else ""
        if ok:
            status = html.escape(p.get("guarantee", "ok")) + (" (cached)" if p.get("cached") else "")
            cells = [f"{p['triangles']:,}", _num(p.get("max_deviation_mm"), ".4f"),
                     _num(p.get("p99_deviation_mm"), ".4f"), _num(p.get("tolerance_mm"), "g"),
                     str(p.get("open_edges", "-")), _num(p.get("open_edge_length_mm"), ".1f"),
                     html.escape(", ".join(p.get("materials") or [])),
                     f"{p['bytes']['total']:,}" if p.get("bytes") else "-",
                     _validation(p.get("validation"))]
            error = ""
        else:
            status = "<b>FAILED</b>"
            cells = ["-"] * 9
            error = html.escape(p.get("error") or "")
        seconds = _num(p.get("seconds"), ".1f")
        rows.append("<tr class=\"{}\"><td>{}</td><td>{}</td><td>{}</td>{}<td>{}</td><td>{}</td></tr>".format(
            "ok" if ok else "failed", img, name, status, "".join(f"<td>{c}</td>" for c in cells),
            seconds, error))
    plot = _data_uri(TRADEOFF_PLOT)
    plot_html = (f'<h2>Speed and accuracy</h2><img src="{plot}" alt="triangles against measured '
                 'deviation (bench/tradeoff.py)" width="720">' if plot else "")
    settings = report.get("settings", {})
    tol = settings.get("chord_tolerance_mm")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>prep report</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; }}
table {{ border-collapse: collapse; }}
td, th {{ border: 1px solid #bbb; padding: 0.3em 0.6em; text-align: right; vertical-align: middle; }}
td:nth-child(2), td:nth-child(14) {{ text-align: left; }}
tr.failed {{ background: #fde8e8; }}
</style></head><body>
<h1>prep {html.escape(str(report.get("prep_version", "")))}: {t['ok']} of {t['files']} files converted</h1>
<p>{t['failed']} failed, {t.get('cached', 0)} unchanged since the last run (cached);
{t['triangles']:,} triangles; {t['seconds']:.1f} s; chord tolerance {html.escape(str(tol))} mm
(per-part overrides apply).</p>
<table>
<tr><th></th><th>file</th><th>status</th><th>triangles</th><th>max dev mm</th><th>p99 mm</th>
<th>tolerance mm</th><th>open edges</th><th>open mm</th><th>materials</th><th>bytes</th>
<th>validator errors / warnings</th>
<th>seconds</th><th>error</th></tr>
{chr(10).join(rows)}
</table>
{plot_html}
</body></html>
"""


def write_html(report: dict, path: Path) -> None:
    """Write report.html for `report` to `path` (thumbnails looked up beside it)."""
    path = Path(path)
    write_atomically(path, [render_html(report, path.parent).encode("utf-8")], what="HTML report")
