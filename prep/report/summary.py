"""The summary table a run prints: one row per input file, a total, and notes.

In:  a report dict (report.json's content: `totals` and `parts`).
Out: the table as text, then one `note:` line per thing the table cannot show.
Units: mm for deviations and open lengths, seconds.
"""

from __future__ import annotations

from pathlib import Path


def summary_table(report: dict) -> str:
    rows = [("file", "status", "triangles", "max dev mm", "p99 mm", "open edges", "open mm",
             "seconds")]
    for p in report["parts"]:
        ok = p["status"] == "ok"
        rows.append((
            Path(p["source"]).name,
            (p.get("guarantee", "ok") + (" (cached)" if p.get("cached") else "")) if ok else "FAILED",
            f"{p['triangles']:,}" if ok else "-",
            f"{p['max_deviation_mm']:.4f}" if ok else "-",
            f"{p['p99_deviation_mm']:.4f}" if ok else "-",
            str(p["open_edges"]) if ok else "-",
            f"{p['open_edge_length_mm']:.1f}" if ok else "-",
            f"{p['seconds']:.1f}" if p.get("seconds") is not None else "-",
        ))
    t = report["totals"]
    cached = f", {t['cached']} cached" if t.get("cached") else ""
    rows.append(("total", f"{t['ok']} ok, {t['failed']} failed{cached}", f"{t['triangles']:,}", "", "", "", "",
                 f"{t['seconds']:.1f}"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
             for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    lines.insert(len(lines) - 1, "-" * len(lines[0]))
    return "\n".join(lines + _notes(report))


def _notes(report: dict) -> list[str]:
    """One line per thing the table cannot show: a bound that stopped sewing, an atlas
    that fell back to surface UVs, a mesher message (refinement stopped, faces unmeshed,
    a mesh over an untrimmed region)."""
    out = []
    skipped = set()
    for p in report["parts"]:
        if p["status"] != "ok":
            continue
        name = Path(p["source"]).name
        v = p.get("validation") or {}
        if v.get("skipped"):
            skipped.add(v["skipped"])
        elif v.get("errors") or v.get("warnings"):
            out.append(f"note: {name}: glTF-Validator: {v['errors']} errors, {v['warnings']} warnings "
                       f"({', '.join(v['codes'])})")
        if p.get("preview_error"):
            out.append(f"note: {name}: no preview: {p['preview_error']}")
        for m in p["meshes"]:
            who = f"{name} / {m['name']}" if len(p["meshes"]) > 1 else name
            if m["healing"]["sew_bound_hit"]:
                out.append(f"note: {who}: not sewn: {m['healing']['sew_skipped']}")
            if m["uv"]["fallback"]:
                out.append(f"note: {who}: surface UVs instead of an atlas: {m['uv']['fallback_reason']}")
            if m["message"]:
                out.append(f"note: {who}: {m['message']}")
    out.extend(f"note: not validated: {why}" for why in sorted(skipped))
    return out
