"""Worker processes for the batch: every file converted outside the batch's own process.

In:  tasks (source, output, settings[, cache hint]), a worker count, a per-file timeout.
Out: each file's report entry, passed to the caller's `finish` as it completes; a worker
     that crashed (a segfault inside OCCT: the signal is named), ran past the timeout or
     could not start gives a failed entry.
Units: seconds, MB.

Files convert in worker processes: OCCT can crash or hang on bad data, and a crash must
cost one file, not the batch. A worker converts one file at a time and is reused for the
next (`LocalPool`), so that its start-up (an interpreter, OCCT, the mesh stack: a second
or more) is paid once per worker rather than per file; a crash, a timeout or running out
of memory costs that worker, which a fresh one replaces. The batch's own process imports
none of the stages.

A worker never outlives its batch, however the batch ends (kill -9, killpg, `timeout`):
  * the kernel kills it when the batch dies (PR_SET_PDEATHSIG, where the batch started it
    from its main thread: the signal follows the thread that started the process), and
    kills its sewing child when it dies (the same, set in every child it forks);
  * a guardian process forked at its start (pure Python, so no OCCT call can hold it up)
    kills the worker's whole process group (the worker, the sewing child, the xatlas
    process) within GUARD_PERIOD_S when the batch or the worker is gone, or when a file
    runs PART_TIMEOUT_GRACE_S past the part timeout, which so holds with nobody watching;
  * a write the worker finishes after all is refused (`prep.atomic.writes_only_for`).
"""

from __future__ import annotations

import contextlib
import mmap
import multiprocessing
import os
import signal
import struct
import sys
import threading
import time
from collections import deque

GUARD_PERIOD_S = 0.25
# The batch kills a file at the part timeout; the guardian only when the batch has not
# (it is gone, or stuck): later, so that the batch's own "timed out" entry comes first.
PART_TIMEOUT_GRACE_S = 5.0
_PR_SET_PDEATHSIG = 1  # linux/prctl.h
# A worker's first message: its code runs. One that dies before sending it could not start
# (an interpreter that cannot be executed dies so, and the batch may not see the exec fail).
UP = "up"


