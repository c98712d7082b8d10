"""report.html's 3D view, looked into as a person would: opened from file:// in headless
Chromium, a part opened, the deviation overlay switched on, judged from the pixels.

In:  sample_cad/body_panel.step (an open B-spline shell: 64 open edges, its worst triangle
     at 0.94 of the tolerance) and sample_cad/rim.step (a closed solid) through prep's real
     CLI, `prep batch --tolerance 0.5` (report.json, the GLBs and their .inspect.json
     sidecars, report.html and OUT/report-assets/); the page driven by
     tests/viewer/report_page.mjs (Node + playwright-core + Debian's /usr/bin/chromium),
     every request routed and refused unless it is file://.
Out: assertions on canvas screenshots (sRGB 0..255): the part is drawn (share of pixels
     that are not the view's background), the materials are the file's and the plain mode
     has none, the deviation colours are the page's colour map, the pixel at the projected
     worst triangle (report.json's worst_deviation_at_mm) is the map's colour for that
     deviation and the hottest in view, open-edge magenta on the open panel and none on the
     closed rim; no console errors, no network, parts' data loaded only when opened; the
     page fits 1400 px. Without a browser: the page without the bundle says why, malformed
     entries do not break it, `prep report --open` hands the page to the browser.

Skips when node or chromium ($PREP_CHROMIUM, default /usr/bin/chromium) is missing; a
missing three.js bundle is built (prep.report.bundle) from the pinned npm tools, installed
first into .tools (as the validator's) when esbuild is not there.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, SAMPLES, read_report

from prep.errors import PrepError
from prep.gltf import validate
from prep.report import bundle as bundle_mod
from prep.report import view as view_mod

DRIVER = REPO / "tests" / "viewer" / "report_page.mjs"
CHROMIUM = Path(os.environ.get("PREP_CHROMIUM", "/usr/bin/chromium"))
WIDTH, HEIGHT = 1400, 1000  # the window: the issue asks for a page readable at 1400 px
TOLERANCE = "0.5"
# SwiftShader writes the flat colours exactly; 8-bit sRGB <-> linear float round trips move
# a channel by at most 1. Four levels also absorb the blend at a triangle's own edges.
COLOUR_TOL = 4
# Pixels this close to the magenta of open edges count as edge pixels; the nearest other
# colour the view draws (viridis, the greys, the background) is over 100 away in a channel.
EDGE_TOL = 40


# --------------------------------------------------------------------------- the run and the page


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """`prep batch body_panel.step rim.step --tolerance 0.5` with the three.js bundle in place."""
    if bundle_mod.bundle_problem():
        try:
            if not (REPO / ".tools" / "node_modules" / ".bin" / "esbuild").exists():
                validate.install_validator()  # the same pinned npm install, esbuild and three in it
            bundle_mod.build_bundle()
        except PrepError as e:
            pytest.fail(f"{e}\nBuild it by hand, from {REPO}: {bundle_mod.MAKE_TARGET}")
    from prep.cli import main

    src = tmp_path_factory.mktemp("view_src")
    for name in ("body_panel.step", "rim.step"):
        shutil.copy(SAMPLES / name, src / name)
    out = tmp_path_factory.mktemp("view_out")
    code = main(["batch", str(src), "-o", str(out), "--tolerance", TOLERANCE, "-q"])
    assert code == 0, read_report(out)
    report = read_report(out)
    parts = {Path(p["source"]).stem: p for p in report["parts"]}
    return {"out": out, "report": report, "parts": parts}


def _worst(part: dict) -> tuple[list[float], float]:
    """(worst_deviation_at_mm, deviation / tolerance) of the part's one mesh."""
    (mesh,) = part["meshes"]
    return mesh["worst_deviation_at_mm"], mesh["max_deviation_mm"] / mesh["tolerance_mm"]


