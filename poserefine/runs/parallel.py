"""Run independent work items in worker processes, each on a fixed number of torch threads.

Why processes with one thread each: the refinement loop is many small torch ops, and on a busy machine several
OpenMP threads per process spin against each other (a render then takes tens of times longer: ``benchmarks/busy.py``). One thread per
process and one process per core scales instead. Workers are forked from a fork server, a fresh interpreter that
has only imported the modules (never from this process), so that no torch or OpenMP thread state is inherited, and
each worker starts without importing torch again (workers are ready sooner than spawned ones). A worker leaves
without the interpreter's teardown (long with torch loaded, and the batch would wait for it at its end): its results
are sent by then.
"""

from __future__ import annotations

import atexit
import os
from collections import deque
import sys
import warnings
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Callable, Sequence, TypeVar

import torch

from ..settings import setting

__all__ = ["run_tasks", "WorkerCrashed", "set_threads", "WorkerSettings"]

T = TypeVar("T")
R = TypeVar("R")


class WorkerCrashed(RuntimeError):
    """A worker process died (killed, out of memory, segfault) while running an item."""


@dataclass(frozen=True)
class WorkerSettings:
    """How :func:`run_tasks` (and the batch, the study, the pseudo-label pass and synthesis, which run their items
    through it) spreads its items: over ``workers`` processes of ``threads`` torch threads each. Neither changes
    results, so neither is fingerprinted."""

    workers: int = setting(1, min=1, help="Worker processes.")
    threads: int = setting(1, min=1, help="Torch threads per worker.")


def set_threads(threads: int) -> None:
    """Pin this process to ``threads`` torch/OpenMP threads."""
    os.environ["OMP_NUM_THREADS"] = str(threads)
    torch.set_num_threads(threads)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {message}", file=sys.stderr)


def _exit_at_once() -> None:
    """A worker's last step (the first of its exit handlers to run): flush and leave, skipping the teardown of the
    interpreter; the pool has its results, sent synchronously, and multiprocessing's own exit step has run."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - a closed stream must not keep the worker alive
            pass
    os._exit(0)


def _init_worker(threads: int, initializer: Callable[[], None] | None) -> None:
    warnings.showwarning = _show_warning  # one line per warning, as the CLI prints them
    atexit.register(_exit_at_once)
    set_threads(threads)
    if initializer is not None:
        initializer()


def _worker_context(fn: Callable):
    """Where the workers come from: a fork server (a fresh interpreter that has imported the main module, torch and
    ``fn``'s module once, with no threads started) forks each worker, so they start without importing anything;
    where there is no fork server (not POSIX), each worker is a spawned interpreter."""
    try:
        ctx = get_context("forkserver")
    except ValueError:
        return get_context("spawn")
    ctx.set_forkserver_preload(["__main__", "torch", fn.__module__])
    return ctx


def _run_here(tasks: Sequence[T], fn: Callable[[T], R], on_result: Callable[[T, R | BaseException], None],
              threads: int, initializer: Callable[[], None] | None) -> None:
    """:func:`run_tasks` with one worker: in this process, in order, with ``threads`` torch threads meanwhile."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        if initializer is not None:
            initializer()
        for task in tasks:
            try:
                result = fn(task)
            except Exception as exc:  # noqa: BLE001 - reported per item, the batch goes on
                result = exc
            on_result(task, result)
    finally:
        torch.set_num_threads(before)


def run_tasks(
    tasks: Sequence[T],
    fn: Callable[[T], R],
    on_result: Callable[[T, R | BaseException], None],
    workers: int = WorkerSettings.workers,
    threads: int = WorkerSettings.threads,
    initializer: Callable[[], None] | None = None,
) -> None:
    """Call ``fn(task)`` for every task and hand each outcome to ``on_result(task, result_or_exception)``.

    ``on_result`` runs in this process, in completion order, as soon as an item finishes, so it can write the result
    to disk: a killed run loses only the items in flight. With ``workers == 1`` the items run here, in order. ``fn``
    and the tasks must be picklable (module-level function, plain data) when ``workers > 1``. A crashed worker
    fails only the item that kills it (:class:`WorkerCrashed`): the items in flight with it are rerun one at a time
    in a fresh pool, then the rest go on.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if workers == 1:
        _run_here(tasks, fn, on_result, threads, initializer)
        return

    queue = deque(tasks)
    suspects: deque = deque()  # in flight when a worker died: rerun one at a time to find the culprit
    env_before = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = str(threads)  # read by the fork server (or spawned interpreters) at import
    try:
        while queue or suspects:
            ctx = _worker_context(fn)
            with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(threads, initializer)) as pool:
                running: dict[Future, T] = {}
                alone = False
                broken = False
                while (queue or suspects or running) and not broken:
                    if suspects:
                        if not running:
                            task = suspects.popleft()
                            running[pool.submit(fn, task)] = task
                            alone = True
                    else:
                        alone = False
                        # each worker busy with one item and one queued, so that a crash involves few items
                        while queue and len(running) < 2 * workers:
                            task = queue.popleft()
                            running[pool.submit(fn, task)] = task
                    done, _ = wait(running, return_when=FIRST_COMPLETED)
                    for fut in done:
                        try:
                            result = fut.result()
                        except BrokenProcessPool:
                            broken = True
                            continue
                        except Exception as exc:  # noqa: BLE001
                            result = exc
                        on_result(running.pop(fut), result)
                if broken:
                    for task in running.values():
                        if alone:
                            on_result(task, WorkerCrashed("a worker process died while running this item"))
                        else:
                            suspects.append(task)
    finally:
        if env_before is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = env_before

