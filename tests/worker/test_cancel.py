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


def test_a_key_that_is_not_running_is_not_remembered(prepared, task_key):
    """A cancel reaches every worker, also those where the key never ran: it is not kept there,
    so the same work submitted again (a resume of the cancelled run) runs to its end."""
    st = prepared(100)
    assert cancel.cancel_keys(["later"]) == 0
    task_key.key = "later"
    r, info = rve.relax(st, max_steps=300, tol=1e-300)
    assert info.status == 1 and info.steps == 300
    assert cancel.running_keys() == []


def test_a_cancel_between_two_runs_of_a_task_stops_the_next(prepared, task_key):
    """The farm's task wrapper holds the flag for the whole task (registrations are counted): a
    cancel that arrives between two DEM runs of the task stops the next at its first check."""
    st = prepared(100)
    task_key.key = "two-runs"
    cancel.flag()  # the task wrapper's hold
    try:
        rve.relax(st, max_steps=100)
        assert cancel.cancel_keys(["two-runs"]) == 1  # between the runs
        with pytest.raises(cancel.Cancelled):
            rve.relax(st, tol=1e-300, max_steps=10**12)
    finally:
        cancel.release()
    assert cancel.running_keys() == []


def test_outside_a_task_nothing_can_cancel(prepared):
    st = prepared(100)
    cancel.cancel_keys(["whatever"])
    _, info = rve.relax(st, max_steps=300, tol=1e-300)
    assert info.status == 1 and info.steps == 300
