"""run_tasks: results in this process, exceptions per item, a crashed worker fails only its items."""

from __future__ import annotations

import os

import pytest

from poserefine.errors import InputError
from poserefine.runs.parallel import WorkerCrashed, run_tasks


def square_or_fail(x: int) -> tuple[int, int]:
    if x == 3:
        raise ValueError("three is bad")
    if x == 5:
        os._exit(1)
    if x == 6:
        raise InputError(f"frame_{x}.png", "unreadable")  # a worker dying (OOM killer, segfault)
    import torch

    return x * x, torch.get_num_threads()


def test_in_process_runs_in_order_and_reports_exceptions():
    seen = []
    run_tasks([1, 2, 3, 4], square_or_fail, lambda t, r: seen.append((t, r)), workers=1, threads=1)
    assert [t for t, _ in seen] == [1, 2, 3, 4]
    assert seen[0][1] == (1, 1) and seen[3][1] == (16, 1)
    assert isinstance(seen[2][1], ValueError) and "three" in str(seen[2][1])


def test_workers_run_every_task_on_one_thread_and_survive_a_crash():
    seen = {}
    run_tasks([1, 2, 3, 4, 5, 6, 7], square_or_fail, lambda t, r: seen.__setitem__(t, r), workers=2, threads=1)
    assert sorted(seen) == [1, 2, 3, 4, 5, 6, 7]
    assert isinstance(seen[3], ValueError)
    assert isinstance(seen[5], WorkerCrashed)
    assert isinstance(seen[6], InputError) and str(seen[6]) == "frame_6.png: unreadable"  # pickled back intact
    ok = {t: r for t, r in seen.items() if not isinstance(r, BaseException)}
    assert {t: r[0] for t, r in ok.items()} == {t: t * t for t in ok}
    assert all(r[1] == 1 for r in ok.values())  # each worker pinned to one torch thread
    assert sorted(ok) == [1, 2, 4, 7]  # only the item that killed its worker is lost


def test_rejects_zero_workers():
    with pytest.raises(ValueError):
        run_tasks([1], square_or_fail, lambda t, r: None, workers=0)


def parent_pid(_: int) -> int:
    return os.getppid()


def test_workers_come_from_a_fork_server():
    """Workers are not children of this process (spawned ones would be, forked ones would inherit its threads) but
    of one fork server, a fresh interpreter that imported the modules once."""
    seen = {}
    run_tasks([1, 2, 3], parent_pid, lambda t, r: seen.__setitem__(t, r), workers=2, threads=1)
    assert all(not isinstance(r, BaseException) for r in seen.values()), seen
    parents = set(seen.values())
    assert os.getpid() not in parents and len(parents) == 1
