"""The one task runner of the long commands (generation, closed-loop evaluation, DAgger
collection): independent tasks -- a shard, a scene -- run in worker processes, on this
machine (``local``, the default: a spawn process pool, nothing to install) or on a Ray
cluster (``ray``: ``pip install -e ".[distributed]"``; ``address`` names an existing cluster,
without one Ray starts a local one).

Every task is a pure function of its arguments (seeds included), and the caller writes each
result as it arrives, so results are the same whatever the backend or the worker count, and
a rerun computes only what is missing. On Ray, a worker process that dies mid-task is
replaced and its task retried (``max_retries``); a task that *raises* stops the run with an
error naming the task, and everything finished before it stays written.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterable, Iterator
from typing import Any

BACKENDS = ("local", "ray")

_INITIALISED: set = set()
"""The initialisers already run in this process (a Ray worker runs many tasks)."""


class TaskError(RuntimeError):
    """A task raised: the run stopped; ``task`` says which."""


def _init_once(init: Callable | None, initargs: tuple) -> None:
    if init is None:
        return
    key = (init.__module__, init.__qualname__, repr(initargs))
    if key not in _INITIALISED:
        init(*initargs)
        _INITIALISED.add(key)


def _call(fn: Callable, init: Callable | None, initargs: tuple, task: Any) -> Any:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _init_once(init, initargs)
    return fn(task)


def run_tasks(fn: Callable[[Any], Any], tasks: Iterable, workers: int = 1,
              init: Callable | None = None, initargs: tuple = (), backend: str = "local",
              address: str | None = None, describe: Callable[[Any], str] = repr,
              max_retries: int = 3) -> Iterator[Any]:
    """Yield ``fn(task)`` for every task as each finishes (any order). ``init(*initargs)``
    runs once per worker process before its first task (and in this process when the tasks
    run here: ``workers`` <= 1 or a single task on the local backend)."""
    tasks = list(tasks)
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if not tasks:
        return
    if backend == "ray":
        yield from _run_ray(fn, tasks, workers, init, initargs, address, describe,
                            max_retries)
        return
    if workers <= 1 or len(tasks) <= 1:
        if init is not None:
            init(*initargs)
        for t in tasks:
            try:
                yield fn(t)
            except (KeyboardInterrupt, TaskError):
                raise
            except Exception as e:  # noqa: BLE001 -- re-raised naming the task
                raise TaskError(f"task {describe(t)} failed: {type(e).__name__}: {e}") from e
        return
    with mp.get_context("spawn").Pool(min(workers, len(tasks)), initializer=_local_init,
                                      initargs=(init, initargs)) as pool:
        for i, result, error in pool.imap_unordered(_local_call,
                                                    [(fn, i, t) for i, t in enumerate(tasks)]):
            if error is not None:
                pool.terminate()
                raise TaskError(f"task {describe(tasks[i])} failed: {error}")
            yield result


def _local_init(init: Callable | None, initargs: tuple) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if init is not None:
        init(*initargs)


def _local_call(args: tuple) -> tuple[int, Any, str | None]:
    fn, i, task = args
    try:
        return i, fn(task), None
    except Exception as e:  # noqa: BLE001 -- reported to the parent with the task's index
        return i, None, f"{type(e).__name__}: {e}"


def _run_ray(fn, tasks, workers, init, initargs, address, describe, max_retries):
    try:
        import ray
    except ImportError as e:
        raise ValueError("backend 'ray' needs Ray: pip install -e '.[distributed]'") from e
    started = False
    if not ray.is_initialized():
        kw = {"address": address} if address else {"num_cpus": max(workers, 1)}
        ray.init(include_dashboard=False, log_to_driver=False, **kw)
        started = True
    try:
        remote = ray.remote(max_retries=max_retries, retry_exceptions=False)(_call)
        queue = list(tasks)
        refs: dict = {}
        pending: list = []
        while queue or pending:
            while queue and len(pending) < max(workers, 1):  # at most `workers` at once
                t = queue.pop(0)
                ref = remote.remote(fn, init, initargs, t)
                refs[ref], pending = t, pending + [ref]
            done, pending = ray.wait(pending, num_returns=1)
            try:
                yield ray.get(done[0])
            except ray.exceptions.RayTaskError as e:
                for r in pending:
                    ray.cancel(r)
                cause = e.cause if getattr(e, "cause", None) is not None else e
                raise TaskError(f"task {describe(refs[done[0]])} failed: "
                                f"{type(cause).__name__}: {cause}") from None
    finally:
        if started:
            ray.shutdown()
