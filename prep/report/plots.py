"""This run's own trade-off, as inline SVG: triangles and seconds per file against the
measured deviation.

In:  the report's `parts` (report.json entries: `max_deviation_mm`, `tolerance_mm`,
     `triangles`, `seconds`, `cached`) and the run's chord tolerance (mm, or None).
Out: SVG text, one scatter plot per quantity (a point per converted file, the tolerance as
     a dashed line, a tooltip per point), or None when no file converted. Byte-stable for
     the same report: `prep report` rewrites the page unchanged.
Units: x in mm, linear from 0 (a file with planar faces only has deviation 0); y
     logarithmic where the values span more than a factor of 10, else linear.
"""

from __future__ import annotations

import html
import math
from pathlib import Path

WIDTH, HEIGHT = 440, 280
LEFT, RIGHT, TOP, BOTTOM = 62, 14, 14, 42
MET, OVER = "#3b6ea5", "#d7191c"  # point fill: within its tolerance / over it


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _points(parts: list) -> list[dict]:
    out = []
    for p in parts:
        if not (isinstance(p, dict) and p.get("status") == "ok"):
            continue
        dev, tris, secs = p.get("max_deviation_mm"), p.get("triangles"), p.get("seconds")
        if not (_finite(dev) and _finite(tris)):
            continue
        tol = p.get("tolerance_mm")
        out.append({"name": Path(str(p.get("source", "?"))).name, "dev": float(dev), "triangles": float(tris),
                    "seconds": float(secs) if _finite(secs) else None,
                    "tol": float(tol) if _finite(tol) else None, "cached": bool(p.get("cached"))})
    return out


def _nice_step(span: float) -> float:
    raw = span / 5
    mag = 10 ** math.floor(math.log10(raw))
    return next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)


def _fmt(v: float) -> str:
    return f"{v:,.0f}" if abs(v) >= 1000 else f"{v:g}"


class _Axis:
    """Value -> pixel along one axis, and its ticks."""

    def __init__(self, values: list[float], lo_px: float, hi_px: float, *, from_zero: bool):
        positive = [v for v in values if v > 0]
        self.log = (not from_zero and len(positive) == len(values) and values
                    and max(values) > 10 * min(values))
        if self.log:
            self.lo = 10 ** math.floor(math.log10(min(values)))
            self.hi = 10 ** math.ceil(math.log10(max(values)))
        else:
            hi = max(values) if values else 1.0
            lo = 0.0 if from_zero or min(values) >= 0 else min(values)
            hi = hi if hi > lo else lo + 1.0
            step = _nice_step(hi - lo)
            self.lo, self.hi, self.step = lo, math.ceil(hi * 1.04 / step) * step, step
        self.lo_px, self.hi_px = lo_px, hi_px

    def __call__(self, v: float) -> float:
        if self.log:
            f = (math.log10(max(v, self.lo)) - math.log10(self.lo)) / (math.log10(self.hi) - math.log10(self.lo))
        else:
            f = (v - self.lo) / (self.hi - self.lo)
        return self.lo_px + f * (self.hi_px - self.lo_px)

    def ticks(self) -> list[float]:
        if self.log:
            return [10.0 ** e for e in range(round(math.log10(self.lo)), round(math.log10(self.hi)) + 1)]
        n = round((self.hi - self.lo) / self.step)
        return [round(self.lo + i * self.step, 12) for i in range(n + 1)]


def _scatter(points: list[dict], y_key: str, y_label: str, tolerance_mm: float | None) -> str:
    pts = [p for p in points if p[y_key] is not None]
    xs = [p["dev"] for p in pts] + ([tolerance_mm] if tolerance_mm else [])
    x = _Axis(xs, LEFT, WIDTH - RIGHT, from_zero=True)
    y = _Axis([p[y_key] for p in pts], HEIGHT - BOTTOM, TOP, from_zero=False)
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" '
           f'viewBox="0 0 {WIDTH} {HEIGHT}" font-size="11" font-family="sans-serif" role="img" '
           f'aria-label="{html.escape(y_label)} against max deviation">']
    for t in x.ticks():
        px = x(t)
        out.append(f'<line x1="{px:.1f}" y1="{TOP}" x2="{px:.1f}" y2="{HEIGHT - BOTTOM}" stroke="#eceef2"/>'
                   f'<text x="{px:.1f}" y="{HEIGHT - BOTTOM + 14}" text-anchor="middle">{_fmt(t)}</text>')
    for t in y.ticks():
        py = y(t)
        out.append(f'<line x1="{LEFT}" y1="{py:.1f}" x2="{WIDTH - RIGHT}" y2="{py:.1f}" stroke="#eceef2"/>'
                   f'<text x="{LEFT - 5}" y="{py + 4:.1f}" text-anchor="end">{_fmt(t)}</text>')
    out.append(f'<rect x="{LEFT}" y="{TOP}" width="{WIDTH - LEFT - RIGHT}" height="{HEIGHT - TOP - BOTTOM}" '
               'fill="none" stroke="#9aa3b0"/>')
    if tolerance_mm:
        px = x(tolerance_mm)
        out.append(f'<line x1="{px:.1f}" y1="{TOP}" x2="{px:.1f}" y2="{HEIGHT - BOTTOM}" stroke="#d7191c" '
                   f'stroke-dasharray="4 3"><title>chord tolerance {tolerance_mm:g} mm</title></line>')
    for p in pts:
        over = p["tol"] is not None and p["dev"] > p["tol"]
        colour = OVER if over else MET
        fill = f'fill="none" stroke="{colour}" stroke-width="1.5"' if p["cached"] else f'fill="{colour}" fill-opacity="0.8"'
        tip = (f'{p["name"]}: {p["triangles"]:,.0f} triangles, '
               f'{p["seconds"]:.2f} s{" (cached)" if p["cached"] else ""}, max deviation {p["dev"]:.4g} mm'
               + (f' (tolerance {p["tol"]:g} mm)' if p["tol"] is not None else ""))
        out.append(f'<circle cx="{x(p["dev"]):.1f}" cy="{y(p[y_key]):.1f}" r="4" {fill}>'
                   f'<title>{html.escape(tip)}</title></circle>')
    out.append(f'<text x="{(LEFT + WIDTH - RIGHT) / 2:.0f}" y="{HEIGHT - 8}" text-anchor="middle">'
               'max measured deviation (mm)</text>')
    out.append(f'<text transform="translate(14 {(TOP + HEIGHT - BOTTOM) / 2:.0f}) rotate(-90)" '
               f'text-anchor="middle">{html.escape(y_label)}{" (log)" if y.log else ""}</text>')
    out.append("</svg>")
    return "".join(out)


def run_tradeoff_svgs(parts: list, tolerance_mm: float | None) -> list[str] | None:
    """[triangles plot, seconds plot] for this run, or None when no file converted."""
    points = _points(parts if isinstance(parts, list) else [])
    if not points:
        return None
    tol = float(tolerance_mm) if _finite(tolerance_mm) else None
    plots = [_scatter(points, "triangles", "triangles", tol)]
    if any(p["seconds"] is not None for p in points):
        plots.append(_scatter(points, "seconds", "seconds", tol))
    return plots
