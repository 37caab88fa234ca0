"""Process pools for simulation work (recording, experts, rollouts), stopped at once on Ctrl-C."""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from typing import Any

_JOIN_S = 5.0


@contextlib.contextmanager
def spawn_pool(workers: int, initializer: Callable[..., None] | None = None,
               initargs: tuple[Any, ...] = ()) -> Iterator[ProcessPoolExecutor]:
    """A ``ProcessPoolExecutor`` of spawned workers. Leaving the block by an exception (a
    KeyboardInterrupt, a failed job) terminates the workers instead of waiting for their jobs:
    ``shutdown(cancel_futures=True)`` still waits for every job already handed to a worker,
    minutes of rollouts, while the CPU stays busy."""
    # Spawned, not forked: a forked child inherits the parent's EGL context and hangs.
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_worker_start, initargs=(initializer, initargs))
    try:
        yield pool
    except BaseException:
        _stop_now(pool)
        raise
    pool.shutdown(wait=True)


def _worker_start(initializer: Callable[..., None] | None, initargs: tuple[Any, ...]) -> None:
    # Ctrl-C signals the whole process group. A worker that took it as its job's exception
    # would report that job failed and start the next; the parent alone decides what stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if initializer is not None:
        initializer(*initargs)


def _stop_now(pool: ProcessPoolExecutor) -> None:
    # No public handle on the workers before Python 3.14's terminate_workers().
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()
    for process in processes:
        process.join(_JOIN_S)
        if process.is_alive():
            process.kill()
            process.join()
