"""training.pool.run_pool: every task recorded once, wherever it runs."""

from __future__ import annotations

import os

import pytest

from training.pool import run_pool


def _where(task: int) -> tuple[int, int]:
    if task < 0:
        raise ValueError(f"task {task} refused")
    return task, os.getpid()


def test_here_runs_the_last_task_in_this_process_and_the_others_in_workers():
    got: dict[int, int] = {}
    run_pool(_where, [0, 1, 2], 2, got.__setitem__, here=True)
    assert sorted(got) == [0, 1, 2]
    assert got[2] == os.getpid()  # the last task: here
    assert got[0] != os.getpid() and got[0] == got[1]  # the others: the one worker left
    spawned: dict[int, int] = {}
    run_pool(_where, [0, 1, 2], 2, spawned.__setitem__)
    assert os.getpid() not in spawned.values()


def test_a_task_that_fails_here_raises_and_leaves_no_worker():
    import multiprocessing as mp

    with pytest.raises(ValueError, match="task -1 refused"):
        run_pool(_where, [0, -1], 2, lambda *_: None, here=True)
    assert mp.active_children() == []


def _sleep_long() -> None:
    import time

    time.sleep(60)


def test_a_local_pool_starts_its_workers_at_once_and_run_pool_uses_them():
    import multiprocessing as mp

    from training.pool import LocalPool

    with LocalPool(2) as pool:
        workers = {p.pid for p in mp.active_children()}
        assert len(workers) == 2 and os.getpid() not in workers  # both running before any task is given
        got: dict[int, int] = {}
        run_pool(_where, [0, 1, 2, 3], 99, got.__setitem__, pool=pool)  # `workers` is the pool's, not 99
        assert sorted(got) == [0, 1, 2, 3] and set(got.values()) <= workers
    assert mp.active_children() == []


def test_closing_a_local_pool_without_waiting_kills_a_running_job():
    import multiprocessing as mp
    import time

    from training.pool import LocalPool

    pool = LocalPool(1, warm=_sleep_long)
    time.sleep(1.0)  # the worker is in its minute-long start-up job
    t0 = time.perf_counter()
    pool.close(wait_for_workers=False)
    pool.executor.shutdown(wait=True)
    assert time.perf_counter() - t0 < 10
    assert mp.active_children() == []
