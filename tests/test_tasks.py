"""densafe.tasks.run_tasks: every task once, errors raised in the caller, no task after one."""

from __future__ import annotations

import threading
import time

import pytest

from densafe.tasks import run_tasks


@pytest.mark.parametrize("threads", [1, 2, 3, 8])
def test_every_task_runs_once(threads):
    seen = []
    lock = threading.Lock()

    def task(j):
        with lock:
            seen.append(j)

    run_tasks(task, 37, threads)
    assert sorted(seen) == list(range(37))


def test_an_error_stops_the_rest_and_is_raised_here():
    started = []

    def task(j):
        started.append(j)
        if j == 3:
            raise ValueError("task 3 failed")
        time.sleep(0.01)

    with pytest.raises(ValueError, match="task 3 failed"):
        run_tasks(task, 200, 2)
    assert 3 in started and len(started) < 200  # nobody took new work after the failure
