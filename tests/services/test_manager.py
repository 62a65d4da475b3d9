"""The run manager: queue, status, cancel, restart with resume, locking."""

import time

import numpy as np
import pytest

from services.manager import RunManager
from services.protocol import UnknownRun
from services.store import RunStore

from .test_farm import biaxial_tiny


def nh_scene(steps=4):
    return {
        "name": "nh",
        "scene": "biaxial",
        "platen": "smooth",
        "sigma0": 1e5,
        "mesh": {"nx": 2, "ny": 2},
        "loading": {"strain": 0.01, "steps": steps},
        "material": {"kind": "neo-hookean"},
    }


@pytest.mark.slow
def test_submit_status_detq_curves_cancel(tmp_path):
    m = RunManager(None, str(tmp_path / "store"), max_concurrent=1)
    try:
        rid = m.submit(nh_scene())
        info = m.wait(rid, 60)
        assert info.status == "finished" and info.step == 4 and info.steps == 4
        dq = m.detq(rid)
        assert len(dq["min"]) == 5 and len(dq["min"][0]) == 16
        assert all(x > 0 for x in dq["min"][-1])  # neo-Hookean stays elliptic
        cv = m.curves(rid)
        assert len(cv["curves"]["sigma"]) == 5 and cv["twin"] is None
        with pytest.raises(UnknownRun):
            m.get("nope")
        with pytest.raises(ValueError, match="loading.steps"):
            m.submit({**nh_scene(), "loading": {"steps": 0}})
        with pytest.raises(ValueError, match="exceeds the bound max_elements = 4096"):
            m.submit({**nh_scene(), "mesh": {"nx": 100, "ny": 100}})
        # a long run and a queued one behind it: cancel both
        long = m.submit(nh_scene(steps=2000))
        queued = m.submit(nh_scene())
        assert m.cancel(queued).status == "cancelled"
        time.sleep(0.3)
        m.cancel(long)
        assert m.wait(long, 60).status == "cancelled"
        assert m.get(queued).status == "cancelled"
        assert {r.id for r in m.list_runs()} == {rid, long, queued}
    finally:
        m.close()


@pytest.mark.slow
def test_restart_mid_run_resumes_and_finishes(tmp_path):
    from macro.spec import parse_scene
    from services import fe2
    from services.executor import SerialExecutor

    spec = biaxial_tiny()
    ref_store = RunStore(tmp_path / "ref")
    fe2.run_scene(parse_scene(spec), ref_store, "ref", executor=SerialExecutor())
    url = str(tmp_path / "store")
    m1 = RunManager(None, url, lock_timeout=1.0, heartbeat=0.2)
    rid = m1.submit(spec)
    t0 = time.time()
    while m1.get(rid).step < 1 and time.time() - t0 < 120:
        time.sleep(0.05)
    assert m1.get(rid).status == "running"
    m1.close()  # the service stops mid-run
    assert m1.store.run_attrs(rid)["status"] == "running"
    time.sleep(1.2)  # the lock goes stale
    m2 = RunManager(None, url, lock_timeout=1.0, heartbeat=0.2)
    try:
        info = m2.wait(rid, 300)
        assert info.status == "finished"
        for k in ("F", "P", "D", "detq_min"):
            np.testing.assert_array_equal(ref_store.history("ref", k), m2.store.history(rid, k), err_msg=k)
    finally:
        m2.close()


@pytest.mark.slow
def test_two_managers_never_drive_one_run(tmp_path):
    url = str(tmp_path / "store")
    m1 = RunManager(None, url, lock_timeout=30.0, heartbeat=0.2)
    try:
        rid = m1.submit(nh_scene(steps=30))
        t0 = time.time()
        while m1.get(rid).status != "running" and time.time() - t0 < 30:
            time.sleep(0.02)
        m2 = RunManager(None, url, lock_timeout=30.0, heartbeat=0.2)
        try:
            assert rid not in m2._driving
            assert m1.wait(rid, 120).status == "finished"
            assert rid not in m2._driving
        finally:
            m2.close()
    finally:
        m1.close()


@pytest.mark.distributed
def test_cancelling_a_run_leaves_a_twin_run_of_the_same_scene_running(tmp_path, inproc_dask):
    """The same scene submitted twice runs both on the same content-addressed tasks (computed
    once); cancelling one mid-run must leave the other to finish with every step."""
    from .test_farm import scene

    spec = scene(loading={"strain": 0.004, "steps": 16}, farm={"twin": False})
    with inproc_dask(2) as client:
        m = RunManager(client, str(tmp_path / "store"), max_concurrent=2)
        try:
            a, b = m.submit(spec), m.submit(spec)
            t0 = time.time()
            # a is cancelled as soon as it is under way (waiting for both let a, computing the
            # shared tasks first, finish all its steps before the cancel in one loaded CI run)
            while m.get(a).step < 2 and time.time() - t0 < 120:
                time.sleep(0.005)
            m.cancel(a)
            info = m.wait(b, 300)
            assert info.status == "finished", info.error
            assert info.step == 16
            assert m.wait(a, 60).status == "cancelled"
        finally:
            m.close()


