"""The `prep` command line: `prep batch`, `prep nightly`, `prep report`, `prep preview`,
`prep view`, `prep --version`.

In:  argv.
Out: files under the output directory (see `prep.jobs.batch`), a summary table on stdout,
     progress and errors on stderr, and an exit code (documented in `prep.errors`):
         0  every file converted
         1  some files failed or were skipped (the others are written)
         2  usage or configuration error (nothing converted)
         3  every file converted, but a cache record or report.html was not written
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from prep import __version__
from prep.cli_parser import Parser as _Parser
from prep.errors import EXIT_INTERRUPTED, EXIT_USAGE, ConfigError, PrepError, batch_exit_code


def _tessellation_flags(p: argparse.ArgumentParser) -> None:
    from prep.config.cli_flags import add_flags

    add_flags(p)  # every setting that has a flag, from prep.config.table
    p.add_argument("--force", action="store_true",
                   help="convert every input again, even those unchanged since the last run")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="prep", description="CAD (STEP/IGES) to shader-ready glTF.")
    parser.add_argument("--version", action="version", version=f"prep {__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)

    b = sub.add_parser("batch", help="convert files and directories of CAD parts")
    b.add_argument("inputs", nargs="+", metavar="INPUT", help="files or directories (searched recursively)")
    b.add_argument("-o", "--output", required=True, metavar="OUT", help="output directory")
    b.add_argument("-c", "--config", metavar="CONFIG", help="YAML settings (tessellation, overrides, ...)")
    _tessellation_flags(b)

    n = sub.add_parser("nightly", help="run a YAML job (inputs, output, profiles)")
    n.add_argument("config", metavar="CONFIG")
    n.add_argument("--profile", metavar="NAME", help="tolerance profile from the config")
    n.add_argument("-o", "--output", metavar="OUT", help="override the config's output directory")
    _tessellation_flags(n)

    r = sub.add_parser("report", help="print the summary of a finished run and rewrite its report.html")
    r.add_argument("report", metavar="OUT", help="the run's output directory, or its report.json")
    r.add_argument("--open", action="store_true", help="then open report.html in the web browser")

    for p in (b, n, r):
        p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")
        p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv: debug)")
    _register_render(sub)
    return parser


def _register_render(sub) -> None:
    """`prep preview` and `prep view`, from the renderer (prep/render/cli.py)."""
    try:
        from prep.render.cli import register
    except ImportError:  # the renderer is optional at import time (moderngl missing)
        return
    register(sub)


def main(argv: list[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else argv
    if _will_convert(words):
        # A conversion's worker starts first of all: it loads OCCT and the stages while
        # this process parses the command line and the config and finds the files
        # (measured: 0.2 to 0.3 s of a one-box command that the worker otherwise waited for).
        from prep.jobs.worker import discard_prestarted, prestart

        prestart()
        try:
            return _main(argv)
        finally:
            discard_prestarted()
    return _main(argv)


def _will_convert(words: list[str]) -> bool:
    """Whether a command line, read before it is parsed, is a first conversion into its
    output directory: `prep batch` or `prep nightly` with `-o OUT` where OUT has no cache
    yet (or with --force). A rerun, whose files may all be cached, starts its worker only
    when a file needs it: a worker started and killed unused costs a core a second."""
    if words[:1] not in (["batch"], ["nightly"]) or "-h" in words or "--help" in words:
        return False
    from prep.jobs.cache import CACHE_DIR

    out = None
    for i, w in enumerate(words):
        if w in ("-o", "--output") and i + 1 < len(words):
            out = words[i + 1]
        elif w.startswith("--output="):
            out = w.split("=", 1)[1]
        elif w.startswith("-o") and not w.startswith("--") and len(w) > 2:
            out = w[2:]
    return out is not None and ("--force" in words or not (Path(out) / CACHE_DIR).exists())


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    if args.command is None:
        build_parser().print_help(sys.stderr)
        return EXIT_USAGE
    level = logging.WARNING - 10 * min(getattr(args, "verbose", 0), 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return _run(args)
    except ConfigError as err:
        print(f"prep: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except PrepError as err:
        print(f"prep: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("prep: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _run(args) -> int:
    from prep.kernel.formats import find_cad_files
    from prep.config.cli_flags import from_args
    from prep.config.settings import Settings
    from prep.config.yaml_file import expand_inputs, load_job, load_settings

    if args.command == "report":
        return _report(Path(args.report), quiet=args.quiet, open_page=args.open)
    if args.command not in ("batch", "nightly"):
        return args.func(args)  # a renderer subcommand (prep/render/cli.py)
    if args.command == "batch":
        settings = load_settings(args.config) if args.config else Settings()
        inputs, out_dir = args.inputs, Path(args.output)
    else:
        job = load_job(args.config, profile=args.profile)
        settings = job.settings
        inputs, out_dir = list(job.inputs), Path(args.output or job.output)
    settings = from_args(settings, args)  # errors name the flag the user typed
    missing = [i for i in inputs if not Path(i).exists()]
    if missing:
        raise ConfigError(f"input not found: {missing[0]}")
    skipped: list[tuple[str, str]] = []  # what the search met and could not take, and why
    files = find_cad_files(expand_inputs(inputs), skipped=skipped)
    if not files:
        why = f" ({len(skipped)} skipped; first: {skipped[0][0]}: {skipped[0][1]})" if skipped else ""
        raise ConfigError(f"no .stp/.step/.igs/.iges files found in {', '.join(map(str, inputs))}{why}")
    return _convert(files, out_dir, settings, quiet=args.quiet, force=args.force, skipped=skipped)


def _report(path: Path, *, quiet: bool, open_page: bool = False) -> int:
    """`prep report OUT`: the summary table of a finished run, and its report.html again."""
    import json

    from prep.report.html import write_html

    report_path = path / "report.json" if path.is_dir() else path
    try:
        report = json.loads(report_path.read_text(encoding="utf-8"))
        if not (isinstance(report, dict) and isinstance(report.get("parts"), list)
                and isinstance(report.get("totals"), dict)):
            raise ValueError("no parts list and totals")
    except FileNotFoundError:
        raise ConfigError(f"{report_path}: no such report (run prep batch or prep nightly first)") from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"{report_path}: not a prep report.json ({type(err).__name__}: {err})") from None
    # Entries lacking other keys are shown with "-" there; these two say what an entry is.
    for i, p in enumerate(report["parts"]):
        if not (isinstance(p, dict) and isinstance(p.get("source"), str) and isinstance(p.get("status"), str)):
            raise ConfigError(f"{report_path}: not a prep report.json (parts[{i}] has no source and status)")
    page = report_path.parent / "report.html"
    write_html(report, page)
    if not quiet:
        from prep.report.summary import summary_table

        print(summary_table(report))
    if open_page:
        import webbrowser

        # The page works from file:// (prep.report.html); False: no browser to hand it to.
        if not webbrowser.open(page.resolve().as_uri()):
            print(f"prep: no web browser found; open {page} by hand", file=sys.stderr)
    return batch_exit_code(report)


def _convert(files, out_dir: Path, settings, *, quiet: bool, force: bool = False, skipped=()) -> int:
    from prep.jobs.batch import run_batch

    bar = None
    running: list[str] = []
    # tqdm's own rule (disable=None): no bar when stderr is not a terminal; then tqdm is
    # not even imported (a tenth of a second before the first worker could start).
    want_bar = not quiet and sys.stderr.isatty()

    def the_bar():
        # Made at the first event, after the first worker has started: tqdm loads while
        # the worker loads OCCT.
        nonlocal bar
        if bar is None and want_bar:
            from tqdm import tqdm
            bar = tqdm(total=len(files), unit="file", file=sys.stderr, dynamic_ncols=True, disable=None)
        return bar

    def started(source):
        running.append(Path(source).name)
        if the_bar() is not None:
            bar.set_postfix_str(", ".join(running)[:60], refresh=True)

    def progress(entry):
        name = Path(entry["source"]).name
        if name in running:
            running.remove(name)
        if the_bar() is not None:
            bar.set_postfix_str(", ".join(running)[:60] or name[:60])
            bar.update(1)
        if entry["status"] != "ok":
            msg = f"prep: failed: {entry['error']}"
            if bar is not None:
                bar.write(msg, file=sys.stderr)
            else:
                print(msg, file=sys.stderr)

    report = run_batch(files, out_dir, settings, jobs=settings.jobs.jobs, progress=progress,
                       started=started, force=force, skipped=skipped)
    if bar is not None:
        bar.close()
    if not quiet:
        from prep.report.summary import summary_table

        print(summary_table(report))
    return batch_exit_code(report)


if __name__ == "__main__":
    raise SystemExit(main())
