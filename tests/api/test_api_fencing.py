"""Fencing between two real ``rvefarm serve`` processes on one store.

Service A drives a run and is paused (SIGSTOP) past the lock timeout; service B, on the same
store and scheduler, takes the run over and drives it; A is then let go on (SIGCONT). A must
stop without driving further: every write of a driver runs inside the run's write lock (a file
lock on a local store, which a take-over takes too) with the lock's owner and epoch checked
inside it, so A's pending commits and checkpoints are refused, and the run ends once, driven by
B, with the bits of an uninterrupted run. Every committed step carries the epoch of the drive
that wrote it (history ``driver_epoch``), which is what this test reads back from the store.

The pause is placed outside A's writes: paused inside one, A holds the write lock, and the
take-over waits until A goes on (A then keeps the run; ``tests/services/test_manager.py`` shows
that case). The test pauses A, and lets it go on and pauses it again, until A holds no write
lock at the pause.
"""

from __future__ import annotations

import fcntl
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    AUTH,
    TOKEN,
    free_port,
    http_json,
    load_spec,
    progressed,
    rvefarm_argv,
    uninterrupted_curves,
    wait_for,
    wait_http_ok,
    wait_run,
)
from test_api_deployment import _dask_cli, _lock_timeout

pytestmark = [pytest.mark.slow, pytest.mark.distributed]


def _wait_stopped(pid: int, timeout: float = 10.0) -> None:
    """Until every thread of process ``pid`` is in the stopped state ('T' in /proc)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        states = []
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                states.append(task.joinpath("stat").read_text().rsplit(")", 1)[1].split()[0])
            except FileNotFoundError:
                pass  # a thread that ended meanwhile
        if states and all(st in ("T", "t") for st in states):
            return
        time.sleep(0.001)
    raise AssertionError(f"process {pid} did not stop")


def _pause_outside_a_write(proc, fence_file: Path) -> None:
    """SIGSTOP to ``proc``'s group, at a moment it holds no write lock of the run."""
    for _ in range(500):
        os.killpg(proc.pid, signal.SIGSTOP)
        _wait_stopped(proc.pid)  # the signal is delivered asynchronously: probe only once it is
        fd = os.open(fence_file, os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return  # free: the pause fell between two writes (closing the fd lets go of it)
        except BlockingIOError:
            pass
        finally:
            os.close(fd)
        os.killpg(proc.pid, signal.SIGCONT)
        time.sleep(0.013)
    raise AssertionError("every pause fell inside a write")


def _serve(processes, name, port, scheduler, store):
    argv = rvefarm_argv("serve", "--host", "127.0.0.1", "--port", str(port), "--scheduler", scheduler, "--store", store)
    proc = processes.start(name, argv, env={"RVEFARM_TOKEN": TOKEN})
    wait_http_ok(f"http://127.0.0.1:{port}/health", 60, f"{name}'s /health", processes, proc)
    return proc


def test_a_paused_service_whose_run_was_taken_over_writes_nothing_more(processes, tmp_path):
    from services.store import RunStore

    dask = _dask_cli()
    s_port, s_dash, a_port, b_port = (free_port() for _ in range(4))
    scheduler = f"tcp://127.0.0.1:{s_port}"
    sched = processes.start(
        "scheduler",
        [dask, "scheduler", "--host", "127.0.0.1", "--port", str(s_port), "--dashboard-address", f"127.0.0.1:{s_dash}"],
    )
    wait_http_ok(f"http://127.0.0.1:{s_dash}/health", 60, "the scheduler's /health", processes, sched)
    store = str(tmp_path / "store")
    a = _serve(processes, "serve-A", a_port, scheduler, store)
    base_a, base_b = f"http://127.0.0.1:{a_port}", f"http://127.0.0.1:{b_port}"

    # a neo-Hookean run: cheap steps, so the driver is ahead of its store writes (the ordered
    # writer's queue holds several steps' rows and checkpoints when A is paused)
    steps = 120
    spec = load_spec("oedometer-small", steps=steps)
    code, body = http_json("POST", f"{base_a}/runs", json=spec, headers=AUTH)
    assert code == 202, body
    run_id = body["id"]
    progressed(base_a, run_id, 10, timeout=120)
    _pause_outside_a_write(a, Path(store) / "runs" / run_id / "lock" / "fence")
    t_stop = time.monotonic()
    try:
        rs = RunStore(store)
        epoch_a = int(rs.run_lock(run_id)["epoch"])
        _serve(processes, "serve-B", b_port, scheduler, store)
        # B takes the run over once A's lock is stale (its scan runs every lock_timeout / 2)
        deadline = time.monotonic() + 3 * _lock_timeout() + 30
        while time.monotonic() < deadline:
            lk = rs.run_lock(run_id)
            if lk.get("epoch", epoch_a) > epoch_a:
                break
            time.sleep(0.2)
        lk = rs.run_lock(run_id)
        assert lk.get("epoch", 0) == epoch_a + 1, (lk, processes.logs())
        epoch_b = epoch_a + 1
        # B drives well past where A was
        step_taken = int(rs.run_attrs(run_id)["step"])
        t0 = time.monotonic()
        while int(rs.run_attrs(run_id)["step"]) < step_taken + 15 and time.monotonic() - t0 < 120:
            time.sleep(0.1)
        assert int(rs.run_attrs(run_id)["step"]) >= step_taken + 15, processes.logs()
    finally:
        os.killpg(a.pid, signal.SIGCONT)
    paused = time.monotonic() - t_stop
    assert paused > _lock_timeout()

    info = wait_run(base_b, run_id, 600)
    assert info["status"] == "finished" and info["step"] == steps, (info, processes.logs())
    assert a.poll() is None and http_json("GET", f"{base_a}/health")[0] == 200  # A lives on, serving

    rs = RunStore(store)
    epochs = rs.history(run_id, "driver_epoch")
    assert epochs is not None and epochs.shape == (steps + 1,)
    first_b = int(np.argmax(epochs == epoch_b))
    assert first_b > 0 and epochs[first_b] == epoch_b
    # A drives no further: its queued writes are refused by the fence, each checked inside the
    # write lock the take-over took. Every row from B's first on is B's.
    assert np.all(epochs[first_b:] == epoch_b), (first_b, epochs.tolist())
    assert np.all(epochs[:first_b] == epoch_a), (first_b, epochs.tolist())
    # released by B at the end of its drive, just after the final status it wrote
    released = {"owner": None, "epoch": epoch_b, "heartbeat": 0.0}
    wait_for(lambda: rs.run_lock(run_id) == released, 10, "B to release the run's lock")
    assert rs.run_lock(run_id) == released
    assert "another service holds its lock now" in processes.log(a), processes.log(a)[-3000:]
    # one run, ended once: every step recorded by B's drive
    _, curves = http_json("GET", f"{base_b}/runs/{run_id}/curves")
    assert len(curves["curves"]["load"]) == steps + 1
    ref = uninterrupted_curves(spec)
    assert all(curves["curves"][k] == ref[k] for k in ("E", "sigma", "p", "q", "E_v"))
