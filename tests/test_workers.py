"""The simulation process pool: an interrupt in the parent stops busy workers at once."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from foam.workers import spawn_pool

BUSY_S = 120


def _busy_after_saying_so(folder: str) -> int:
    """A job that takes minutes, like a batch of rollouts; it says when it started."""
    Path(folder, str(os.getpid())).touch()
    time.sleep(BUSY_S)
    return os.getpid()


def _interrupt_seen_by_worker() -> bool:
    """Ctrl-C signals the whole process group; the worker must not take it as its own."""
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.2)
    return True


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as stat:  # a zombie is gone for our purpose
        return stat.read().split(") ")[-1][0] != "Z"


def test_an_interrupt_stops_busy_workers_instead_of_waiting_for_their_jobs(tmp_path):
    started = time.monotonic()
    with pytest.raises(KeyboardInterrupt), spawn_pool(2) as pool:
        [pool.submit(_busy_after_saying_so, str(tmp_path)) for _ in range(6)]
        while len(list(tmp_path.iterdir())) < 2:
            assert time.monotonic() - started < 60, "the workers never started"
            time.sleep(0.05)
        raise KeyboardInterrupt
    assert time.monotonic() - started < BUSY_S / 2, "the pool waited for its running jobs"
    pids = [int(p.name) for p in tmp_path.iterdir()]
    assert len(pids) == 2 and not any(_alive(pid) for pid in pids)


def test_a_worker_ignores_the_interrupt_and_a_clean_exit_waits_for_the_jobs():
    with spawn_pool(1) as pool:
        first = pool.submit(_interrupt_seen_by_worker)
        second = pool.submit(abs, -3)
        try:
            survived = first.result()
        except KeyboardInterrupt:  # re-raised here, it would also stop pytest itself
            pytest.fail("the worker took the interrupt as its job's exception")
    assert survived is True and second.result() == 3
