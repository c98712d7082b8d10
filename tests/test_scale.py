"""Batches at scale: the incremental cache, kill -9 and restart, Dask, memory limits, the
HTML report and `prep report`. Real OCCT, real processes, a real distributed.LocalCluster.

Measured: which entries were rebuilt (the report's "cached"), output bytes against a clean
run, files left in the output directory, exit codes and error lines.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import SAMPLES, read_report

from prep.cli import main

TOL = "1"


def _inputs(tmp_path: Path, names=("rim.step", "patches.igs", "body_panel.step")) -> Path:
    src = tmp_path / "in"
    src.mkdir(exist_ok=True)
    for n in names:
        shutil.copyfile(SAMPLES / n, src / n)
    return src


def _outputs(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.suffix in (".glb", ".gltf", ".bin")}


def _temps(out: Path) -> list[str]:
    return [str(p.relative_to(out)) for p in out.rglob("*") if p.name.endswith(".tmp")]


def test_rerun_skips_unchanged_and_rebuilds_what_changed(tmp_path):
    src, out = _inputs(tmp_path), tmp_path / "out"
    assert main(["batch", str(src), "-o", str(out), "--tolerance", TOL, "-q"]) == 0
    first = read_report(out)
    assert first["totals"]["cached"] == 0
    before = _outputs(out)
    mtimes = {p.name: p.stat().st_mtime_ns for p in out.glob("*.glb")}

    # Nothing changed: every entry is the last run's, no output is touched.
    assert main(["batch", str(src), "-o", str(out), "--tolerance", TOL, "-q"]) == 0
    second = read_report(out)
    assert second["totals"]["cached"] == 3 and all(p["cached"] for p in second["parts"])
    assert _outputs(out) == before
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.glb")} == mtimes
    # The cached entries carry the first run's measurements.
    for a, b in zip(first["parts"], second["parts"]):
        assert (a["triangles"], a["max_deviation_mm"]) == (b["triangles"], b["max_deviation_mm"])
    assert second["totals"]["seconds"] < first["totals"]["seconds"]

    # One input changes (another part's content under the same name): only it rebuilds.
    shutil.copyfile(SAMPLES / "rim.step", src / "body_panel.step")
    assert main(["batch", str(src), "-o", str(out), "--tolerance", TOL, "-q"]) == 0
    third = {Path(p["source"]).name: p for p in read_report(out)["parts"]}
    assert [n for n, p in third.items() if not p["cached"]] == ["body_panel.step"]
    assert third["body_panel.step"]["triangles"] == third["rim.step"]["triangles"]  # it holds the rim now

    # A setting that changes output bytes rebuilds everything; one that does not (jobs) doesn't.
    assert main(["batch", str(src), "-o", str(out), "--tolerance", TOL, "--jobs", "2", "-q"]) == 0
    assert read_report(out)["totals"]["cached"] == 3
    assert main(["batch", str(src), "-o", str(out), "--tolerance", "2", "-q"]) == 0
    assert read_report(out)["totals"]["cached"] == 0
    # --force rebuilds, and the rebuilt bytes equal the cached ones (deterministic output).
    after = _outputs(out)
    assert main(["batch", str(src), "-o", str(out), "--tolerance", "2", "--force", "-q"]) == 0
    assert read_report(out)["totals"]["cached"] == 0 and _outputs(out) == after


def test_edited_output_is_rebuilt(tmp_path):
    src, out = _inputs(tmp_path, ("patches.igs",)), tmp_path / "out"
    assert main(["batch", str(src), "-o", str(out), "--tolerance", TOL, "-q"]) == 0
    good = (out / "patches.glb").read_bytes()
    (out / "patches.glb").write_bytes(good[:100])  # someone truncated it
    assert main(["batch", str(src), "-o", str(out), "--tolerance", TOL, "-q"]) == 0
    assert read_report(out)["totals"]["cached"] == 0
    assert (out / "patches.glb").read_bytes() == good


def test_kill_9_and_restart_gives_the_clean_result(tmp_path):
    """A run killed with SIGKILL mid-batch, then restarted, ends with exactly the bytes of
    a clean run and no temp file; no partial output is visible at any time."""
    src = _inputs(tmp_path)
    clean, out = tmp_path / "clean", tmp_path / "out"
    assert main(["batch", str(src), "-o", str(clean), "--tolerance", "0.2", "-q"]) == 0
    cmd = [sys.executable, "-m", "prep.cli", "batch", str(src), "-o", str(out), "--tolerance", "0.2", "-q"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            done = list(out.glob("*.glb")) if out.exists() else []
            for glb in done:  # whatever is visible is complete
                assert glb.read_bytes() == (clean / glb.name).read_bytes(), glb.name
            # A file is finished once its cache record is written (after its outputs):
            # kill then, so that the restart has something finished to keep.
            if done and list((out / ".prep-cache").glob("*.json")):
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the batch finished before it could be killed"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the CLI, its workers, their children
        proc.wait()
    assert len(list(out.glob("*.glb"))) < 3
    assert main(["batch", str(src), "-o", str(out), "--tolerance", "0.2", "-q"]) == 0
    assert _outputs(out) == _outputs(clean)
    assert not _temps(out), _temps(out)
    assert read_report(out)["totals"]["cached"] >= 1  # what the killed run finished is kept


def test_stale_temp_files_are_removed(tmp_path):
    src, out = _inputs(tmp_path, ("patches.igs",)), tmp_path / "out"
    out.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()
    stale = out / f".patches.glb.{dead}.0123abcd.tmp"
    stale.write_bytes(b"half a file")
    mine = out / f".other.glb.{os.getpid()}.0123abcd.tmp"  # a live writer's: left alone
    mine.write_bytes(b"in progress")
    assert main(["batch", str(src), "-o", str(out), "--tolerance", TOL, "-q"]) == 0
    assert not stale.exists() and mine.exists()


def test_dask_local_cluster_matches_the_local_run(tmp_path):
    pytest.importorskip("distributed")
    src = _inputs(tmp_path, ("rim.step", "patches.igs"))
    local, dask_out = tmp_path / "local", tmp_path / "dask"
    assert main(["batch", str(src), "-o", str(local), "--tolerance", TOL, "-q"]) == 0
    cfg = tmp_path / "dask.yaml"
    cfg.write_text("executor: dask\njobs: 2\n", encoding="utf-8")
    assert main(["batch", str(src), "-o", str(dask_out), "-c", str(cfg), "--tolerance", TOL, "-q"]) == 0
    assert _outputs(dask_out) == _outputs(local) and len(_outputs(local)) == 2
    rep = read_report(dask_out)
    assert rep["settings"]["executor"] == "dask" and rep["totals"]["ok"] == 2


def test_dask_scheduler_address_and_failures(tmp_path):
    """--scheduler runs on a cluster the user started (here a LocalCluster of its own); a
    broken file fails alone there too, with its error."""
    distributed = pytest.importorskip("distributed")
    import dask

    src = _inputs(tmp_path, ("patches.igs",))
    (src / "broken.step").write_text("ISO-10303-21;\nHEADER;\nthis is not STEP\n", encoding="utf-8")
    out = tmp_path / "out"
    with dask.config.set({"distributed.worker.daemon": False}):
        with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                      dashboard_address=None) as cluster:
            code = main(["batch", str(src), "-o", str(out), "--tolerance", TOL,
                         "--scheduler", cluster.scheduler_address, "-q"])
    assert code == 1
    by = {Path(p["source"]).name: p for p in read_report(out)["parts"]}
    assert by["patches.igs"]["status"] == "ok"
    assert by["broken.step"]["status"] == "failed" and "broken.step" in by["broken.step"]["error"]
    assert not _temps(out)


def test_unreachable_scheduler_is_a_usage_error(tmp_path, capsys):
    pytest.importorskip("distributed")
    src = _inputs(tmp_path, ("patches.igs",))
    code = main(["batch", str(src), "-o", str(tmp_path / "out"), "--scheduler", "tcp://127.0.0.1:9", "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "cannot reach the Dask scheduler tcp://127.0.0.1:9" in err[0], err


def test_memory_limit_fails_the_file_not_the_batch(tmp_path):
    src = _inputs(tmp_path, ("patches.igs",))
    out = tmp_path / "out"
    code = main(["batch", str(src), "-o", str(out), "--tolerance", TOL, "--memory-limit", "64", "-q"])
    assert code == 1
    (p,) = read_report(out)["parts"]
    assert p["status"] == "failed" and ("memory" in p["error"]), p["error"]
    assert "\n" not in p["error"] and not list(out.glob("*.glb")) and not _temps(out)
    # A generous limit changes nothing.
    assert main(["batch", str(src), "-o", str(out), "--tolerance", TOL, "--memory-limit", "4000", "-q"]) == 0


def test_html_report_and_prep_report(tmp_path, capsys):
    src = _inputs(tmp_path, ("patches.igs",))
    (src / "empty.step").write_bytes(b"")
    out = tmp_path / "out"
    assert main(["batch", str(src), "-o", str(out), "--tolerance", TOL, "-q"]) == 1
    page = (out / "report.html").read_text(encoding="utf-8")
    assert page.count('<tr class="ok">') == 1 and page.count('<tr class="failed">') == 1
    assert "empty.step" in page and "patches.igs" in page and "1 of 2 files converted" in page
    (out / "report.html").unlink()
    capsys.readouterr()
    assert main(["report", str(out)]) == 1  # a failed file: the run's exit code again
    table = capsys.readouterr().out
    assert "FAILED" in table and "patches.igs" in table
    assert (out / "report.html").read_text(encoding="utf-8") == page
    (out / "report.json").write_text("{not json", encoding="utf-8")
    assert main(["report", str(out)]) == 2
    assert "not a prep report.json" in capsys.readouterr().err


@pytest.mark.parametrize("body, line, message", [
    ("executor: ray\n", 1, "executor: 'ray' is not a executor"),
    ("scheduler: 'tcp://a b'\n", 1, "scheduler: expected a Dask scheduler address"),
    ("memory_limit_mb: 10\n", 1, "memory_limit_mb: 10 is out of range [64, inf)"),
    ("preview_width: 0\n", 1, "preview_width: 0 is out of range [16, inf)"),
])
def test_run_settings_are_checked(tmp_path, body, line, message):
    from prep.config.yaml_file import load_settings
    from prep.errors import ConfigError

    p = tmp_path / "s.yaml"
    p.write_text(body, encoding="utf-8")
    with pytest.raises(ConfigError) as e:
        load_settings(p)
    assert str(e.value).startswith(f"{p}:{line}: ") and message in str(e.value), str(e.value)


def test_previews_in_the_report(tmp_path):
    """preview_images: a picture per output, drawn by prep's renderer (llvmpipe here), not
    blank, embedded in report.html; a cached rerun keeps it."""
    from prep.materials.textures import decode_png

    src = _inputs(tmp_path, ("rim.step",))
    cfg = tmp_path / "p.yaml"
    cfg.write_text("preview_images: true\npreview_width: 160\npreview_height: 120\n", encoding="utf-8")
    out = tmp_path / "out"
    assert main(["batch", str(src), "-o", str(out), "-c", str(cfg), "--tolerance", TOL, "-q"]) == 0
    (p,) = read_report(out)["parts"]
    png = Path(p["preview"])
    assert png == out / "previews" / "rim.png"
    img = decode_png(png.read_bytes())
    assert img.shape[:2] == (120, 160)
    grey = img[..., :3].mean(axis=-1)
    background = np.median(np.concatenate([grey[0], grey[-1], grey[:, 0], grey[:, -1]]))
    assert (np.abs(grey - background) > 0.05).mean() > 0.05  # the rim covers part of it
    assert "data:image/png;base64," in (out / "report.html").read_text(encoding="utf-8")
    before = png.stat().st_mtime_ns
    assert main(["batch", str(src), "-o", str(out), "-c", str(cfg), "--tolerance", TOL, "-q"]) == 0
    assert read_report(out)["parts"][0]["cached"] and png.stat().st_mtime_ns == before


def test_per_part_settings_rebuild_only_the_files_they_touch(tmp_path):
    """A new override for rims rebuilds the rim and nothing else; a material rule that
    gives the patches chrome rebuilds the patches only. Each rebuilt file equals a clean
    run under the new settings, byte for byte."""
    src, out = _inputs(tmp_path, ("rim.step", "patches.igs")), tmp_path / "out"
    # The tolerance in the file, not as --tolerance: a flag would override the overrides.
    base = f"tessellation:\n  chord_tolerance_mm: {TOL}\n"
    cfg = tmp_path / "c.yaml"

    def run(text: str, where: Path) -> dict[str, dict]:
        cfg.write_text(base + text, encoding="utf-8")
        assert main(["batch", str(src), "-o", str(where), "-c", str(cfg), "-q"]) == 0
        return {Path(p["source"]).name: p for p in read_report(where)["parts"]}

    run("", out)
    rim_override = "overrides:\n  - match: 'rim*'\n    chord_tolerance_mm: 0.5\n"
    got = run(rim_override, out)
    assert not got["rim.step"]["cached"] and got["patches.igs"]["cached"]
    assert got["rim.step"]["tolerance_mm"] == 0.5
    # The next run with the same settings finds both at once, no worker needed.
    got = run(rim_override, out)
    assert got["rim.step"]["cached"] and got["patches.igs"]["cached"]
    # The rim keeps its brushed aluminium (as under the default rules); the patches change.
    chrome = rim_override + ("materials:\n  rules:\n    - {name: '*rim*', preset: brushed_aluminium}\n"
                             "    - {name: '*patch*', preset: chrome}\n    - {preset: plain}\n")
    got = run(chrome, out)
    assert got["rim.step"]["cached"] and not got["patches.igs"]["cached"]
    assert got["patches.igs"]["materials"] == ["chrome"]
    clean = tmp_path / "clean"
    run(chrome, clean)
    assert _outputs(out) == _outputs(clean)
