"""The summary table a run prints: one row per input file, a total, and notes.

In:  a report dict (report.json's content: `totals`, `parts` and a merged `scene`); an entry or total that
     lacks a key (an older or hand-edited report) shows "-" there.
Out: the table as text, then one `note:` line per thing the table cannot show.
Units: mm for deviations and open lengths, seconds.
"""

from __future__ import annotations

from pathlib import Path


def summary_table(report: dict) -> str:
    rows = [("file", "status", "triangles", "max dev mm", "p99 mm", "open edges", "open mm",
             "seconds")]
    for p in report["parts"]:
        ok = p.get("status") == "ok"
        rows.append((
            Path(str(p.get("source", "?"))).name,
            (str(p.get("guarantee", "ok")) + (" (cached)" if p.get("cached") else "")) if ok
            else "SKIPPED" if p.get("status") == "skipped" else "FAILED",
            _cell(p, "triangles", ",", ok),
            _cell(p, "max_deviation_mm", ".4f", ok),
            _cell(p, "p99_deviation_mm", ".4f", ok),
            _cell(p, "open_edges", "", ok),
            _cell(p, "open_edge_length_mm", ".1f", ok),
            _cell(p, "seconds", ".1f"),
        ))
    t = report.get("totals") or {}
    cached = f", {t['cached']} cached" if t.get("cached") else ""
    skipped = f", {t['skipped']} skipped" if t.get("skipped") else ""
    rows.append(("total", f"{t.get('ok', '-')} ok, {t.get('failed', '-')} failed{skipped}{cached}",
                 _cell(t, "triangles", ","), "", "", "", "", _cell(t, "seconds", ".1f")))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
             for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    lines.insert(len(lines) - 1, "-" * len(lines[0]))
    return "\n".join(lines + _notes(report))


def _cell(d: dict, key: str, fmt: str, shown: bool = True) -> str:
    v = d.get(key)
    if not shown or isinstance(v, bool) or not isinstance(v, (int, float)):
        return "-"
    return format(v, fmt)


def _stage_line(stage: dict) -> str:
    """What the scene stage did, in one line."""
    parts = [f"scene stage (hidden removal {stage.get('hidden_removal')})",
             f"triangles drawn {stage.get('triangles_drawn_before', 0):,} -> {stage.get('triangles_drawn_after', 0):,}"]
    for key, words in (("placements_removed", "placements removed"), ("faces_removed", "faces removed"),
                       ("instanced_parts", "parts instanced"), ("tiny_parts", "tiny parts")):
        if stage.get(key):
            parts.append(f"{stage[key]} {words}")
    return ", ".join(parts)


def _notes(report: dict) -> list[str]:
    """One line per thing the table cannot show: a bound that stopped sewing, an atlas
    that fell back to surface UVs, a mesher message (refinement stopped, faces unmeshed,
    a mesh over an untrimmed region)."""
    out = []
    skipped = set()
    for p in report["parts"]:
        if p.get("status") != "ok":
            continue
        name = Path(str(p.get("source", "?"))).name
        v = p.get("validation") or {}
        if v.get("skipped"):
            skipped.add(v["skipped"])
        elif v.get("errors") or v.get("warnings"):
            out.append(f"note: {name}: glTF-Validator: {v.get('errors')} errors, {v.get('warnings')} warnings "
                       f"({', '.join(v.get('codes') or [])})")
        if p.get("preview_error"):
            out.append(f"note: {name}: no preview: {p['preview_error']}")
        partial = p.get("partial") or {}
        if partial:
            first = (partial.get("messages") or ["-"])[0]
            out.append(f"note: {name}: partial file, converted (allow_partial): {partial.get('lost')} "
                       f"entities lost; first: {first}")
        meshes = p.get("meshes") or []
        for m in meshes:
            who = f"{name} / {m.get('name')}" if len(meshes) > 1 else name
            healing, uv = m.get("healing") or {}, m.get("uv") or {}
            if healing.get("sew_bound_hit"):
                out.append(f"note: {who}: not sewn: {healing.get('sew_skipped')}")
            if uv.get("fallback"):
                out.append(f"note: {who}: surface UVs instead of an atlas: {uv.get('fallback_reason')}")
            if m.get("message"):
                out.append(f"note: {who}: {m['message']}")
        stage = p.get("scene") or {}
        if stage:
            out.append(f"note: {name}: {_stage_line(stage)}")
    merged = report.get("scene")
    if isinstance(merged, dict):
        if merged.get("status") == "ok":
            stage = merged.get("scene") or {}
            what = f"; {_stage_line(stage)}" if stage else ""
            cached = " (cached)" if merged.get("cached") else ""
            out.append(f"note: merged scene {Path(str(merged.get('output'))).name}{cached}: "
                       f"{len(merged.get('sources') or [])} files, {merged.get('triangles', 0):,} triangles{what}")
        else:
            out.append(f"note: merged scene FAILED: {merged.get('error')}")
    out.extend(f"note: not validated: {why}" for why in sorted(skipped))
    out.extend(f"note: {why}" for why in report.get("write_errors") or [])
    return out
