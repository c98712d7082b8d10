"""`prep preview` and `prep view`: the renderer's subcommands, registered into prep's CLI.

In:  argparse subparsers (`register`), then parsed arguments (the handlers).
Out: PNG files (preview) or a window (view); exit code 0, or 2 with one line
     `prep: error: FILE: problem` on stderr for bad input (missing, corrupt, inconsistent or
     non-glTF file, bad --size / --turntable / --env, a size over what the OpenGL context can
     render), as prep.errors documents.
"""

from __future__ import annotations

import argparse
import re
import sys

from prep.cli_parser import Parser
from prep.errors import EXIT_OK, EXIT_USAGE, PrepError


def parse_size(text: str) -> tuple[int, int]:
    """'WxH' -> (w, h), each at least 1 pixel. The upper limit is the OpenGL context's
    (`prep.render.renderer.max_image_side`), checked when the renderer starts."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text or "")
    if not m:
        raise argparse.ArgumentTypeError(f"--size must be WxH in pixels, e.g. 1280x1024, got {text!r}")
    w, h = int(m.group(1)), int(m.group(2))
    if not (w >= 1 and h >= 1):
        raise argparse.ArgumentTypeError(f"--size {w}x{h}: each side must be at least 1 pixel")
    return w, h


def _turns(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--turntable must be a whole number of views, got {text!r}") from None
    if not 1 <= n <= 3600:
        raise argparse.ArgumentTypeError(f"--turntable must be 1..3600 views, got {n}")
    return n


def _millimetres(low: float, open_low: bool):
    """An argparse type: a finite number of mm, > low (open_low) or >= low."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number of mm, got {text!r}") from None
        if not (v == v and abs(v) != float("inf") and (v > low if open_low else v >= low)):
            raise argparse.ArgumentTypeError(f"must be {'>' if open_low else '>='} {low:g} mm, got {text!r}")
        return v
    return parse


def register(subparsers) -> None:
    """Add `preview` and `view` to prep's subparsers; each sets `func` to its handler, which
    takes the parsed args and returns an exit code."""
    p = subparsers.add_parser("preview", help="render a glTF file to PNG, headless")
    p.add_argument("file", metavar="FILE.glb", help="glTF 2.0 file (.glb or .gltf)")
    p.add_argument("-o", "--output", required=True, metavar="PICTURE.png",
                   help="output PNG; a turntable writes PICTURE_000.png, PICTURE_001.png, ...")
    _common(p, default_size=(1280, 1024))
    p.add_argument("--turntable", type=_turns, default=0, metavar="N",
                   help="N views around the up axis, 360/N degrees apart")
    p.add_argument("--samples", type=int, default=4, choices=(0, 2, 4, 8), help="MSAA samples (default 4)")
    p.add_argument("--exposure", type=float, default=1.0, help="linear exposure before the tone map")
    p.add_argument("--alpha", action="store_true", help="transparent background (RGBA PNG)")
    p.add_argument("--stereo", action="store_true",
                   help="both eyes side by side in one picture of twice the width (off-axis frusta)")
    p.add_argument("--ipd", type=_millimetres(0.0, False), default=64.0, metavar="MM",
                   help="stereo: interpupillary distance, mm (default 64)")
    p.add_argument("--convergence", type=_millimetres(0.0, True), default=None, metavar="MM",
                   help="stereo: distance of the zero-parallax plane, mm (default: the scene centre's)")
    p.set_defaults(func=run_preview)

    v = subparsers.add_parser("view", help="show a glTF file in an interactive window (needs glfw and a display)")
    v.add_argument("file", metavar="FILE.glb", help="glTF 2.0 file (.glb or .gltf)")
    _common(v, default_size=(1280, 1024))
    v.set_defaults(func=run_view)


def _common(p, default_size) -> None:
    p.add_argument("--size", type=parse_size, default=default_size, metavar="WxH",
                   help=f"image size in pixels (default {default_size[0]}x{default_size[1]})")
    p.add_argument("--env", metavar="IMAGE",
                   help="environment: one equirectangular image, six face images px,nx,py,ny,pz,nz "
                        "(comma-separated, or a directory); default: a procedural studio")
    p.add_argument("--up", choices=("x", "y", "z"), default="y",
                   help="the scene's up axis (default y: glTF's, which prep writes; z for Z-up files)")


def run_preview(args) -> int:
    from prep.render.api import preview_file

    try:
        written = preview_file(args.file, args.output, args.size, turntable=args.turntable, env=args.env,
                               up=args.up, samples=args.samples, exposure=args.exposure, alpha=args.alpha,
                               stereo=args.stereo, ipd_mm=args.ipd, convergence_mm=args.convergence)
    except PrepError as err:
        print(f"prep: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    for path in written:
        print(path)
    return EXIT_OK


def run_view(args) -> int:
    from prep.render.window import view

    try:
        view(args.file, args.size, up=args.up, env=args.env)
    except PrepError as err:
        print(f"prep: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    return EXIT_OK


def main(argv=None) -> int:
    """Standalone entry (`python -m prep.render.cli preview ...`); prep's CLI calls register."""
    parser = Parser(prog="prep")
    register(parser.add_subparsers(dest="command", parser_class=Parser, required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
