"""Nothing lost, nothing silent: `prep batch` under broken inputs, killed batches, write
faults, odd paths and a second batch into the same OUT.

In:  the samples in sample_cad/ (and files made from them in tmp_path), converted by the
     real pipeline: `python -m prep.cli` in a session of its own where the process's exit,
     its stderr or its children are the point, `prep.cli.main` in-process elsewhere.
Out: assertions on what was measured: exit codes, one-line errors, report entries
     (status, "partial" counts, "skipped" reasons, "write_errors"), the bytes of the files
     in OUT, and the processes of the batch's session (/proc).
Units: mm, seconds.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import PANEL, PATCHES, REPO, WHEELS, processes, read_report
from test_fuzz import session_processes

from prep.atomic import NAME_MAX, temp_name, write_set_atomically
from prep.cli import main
from prep.errors import EXIT_OK, EXIT_PART_FAILED, EXIT_USAGE, EXIT_WRITE_FAILED, PartialFileError, PrepError

COARSE = "1.0"  # mm
SLOW = ("--tolerance", "0.05")  # the wheel assembly takes 20-40 s here: long enough to kill mid-way


def _env(**extra) -> dict:
    return dict(os.environ, PYTHONPATH=str(REPO), **extra)


def _start(args: list[str], cwd: Path, **kw) -> subprocess.Popen:
    """`python -m prep.cli ARGS` in a session of its own (so /proc tells its processes)."""
    return subprocess.Popen([sys.executable, "-m", "prep.cli", *args], cwd=cwd, env=kw.pop("env", _env()),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True, **kw)


def _run(args: list[str], cwd: Path, timeout: float = 600, **kw) -> tuple[int, str]:
    proc = _start(args, cwd, **kw)
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err.decode("utf-8", "replace")


def _one_error_line(stderr: str) -> str:
    assert "Traceback" not in stderr, stderr
    lines = [ln for ln in stderr.splitlines() if ln.startswith("prep: error:")]
    assert len(lines) == 1, stderr
    return lines[0]


def _workers(batch_pid: int) -> list[int]:
    """The conversion workers (spawned children) of a batch process."""
    return [p["pid"] for p in processes() if p["ppid"] == batch_pid and b"spawn_main" in p["cmdline"]]


def _has_loaded(pid: int, name: bytes) -> bool:
    """Whether process `pid` has a shared object whose path holds `name` mapped."""
    try:
        return name in Path(f"/proc/{pid}/maps").read_bytes()
    except OSError:
        return False


def _wait_for(predicate, timeout: float, step: float = 0.1):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    return predicate()


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _missing_reference(folder: Path) -> Path:
    """body_panel.step with its shell naming a face entity the file does not hold."""
    text = PANEL.read_text(encoding="latin-1")
    broken = text.replace("#16 = OPEN_SHELL('',(#17,#184,#273,#369,#441,#504));",
                          "#16 = OPEN_SHELL('',(#17,#184,#273,#369,#441,#99999));")
    assert broken != text
    path = folder / "missing_face.step"
    path.write_text(broken, encoding="latin-1")
    return path


# --------------------------------------------------------------------------- 1. partial files

def test_missing_reference_is_a_partial_failure(tmp_path, capsys):
    # Before: 5 of 6 faces converted, status ok, guarantee met, exit 0.
    src = _missing_reference(tmp_path)
    code = main(["batch", str(src), "-o", str(tmp_path / "out"), "--tolerance", COARSE, "-q"])
    assert code == EXIT_PART_FAILED
    (entry,) = read_report(tmp_path / "out")["parts"]
    assert entry["status"] == "failed" and entry["output"] is None
    assert entry["error"].startswith(f"{src}: partial file: 1 unresolved") and "\n" not in entry["error"]
    assert entry["partial"]["unresolved_references"] == 1 and entry["partial"]["lost"] == 1
    assert "#99999" in entry["partial"]["messages"][0]
    assert not (tmp_path / "out" / "missing_face.glb").exists()
    assert capsys.readouterr().err.count("prep: failed: ") == 1


def test_allow_partial_converts_and_says_what_was_lost(tmp_path):
    src = _missing_reference(tmp_path)
    code = main(["batch", str(src), "-o", str(tmp_path / "out"), "--tolerance", COARSE, "-q", "--allow-partial"])
    assert code == EXIT_OK
    (entry,) = read_report(tmp_path / "out")["parts"]
    assert entry["status"] == "ok" and entry["triangles"] > 0
    p = entry["partial"]
    assert (p["faces_declared"], p["faces_transferred"], p["faces_lost"]) == (6, 5, 1)
    assert p["unresolved_references"] == 1 and p["transfer_failures"] == 1 and p["lost"] == 3
    assert sum(m["faces"] for m in entry["meshes"]) == 5


def test_read_cad_counts_what_the_file_lost(tmp_path):
    from prep.kernel.read import read_cad

    src = _missing_reference(tmp_path)
    with pytest.raises(PartialFileError) as err:
        read_cad(src)
    assert err.value.partial["unresolved_references"] == 1
    gz = tmp_path / "missing_face.step.gz"
    gz.write_bytes(gzip.compress(src.read_bytes()))
    with pytest.raises(PartialFileError) as err:
        read_cad(gz)
    assert str(err.value).startswith(f"{gz}: partial file") and "inside the gzip data" in str(err.value)
    assert err.value.partial["lost"] == 1
    # The samples lose nothing.
    for name in ("body_panel.step", "rim.step", "wheel_assembly.step", "patches.igs"):
        assert read_cad(REPO / "sample_cad" / name).partial is None, name


# Losses OCCT files only in the parser's "error entities", which the check tool empties
# (both converted ok, with the same face count, before): a misspelt PCURVE under a
# SURFACE_CURVE, which OCCT rebuilds without a word; an IGES trimmed surface pointing past
# the directory, whose orphaned surface OCCT then transfers on its own, untrimmed.
@pytest.mark.parametrize("base, old, new, counted", [
    (PANEL, "#385 = PCURVE('',#225,#386);", "#385 = PCURVX('',#225,#386);", "unresolved_references"),
    (PATCHES, "144,71,0,0,0;      ", "144,99999,0,0,0;   ", "unreadable"),
])
def test_an_entity_the_parser_could_not_fill_is_a_loss(tmp_path, base, old, new, counted):
    from prep.kernel.read import read_cad

    text = base.read_text(encoding="latin-1")
    assert text.count(old) == 1
    src = tmp_path / f"broken{base.suffix}"
    src.write_text(text.replace(old, new), encoding="latin-1")
    with pytest.raises(PartialFileError) as err:
        read_cad(src)
    assert err.value.partial[counted] == 1 and err.value.partial["lost"] == 1
    assert "\n" not in str(err.value) and str(err.value).startswith(f"{src}: partial file: 1 ")
    assert read_cad(src, allow_partial=True).partial["lost"] == 1


def test_a_part_without_triangles_is_never_ok(tmp_path, capsys):
    # A vertex at 1e30: before, the part came out with 0 triangles, reported ok.
    text = PANEL.read_text(encoding="latin-1")
    far = text.replace("#23 = CARTESIAN_POINT('',(-600.,-400.,20.));", "#23 = CARTESIAN_POINT('',(1.E30,-400.,20.));")
    assert far != text
    src = tmp_path / "far_vertex.step"
    src.write_text(far, encoding="latin-1")
    code = main(["batch", str(src), "-o", str(tmp_path / "out"), "--tolerance", "0.5", "-q"])
    assert code == EXIT_PART_FAILED
    (entry,) = read_report(tmp_path / "out")["parts"]
    assert entry["status"] == "failed"
    assert entry["error"] == f"{src}: part 'body_panel': meshing gave no triangles (no usable geometry)"


# --------------------------------------------------------------------------- 2. orphaned workers

@pytest.mark.parametrize("how", ["kill -9", "killpg", "timeout"])
def test_a_killed_batch_leaves_no_worker(tmp_path, how):
    out = tmp_path / "out"
    args = ["batch", str(WHEELS), "-o", str(out), *SLOW, "-q"]
    if how == "timeout":  # coreutils timeout: SIGTERM to the batch alone
        proc = subprocess.Popen(["timeout", "-s", "TERM", "8", sys.executable, "-m", "prep.cli", *args],
                                cwd=tmp_path, env=_env(), stderr=subprocess.PIPE, start_new_session=True)
        batch = _wait_for(lambda: next((p for p, name in session_processes(proc.pid) if p != proc.pid), None), 10)
    else:
        proc = _start(args, tmp_path)
        batch = proc.pid
    assert _wait_for(lambda: _workers(batch), 30), "no worker started"
    if how == "kill -9":
        time.sleep(3)  # mid-conversion
        os.kill(batch, signal.SIGKILL)
    elif how == "killpg":
        time.sleep(3)
        os.killpg(batch, signal.SIGKILL)  # the batch's group: its workers have their own
    proc.communicate(timeout=60)
    t_dead = time.monotonic()
    left = _wait_for(lambda: not session_processes(proc.pid), 3) or session_processes(proc.pid)
    assert left is True, f"left behind {time.monotonic() - t_dead:.1f} s after the batch: {left}"
    # Nothing written afterwards: the conversion alone takes longer than this whole test.
    time.sleep(1.0)
    assert not list(out.glob("*.glb")) and not list(out.glob(".*.tmp")), sorted(os.listdir(out))


def test_the_part_timeout_holds_while_the_batch_is_stopped(tmp_path):
    # The batch cannot kill at the timeout while it is stopped; the worker's guardian does.
    from prep.jobs.worker import PART_TIMEOUT_GRACE_S

    proc = _start(["batch", str(WHEELS), "-o", str(tmp_path / "out"), *SLOW, "-q", "--part-timeout", "2"], tmp_path)
    workers = _wait_for(lambda: _workers(proc.pid), 30)
    assert workers
    # The worker starts at the command's entry (prep.jobs.worker.prestart), before the
    # batch has sent it the file; once it has OCCT loaded (a second), the batch has sent
    # it (a few tenths of a second after its start). The part's time runs from the send.
    assert _wait_for(lambda: _has_loaded(workers[0], b"OCP"), 120)
    time.sleep(0.5)
    t0 = time.monotonic()
    os.kill(proc.pid, signal.SIGSTOP)
    try:
        gone = _wait_for(lambda: not any(Path(f"/proc/{w}").exists() and _state(w) != "Z" for w in workers),
                         2 + PART_TIMEOUT_GRACE_S + 5)
        waited = time.monotonic() - t0
    finally:
        os.kill(proc.pid, signal.SIGCONT)
    _, err = proc.communicate(timeout=120)
    assert gone, "the worker ran on past the part timeout while its batch was stopped"
    assert waited <= 2 + PART_TIMEOUT_GRACE_S + 3, waited
    (entry,) = read_report(tmp_path / "out")["parts"]
    assert "timed out after 2 s" in entry["error"], entry["error"]
    assert proc.returncode == EXIT_PART_FAILED and "Traceback" not in err.decode()


def _state(pid: int) -> str:
    try:
        stat = Path(f"/proc/{pid}/stat").read_bytes()
    except OSError:
        return "Z"
    return stat[stat.rindex(b")") + 2:].split()[0].decode()


def test_a_crash_names_its_signal(tmp_path):
    proc = _start(["batch", str(WHEELS), "-o", str(tmp_path / "out"), *SLOW, "-q"], tmp_path)
    workers = _wait_for(lambda: _workers(proc.pid), 30)
    # Once the worker has OCCT loaded it is converting (it said it is up before that): a
    # fixed sleep was too short on a loaded machine, and the crash then read as a worker
    # that could not start.
    assert _wait_for(lambda: _has_loaded(workers[0], b"OCP"), 120)
    time.sleep(0.5)
    os.kill(workers[0], signal.SIGSEGV)  # what OCCT does to a worker on some broken files
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == EXIT_PART_FAILED
    (entry,) = read_report(tmp_path / "out")["parts"]
    assert entry["error"] == (f"{WHEELS}: the worker process crashed (signal SIGSEGV) inside OCCT on this file")
    assert "Traceback" not in err.decode() and session_processes(proc.pid) == []


def test_a_worker_that_cannot_start_is_one_line_per_file(tmp_path):
    code = ("import multiprocessing, sys; multiprocessing.set_executable('/nonexistent/python'); "
            "from prep.cli import main; "
            f"sys.exit(main(['batch', {str(PANEL)!r}, {str(PATCHES)!r}, '-o', {str(tmp_path / 'out')!r}, '-q']))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_env(), capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == EXIT_PART_FAILED and "Traceback" not in proc.stderr, proc.stderr
    entries = read_report(tmp_path / "out")["parts"]
    assert [e["status"] for e in entries] == ["failed", "failed"]
    for e in entries:
        # (the exec fails in the child; the parent sees the pipe to it break)
        assert e["error"].startswith(f"{e['source']}: could not start a worker process ("), e["error"]
    assert proc.stderr.count("prep: failed: ") == 2


# --------------------------------------------------------------------------- 3. write faults

def test_a_failed_gltf_write_keeps_the_old_pair(tmp_path):
    out = tmp_path / "out"
    assert main(["batch", str(PANEL), "-o", str(out), "--format", "gltf", "--tolerance", COARSE, "-q"]) == EXIT_OK
    gltf, bin_ = out / "body_panel.gltf", out / "body_panel.bin"
    before = (_digest(gltf), _digest(bin_))
    # A finer mesh needs a bigger .bin than the file size limit lets through: a full disk.
    limit = bin_.stat().st_size + 1024

    def cap():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    code, err = _run(["batch", str(PANEL), "-o", str(out), "--format", "gltf", "--tolerance", "0.05", "-q"], tmp_path,
                     preexec_fn=cap)
    assert code == EXIT_PART_FAILED, err
    (entry,) = read_report(out)["parts"]
    assert "cannot write glTF" in entry["error"] and "File too large" in entry["error"], entry["error"]
    assert (_digest(gltf), _digest(bin_)) == before  # the old pair, still each other's
    doc = json.loads(gltf.read_text())
    assert doc["buffers"][0]["byteLength"] == bin_.stat().st_size
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]


def test_write_set_puts_the_old_files_back_when_a_rename_fails(tmp_path):
    a, b = tmp_path / "x.bin", tmp_path / "x.gltf"
    a.write_bytes(b"old a")
    b.mkdir()  # the second target cannot be replaced: its rename fails after the first's
    (b / "keep").write_bytes(b"")
    with pytest.raises(PrepError):
        write_set_atomically([(a, [b"new a"]), (b, [b"new b"])])
    assert a.read_bytes() == b"old a" and (b / "keep").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.bin", "x.gltf"]


def test_a_failed_cache_record_is_a_note_and_exit_3(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / ".prep-cache").write_text("in the way")  # a file where the cache folder goes
    code, err = _run(["batch", str(PANEL), str(PATCHES), "-o", str(out), "--tolerance", COARSE, "-q"], tmp_path)
    assert code == EXIT_WRITE_FAILED, err
    report = read_report(out)
    assert [e["status"] for e in report["parts"]] == ["ok", "ok"]  # the batch went on
    assert len(report["write_errors"]) == 2
    assert all(w.startswith("cache record not written") for w in report["write_errors"])
    assert (out / "body_panel.glb").is_file() and (out / "patches.glb").is_file()
    assert "Traceback" not in err and err.count("cache record not written") == 2


def test_a_failed_report_html_is_a_note_and_exit_3(tmp_path):
    out = tmp_path / "out"
    (out / "report.html").mkdir(parents=True)  # the page cannot be put there
    code, err = _run(["batch", str(PANEL), "-o", str(out), "--tolerance", COARSE, "-q"], tmp_path)
    assert code == EXIT_WRITE_FAILED, err
    report = read_report(out)
    assert report["parts"][0]["status"] == "ok" and (out / "body_panel.glb").is_file()
    assert report["write_errors"][0].startswith("report.html not written: ")
    assert "Traceback" not in err and "report.html not written" in err


# --------------------------------------------------------------------------- 4. one line, not a traceback

@pytest.mark.parametrize("case", ["existing file", "under a file", "dangling link"])
def test_a_bad_output_directory_is_one_line_and_exit_2(tmp_path, case):
    (tmp_path / "afile").write_text("x")
    os.symlink(tmp_path / "nowhere", tmp_path / "dangling")
    out = {"existing file": "afile", "under a file": "afile/sub", "dangling link": "dangling"}[case]
    code, err = _run(["batch", str(PANEL), "-o", str(tmp_path / out), "-q"], tmp_path)
    assert code == EXIT_USAGE
    line = _one_error_line(err)
    assert str(tmp_path / out) in line, line
    assert (tmp_path / "afile").read_text() == "x"


def test_prep_report_tolerates_entries_without_keys(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["batch", str(PANEL), "-o", str(out), "--tolerance", COARSE, "-q"]) == EXIT_OK
    report = read_report(out)
    entry = report["parts"][0]
    for key in ("triangles", "meshes", "bytes", "max_deviation_mm"):
        del entry[key]
    del report["totals"]["seconds"]
    report["parts"].append({"source": "gone.step", "status": "failed"})  # no error, no output
    edited = tmp_path / "edited.json"  # not report.json: this one breaks the schema on purpose
    edited.write_text(json.dumps(report))
    assert main(["report", str(edited)]) == EXIT_PART_FAILED
    captured = capsys.readouterr()
    assert "body_panel.step" in captured.out and "FAILED" in captured.out
    assert "Traceback" not in captured.err
    assert (tmp_path / "report.html").read_text().count("<tr class=") == 2


def test_prep_report_refuses_entries_that_are_not_entries(tmp_path, capsys):
    edited = tmp_path / "edited.json"
    edited.write_text(json.dumps({"totals": {}, "parts": [{"status": "ok"}]}))
    assert main(["report", str(edited)]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.strip() == f"prep: error: {edited}: not a prep report.json (parts[0] has no source and status)"


# --------------------------------------------------------------------------- 5. nothing skipped silently

def _without_dac_override() -> str:
    """Python source that drops CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH from this
    process's effective set (root otherwise reads a folder of mode 000)."""
    return ("import ctypes\n"
            "class H(ctypes.Structure): _fields_ = [('v', ctypes.c_uint32), ('pid', ctypes.c_int)]\n"
            "class D(ctypes.Structure): _fields_ = [('e', ctypes.c_uint32), ('p', ctypes.c_uint32), "
            "('i', ctypes.c_uint32)]\n"
            "libc = ctypes.CDLL(None, use_errno=True)\n"
            "h, d = H(0x20080522, 0), (D * 2)()\n"
            "assert libc.capget(ctypes.byref(h), d) == 0\n"
            "d[0].e &= ~((1 << 1) | (1 << 2))\n"
            "assert libc.capset(ctypes.byref(h), d) == 0\n")


