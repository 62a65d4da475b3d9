"""Cancellation inside the compiled time loops (worker.cancel)."""

import threading
import time

import numpy as np
import pytest

from worker import cancel, rve


@pytest.fixture
def task_key():
    """Pretend the calling threads run the task their thread-local name says (as the farm's
    key source does with dask's)."""
    local = threading.local()
    cancel.set_key_source(lambda: getattr(local, "key", None))
    yield local
    cancel.set_key_source(None)


@pytest.mark.parametrize("fire", [False, True])
def test_a_cancelled_relaxation_stops_within_a_check(prepared, task_key, fire):
    st = prepared(100)
    st = rve.drive(st, np.array([[1.0, 0.0], [0.0, 0.99]]), tol=1e-3).state  # something to relax
    rve.relax(st, max_steps=100, relax_fire=fire)  # compiled before the clock starts
    out = {}

    def run():
        task_key.key = "relax-task"
        t0 = time.perf_counter()
        try:
            # a tolerance no relaxation reaches and no step cap to speak of: only the flag ends it
            rve.relax(st, tol=1e-300, max_steps=10**12, relax_fire=fire)
        except cancel.Cancelled as exc:
            out["exc"] = exc
        out["t"] = time.perf_counter() - t0
        cancel.release()

    th = threading.Thread(target=run)
    th.start()
    deadline = time.time() + 30
    while "relax-task" not in cancel.running_keys() and time.time() < deadline:
        time.sleep(0.01)
    time.sleep(0.3)  # well inside the compiled loop
    t_cancel = time.perf_counter()
    assert cancel.cancel_keys(["relax-task"]) == 1
    th.join(timeout=30)
    assert not th.is_alive()
    assert isinstance(out.get("exc"), cancel.Cancelled)
    # it stopped at a check of the loop: within a second of the flag (100 steps of 100 discs
    # take about a millisecond)
    assert time.perf_counter() - t_cancel < 1.0
    assert cancel.running_keys() == []


def test_a_key_cancelled_before_it_runs_stops_at_its_first_check(prepared, task_key):
    st = prepared(100)
    cancel.cancel_keys(["later"])
    task_key.key = "later"
    with pytest.raises(cancel.Cancelled):
        rve.relax(st, tol=1e-300, max_steps=10**12)
    cancel.release()
    # and once released, the same key runs again (a resubmitted task)
    r, info = rve.relax(st, max_steps=200)
    assert info.status in (0, 1)


def test_outside_a_task_nothing_can_cancel(prepared):
    st = prepared(100)
    cancel.cancel_keys(["whatever"])
    _, info = rve.relax(st, max_steps=300, tol=1e-300)
    assert info.status == 1 and info.steps == 300
