"""Build the three.js bundle that report.html's 3D view runs on.

In:  esbuild and three.js from the pinned npm tools under <repo>/.tools
     (prep/gltf/validator/package.json; `make` installs them) and the entry
     prep/report/three_entry.js.
Out: <repo>/.tools/report-three.js, written atomically: one minified classic script (an
     IIFE) that sets `window.PREP_THREE = {THREE, GLTFLoader, OrbitControls,
     RoomEnvironment, LineSegments2, LineSegmentsGeometry, LineMaterial}`. It opens with
     three.js's version and full MIT licence text; esbuild keeps three's own @license
     headers at its end. `prep.report.view` copies it into OUT/report-assets/ with each
     report.html.
Units: none.

Run as `python -m prep.report.bundle` (the Makefile's `.tools/report-three.js` rule does).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from prep.atomic import write_atomically
from prep.errors import PrepError
from prep.gltf.validate import TOOLS_DIR

BUNDLE = TOOLS_DIR / "report-three.js"
ENTRY = Path(__file__).resolve().with_name("three_entry.js")
# The global the entry sets; the page checks for it, and bundle_problem for its name.
GLOBAL = "PREP_THREE"
# es2020: Chromium, Firefox and Safari releases of the last four years; --legal-comments=eof
# keeps three.js's @license headers (MIT asks that its notice stays with the code).
ESBUILD_ARGS = ("--bundle", "--format=iife", "--minify", "--legal-comments=eof",
                "--target=es2020", "--log-level=warning")
MAKE_TARGET = "make .tools/report-three.js"


def bundle_problem(bundle: Path = BUNDLE) -> str | None:
    """Why `bundle` cannot serve the 3D view (one line, with the fix), or None."""
    try:
        text = Path(bundle).read_text(encoding="utf-8")
    except FileNotFoundError:
        return f"the three.js bundle {bundle} is missing (build it: {MAKE_TARGET})"
    except (OSError, UnicodeDecodeError) as err:
        return f"the three.js bundle {bundle} is unreadable ({err}; rebuild it: {MAKE_TARGET})"
    if f"window.{GLOBAL}=" not in text.replace(" ", ""):
        return f"{bundle} is not prep's three.js bundle (rebuild it: {MAKE_TARGET})"
    return None


def _three_dir(tools: Path) -> Path:
    return Path(tools) / "node_modules" / "three"


def _licence_header(tools: Path) -> bytes:
    three = _three_dir(tools)
    version = json.loads((three / "package.json").read_text(encoding="utf-8"))["version"]
    licence = (three / "LICENSE").read_text(encoding="utf-8").strip()
    # "*/" inside the licence would end the comment early; three's has none, but be sure.
    licence = licence.replace("*/", "* /")
    return (f"/*! three.js {version} (https://threejs.org), with its addons GLTFLoader, "
            f"OrbitControls, RoomEnvironment and lines/, bundled by prep (prep/report/bundle.py).\n\n"
            f"{licence}\n*/\n").encode("utf-8")


def build_bundle(tools: Path = TOOLS_DIR, out: Path = BUNDLE, *, timeout_s: float = 120.0) -> Path:
    """Bundle three.js from `tools` (an npm prefix holding esbuild and three) into `out`."""
    tools = Path(tools).resolve()
    esbuild = tools / "node_modules" / ".bin" / "esbuild"
    missing = [str(p) for p in (esbuild, _three_dir(tools) / "package.json") if not p.exists()]
    if missing:
        raise PrepError(f"cannot bundle three.js: {', '.join(missing)} missing; install the npm tools "
                        "first (make .tools/.installed)")
    # The entry lives in the source tree, outside the npm prefix: NODE_PATH tells esbuild
    # where `import 'three'` resolves.
    env = dict(os.environ, NODE_PATH=str(tools / "node_modules"))
    with tempfile.TemporaryDirectory(prefix="prep-bundle-") as tmp:
        built = Path(tmp) / "three.js"
        cmd = [str(esbuild), str(ENTRY), *ESBUILD_ARGS, f"--outfile={built}"]
        try:
            proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise PrepError(f"esbuild did not finish bundling three.js in {timeout_s:g} s") from None
        if proc.returncode != 0 or not built.is_file():
            why = (proc.stderr or proc.stdout).strip().splitlines()
            raise PrepError(f"esbuild failed (exit {proc.returncode}) bundling three.js: "
                            f"{why[0] if why else 'no message'}")
        body = built.read_bytes()
    write_atomically(Path(out), [_licence_header(tools), body], what="three.js bundle")
    problem = bundle_problem(Path(out))
    if problem:
        raise PrepError(problem)
    return Path(out)


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m prep.report.bundle", description=__doc__.splitlines()[0])
    p.add_argument("--tools", type=Path, default=TOOLS_DIR, help="npm prefix with esbuild and three")
    p.add_argument("--out", type=Path, default=BUNDLE, help="the bundle to write")
    args = p.parse_args(argv)
    try:
        out = build_bundle(args.tools, args.out)
    except PrepError as err:
        print(f"prep: error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({out.stat().st_size:,} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
