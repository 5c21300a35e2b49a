"""The Dask side of a sweep: the cluster, the tasks, and the results as they arrive.

Two ways to get workers, one code path after that:

* embedded (the default): a ``dask.distributed`` LocalCluster of ``workers`` processes on
  this machine, one thread each (the solvers are single-threaded C++; processes sidestep
  the GIL), its web server on a free port, BLAS pinned to one thread per worker
  (:data:`WORKER_ENV`) so that N workers use N cores;
* ``--scheduler ADDRESS``: a client of an existing Dask cluster (``dask scheduler`` and
  ``dask worker`` started elsewhere, with this package installed on every worker, and the
  config's DEM table, when it is a file, at the same path).  An address that cannot be
  reached within ``timeout`` seconds is an :class:`InputError` naming it (exit 2).

The context (config, job, key map: a few kB) is scattered to the workers once; each chunk
is one task (:func:`gtmms_casadi.sweep.runner.run_chunk`); results are taken in the order
they finish and handed to the store and the progress bar.  A task lost with its worker
(e.g. a crashed process, after Dask's own retries) becomes rows of status ``error`` naming
what happened, so the file still has every scenario.  Ctrl-C (KeyboardInterrupt) cancels
what is pending; the store keeps what arrived (:mod:`.store`).

Ctrl-C in a terminal sends SIGINT to the whole process group, the embedded workers
included: each would die in a KeyboardInterrupt traceback of its event loop (about 30
lines per worker) before the driver has said "interrupted".  The embedded workers therefore
ignore SIGINT (:class:`IgnoreSigint`, a worker plugin, so a worker the nanny restarts
ignores it too); the driver alone handles the interrupt and closes the cluster, which stops
them.  Workers of a ``--scheduler`` cluster are not this terminal's and are left alone.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from contextlib import contextmanager

from distributed.diagnostics.plugin import WorkerPlugin

from ..errors import InputError

#: Environment of each embedded worker process: one BLAS / OpenMP thread.
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: Seconds to wait for ``--scheduler``.
CONNECT_TIMEOUT_S = 10.0


@contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None,
                timeout: float = CONNECT_TIMEOUT_S):
    """A ``distributed.Client``: of ``scheduler``, or of an embedded LocalCluster of
    ``workers`` processes (default: the cores); closed on exit."""
    from distributed import Client, LocalCluster

    logging.getLogger("tornado.application").addFilter(_drop_sync_cancel_race)
    if scheduler:
        try:
            client = Client(scheduler, timeout=timeout)
        except Exception as exc:   # noqa: BLE001 - OSError, TimeoutError, ValueError, ...
            raise InputError(f"--scheduler {scheduler}: cannot reach the Dask scheduler "
                             f"within {timeout:g} s ({type(exc).__name__}: {exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = workers or os.cpu_count() or 1
    for k, v in WORKER_ENV.items():   # inherited by the spawned worker processes
        os.environ.setdefault(k, v)
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=":0", silence_logs=logging.ERROR,
                           env=dict(WORKER_ENV))
    client = Client(cluster)
    try:
        client.register_plugin(IgnoreSigint(), name="gtmms-ignore-sigint")
        yield client
    finally:
        _close_quietly(client, cluster)


class IgnoreSigint(WorkerPlugin):
    """Dask worker plugin: the worker process ignores SIGINT (module docstring).

    ``setup`` runs on the worker's event loop, in the main thread of its process, where
    ``signal.signal`` may be called; it replaces asyncio's own SIGINT handler."""

    idempotent = True

    def setup(self, worker) -> None:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)


def _drop_sync_cancel_race(record: logging.LogRecord) -> bool:
    """Logging filter for ``tornado.application``: drop the one traceback a Ctrl-C can leave.

    When the interrupt lands inside ``distributed.utils.sync`` before its coroutine has
    started, the ``cancel`` callback it schedules reads a variable not yet assigned, and
    the event loop thread logs that ``NameError`` ("cannot access free variable 'future'")
    to the terminal after the driver's "interrupted".  Nothing was left running: the
    coroutine it would cancel had not begun.  Every other record passes."""
    exc = record.exc_info[1] if record.exc_info else None
    if not isinstance(exc, NameError) or "future" not in str(exc):
        return True
    tb = exc.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    code = tb.tb_frame.f_code if tb is not None else None
    return not (code is not None and code.co_name == "cancel"
                and code.co_filename.replace("\\", "/").endswith("distributed/utils.py"))


def _close_quietly(client, cluster) -> None:
    """Close the embedded cluster; its shutdown chatter stays off the terminal: lost
    heartbeats, and after Ctrl-C the scheduler's CRITICAL "Closed comm ... cancelled-keys"
    tracebacks for each task cancelled while the client disconnects (the scheduler runs in
    this process; the tasks' fate is already in the results file)."""
    quiet = logging.CRITICAL + 1
    logging.getLogger("distributed").setLevel(quiet)
    for name in list(logging.root.manager.loggerDict):
        if name.startswith("distributed."):
            logging.getLogger(name).setLevel(quiet)
    for thing in (client, cluster):
        try:
            thing.close(timeout=10)
        except Exception:   # noqa: BLE001 - closing after an interrupt may race
            pass


def worker_count(client) -> int:
    """Worker threads of the cluster (how many tasks run at once)."""
    return max(1, sum(client.nthreads().values()))


def run_tasks(client, ctx, chunks, on_rows) -> None:
    """Submit every chunk ((ids, rows, coords): scenario ids, values, design coordinates)
    and call ``on_rows(rows)`` as each finishes."""
    from distributed import as_completed

    from .runner import run_chunk

    ctx_future = client.scatter(ctx, broadcast=True, hash=False)
    futures = {}
    for ids, rows, coords in chunks:
        f = client.submit(run_chunk, ctx_future, ids, rows, coords, pure=False)
        futures[f] = (ids, rows)
    try:
        for f in as_completed(list(futures)):
            try:
                rows = f.result()
            except KeyboardInterrupt:
                raise
            except Exception as exc:   # noqa: BLE001 - a lost task is rows, not a crash
                rows = lost_rows(ctx, *futures[f], exc)
            on_rows(rows)
    finally:
        pending = [f for f in futures if not f.done()]
        if pending:
            client.cancel(pending)


def lost_rows(ctx, ids, rows, exc) -> list[dict]:
    """Rows of status ``error`` for a task that never returned (its worker died)."""
    message = f"task lost: {type(exc).__name__}: {exc}"
    return [{"scenario": int(sid), **{v.name: float(x) for v, x in zip(ctx.keymap.varied, r)},
             "status": "error", "message": message, "start": "", "solver_status": ""}
            for sid, r in zip(ids, rows)]


def progress_bar(total: int, done: int):
    """tqdm on stderr: scenarios done, rate and ETA."""
    from tqdm import tqdm

    return tqdm(total=total, initial=done, unit="scenario", file=sys.stderr,
                desc="gtmms sweep", mininterval=0.5, smoothing=0.1, dynamic_ncols=True)