@pytest.mark.slow
def test_resume_of_a_cancelled_run_is_not_cancelled_again(tmp_path):
    """A run cancelled while queued stays in the manager's cancel set; resumed, it must run (the
    set forgets it) and finish with the histories of a run never cancelled. The queued run is made
    by hand, so the test does not depend on how fast a running run stops."""
    from macro.spec import parse_scene
    from services import fe2
    from services.protocol import RunConflict

    m = RunManager(None, str(tmp_path / "store"), resume=False)
    try:
        sp = parse_scene(nh_scene(steps=3))
        m.store.create_run(
            "q", sp.model_dump(mode="json", by_alias=True), {"name": sp.name, "scene": sp.scene, "steps": 3}
        )
        with pytest.raises(RunConflict, match="queued"):
            m.resume("q")
        assert m.cancel("q").status == "cancelled"
        info = m.resume("q", {"max_cutbacks": 3})
        assert info.status in ("queued", "running", "finished")
        assert m.wait("q", 60).status == "finished"
        ref = fe2.run_scene(parse_scene(nh_scene(steps=3)), RunStore(tmp_path / "ref"), "r")
        assert m.curves("q")["curves"]["sigma"] == ref["curves"]["sigma"]
        assert [c["solver"] for c in m.store.run_attrs("q")["solver_changes"]] == [{"max_cutbacks": 3}]
        with pytest.raises(RunConflict, match="finished"):
            m.resume("q")
        with pytest.raises(UnknownRun):
            m.resume("nope")
    finally:
        m.close()


def test_a_run_that_fails_while_its_sample_is_prepared_is_failed_and_not_retried(tmp_path):
    """A DEM scene whose preparation raises (a step cap too small for the compaction) was left
    "running" and queued again by every take-over scan. Now it is "failed" with the reason, and
    stays so across scans (lock timeout 1 s, scans every 0.5 s)."""
    from .test_farm import scene

    spec = scene(material={"dem": {"n": 40, "seed": 1, "max_prep_steps": 10}}, farm={"twin": False})
    m = RunManager(None, str(tmp_path / "store"), lock_timeout=1.0, heartbeat=0.1)
    try:
        rid = m.submit(spec)
        info = m.wait(rid, 60)
        assert info.status == "failed", info
        assert "max_prep_steps" in (info.error or ""), info.error
        time.sleep(2.5)  # several take-over scans
        assert m.get(rid).status == "failed"
        assert m.store.run_lock(rid).get("owner") is None  # released
    finally:
        m.close()


def test_a_cancel_sent_to_another_service_is_honoured_by_the_driving_one(tmp_path):
    """A DELETE reaching a service that does not drive the run answered 200 and did nothing: the
    other service finished the run. The cancel is now stored with the run and the driving
    service stops it (it reads the store between evaluations, at most every CANCEL_POLL_S)."""
    url = str(tmp_path / "store")
    m1 = RunManager(None, url, lock_timeout=30.0, heartbeat=0.2)
    try:
        rid = m1.submit(nh_scene(steps=5000))
        t0 = time.time()
        while m1.get(rid).step < 2 and time.time() - t0 < 30:
            time.sleep(0.02)
        m2 = RunManager(None, url, lock_timeout=30.0, heartbeat=0.2)
        try:
            assert m2.get(rid).status == "running" and rid not in m2._driving
            t_cancel = time.time()
            m2.cancel(rid)
            info = m1.wait(rid, 30)
            print(f"cancelled through the other service after {time.time() - t_cancel:.2f} s")
            assert info.status == "cancelled", info
            assert time.time() - t_cancel < 10.0
            assert info.step < 5000
            assert m2.get(rid).status == "cancelled"
        finally:
            m2.close()
    finally:
        m1.close()