def test_dangling_links_and_unreadable_folders_are_reported(tmp_path):
    src = tmp_path / "in"
    (src / "locked").mkdir(parents=True)
    (src / "panel.step").write_bytes(PANEL.read_bytes())
    (src / "locked" / "inside.step").write_bytes(PANEL.read_bytes())
    os.symlink(tmp_path / "gone.step", src / "dangling.step")
    os.chmod(src / "locked", 0)
    try:
        argv = ["batch", str(src), "-o", str(tmp_path / "out"), "--tolerance", COARSE, "-q"]
        code = (_without_dac_override() if os.geteuid() == 0 else "") + \
            f"import sys\nfrom prep.cli import main\nsys.exit(main({argv!r}))\n"
        proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_env(), capture_output=True,
                              text=True, timeout=300)
    finally:
        os.chmod(src / "locked", 0o755)
    assert proc.returncode == EXIT_PART_FAILED and "Traceback" not in proc.stderr, proc.stderr
    report = read_report(tmp_path / "out")
    by_source = {e["source"]: e for e in report["parts"]}
    assert by_source[str(src / "panel.step")]["status"] == "ok"
    dangling = by_source[str(src / "dangling.step")]
    assert dangling["status"] == "skipped"
    assert dangling["error"] == f"{src / 'dangling.step'}: skipped: dangling symbolic link (to {tmp_path / 'gone.step'})"
    locked = by_source[str(src / "locked")]
    assert locked["status"] == "skipped" and "cannot read folder (Permission denied)" in locked["error"]
    assert report["totals"]["skipped"] == 2 and report["totals"]["failed"] == 2
    assert "skipped" in proc.stderr


