"""Per-view work in worker processes, results in order: the ``--jobs`` of ``citrusmap map`` and
``citrusmap detect`` (:func:`pipeline.perceive.perceive_views`).

Why processes and a fork server: the work is Python and OpenCV on one view at a time, so threads
would share one interpreter; and the caller may hold an open SQLite map and GTSAM's threads, which
a plain ``fork`` would copy into every worker.  The workers fork from a clean server process
instead, and each runs OpenCV on one thread (the workers share the cores).  Like every
``multiprocessing`` start method but ``fork``, the workers import the caller's main module again,
so it must be a file (the ``citrusmap`` command, a script, ``python -m``), not standard input.

Not used for the canopy cloud's dense stereo: OpenCV's SGBM already runs on every core, and two
workers of one thread each built the cloud of 40 views no faster than one process (7.1–9.0 s
against 7.8–8.5 s, the 2-core AMD EPYC, 2026-12-25).
"""
from __future__ import annotations

import collections
import concurrent.futures
import multiprocessing


def ordered_map(fn, items, jobs: int, initializer=None, initargs=(), preload=()):
    """Yield ``fn(item)`` for each of ``items``, in their order, computed in ``jobs`` worker
    processes at most ``2 · jobs`` items ahead of the caller.

    Parameters
    ----------
    fn : a module-level function (it is sent to the workers by name).
    items : the inputs (each is pickled to a worker).
    jobs : worker processes (≥ 1; 1 still uses one worker: callers run ``fn`` themselves then).
    initializer, initargs : run once in each worker before any item, e.g. to hold the state
        every item shares (sent once per worker, not once per item).
    preload : modules the fork server imports once, so that the workers start with them (only
        the first pool of a process starts the server; later pools reuse it).

    An exception raised by ``fn`` in a worker is raised here when the caller reaches that item;
    items not reached yet are cancelled when the caller stops (an error, or closing the generator).
    """
    context = multiprocessing.get_context("forkserver")
    if preload:
        context.set_forkserver_preload(list(preload))
    queued = iter(items)
    pending: collections.deque = collections.deque()
    with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=context, initializer=_start,
                                                initargs=(initializer, tuple(initargs))) as pool:
        try:
            def submit_next() -> None:
                item = next(queued, _END)
                if item is not _END:
                    pending.append(pool.submit(fn, item))

            for _ in range(2 * jobs):
                submit_next()
            while pending:
                result = pending.popleft().result()
                submit_next()
                yield result
        finally:
            for future in pending:
                future.cancel()


_END = object()


def _start(initializer, initargs) -> None:
    import cv2

    cv2.setNumThreads(1)  # the workers share the cores: one OpenCV thread each
    if initializer is not None:
        initializer(*initargs)
