"""One home for running tasks in parallel: local worker processes that die with their parent, or Ray tasks.

:func:`run_pool` calls ``record(*fn(task))`` for every task, in this process, as the results arrive. Locally the
workers are spawned processes with one BLAS / torch thread each (the cores are the workers); each one exits when
its parent dies, by ``kill -9`` included (:func:`worker_init`), so no worker outlives the command that started it.
With ``backend="ray"`` the tasks run on a Ray cluster (the optional ``ray`` extra).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

__all__ = ["BACKENDS", "LocalPool", "check_ray_address", "import_ray", "run_pool", "worker_init"]

BACKENDS = ("local", "ray")
_WATCHDOG_PERIOD = 0.25  # [s] how often a worker checks that its parent is alive
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
RAY_CONNECT_TIMEOUT = 30.0
"""[s] how long :func:`run_pool` waits for a Ray cluster at an ``address`` before it gives up with an error."""


def worker_init(parent_pid: int, torch_threads: bool = False) -> None:
    """Worker initializer: die with the parent; with ``torch_threads``, torch computes on one thread.

    Linux: the kernel sends SIGKILL when the parent exits (``prctl(PR_SET_PDEATHSIG)``). Elsewhere, and as a
    fallback, a daemon thread exits the worker once ``os.getppid()`` is no longer ``parent_pid`` (every 0.25 s).
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True, name="parent-watchdog").start()
    if torch_threads:
        import torch

        torch.set_num_threads(1)


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(_WATCHDOG_PERIOD)
    os._exit(1)