def worker_main(conn, batch_pid: int | None = None, die_with_batch: bool = False) -> None:
    """Worker process: convert the files it is sent until it gets None. `batch_pid` is
    the batch process that started it (None: no guardian, as before); `die_with_batch`
    asks the kernel to kill it when the batch dies."""
    conn.send(UP)  # it runs: a death from here on is the file's, not the start's
    # Its own process group, so that killing the worker also kills the sewing child it
    # may have forked (prep.kernel.sew.sew's time bound), which would otherwise run on.
    os.setpgrp()
    # OCCT's STEP parser prints its errors ("*** ERR StepReaderData ...") with printf, past
    # its message system: from a worker they would land in the batch's stdout, among the
    # summary table's lines. A worker has nothing to say on stdout, so it goes to stderr.
    os.dup2(2, 1)
    deadline = None
    if batch_pid is not None:
        if die_with_batch:
            _die_with_parent()
        if os.getppid() != batch_pid:
            return  # the batch died while this process started
        deadline = _Deadline()
        _start_guardian(batch_pid, deadline, conn.fileno())
        from prep.atomic import writes_only_for

        writes_only_for(batch_pid)
        # The sewing child (a fork) dies with this worker, not just with the guardian.
        os.register_at_fork(after_in_child=_die_with_parent)
    # Here, not at the top: the batch imports this module too, and must not load the
    # stages (OCCT and the mesh stack) that only its workers run. Loaded before the first
    # task is read: a worker started at the command's entry (`prestart`) loads them while
    # the batch reads its settings and finds its files.
    from prep.pipeline import load_stages, run_task

    load_stages()

    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            _exit_now()  # the parent is gone (a Dask worker shut down): nothing left to do
        if message is None:
            _exit_now()
        # `sent`: when the batch sent it (CLOCK_MONOTONIC, one clock for every process),
        # from which the batch times the part too: a task that waited in the pipe while
        # this worker loaded the stages has had that time already.
        task, timeout, sent = message
        limit_memory(task[2].jobs.memory_limit_mb)
        # The compiled kernels' threads (prep.kernel.geometry.threads): this worker's share
        # of the cores, so that `jobs` workers do not each take them all.
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        os.environ["PREP_THREADS"] = str(max(1, cores // max(1, task[2].jobs.jobs)))
        if deadline is not None:
            deadline.set(sent + timeout + PART_TIMEOUT_GRACE_S)
        try:
            entry = run_task(*task)
        except MemoryError:  # raised outside convert_file's own handler (while reporting)
            entry = failed_entry(task[0], f"{task[0]}: out of memory", None)
        if deadline is not None:
            deadline.set(0.0)
        conn.send(entry)


def _exit_now() -> None:
    """End the worker without the interpreter's teardown, which frees OCCT's and the mesh
    stack's module state one object at a time: measured 1.2 s after a one-box batch, all
    of it waited for by the batch. Nothing of the worker's needs it: its outputs are
    renamed and synced before it answers, and its guardian then ends the process group."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):  # a closed or broken stream: nothing to flush
            stream.flush()
    os._exit(0)


def _die_with_parent() -> None:
    """Ask the kernel for SIGKILL when the parent dies (Linux; elsewhere the guardian does
    it alone)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)


class _Deadline:
    """A monotonic time shared with the guardian (an anonymous shared mapping survives the
    fork); 0 while no file is being converted."""

    def __init__(self):
        self._map = mmap.mmap(-1, 8)  # MAP_SHARED | MAP_ANONYMOUS
        self.set(0.0)

    def set(self, t: float) -> None:
        self._map[:8] = struct.pack("d", t)

    def get(self) -> float:
        return struct.unpack("d", self._map[:8])[0]


def _start_guardian(batch_pid: int, deadline: _Deadline, conn_fd: int) -> None:
    worker = os.getpid()
    pid = os.fork()
    if pid:
        return
    # The guardian: the worker's end of the batch's pipe must close when the worker dies,
    # or the batch would not see the crash until the guardian went too.
    try:
        os.close(conn_fd)
        while True:
            time.sleep(GUARD_PERIOD_S)
            if os.getppid() != worker:
                break  # the worker is gone (crashed, killed, or finished)
            if not _batch_alive(worker, batch_pid):
                break  # the batch is gone: the worker was reparented
            t = deadline.get()
            if t and time.monotonic() > t:
                break  # past the part timeout and nobody killed it
        if os.getpgid(0) == worker:
            os.killpg(worker, signal.SIGKILL)  # the worker's group, this process too
        else:  # setpgrp failed: the group may be the batch's own, so only the worker
            os.kill(worker, signal.SIGKILL)
    finally:
        os._exit(0)


def _batch_alive(worker: int, batch_pid: int) -> bool:
    """Whether the worker's parent is still the batch: /proc's record of the worker's
    parent, which changes the moment the batch dies (a batch not yet reaped by its own
    parent still answers kill(pid, 0)); where there is no /proc, kill(pid, 0)."""
    try:
        with open(f"/proc/{worker}/stat", "rb") as fh:
            stat = fh.read()
        # "pid (comm) state ppid ...": comm may hold spaces and parentheses.
        return int(stat[stat.rindex(b")") + 2:].split()[1]) == batch_pid
    except (OSError, ValueError, IndexError):
        pass
    try:
        os.kill(batch_pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


def exit_reason(code: int | None) -> str:
    """A worker's exit code in words: "signal SIGSEGV", "exit code 1"."""
    if code is None:
        return "no exit status"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = str(-code)
        return f"signal {name}"
    return f"exit code {code}"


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
    from prep.pipeline import STAGE_MODULES

    for name in ("scipy.linalg", *STAGE_MODULES, "prep.mesh.lod", "pymeshlab"):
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
        self.released = False  # told to exit (`release`): takes no task more
        self.up = False  # its worker has said `UP`

    def spawn(self) -> None:
        """Start this slot's worker process, with no task yet. Raises OSError (or another
        multiprocessing error) when it cannot be started."""
        parent, child = self.ctx.Pipe()
        # Not a daemon: a daemonic process may not fork the sewing child. run_batch
        # stops every worker in its `finally`, so none outlives the batch.
        main = threading.current_thread() is threading.main_thread()
        proc = self.ctx.Process(target=worker_main, args=(child, os.getpid(), main), daemon=False)
        try:
            proc.start()
        finally:
            child.close()
        self.proc, self.conn, self.up = proc, parent, False

    def start(self, task, timeout: float = float("inf")) -> None:
        """Send `task` to the worker (started first where there is none); `timeout` is the
        part timeout, which the worker's guardian holds it to. Raises OSError (or another
        multiprocessing error) when no worker process can be started."""
        if self.released:
            self.kill()  # it is exiting: a fresh one takes the task
        if self.proc is None or not self.proc.is_alive():
            self.spawn()
        self.started = time.monotonic()
        self.conn.send((task, timeout, self.started))
        self.task = task

    def kill(self) -> None:
        if self.proc is not None:
            pid = self.proc.pid
            try:
                os.killpg(pid, signal.SIGKILL)  # the worker and its children
            except (ProcessLookupError, PermissionError):
                pass  # the group is gone already (or was never made: died at start)
            self.proc.kill()
            self.proc.join()
            from prep.kernel.formats import remove_gz_copies

            remove_gz_copies(pid)  # a gzip input it was unpacking when it died
        self.proc = self.conn = self.task = None
        self.released = False

    def release(self) -> None:
        """Tell an idle worker to exit, without waiting for it: it ends while the batch
        writes its report, and `stop` then only reaps it."""
        if self.proc is not None and self.task is None and not self.released:
            with contextlib.suppress(OSError):  # it may have died meanwhile: stop() copes
                self.conn.send(None)
            self.released = True

    def stop(self) -> None:
        if self.proc is not None and self.proc.is_alive():
            with contextlib.suppress(OSError):  # it may die meanwhile: kill() copes
                if not self.released:
                    self.conn.send(None)
                self.proc.join(timeout=10)
        self.kill()

    def exit_code(self) -> int | None:
        """The worker's exit code once it has ended (a crash closes the pipe a moment
        before the process is gone)."""
        if self.proc is None:
            return None
        self.proc.join(timeout=5)
        return self.proc.exitcode


def failed_entry(src: str, error: str, seconds: float | None) -> dict:
    """The report entry of a file whose worker gave no result (`WorkerFailure`)."""
    from prep.report.records import WorkerFailure

    return WorkerFailure(source=src, error=error, seconds=seconds).to_dict()


def ran_out_of_memory(entry: dict) -> bool:
    """Whether a worker's entry says its file ran out of memory (`prep.pipeline.convert_file`
    words it so): that worker is replaced, since what it holds after a failed allocation
    (fragmented heap, OCCT's state after Standard_OutOfMemory) is no start for the next file."""
    return entry.get("status") == "failed" and "out of memory" in (entry.get("error") or "")


class LocalPool:
    """Up to `jobs` worker processes, converting tasks (source, output, settings[, hint]) as
    they are submitted; each entry goes to `finish` as its file completes, each start to
    `started(source)`.

    A worker is started with its first task, so that it loads OCCT while the batch is still
    checking its other inputs, and is then reused for the next tasks: the start-up (a
    fresh interpreter, OCCT and the mesh stack, a second or more) is paid once per worker,
    not per file. One that crashed, ran past `timeout` or ran out of memory is replaced
    by a fresh one for the next task. Given `slots`, it runs on those and leaves them
    running for the caller's next pool (`close` stops only the workers it started).
    """

    def __init__(self, jobs: int, timeout: float, finish, started=None, slots: list | None = None):
        from prep.kernel.formats import remove_gz_copies

        remove_gz_copies()  # left by the workers of a batch that was killed
        self.jobs, self.timeout, self.finish, self.started = max(1, jobs), timeout, finish, started
        self.keep = slots is not None
        self.slots: list[Slot] = list(slots or ())
        if not self.keep and _PRESTARTED:
            self.slots.append(_PRESTARTED.pop())  # started at the command's entry: this pool's now
        self.pending: deque = deque()
        # spawn: a forked child would inherit OCCT's global state and threads mid-flight.
        self._ctx = multiprocessing.get_context("spawn")

    def submit(self, task: tuple) -> None:
        """Queue `task`; it starts at once where a worker is free or one more may start."""
        self.pending.append(task)
        self._feed()

    def _feed(self) -> None:
        while self.pending:
            slot = next((s for s in self.slots if s.task is None), None)
            if slot is None:
                if self.keep or len(self.slots) >= self.jobs:
                    return
                slot = Slot(self._ctx)
                self.slots.append(slot)
            task = self.pending.popleft()
            try:
                slot.start(task, self.timeout)
            except Exception as err:  # fork/exec failed: no process, so no file converts here
                slot.kill()
                why = " ".join(str(err).split()) or type(err).__name__
                self.finish(failed_entry(task[0], f"{task[0]}: could not start a worker process "
                                         f"({type(err).__name__}: {why})", None))
                continue
            if self.started:
                self.started(task[0])

    def run(self) -> None:
        """Until every submitted task has finished."""
        from multiprocessing.connection import wait

        timeout = self.timeout
        while self.pending or any(s.task for s in self.slots):
            self._feed()
            busy = [s for s in self.slots if s.task]
            if not busy:
                continue
            now = time.monotonic()
            next_deadline = min(s.started + timeout for s in busy)
            ready = wait([s.conn for s in busy], timeout=max(0.0, min(next_deadline - now, 5.0)))
            for slot in busy:
                src = slot.task[0]
                if slot.conn in ready:
                    try:
                        entry = slot.conn.recv()
                    except (EOFError, OSError):
                        late = time.monotonic() - slot.started > timeout
                        code = slot.exit_code()
                        limit = slot.task[2].jobs.memory_limit_mb
                        up = slot.up
                        slot.kill()
                        if not up:
                            self.finish(failed_entry(src, f"{src}: could not start a worker process (it ended "
                                                     f"before running, {exit_reason(code)})", None))
                            continue
                        if late:  # its guardian killed it: the batch was held up past the deadline
                            self.finish(failed_entry(src, f"{src}: timed out after {timeout:g} s (part_timeout_s); "
                                                     "the worker was killed", timeout))
                            continue
                        why = (f"; memory_limit_mb is {limit:g}, so it may have run out of memory"
                               if limit else "")
                        if code == -signal.SIGKILL and not limit:
                            why = "; killed from outside the batch (the kernel's out-of-memory killer?)"
                        self.finish(failed_entry(src, f"{src}: the worker process crashed ({exit_reason(code)}) "
                                                 f"inside OCCT on this file{why}", None))
                        continue
                    if entry == UP:
                        slot.up = True
                        continue
                    slot.task = None
                    if ran_out_of_memory(entry):
                        slot.stop()  # the next task starts a fresh worker in this slot
                    self.finish(entry)
                elif time.monotonic() - slot.started > timeout:
                    slot.kill()
                    self.finish(failed_entry(src, f"{src}: timed out after {timeout:g} s (part_timeout_s); "
                                             "the worker was killed", timeout))

    def release(self) -> None:
        """Tell the idle workers this pool started to exit, without waiting (`Slot.release`)."""
        if not self.keep:
            for slot in self.slots:
                slot.release()

    def close(self) -> None:
        """Stop the workers this pool started (every one, however the batch ends)."""
        if not self.keep:
            for slot in self.slots:
                slot.stop()


# The worker `prestart` started, until the first LocalPool takes it.
_PRESTARTED: list[Slot] = []


def prestart() -> None:
    """Start one worker process now, at the command's entry, before it has read its
    settings or found its files: the worker loads OCCT and the stages (a second or more)
    while this process does that, and the first `LocalPool` takes it as its first slot.
    `discard_prestarted` kills it where no pool took it (a usage error, every file cached,
    a Dask run). A worker that cannot start here is started again, and its failure
    reported, by the pool."""
    if _PRESTARTED:
        return
    slot = Slot(multiprocessing.get_context("spawn"))
    try:
        slot.spawn()
    except Exception:  # noqa: BLE001 - the pool tries again and reports why
        slot.kill()
        return
    _PRESTARTED.append(slot)


def discard_prestarted() -> None:
    """Kill the prestarted worker if no pool took it: it holds nothing yet, so nothing
    is lost, and the command does not wait for it to finish loading."""
    while _PRESTARTED:
        _PRESTARTED.pop().kill()


def run_local(tasks: list[tuple], jobs: int, timeout: float, finish, started=None,
              slots: list | None = None) -> None:
    """Run `tasks` (source, output, settings) on `jobs` worker processes (`LocalPool`), or
    on the given `slots`, which are then kept running for the caller's next call."""
    pool = LocalPool(jobs, timeout, finish, started, slots)
    try:
        for task in tasks:
            pool.submit(task)
        pool.run()
    finally:
        pool.close()