# --------------------------------------------------------------------------- 6. odd paths

def test_an_output_never_overwrites_an_input(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    trap = out / "model.glb"  # STEP content under the name its output would get
    trap.write_bytes(PANEL.read_bytes())
    code = main(["batch", str(trap), "-o", str(out), "--tolerance", COARSE, "-q"])
    assert code == EXIT_PART_FAILED
    (entry,) = read_report(out)["parts"]
    assert entry["status"] == "failed" and "would overwrite an input" in entry["error"]
    assert trap.read_bytes() == PANEL.read_bytes()


def test_temp_names_fit_name_max():
    for name in ("a" * 250 + ".glb", "ü" * 127 + ".glb", "x.glb"):
        tmp = temp_name(name)
        assert len(os.fsencode(tmp)) <= NAME_MAX and tmp.startswith(".") and tmp.endswith(".tmp")
        tmp.encode("utf-8")  # no character cut in half


def test_a_240_character_name_converts(tmp_path):
    src = tmp_path / ("p" * 236 + ".stp")
    src.write_bytes(PANEL.read_bytes())
    out = tmp_path / "out"
    assert main(["batch", str(src), "-o", str(out), "--tolerance", COARSE, "-q"]) == EXIT_OK
    assert (out / ("p" * 236 + ".glb")).is_file()


def test_a_killed_gzip_read_leaves_no_copy(tmp_path):
    # 1,600,000 unused points: reading takes about 10 s (5.3 s for half as many on a quiet
    # 2-core machine), so the part timeout strikes mid-read; 5 s leaves a worker that starts
    # slowly (spawn and imports, seconds under load) the time to unpack first.
    text = PANEL.read_text(encoding="latin-1")
    end = text.rindex("ENDSEC;")
    extra = "".join(f"#{100000 + i} = CARTESIAN_POINT('',({i}.,1.,2.));\n" for i in range(1_600_000))
    src = tmp_path / "slow.step.gz"
    src.write_bytes(gzip.compress((text[:end] + extra + text[end:]).encode("latin-1"), compresslevel=1))
    temp = tmp_path / "tmp"
    temp.mkdir()
    stale = temp / "prep-gz-999999999-old"  # a copy left by a process long gone
    stale.mkdir()
    proc = _start(["batch", str(src), "-o", str(tmp_path / "out"), "-q", "--part-timeout", "5"], tmp_path,
                  env=_env(TMPDIR=str(temp)))
    seen = _wait_for(lambda: [p for p in temp.iterdir() if p.name.startswith("prep-gz-") and p != stale], 30, 0.02)
    proc.communicate(timeout=120)
    assert seen, "the gzip input was never unpacked"
    (entry,) = read_report(tmp_path / "out")["parts"]
    assert "timed out" in entry["error"], entry["error"]
    assert [p.name for p in temp.iterdir() if p.name.startswith("prep-gz-")] == []


# --------------------------------------------------------------------------- 7. one batch per OUT

def test_a_second_batch_into_the_same_out_is_refused(tmp_path):
    out = tmp_path / "out"
    first = _start(["batch", str(WHEELS), "-o", str(out), "--tolerance", "0.2", "-q"], tmp_path)
    # Its worker starts before it claims OUT (prep.jobs.worker.prestart): wait for the
    # claim, then for the worker that converts under it.
    assert _wait_for(lambda: (out / ".prep-lock").exists() and _workers(first.pid), 30)
    code, err = _run(["batch", str(PANEL), "-o", str(out), "--tolerance", COARSE, "-q"], tmp_path)
    assert code == EXIT_USAGE
    line = _one_error_line(err)
    assert f"output directory {out} is in use by another prep batch (pid {first.pid})" in line, line
    first.communicate(timeout=300)
    assert first.returncode == EXIT_OK
    assert [Path(e["source"]).name for e in read_report(out)["parts"]] == ["wheel_assembly.step"]
    assert not (out / ".prep-lock").exists()
    # Once the first is done, the next one runs.
    assert main(["batch", str(PANEL), "-o", str(out), "--tolerance", COARSE, "-q"]) == EXIT_OK


# --------------------------------------------------------------------------- 8. budgets before meshing

def test_every_budget_is_checked_before_any_part_is_meshed(tmp_path):
    from prep.kernel.read import read_cad
    from prep.kernel.tessellate import MeshSettings, mesh_prototype

    config = tmp_path / "tyre_budget.yaml"
    config.write_text('overrides:\n  - match: "tyre*"\n    max_triangles: 1000\n')
    code = main(["batch", str(WHEELS), "-o", str(tmp_path / "out"), "-c", str(config), "--tolerance", "0.2", "-q"])
    assert code == EXIT_PART_FAILED
    (entry,) = read_report(tmp_path / "out")["parts"]
    assert "part 'tyre'" in entry["error"] and "over the budget of 1,000" in entry["error"], entry["error"]
    # The body comes first in the file; meshing it alone takes longer than the whole failure.
    body = read_cad(WHEELS).prototypes[0]
    assert body.name == "body"
    t0 = time.perf_counter()
    mesh_prototype(body, MeshSettings(chord_tolerance_mm=0.2))
    body_seconds = time.perf_counter() - t0
    assert entry["seconds"] < body_seconds, (entry["seconds"], body_seconds)
