"""Worker processes for the batch: each file converted in a process of its own.

In:  tasks (source, output, settings[, cache hint]), a worker count, a per-file timeout.
Out: each file's report entry, passed to the caller's `finish` as it completes; a worker
     that crashed (a segfault inside OCCT) or ran past the timeout gives a failed entry.
Units: seconds, MB.

Each file runs in a separate process: OCCT can crash or hang on bad data, and a crash
must cost one file, not the batch.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time

from prep.pipeline import convert_file


def worker_main(conn) -> None:
    """Worker process: convert the files it is sent until it gets None."""
    # Its own process group, so that killing the worker also kills the sewing child it
    # may have forked (prep.kernel.sew.sew's time bound), which would otherwise run on.
    os.setpgrp()
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return  # the parent is gone (a Dask worker shut down): nothing left to do
        if task is None:
            return
        limit_memory(task[2].jobs.memory_limit_mb)
        try:
            entry = convert_file(*task)
        except MemoryError:  # raised outside convert_file's own handler (while reporting)
            entry = failed_entry(task[0], f"{task[0]}: out of memory", None)
        conn.send(entry)


def limit_memory(limit_mb: float | None) -> None:
    """Cap this process's data (heap and anonymous mappings) at `limit_mb`.

    RLIMIT_DATA rather than RLIMIT_AS: OCCT's and glibc's threads reserve address space
    they never touch (64 MiB malloc arenas, thread stacks), which RLIMIT_AS counts and
    RLIMIT_DATA, since Linux 4.7, does not until it is made writable. Children (the sewing
    fork, the xatlas process) inherit the cap.
    """
    if limit_mb is None:
        return
    import importlib
    import resource

    # Load the libraries first: their start-up allocations are not the file's, and
    # OpenBLAS (under scipy) retries a failed allocation at load forever (seen: a worker
    # spinning for 10 minutes under a 300 MB cap) instead of failing.
    for name in ("scipy.linalg", "scipy.spatial", "prep.kernel.read", "prep.kernel.sew", "prep.kernel.tessellate",
                 "prep.mesh.heal", "prep.mesh.uv", "prep.mesh.tangents", "prep.gltf.write", "prep.mesh.lod", "pymeshlab"):
        try:
            importlib.import_module(name)
        except ImportError:
            pass

    limit = int(limit_mb * 2**20)
    _, hard = resource.getrlimit(resource.RLIMIT_DATA)
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_DATA, (limit, hard))


class Slot:
    """One worker process and the file it is converting."""

    def __init__(self, ctx):
        self.ctx = ctx
        self.proc = None
        self.conn = None
        self.task = None
        self.started = 0.0

    def start(self, task) -> None:
        if self.proc is None or not self.proc.is_alive():
            parent, child = self.ctx.Pipe()
            # Not a daemon: a daemonic process may not fork the sewing child. run_batch
            # stops every worker in its `finally`, so none outlives the batch.
            self.proc = self.ctx.Process(target=worker_main, args=(child,), daemon=False)
            self.proc.start()
            child.close()
            self.conn = parent
        self.conn.send(task)
        self.task = task
        self.started = time.monotonic()

    def kill(self) -> None:
        if self.proc is not None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)  # the worker and its children
            except (ProcessLookupError, PermissionError):
                pass  # the group is gone already (or was never made: died at start)
            self.proc.kill()
            self.proc.join()
        self.proc = self.conn = self.task = None

    def stop(self) -> None:
        if self.proc is not None and self.proc.is_alive():
            self.conn.send(None)
            self.proc.join(timeout=10)
        self.kill()


def failed_entry(src: str, error: str, seconds: float | None) -> dict:
    """The report entry of a file whose worker gave no result (`WorkerFailure`)."""
    from prep.report.records import WorkerFailure

    return WorkerFailure(source=src, error=error, seconds=seconds).to_dict()


def run_local(tasks: list[tuple], jobs: int, timeout: float, finish, started=None,
               slots: list | None = None) -> None:
    """Run `tasks` (source, output, settings) on `jobs` worker processes, or on the given
    `slots`, which are then kept running for the caller's next call."""
    from multiprocessing.connection import wait

    pending = list(reversed(tasks))  # pop() from the end keeps the input order
    keep = slots is not None
    if slots is None:
        # spawn: a forked child would inherit OCCT's global state and threads mid-flight.
        ctx = multiprocessing.get_context("spawn")
        slots = [Slot(ctx) for _ in range(max(1, min(jobs, len(pending))))]
    try:
        while pending or any(s.task for s in slots):
            for slot in slots:
                if slot.task is None and pending:
                    slot.start(pending.pop())
                    if started:
                        started(slot.task[0])
            busy = [s for s in slots if s.task]
            now = time.monotonic()
            next_deadline = min(s.started + timeout for s in busy)
            ready = wait([s.conn for s in busy], timeout=max(0.0, min(next_deadline - now, 5.0)))
            for slot in busy:
                src = slot.task[0]
                if slot.conn in ready:
                    try:
                        entry = slot.conn.recv()
                    except (EOFError, OSError):
                        code = slot.proc.exitcode if slot.proc else None
                        limit = slot.task[2].jobs.memory_limit_mb
                        slot.kill()
                        why = (f"; memory_limit_mb is {limit:g}, so it may have run out of memory"
                               if limit else "")
                        finish(failed_entry(src, f"{src}: the worker process crashed (exit code {code}) "
                                            f"inside OCCT on this file{why}", None))
                        continue
                    slot.task = None
                    finish(entry)
                elif time.monotonic() - slot.started > timeout:
                    slot.kill()
                    finish(failed_entry(src, f"{src}: timed out after {timeout:g} s (part_timeout_s); "
                                        "the worker was killed", timeout))
    finally:
        if not keep:
            for slot in slots:
                slot.stop()