@pytest.fixture(scope="module")
def page(run, tmp_path_factory):
    """Drive report.html once through every step; {"report": driver JSON, "shots": name -> image}."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not on PATH; the report view test drives Chromium from Node.js")
    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"{CHROMIUM} not found; the report view test needs Debian's chromium "
                    "(apt-get install chromium; make test installs it)")
    if not (REPO / ".tools" / "node_modules" / "playwright-core" / "package.json").is_file():
        pytest.skip("playwright-core is not installed in .tools (make .tools/.installed)")
    worst_panel, _ = _worst(run["parts"]["body_panel"])
    steps = [
        {"layout": True},
        {"click": "body_panel"}, {"shot": "panel_materials"},
        {"overlay": "plain"}, {"shot": "panel_plain"},
        {"overlay": "deviation"}, {"shot": "panel_deviation"},
        {"worst": True}, {"project": worst_panel}, {"shot": "panel_worst"},
        {"open": "rim"}, {"shot": "rim_deviation"},
        {"layout": True},
    ]
    work = tmp_path_factory.mktemp("view_page")
    (work / "steps.json").write_text(json.dumps(steps), encoding="utf-8")
    cmd = [node, str(DRIVER), str(run["out"] / "report.html"), "--steps", str(work / "steps.json"),
           "--out", str(work), "--width", str(WIDTH), "--height", str(HEIGHT), "--timeout", "90",
           "--tools", str(REPO / ".tools"), "--chromium", str(CHROMIUM)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    try:
        rep = json.loads(proc.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        pytest.fail(f"driver printed no JSON (exit {proc.returncode}): {proc.stderr[-2000:]}")
    if not rep.get("ok"):
        pytest.fail(f"driver failed: {rep.get('error')}\npage errors: {rep.get('page_errors')}\n"
                    f"console: {rep.get('console')}")
    from prep.materials.textures import decode_png

    shots = {}
    for s in rep["steps"]:
        if "shot" in s["action"]:
            img = decode_png(Path(s["result"]).read_bytes())
            shots[s["action"]["shot"]] = np.rint(img[..., :3] * 255).astype(np.int32)
    results = {next(iter(s["action"])): s.get("result") for s in rep["steps"]}
    layouts = [s["result"] for s in rep["steps"] if "layout" in s["action"]]
    return {"report": rep, "shots": shots, "results": results, "layouts": layouts}


# --------------------------------------------------------------------------- pixels


BACKGROUND = np.array(view_mod.COLORS["background"])
MAGENTA = np.array(view_mod.COLORS["open_edge"])
# The map densely sampled: a pixel's place on it is the nearest sample's.
MAP_T = np.linspace(0.0, 1.0, 1001)
MAP_RGB = np.array([view_mod.deviation_rgb(t) for t in MAP_T])


def foreground(img: np.ndarray) -> np.ndarray:
    return np.abs(img - BACKGROUND).max(axis=-1) > COLOUR_TOL


def map_place(pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(place on the map 0..1, max-channel distance to it) of (n, 3) pixels."""
    colours, inverse = np.unique(pixels, axis=0, return_inverse=True)  # flat triangles: few
    d = np.abs(colours[:, None, :] - MAP_RGB[None, :, :]).max(axis=-1)
    i = d.argmin(axis=1)
    inverse = inverse.reshape(-1)
    return MAP_T[i][inverse], d[np.arange(len(i)), i][inverse]


def edge_pixels(img: np.ndarray) -> int:
    return int((np.abs(img - MAGENTA).max(axis=-1) <= EDGE_TOL).sum())


# --------------------------------------------------------------------------- tests: the run


def test_run_wrote_view_data(run):
    """What the view is built from is there, and the two parts differ as the test needs."""
    out, parts = run["out"], run["parts"]
    assets = out / view_mod.ASSETS_DIR
    assert (assets / "lib" / "three.js").is_file()
    assert sorted(p.name for p in assets.glob("*.js")) == ["body_panel.js", "rim.js"]
    assert (out / "body_panel.inspect.json").is_file() and (out / "rim.inspect.json").is_file()
    assert parts["body_panel"]["open_edges"] > 0 and parts["rim"]["open_edges"] == 0
    _, rel = _worst(parts["body_panel"])
    # The worst triangle is in the top tenth of the map: "top end" is a fact of the run.
    assert 0.9 <= rel <= 1.0, rel


def test_bundle_keeps_three_licence(run):
    text = (run["out"] / view_mod.BUNDLE_REL).read_text(encoding="utf-8")
    assert text.startswith("/*! three.js ") and "The MIT License" in text[:2000]
    assert "@license" in text and "window.PREP_THREE" in text.replace(" ", "")


# --------------------------------------------------------------------------- tests: the browser


def test_no_console_errors_and_no_network(page):
    rep = page["report"]
    assert not rep["page_errors"], rep["page_errors"]
    assert not [c for c in rep["console"] if c["type"] == "error"], rep["console"]
    assert not rep["blocked"], rep["blocked"]
    assert rep["requests"] and all(u.startswith(("file:", "data:")) for u in rep["requests"]), rep["requests"]


def test_parts_load_when_opened(page):
    """Nothing of the 3D view is loaded with the page; each part's data when it is opened."""
    before = page["layouts"][0]
    assert not [u for u in before["requests"] if "/report-assets/" in u], before["requests"]
    loaded = [u.rsplit("/", 1)[-1] for u in page["layouts"][-1]["requests"] if "/report-assets/" in u]
    assert sorted(loaded) == ["body_panel.js", "rim.js", "three.js"], loaded


def test_readable_at_1400_px(page):
    """No sideways scrolling at 1400 px; the parts table scrolls inside its own box."""
    lay = page["layouts"][0]
    assert lay["page_width"] <= WIDTH, lay
    assert lay["table_box"]["height"] <= 0.6 * HEIGHT + 1, lay
    assert lay["canvas"]["width"] >= 800 and lay["canvas"]["height"] >= 400, lay


def test_part_is_drawn(page):
    img = page["shots"]["panel_materials"]
    share = foreground(img).mean()
    assert share > 0.05, f"panel covers {share:.3f} of the view"


