"""Start-up cost: which commands load OpenCASCADE in the process the user started.

In:  the samples in sample_cad/, converted into tmp_path; fresh interpreters run with
     `python -X importtime` (every module a process imports is listed on stderr).
Out: assertions that the parent of `prep batch`, a fully cached rerun, `prep --help` and
     `prep report` import no OCP module (OCCT loads in the conversion workers only); that
     a batch's worker loads OCCT once for all its files; that no load falls into the
     report's time of a file.

Why it matters: importing OCP and the mesh stack costs seconds, paid again by every
worker; a command that converts nothing (a cached rerun, a report) should cost none of it.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SAMPLES = REPO / "sample_cad"


def _imported(args: list[str], cwd: Path) -> tuple[int, set[str], str, Counter]:
    """Run `python -X importtime -m prep.cli ARGS`: (exit code, top-level names of every
    module the parent process imported, stderr without the import lines, how many
    processes imported each module: the workers' lines land on the same stderr)."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "prep.cli", *args], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=600)
    loads, rest = Counter(), []
    for line in proc.stderr.splitlines():
        m = re.match(r"import time:\s+\d+\s+\|\s+\d+\s+\|\s*(\S+)", line)
        if m:
            loads[m.group(1)] += 1
        else:
            rest.append(line)
    return proc.returncode, {m.split(".")[0] for m in loads}, "\n".join(rest), loads


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """The samples converted once (coarse, so it is quick); (out dir, first run's module
    loads per name)."""
    out = tmp_path_factory.mktemp("startup_out")
    rc, _, err, loads = _imported(["batch", str(SAMPLES), "-o", str(out), "--tolerance", "0.5", "-q"], out)
    assert rc == 0, err
    return out, loads


def test_one_worker_loads_occt_once_for_every_file(converted):
    # The samples, one job: one process, the worker, loads OCCT and the stages, once for
    # all the files; the batch's own process neither (it used to import the pipeline).
    _, loads = converted
    assert loads["OCP.OCP"] == 1 and loads["prep.pipeline"] == 1, (loads["OCP.OCP"], loads["prep.pipeline"])


def test_workers_load_neither_numba_nor_scipy(converted, tmp_path):
    # The compiled kernels are C (loaded in a millisecond): no process of the samples'
    # conversion loads numba, which cost a worker 0.9 s. The weld and re-measure of small
    # parts are numpy (prep.mesh.proximity): converting the two small closed samples loads
    # no scipy either (0.3 s); the open ones' boundary tests and the wheel assembly's weld
    # are large enough to take scipy's tree.
    _, loads = converted
    assert loads["numba"] == 0, loads["numba"]
    rc, _, err, loads = _imported(["batch", str(SAMPLES / "rim.step"), str(SAMPLES / "gearbox.step"), "-o",
                                   str(tmp_path / "closed"), "--tolerance", "0.5", "-q"], tmp_path)
    assert rc == 0, err
    assert loads["scipy"] == 0 and loads["numba"] == 0, (loads["scipy"], loads["numba"])


@pytest.mark.parametrize("words, fresh, want", [
    (["batch", "a.step", "-o", "OUT"], True, True),
    (["batch", "a.step", "--output=OUT", "-q"], True, True),
    (["batch", "a.step", "-oOUT"], True, True),
    (["batch", "a.step", "-o", "OUT"], False, False),           # a rerun: its files may all be cached
    (["batch", "a.step", "-o", "OUT", "--force"], False, True),
    (["batch", "--help"], True, False),
    (["nightly", "job.yaml"], True, False),                      # the output is in the YAML
    (["nightly", "job.yaml", "-o", "OUT"], True, True),
    (["report", "OUT"], True, False),
])
def test_worker_starts_at_entry_only_for_a_first_conversion(words, fresh, want, tmp_path):
    from prep.cli import _will_convert

    out = tmp_path / "out"
    if not fresh:
        (out / ".prep-cache").mkdir(parents=True)
    assert _will_convert([str(out) if w == "OUT" else w.replace("OUT", str(out)) for w in words]) is want


def test_stage_times_hold_no_load(converted):
    # A file's seconds are its stages' sum: before, the first file's held two seconds of
    # loading OCCT that no stage accounted for (and its "sew" the mesher's load), and the
    # meshing stage left out copying the triangulations (0.8 s of the rim's 1.4 s). What
    # is left between stages is bookkeeping, milliseconds.
    out, _ = converted
    parts = json.loads((out / "report.json").read_text(encoding="utf-8"))["parts"]
    assert len(parts) == len(list(SAMPLES.glob("*.st*p")) + list(SAMPLES.glob("*.igs")))
    for p in parts:
        gap = p["seconds"] - sum(p["seconds_by_stage"].values())
        assert 0 <= gap < 0.3, (p["source"], p["seconds"], p["seconds_by_stage"])


def test_batch_parent_loads_no_occt(converted):
    # The conversion itself ran in spawned workers; importtime lines of theirs go to the
    # same stderr, so only the parent's absence of OCP is asserted through the rerun below
    # and the in-process check here.
    out, _ = converted
    code = ("import sys; from prep.cli import main; "
            f"rc = main(['batch', {str(SAMPLES / 'patches.igs')!r}, '-o', {str(out / 'single')!r}, '-q', "
            "'--tolerance', '0.5']); "
            "print(rc, sorted({m.split('.')[0] for m in sys.modules} & {'OCP', 'cadquery', 'pymeshlab', 'xatlas', "
            "'scipy', 'moderngl'} | {m for m in sys.modules} & {'prep.pipeline', 'prep.render.api'}))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=out, capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "0 []", proc.stdout


def test_cached_rerun_loads_no_occt(converted):
    out, _ = converted
    rc, mods, err, _ = _imported(["batch", str(SAMPLES), "-o", str(out), "--tolerance", "0.5", "-q"], out)
    assert rc == 0, err
    assert "OCP" not in mods and "cadquery" not in mods, sorted(mods)
    report = (out / "report.json").read_text()
    assert report.count('"cached": true') == len(list(SAMPLES.glob("*.st*p")) + list(SAMPLES.glob("*.igs")))


@pytest.mark.parametrize("args", [["--help"], ["batch", "--help"], ["nightly", "--help"], ["--version"]])
def test_help_loads_no_occt(args, tmp_path):
    rc, mods, err, _ = _imported(args, tmp_path)
    assert rc == 0, err
    assert "OCP" not in mods, sorted(mods)


def test_report_loads_no_occt(converted):
    out, _ = converted
    rc, mods, err, _ = _imported(["report", str(out), "-q"], out)
    assert rc == 0, err
    assert "OCP" not in mods and "moderngl" not in mods, sorted(mods)
