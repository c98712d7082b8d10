"""The argument parser class of prep's command line, shared by `prep.cli` and the renderer's
subcommands (`prep.render.cli`) without either importing the other.

In:  argv, through argparse. Out: parsed arguments; on a usage error one line
     `prep: error: MESSAGE` on stderr (after the usage line) and exit code 2
     (`prep.errors.EXIT_USAGE`).
"""

from __future__ import annotations

import argparse
import sys

from prep.errors import EXIT_USAGE


class Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own exit code is 2 too; keep the message one line
        self.print_usage(sys.stderr)
        print(f"prep: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)