def test_materials_as_written_and_plain(page):
    """Materials: the panel's red metallic paint; plain: the same part grey, no materials."""
    mat, plain = page["shots"]["panel_materials"], page["shots"]["panel_plain"]
    m = mat[foreground(mat) & (np.abs(mat - MAGENTA).max(axis=-1) > EDGE_TOL)].mean(axis=0)
    p = plain[foreground(plain) & (np.abs(plain - MAGENTA).max(axis=-1) > EDGE_TOL)].mean(axis=0)
    assert m[0] > m[1] + 40 and m[0] > m[2] + 40, f"paint is not red: mean {m}"
    assert np.ptp(p) < 12, f"plain shading is not grey: mean {p}"


def test_deviation_colours_are_the_map(page):
    img = page["shots"]["panel_deviation"]
    fg = foreground(img) & (np.abs(img - MAGENTA).max(axis=-1) > EDGE_TOL)
    _, dist = map_place(img[fg])
    # Triangle borders blend two colours of the map (or a colour with the background).
    assert (dist <= COLOUR_TOL).mean() > 0.8, f"only {(dist <= COLOUR_TOL).mean():.2f} of the part is map-coloured"


def test_worst_triangle_shows_the_top_of_the_map(page, run):
    """At the projected worst point: the map's colour for the worst deviation, which is
    the hottest colour in view."""
    _, rel = _worst(run["parts"]["body_panel"])
    assert page["results"]["worst"]["visible"], page["results"]["worst"]
    img = page["shots"]["panel_worst"]
    x, y = (int(round(v)) for v in page["results"]["project"])
    h, w, _ = img.shape
    assert 3 <= x < w - 3 and 3 <= y < h - 3, f"worst point projects to ({x}, {y}) outside {w}x{h}"
    window = img[y - 3:y + 4, x - 3:x + 4].reshape(-1, 3)
    want = np.array(view_mod.deviation_rgb(rel))
    err = np.abs(window - want).max(axis=1)
    assert err.min() <= COLOUR_TOL, f"near ({x}, {y}): {window[err.argmin()]}, want {want} (worst/tol {rel:.3f})"
    place, dist = map_place(img[foreground(img)])
    hottest = place[dist <= COLOUR_TOL].max()
    assert hottest <= rel + 0.01, f"a hotter colour ({hottest:.3f}) than the worst triangle's ({rel:.3f})"


def test_open_edges_on_the_open_part_only(page):
    assert edge_pixels(page["shots"]["panel_deviation"]) > 500
    assert edge_pixels(page["shots"]["panel_materials"]) > 500
    assert edge_pixels(page["shots"]["rim_deviation"]) == 0
    assert foreground(page["shots"]["rim_deviation"]).mean() > 0.05  # the rim itself is there


# --------------------------------------------------------------------------- tests: no browser


def test_page_without_bundle_says_why(tmp_path, monkeypatch):
    """No bundle: tables only, one sentence why, no report-assets and no viewer."""
    from prep.report.html import write_html

    monkeypatch.setattr(view_mod, "BUNDLE", tmp_path / "missing-three.js")
    report = {"prep_version": "x", "settings": {"chord_tolerance_mm": 0.5},
              "totals": {"files": 1, "ok": 1, "failed": 0, "triangles": 2, "seconds": 0.1},
              "parts": [{"source": "a.step", "status": "ok", "output": str(tmp_path / "a.glb"),
                         "triangles": 2, "max_deviation_mm": 0.1, "seconds": 0.1, "meshes": []}]}
    write_html(report, tmp_path / "report.html")
    page = (tmp_path / "report.html").read_text(encoding="utf-8")
    assert "3D view unavailable: the three.js bundle" in page and "is missing" in page
    assert "prep-view-data" not in page and "report-assets/" not in page
    assert not (tmp_path / view_mod.ASSETS_DIR).exists()
    assert page.count('<tr class="ok">') == 1


def test_malformed_entries_do_not_break_the_page(tmp_path):
    from prep.report.html import write_html

    report = {"totals": {}, "settings": None,
              "parts": ["not an entry", {"source": "b.step", "status": "ok"},
                        {"source": "c.step", "status": "failed", "error": "broken"}]}
    write_html(report, tmp_path / "report.html")
    page = (tmp_path / "report.html").read_text(encoding="utf-8")
    assert "parts[0]" in page and "malformed entry" in page
    assert "b.step" in page and "c.step" in page and "broken" in page


def test_prep_report_open(run, monkeypatch, capsys):
    """`prep report OUT --open` rewrites the page (data files left as they were) and hands
    its file:// URL to the browser."""
    import webbrowser

    from prep.cli import main

    asset = run["out"] / view_mod.ASSETS_DIR / "rim.js"
    before = asset.stat().st_mtime_ns
    opened = []
    monkeypatch.setattr(webbrowser, "open", lambda url, *a, **k: opened.append(url) or True)
    assert main(["report", str(run["out"]), "--open", "-q"]) == 0
    assert opened == [(run["out"] / "report.html").resolve().as_uri()]
    assert asset.stat().st_mtime_ns == before
