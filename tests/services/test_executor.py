"""The executors on hand-made jobs: batched submission (one graph per priority) against one submit
per job and the serial executor, dependencies inside a batch and on earlier batches, dedup,
priorities, and the error for a dependency the batch cannot satisfy."""

import time
from concurrent.futures import CancelledError
from types import SimpleNamespace

import pytest

from services.executor import DaskExecutor, Dep, Job, SchedulerLost, SerialExecutor, lost_scheduler, scheduler_lost


def leaf(x, key):
    return {"v": x, "t0": time.perf_counter(), "key": key}


def add(a, b, k, key):
    # a and b are results of other jobs (dicts), k a literal; the task's own key comes last
    time.sleep(0.002)
    return {"v": a["v"] + b["v"] + k, "t0": time.perf_counter(), "key": key}


def batches(p=""):
    """Two batches as the FE2 material sends them: base-like jobs (priority 1) first, jobs that
    take them (priority 0), a job given twice in a batch, and a second batch that depends on
    a held result of the first and repeats one of its keys."""
    a, b, c, d, e = (p + x for x in "abcde")
    first = [
        Job(a, leaf, (1.0,), priority=1, gather=False),
        Job(b, leaf, (2.0,), priority=1),
        Job(c, add, (Dep(a), Dep(b), 10.0)),
        Job(d, add, (Dep(a), Dep(a), 0.5)),
        Job(c, add, (Dep(a), Dep(b), 10.0)),
    ]
    second = [Job(e, add, (Dep(c), Dep(a), 100.0)), Job(b, leaf, (2.0,), priority=1)]
    return first, second


def run_both(ex, prefix=""):
    """Results by key without the prefix (each executor gets keys of its own, so that no result
    of an earlier executor is still on the scheduler), and the counts."""
    first, second = batches(prefix)
    r1 = ex.run(first)
    r2 = ex.run(second)
    n = len(prefix)
    return ({k[n:]: v["v"] for k, v in r1.items()}, {k[n:]: v["v"] for k, v in r2.items()}, ex.counts.as_dict())


@pytest.fixture(scope="module")
def one_worker_client(inproc_dask):
    with inproc_dask(1) as client:
        yield client


@pytest.mark.distributed
def test_batched_submission_gives_the_serial_results_and_counts(one_worker_client):
    expect = run_both(SerialExecutor())
    # hand-computed: c = 1 + 2 + 10, d = 1 + 1 + 0.5, e = 13 + 1 + 100; "a" is never gathered
    assert expect[0] == {"b": 2.0, "c": 13.0, "d": 2.5}
    assert expect[1] == {"e": 114.0, "b": 2.0}
    # 4 distinct jobs in the first batch (c given twice), 1 new in the second (b held already)
    assert expect[2] == {"submitted": 5, "deduplicated": 2, "retried": 0}
    for batched in (True, False):
        ex = DaskExecutor(one_worker_client, batched=batched)
        assert run_both(ex, f"batched{batched}-") == expect
        ex.cancel()


@pytest.mark.distributed
def test_batched_submission_keeps_priorities(one_worker_client):
    """One worker thread: every priority-1 job starts before any priority-0 job, although the
    batch lists the priority-0 jobs first."""
    ex = DaskExecutor(one_worker_client)
    jobs = [Job(f"lo{i}", leaf, (float(i),), priority=0) for i in range(6)]
    jobs += [Job(f"hi{i}", leaf, (float(i),), priority=1) for i in range(6)]
    res = ex.run(jobs)
    assert max(res[f"hi{i}"]["t0"] for i in range(6)) < min(res[f"lo{i}"]["t0"] for i in range(6))
    ex.cancel()


@pytest.mark.distributed
def test_dependency_on_a_later_priority_is_refused_by_name(one_worker_client):
    ex = DaskExecutor(one_worker_client)
    jobs = [Job("late", leaf, (1.0,), priority=0), Job("early", add, (Dep("late"), Dep("late"), 0.0), priority=1)]
    with pytest.raises(RuntimeError, match="depends on late"):
        ex.run(jobs)
    ex.cancel()


STARTED = []  # keys of slow_leaf calls (the in-process workers share this module)


def slow_leaf(x, key):
    STARTED.append(key)
    time.sleep(0.3)
    return {"v": x, "t0": time.perf_counter(), "key": key}


@pytest.mark.distributed
def test_cancelling_one_run_leaves_another_run_of_the_same_keys_running(one_worker_client):
    """Task keys are content addresses, so two runs of one scene in one service share them
    (the second is computed once). Cancelling the first must not cancel the second's tasks,
    and a run resubmitting a cancelled run's keys at once (a user cancelling and submitting
    the scene again) must get its results, not cancelled futures."""
    first = DaskExecutor(one_worker_client)
    second = DaskExecutor(one_worker_client)
    jobs = [Job(f"shared-{i}", slow_leaf, (float(i),)) for i in range(4)]
    first._submit_batch(jobs)  # the first run's tasks are queued / running
    first.cancel()  # the first run is cancelled while the second starts
    res = second.run(jobs)
    assert {k: v["v"] for k, v in res.items()} == {f"shared-{i}": float(i) for i in range(4)}
    again = DaskExecutor(one_worker_client)  # cancelled, then submitted again at once
    res2 = again.run(jobs)
    assert {k: v["v"] for k, v in res2.items()} == {f"shared-{i}": float(i) for i in range(4)}
    second.cancel()
    again.cancel()


@pytest.mark.distributed
def test_a_cancelled_run_stops_its_queued_tasks(one_worker_client):
    """Released rather than client-cancelled, the tasks of a cancelled run that no other run
    holds still never start: on one worker thread, at most the one or two already handed to
    it run (10 would take 3 s)."""
    STARTED.clear()
    ex = DaskExecutor(one_worker_client)
    ex._submit_batch([Job(f"alone-{i}", slow_leaf, (float(i),)) for i in range(10)])
    time.sleep(0.1)
    ex.cancel()
    time.sleep(3.5)
    started = [k for k in STARTED if k.startswith("alone-")]
    assert len(started) <= 2, started


@pytest.mark.parametrize(
    "status, exc, lost",
    [
        # a task's own failure on a connected client is the run's failure
        ("running", ValueError("bad input"), False),
        ("running", OSError("worker disk full"), False),
        # a future cancelled because the connection went, reason and all
        ("running", CancelledError("k cancelled for reason: scheduler-connection-lost."), True),
        # cancelled or closed while the client is away: reconnecting, giving up, given up
        ("connecting", CancelledError("k cancelled for reason: scheduler-connection-lost."), True),
        ("closing", CancelledError("5 Futures cancelled for reason: unknown."), True),
        ("closed", OSError("Timed out trying to connect"), True),
        # no client (the serial executor), or an error that is not a cancel or a comm error
        (None, CancelledError("x"), False),
        ("closed", ValueError("bad input"), False),
    ],
)
def test_a_lost_scheduler_is_told_from_a_tasks_failure(status, exc, lost):
    """The client's status at the error decides, whatever the cancel's reason: a client that gives
    up reconnecting cancels the futures submitted meanwhile with reason "unknown" while "closing"."""
    client = None if status is None else SimpleNamespace(status=status)
    assert scheduler_lost(client, exc) is lost
    assert lost_scheduler(SimpleNamespace(client=client), exc) is lost
    assert lost_scheduler(SerialExecutor(), SchedulerLost("gone")) is True