def test_a_driver_whose_lock_was_taken_over_stops_without_writing(tmp_path):
    """Fencing: the heartbeat renews only the manager's own lock; a run whose lock another
    manager holds (as after a pause past lock_timeout) is dropped at the next evaluation, and the
    paused manager writes no status over the new owner's."""
    url = str(tmp_path / "store")
    m1 = RunManager(None, url, lock_timeout=30.0, heartbeat=0.1)
    try:
        rid = m1.submit(nh_scene(steps=5000))
        t0 = time.time()
        while m1.get(rid).step < 2 and time.time() - t0 < 30:
            time.sleep(0.02)
        # another service holds the run's lock now and renews it, as its heartbeat does (a
        # single write could fall between m1's heartbeat read and write, and be overwritten)
        t0 = time.time()
        while rid in m1._driving and time.time() - t0 < 30:
            m1.store.set_run_lock(rid, "another-service", 99, time.time())
            time.sleep(0.05)
        assert rid not in m1._driving
        a = m1.store.run_attrs(rid)
        assert a["status"] == "running" and m1.store.run_lock(rid)["owner"] == "another-service"
        step = a["step"]
        time.sleep(0.5)
        assert m1.store.run_attrs(rid)["step"] == step  # nothing more written by m1
    finally:
        m1.close()


def test_a_driver_paused_inside_a_write_holds_the_take_over_off_until_it_goes_on(tmp_path):
    """A driver paused inside a write of its run holds the run's write lock (here the test holds
    it for the driver, as a paused writer would): its heartbeat cannot renew the lock meanwhile,
    so the lock goes stale, yet no other manager takes the run over while the write lock is held
    (a take-over takes it too). Once let go, the driver writes on and keeps its run: no two
    epochs of writes interleave."""
    url = str(tmp_path / "store")
    m1 = RunManager(None, url, lock_timeout=30.0, heartbeat=0.1)
    m2 = RunManager(None, url, resume=False, lock_timeout=0.5)
    try:
        rid = m1.submit(nh_scene(steps=5000))
        t0 = time.time()
        while m1.get(rid).step < 2 and time.time() - t0 < 30:
            time.sleep(0.02)
        epoch = m1.store.run_lock(rid)["epoch"]
        with m1.store.write_lock(rid):
            time.sleep(1.0)  # no renewal meanwhile: stale for m2 (lock_timeout 0.5 s)
            assert time.time() - m1.store.run_lock(rid)["heartbeat"] > m2.lock_timeout
            step = m1.store.run_attrs(rid)["step"]
            assert not m2._acquire(rid)
            time.sleep(0.3)
            assert m1.store.run_attrs(rid)["step"] == step  # m1's writes wait for the lock too
        t0 = time.time()
        while m1.store.run_attrs(rid)["step"] <= step + 2 and time.time() - t0 < 30:
            time.sleep(0.02)
        assert m1.store.run_attrs(rid)["step"] > step + 2 and rid in m1._driving
        assert m1.store.run_lock(rid)["epoch"] == epoch and m1.store.run_lock(rid)["owner"] == m1.owner
    finally:
        m2.close()
        m1.close()


@pytest.mark.distributed
def test_cancel_stops_the_dem_work_running_on_a_worker(tmp_path):
    """A run whose relaxations never end (tolerance 1e-300, a step cap of 10^12: no bounds
    once the bounds allow it) kept a worker busy after its DELETE. The cancel now stops the
    task inside its compiled loop: the worker is idle within seconds."""
    from services.cluster import start_local_cluster

    from .test_farm import scene

    spec = scene(
        material={"dem": {"n": 40, "seed": 1}},
        tangent={"tol": 1e-300, "max_relax_steps": 10**12},
        farm={"twin": False},
    )
    cluster, client = start_local_cluster(1, dashboard=False)
    # the work bounds let such a run in only when they are raised (here, on purpose)
    limits = {"max_relax_steps": 10**13, "min_dem_tol": 1e-301}
    m = RunManager(client, str(tmp_path / "store"), limits=limits, lock_timeout=30.0, heartbeat=0.2)
    try:
        rid = m.submit(spec)
        t0 = time.time()
        # the sample is prepared, then a Gauss-point task relaxes for ever
        while time.time() - t0 < 120:
            busy = [k for ks in client.processing().values() for k in ks if not str(k).startswith("prepare-")]
            if busy:
                break
            time.sleep(0.05)
        assert busy, "no Gauss-point task started"
        time.sleep(1.0)
        t_cancel = time.time()
        m.cancel(rid)
        assert m.wait(rid, 30).status == "cancelled"
        while any(client.processing().values()) and time.time() - t_cancel < 30:
            time.sleep(0.05)
        idle_after = time.time() - t_cancel
        print(f"worker idle {idle_after:.2f} s after the cancel")
        assert not any(client.processing().values()), client.processing()
        assert idle_after < 10.0, idle_after
    finally:
        m.close()
        client.close()
        cluster.close()


