"""The batch on a Dask distributed cluster: a scheduler's address, or a local cluster.

In:  tasks (source, output, settings[, cache hint]), the settings (`scheduler`), a worker
     count, a per-file timeout.
Out: each file's report entry, passed to the caller's `finish` as it completes.
Units: seconds.
"""

from __future__ import annotations

import hashlib
import multiprocessing

from prep.errors import PrepError
from prep.jobs.worker import Slot, failed_entry, run_local
from prep.pipeline import convert_file


def run_dask(tasks: list[tuple], settings, jobs: int, timeout: float, finish) -> None:
    """Run `tasks` on a Dask distributed cluster: `settings.jobs.scheduler`, or a local cluster
    of `jobs` single-threaded worker processes. Each task converts in a worker process of
    its own inside the Dask worker (`dask_task`), so a crash or hang in OCCT costs that
    file, as locally, and not a Dask worker."""
    import dask
    from distributed import Client, LocalCluster, as_completed

    # Dask workers are daemonic by default, and a daemonic process may not start the
    # conversion process.
    with dask.config.set({"distributed.worker.daemon": False}):
        cluster = None
        try:
            if settings.jobs.scheduler:
                try:
                    client = Client(settings.jobs.scheduler, timeout=30)
                except (OSError, TimeoutError) as err:
                    raise PrepError(f"cannot reach the Dask scheduler {settings.jobs.scheduler} ({err})") from None
            else:
                cluster = LocalCluster(n_workers=max(1, min(jobs, len(tasks))), threads_per_worker=1,
                                       processes=True, dashboard_address=None)
                client = Client(cluster)
            with client:
                futures = {client.submit(dask_task, task, timeout, pure=False,
                                         key=f"prep-{i}-{hashlib.sha256(task[0].encode()).hexdigest()[:12]}"):
                           task[0] for i, task in enumerate(tasks)}
                for fut in as_completed(futures):
                    src = futures[fut]
                    try:
                        entry = fut.result()
                    except Exception as err:  # the Dask worker itself died, or the task could not run
                        entry = failed_entry(src, f"{src}: the Dask task failed ({type(err).__name__}: "
                                             f"{str(err).splitlines()[0] if str(err) else ''})", None)
                    finish(entry)
                # Let each Dask worker end its conversion process now, while it can: a
                # worker shut down with one still waiting is killed after a grace period.
                try:
                    client.run(stop_dask_slot)
                except Exception:  # a worker already gone: nothing to stop there
                    pass
        finally:
            if cluster is not None:
                cluster.close()


_DASK_SLOT = None


def stop_dask_slot() -> None:
    """Run on each Dask worker at the end of a batch: stop its conversion process."""
    global _DASK_SLOT
    if _DASK_SLOT is not None:
        _DASK_SLOT.stop()
        _DASK_SLOT = None


def dask_task(task: tuple, timeout: float) -> dict:
    """One conversion inside a Dask worker, in a conversion process kept per Dask worker."""
    global _DASK_SLOT
    if multiprocessing.current_process().daemon:
        # A daemonic Dask worker (an external cluster started without
        # DASK_DISTRIBUTED__WORKER__DAEMON=False) cannot start one: convert in place.
        return convert_file(*task)
    if _DASK_SLOT is None:
        import atexit

        _DASK_SLOT = Slot(multiprocessing.get_context("spawn"))
        # Before multiprocessing's own exit handler, which would join the conversion
        # process while it still waits for work from us.
        atexit.register(_DASK_SLOT.stop)
    out: list[dict] = []
    run_local([task], 1, timeout, out.append, slots=[_DASK_SLOT])
    return out[0]