def import_ray() -> Any:
    """The ``ray`` module, or a ``ValueError`` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ValueError('--backend ray needs Ray, which is not installed: pip install -e ".[ray]"') from None
    return ray


def run_pool(
    fn: Callable[[Any], tuple],
    tasks: Iterable[Any],
    workers: int,
    record: Callable[..., Any],
    backend: str = "local",
    address: str | None = None,
    torch_threads: bool = False,
    here: bool = False,
    pool: LocalPool | None = None,
) -> None:
    """``record(*fn(task))`` for every task as results arrive.

    ``backend="local"``: in this process (``workers`` ≤ 1) or in ``workers`` spawned processes that exit when this
    process dies. ``backend="ray"``: as Ray tasks of one CPU each, on a local instance of ``workers`` CPUs or on the
    cluster at ``address`` (refused after :data:`RAY_CONNECT_TIMEOUT` s when nothing answers there). ``fn`` must be
    importable (a module-level function) and return a tuple; ``record`` runs here. ``torch_threads``: each local
    worker runs torch on one thread (for tasks that use torch). ``here``: this process, which would only wait, runs
    the last task itself (on one torch thread with ``torch_threads``) while one worker fewer runs the others: a
    worker's start-up (importing torch) is saved, for short jobs. Interrupted (an exception in ``fn`` here or in
    ``record``, Ctrl-C): the pending tasks are cancelled and the workers end. ``pool``: the local workers to use
    (a :class:`LocalPool` started earlier, which the caller closes) instead of ``workers`` new ones.
    """
    tasks = list(tasks)
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r} is not one of {', '.join(BACKENDS)}")
    if backend == "ray":
        _run_ray(fn, tasks, workers, address, record)
        return
    if workers <= 1 and pool is None:
        for task in tasks:
            record(*fn(task))
        return
    mine = None
    if here and len(tasks) > 1:
        mine, tasks, workers = tasks[-1], tasks[:-1], workers - 1
    own = pool is None
    if pool is None:
        pool = LocalPool(workers, torch_threads)
    try:
        pending = {pool.executor.submit(fn, task) for task in tasks}
        try:
            if mine is not None:
                record(*_run_here(fn, mine, pool.torch_threads))
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    record(*fut.result())
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise
    finally:
        if own:
            pool.close()


class LocalPool:
    """``workers`` spawned processes with one BLAS / torch thread each that die with this one (:func:`worker_init`),
    all started at construction: a caller with work of its own before its tasks (checks that import torch, say)
    lets the workers' start-up overlap it, ``warm`` (a module-level function, run once by each) importing what the
    tasks need, and then passes the pool to :func:`run_pool`. A context manager; :meth:`close` ends the workers."""

    def __init__(self, workers: int, torch_threads: bool = False, warm: Callable[[], Any] | None = None) -> None:
        import multiprocessing as mp

        if workers < 1:
            raise ValueError(f"a LocalPool needs at least one worker (got {workers})")
        self.torch_threads = torch_threads
        saved = {k: os.environ.get(k) for k in _THREAD_VARS}
        os.environ.update(dict.fromkeys(_THREAD_VARS, "1"))  # the spawned workers inherit one BLAS thread each
        try:
            self.executor = ProcessPoolExecutor(
                max_workers=workers,
                mp_context=mp.get_context("spawn"),
                initializer=worker_init,
                initargs=(os.getpid(), torch_threads),
            )
            # one job per worker now: the pool spawns a process per job while none is idle, so all start here,
            # under the environment above
            self._started = [self.executor.submit(warm or os.getpid) for _ in range(workers)]
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    def close(self, wait_for_workers: bool = True) -> None:
        """End the workers: after their jobs (``wait_for_workers``), or at once (killed), cancelling what is queued."""
        if not wait_for_workers:  # the stdlib has no public way to stop a running job: its processes are killed
            procs = list((getattr(self.executor, "_processes", None) or {}).values())
            for proc in procs:
                proc.kill()
            for proc in procs:
                proc.join(timeout=10)
        self.executor.shutdown(wait=wait_for_workers, cancel_futures=True)

    def __enter__(self) -> LocalPool:
        return self

    def __exit__(self, kind: type | None, *_: Any) -> None:
        self.close(wait_for_workers=kind is None)


def _run_here(fn: Callable[[Any], tuple], task: Any, torch_threads: bool) -> tuple:
    """``fn(task)`` in this process, with torch on one thread (as in a worker) when ``torch_threads``."""
    if not torch_threads:
        return fn(task)
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return fn(task)
    finally:
        torch.set_num_threads(threads)


def _run_ray(fn: Callable[[Any], tuple], tasks: list, workers: int, address: str | None, record) -> None:
    """The Ray backend of :func:`run_pool`: starts a local instance (``num_cpus=workers``) when none is running
    and no ``address`` is given, else connects to ``address``; shuts down only what it started."""
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        if address is None:
            # "local": a new instance even when a `ray start` cluster runs on this machine
            opts = {"address": "local", "num_cpus": max(int(workers), 1), "include_dashboard": False}
        else:
            opts = {"address": address}
            check_ray_address(address)
        try:
            ray.init(**opts, logging_level="ERROR", log_to_driver=False)
        except (ConnectionError, RuntimeError, TimeoutError) as err:
            raise ValueError(f"cannot connect to the Ray cluster at --address {address}: {err}") from None
    pending: list = []
    try:
        remote = ray.remote(num_cpus=1)(fn)
        pending = [remote.remote(task) for task in tasks]
        while pending:
            finished, pending = ray.wait(pending, num_returns=1)
            for ref in finished:
                record(*ray.get(ref))
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()


def check_ray_address(address: str) -> None:
    """Refuse at once an ``address`` where no Ray cluster answers (``ray.init`` would retry for minutes).

    ``host:port`` is probed with a TCP connection (:data:`RAY_CONNECT_TIMEOUT` s at most); ``auto`` and
    ``ray://`` addresses are left to Ray.
    """
    import socket

    if address == "auto" or "://" in address:
        return
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"--address {address!r} is not host:port (or auto, or ray://host:port)")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=min(RAY_CONNECT_TIMEOUT, 5.0)):
            pass
    except OSError as err:
        raise ValueError(f"cannot connect to the Ray cluster at --address {address}: {err.strerror or err}") from None