def test_the_take_over_scan_never_queues_the_managers_own_runs_again(tmp_path, caplog):
    """A run is this manager's from its submit to the end of its drive. There were two gaps
    (after the store had the run but before it was queued here, and between leaving the queue
    and taking the lock): a take-over scan in one of them queued the run a second time, and the
    second drive, at the next lock epoch, fenced the first out. Here the scan runs every 0.1 s
    while 30 runs are submitted: each run is driven once, at epoch 1."""
    import logging

    caplog.set_level(logging.INFO, logger="services.manager")
    m = RunManager(None, str(tmp_path / "store"), max_concurrent=2, lock_timeout=0.2, heartbeat=0.02)
    try:
        ids = [m.submit(nh_scene(steps=2)) for _ in range(30)]
        infos = [m.wait(r, 120) for r in ids]
        assert all(i.status == "finished" for i in infos), [(i.id, i.status, i.error) for i in infos]
        taken = [r.getMessage() for r in caplog.records if "taking it over" in r.getMessage()]
        assert not taken, taken[:5]
        for r in ids:
            epochs = m.store.history(r, "driver_epoch")
            assert epochs.tolist() == [1, 1, 1], (r, epochs)
            t0 = time.time()  # released just after the status is written
            while m.store.run_lock(r).get("owner") is not None and time.time() - t0 < 10:
                time.sleep(0.02)
            assert m.store.run_lock(r) == {"owner": None, "epoch": 1, "heartbeat": 0.0}
    finally:
        m.close()


def test_a_page_of_runs_read_from_the_store_is_the_page_of_all_runs(tmp_path):
    """The manager's listing reads only the page's runs into RunInfo and filters and orders on the
    stored attributes; it must give what filtering and ordering every run's RunInfo gives
    (services.protocol.page_of), on runs of each status of a real store."""
    from services.protocol import page_of

    m = RunManager(None, str(tmp_path / "store"), max_concurrent=1)
    try:
        done = [m.submit({**nh_scene(steps=1), "name": f"r{k}"}) for k in range(3)]
        for rid in done:
            assert m.wait(rid, 120).status == "finished"
        long = m.submit({**nh_scene(steps=2000), "name": "long"})
        queued = m.submit({**nh_scene(), "name": "queued"})
        m.cancel(queued)
        m.cancel(long)
        assert m.wait(long, 60).status == "cancelled"
        everything = m.list_runs()
        assert sorted(r.status for r in everything) == ["cancelled"] * 2 + ["finished"] * 3
        # the creation times are the submissions' (a driver starting a run once wrote them again)
        created = {r.name: r.created for r in everything}
        assert created["r0"] < created["r1"] < created["r2"] < created["long"] < created["queued"], created
        for status in ((), ("finished",), ("cancelled", "queued")):
            for order in ("id", "created", "-created"):
                for offset, limit in ((0, None), (1, 2), (4, 3), (9, 1)):
                    got, total = m.runs_page(status, order, offset, limit)
                    want, n = page_of(everything, status, order, offset, limit)
                    assert [r.id for r in got] == [r.id for r in want] and total == n, (status, order, offset)
        assert [r.id for r in m.runs_page(order="-created", limit=1)[0]] == [queued]
        for bad, field in ((dict(status=("done",)), "status"), (dict(order="x"), "order"), (dict(limit=0), "limit")):
            with pytest.raises(ValueError, match=field):
                m.runs_page(**bad)
    finally:
        m.close()


@pytest.mark.slow
def test_an_ended_run_leaves_no_state_of_its_own_in_the_manager_or_the_store(tmp_path):
    """Per-run state is freed when a run ends (finished, cancelled, failed): the manager's
    progress, cancel, epoch, driving and queue maps and the store's open history arrays, row
    counts and groups hold nothing of it; the store keeps only the size of an ended run."""
    m = RunManager(None, str(tmp_path / "store"), max_concurrent=2)
    try:
        done = [m.submit(nh_scene(steps=2)) for _ in range(3)]
        long = m.submit(nh_scene(steps=2000))
        for rid in done:
            assert m.wait(rid, 60).status == "finished"
        time.sleep(0.3)
        m.cancel(long)
        assert m.wait(long, 60).status == "cancelled"
        from .test_farm import scene

        # a preparation that cannot finish within its step cap fails the run
        failed = m.submit(scene(material={"dem": {"n": 40, "seed": 1, "max_prep_steps": 10}}, farm={"twin": False}))
        assert m.wait(failed, 60).status == "failed"
        runs = set(done) | {long, failed}
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and (m._driving or m._queued):
            time.sleep(0.05)  # the run threads let go of their runs after the status is written
        with m._lock:
            held = {
                "progress": set(m._progress) & runs,
                "cancel": m._cancel & runs,
                "epochs": set(m._epochs) & runs,
                "driving": m._driving & runs,
                "queued": m._queued & runs,
            }
        assert held == {k: set() for k in held}
        st = m.store
        assert not [k for k in st._rows if k[0] in runs]
        assert not [k for k in st._hist if k[0] in runs]
        assert not set(st._hist_group) & runs
    finally:
        m.close()
