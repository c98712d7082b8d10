"""Start-up cost: which commands load OpenCASCADE in the process the user started.

In:  the samples in sample_cad/, converted into tmp_path; fresh interpreters run with
     `python -X importtime` (every module a process imports is listed on stderr).
Out: assertions that the parent of `prep batch`, a fully cached rerun, `prep --help` and
     `prep report` import no OCP module (OCCT loads in the conversion workers only).

Why it matters: importing OCP and the mesh stack costs seconds, paid again by every
worker; a command that converts nothing (a cached rerun, a report) should cost none of it.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SAMPLES = REPO / "sample_cad"


def _imported(args: list[str], cwd: Path) -> tuple[int, set[str], str]:
    """Run `python -X importtime -m prep.cli ARGS`: (exit code, top-level names of every
    module the parent process imported, stderr without the import lines)."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "prep.cli", *args], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=600)
    mods, rest = set(), []
    for line in proc.stderr.splitlines():
        m = re.match(r"import time:\s+\d+\s+\|\s+\d+\s+\|\s*(\S+)", line)
        if m:
            mods.add(m.group(1).split(".")[0])
        else:
            rest.append(line)
    return proc.returncode, mods, "\n".join(rest)


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """The samples converted once (coarse, so it is quick); (out dir, first run's modules)."""
    out = tmp_path_factory.mktemp("startup_out")
    rc, mods, err = _imported(["batch", str(SAMPLES), "-o", str(out), "--tolerance", "0.5", "-q"], out)
    assert rc == 0, err
    return out, mods


def test_batch_parent_loads_no_occt(converted):
    # The conversion itself ran in spawned workers; importtime lines of theirs go to the
    # same stderr, so only the parent's absence of OCP is asserted through the rerun below
    # and the in-process check here.
    out, _ = converted
    code = ("import sys; from prep.cli import main; "
            f"rc = main(['batch', {str(SAMPLES / 'patches.igs')!r}, '-o', {str(out / 'single')!r}, '-q', "
            "'--tolerance', '0.5']); "
            "print(rc, sorted({m.split('.')[0] for m in sys.modules} & {'OCP', 'cadquery', 'pymeshlab', 'xatlas'}))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=out, capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "0 []", proc.stdout


def test_cached_rerun_loads_no_occt(converted):
    out, _ = converted
    rc, mods, err = _imported(["batch", str(SAMPLES), "-o", str(out), "--tolerance", "0.5", "-q"], out)
    assert rc == 0, err
    assert "OCP" not in mods and "cadquery" not in mods, sorted(mods)
    report = (out / "report.json").read_text()
    assert report.count('"cached": true') == len(list(SAMPLES.glob("*.st*p")) + list(SAMPLES.glob("*.igs")))


@pytest.mark.parametrize("args", [["--help"], ["batch", "--help"], ["nightly", "--help"], ["--version"]])
def test_help_loads_no_occt(args, tmp_path):
    rc, mods, err = _imported(args, tmp_path)
    assert rc == 0, err
    assert "OCP" not in mods, sorted(mods)


def test_report_loads_no_occt(converted):
    out, _ = converted
    rc, mods, err = _imported(["report", str(out), "-q"], out)
    assert rc == 0, err
    assert "OCP" not in mods and "moderngl" not in mods, sorted(mods)
