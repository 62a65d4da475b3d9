"""The task farm: farmed equals serial, dedup, store round trips, resume, worker loss, early errors."""

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from macro.spec import parse_scene
from services import fe2
from services.executor import DaskExecutor, SerialExecutor
from services.store import RunStore, hash_arrays

HIST = ("F", "P", "D", "detq_min", "detq_angle", "sigma", "E")


def scene(**over):
    d = {
        "name": "oedo-rough-tiny",
        "scene": "oedometer",
        "platen": "rough",
        "sigma0": 1.0e5,
        "mesh": {"width": 0.05, "height": 0.05, "nx": 1, "ny": 1},
        "loading": {"strain": 0.002, "steps": 2},
        "material": {"kind": "dem", "samples": "shared", "dem": {"n": 40, "seed": 1}},
        "solver": {"tol": 1e-4, "floor_tol": 1e-2},
        "farm": {"twin_points": 4},
    }
    for k, v in over.items():
        if isinstance(v, dict):
            d[k] = {**d.get(k, {}), **v}
        else:
            d[k] = v
    return d


def histories(store, run_id):
    return {k: store.history(run_id, k) for k in HIST}


def assert_same_histories(store_a, store_b, run_id):
    """Every history of ``run_id`` equal, bit for bit, in both stores."""
    a, b = histories(store_a, run_id), histories(store_b, run_id)
    for k in HIST:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def serial_oedo(tmp_path_factory):
    store = RunStore(tmp_path_factory.mktemp("serial") / "store")
    doc = fe2.run_scene(parse_scene(scene()), store, "oedo", executor=SerialExecutor())
    return store, doc


@pytest.fixture(scope="module")
def inproc_client(inproc_dask):
    with inproc_dask(2) as client:
        yield client


@pytest.mark.distributed
def test_farmed_equals_serial_bit_for_bit_and_matches_twin(serial_oedo, inproc_client, tmp_path):
    s_store, s_doc = serial_oedo
    store = RunStore(tmp_path / "store")
    doc = fe2.run_scene(parse_scene(scene()), store, "oedo", executor=DaskExecutor(inproc_client))
    assert_same_histories(s_store, store, "oedo")
    assert doc["curves"] == s_doc["curves"] and doc["detq"] == s_doc["detq"]
    assert doc["tasks"]["submitted"] == s_doc["tasks"]["submitted"]
    # the rough oedometer prescribes the whole field: every Gauss point follows the twin's path;
    # FE2 relaxes at each step where the twin drives continuously at I = 1e-3, and the twin's
    # stress includes the dashpot part of that motion: measured 2.6 % of the stress increment
    # (relaxed below, moving above); a rate effect of order I sqrt(kappa) ~ 3 %
    syy = -np.array(doc["curves"]["sigma"])[:, 1, 1]
    tw = -np.array(doc["twin"]["sigma"])[:, 1, 1]
    assert 0.0 <= (tw[-1] - syy[-1]) / (tw[-1] - tw[0]) < 0.05
    assert doc["kind"] == "fe2" and doc["dem_steps"] > 0 and doc["newton"][0] == 0
    # solver.accept_tol is off: no step was forced, and the history says so per step
    assert doc["forced_steps"] == [] and not store.history("oedo", "forced").any()
    assert store.history("oedo", "forced").shape == (len(doc["newton"]),)


def test_rough_oedometer_one_job_per_distinct_state(serial_oedo):
    _, doc = serial_oedo
    steps = 2
    # one preparation, then per evaluation one base and five tangent tasks for all 4 points
    assert doc["tasks"]["submitted"] == 1 + 6 * (steps + 1)
    assert doc["tasks"]["deduplicated"] == 3 * 6 * (steps + 1)


def test_per_point_samples_never_merge(tmp_path):
    store = RunStore(tmp_path / "store")
    doc = fe2.run_scene(
        parse_scene(scene(material={"samples": "per-point"}, loading={"steps": 1}, farm={"twin": False})),
        store,
        "pp",
        executor=SerialExecutor(),
    )
    assert doc["tasks"]["submitted"] == 4 + 4 * 6 * 2
    assert doc["tasks"]["deduplicated"] == 0
    P = store.history("pp", "P")[-1]
    assert len({p.tobytes() for p in P}) == 4  # four different samples, four answers


def test_merge_tolerance_merges_only_within_its_bound(tmp_path):
    from services.material import FarmMaterial
    from worker import gauss, standin

    store = RunStore(tmp_path / "store")
    key = store.put_state(standin.initial_state().to_dict())
    F = np.tile(np.eye(2), (4, 1, 1))
    F[:, 1, 1] = 1 - 1e-3
    F[1, 1, 1] += 5e-8  # within 1e-7 of point 0
    F[2, 1, 1] += 5e-6  # beyond it
    opts = gauss.GaussOptions()
    for tol, distinct in ((0.0, 3), (1e-7, 2), (1e-4, 1)):
        ex = SerialExecutor()
        m = FarmMaterial(ex, store.url, "standin", [key] * 4, opts, merge_tol=tol)
        r = m.evaluate(F, need_tangent=False)
        assert ex.counts.submitted == distinct, tol
        assert r.info["merge_max_dF"] <= tol
    # merged points got the representative's answer, exactly
    ex = SerialExecutor()
    m = FarmMaterial(ex, store.url, "standin", [key] * 4, opts, merge_tol=1e-7)
    r = m.evaluate(F, need_tangent=False)
    np.testing.assert_array_equal(r.P[1], r.P[0])
    assert not np.array_equal(r.P[2], r.P[0])


@pytest.mark.parametrize(
    "method, with_d, fns",
    [
        ("rate", True, ["base_run_task"] + ["tangent_run_task"] * 5),
        ("rate", False, ["base_run_task", "summary_task"]),
        ("condensed", True, ["base_run_task", "tangent_run_task"]),
        ("algorithmic", True, ["base_run_task", "summary_task"] + ["tangent_run_task"] * 4),
    ],
)
def test_summary_task_only_where_no_tangent_task_carries_the_base_result(method, with_d, fns, tmp_path):
    """A point's jobs are its plan's runs: the caller gets the base result's small part from the
    first tangent task that depends on the base run (the variation, the condensed tangent), else
    from a summary task; the evaluation reads the same P and state key either way (the standin
    model, serial)."""
    from services.material import FarmMaterial
    from worker import gauss, standin

    store = RunStore(tmp_path / "store")
    key = store.put_state(standin.initial_state().to_dict())
    opts = gauss.GaussOptions(method=method)
    mat = FarmMaterial(SerialExecutor(), store.url, "standin", [key], opts)
    p, _, jobs, tkeys, skey = mat._point_jobs(0, np.array([[1.0, 0.0], [0.0, 0.999]]), with_d)
    assert [j.fn.__name__ for j in jobs] == fns
    assert list(tkeys) == [r.label for r in p.tangent_runs]
    carrier = "summary_task" if "summary_task" in fns else "tangent_run_task"
    assert {j.key: j.fn.__name__ for j in jobs}[skey] == carrier
    r = mat.evaluate(np.array([[[1.0, 0.0], [0.0, 0.999]]]), need_tangent=with_d)
    mat0 = FarmMaterial(SerialExecutor(), store.url, "standin", [key], opts)
    r0 = mat0.evaluate(np.array([[[1.0, 0.0], [0.0, 0.999]]]), need_tangent=False)
    np.testing.assert_array_equal(r.P, r0.P)
    assert mat._trial_keys == mat0._trial_keys and mat._trial_keys[0] != key


def test_store_round_trip_lossless_and_never_unpickles(tmp_path, prepared):
    store = RunStore(tmp_path / "store")
    st = prepared(40)
    d = st.to_dict()
    key = store.put_state(d)
    assert key == hash_arrays(d)
    from services.store import _STATE_CACHE

    _STATE_CACHE.data.clear()  # read from disk, not from the cache
    back = store.get_state(key)
    assert set(back) == set(d)
    for k in d:
        assert back[k].dtype == d[k].dtype and back[k].shape == d[k].shape
        np.testing.assert_array_equal(back[k], d[k])
    from worker.state import RVEState

    assert RVEState.from_dict(back).content_hash() == st.content_hash()
    # one content hash: the store's key of a state is the state's own hash, 0-d arrays included
    assert any(np.ndim(v) == 0 for v in d.values())
    assert key == st.content_hash()
    with pytest.raises(ValueError, match="numeric"):
        store.put_state({"x": np.array([object()], dtype=object)})
    # a corrupted stored state is detected by its content hash
    g = store.root[f"states/{key}"]
    z = g["pack_float64"]
    z[0] = z[0] + 1.0
    _STATE_CACHE.data.clear()
    with pytest.raises(ValueError, match="content hash"):
        store.get_state(key)


def test_half_written_state_is_never_read_and_is_rewritten(tmp_path, prepared):
    """A writer killed mid-write leaves a group without "complete": it is not a state (reads
    refuse it), and the next put of the same content rewrites it in place, whole."""
    from services.store import _STATE_CACHE

    store = RunStore(tmp_path / "store")
    d = prepared(40).to_dict()
    key = hash_arrays(d)
    g = store.root.create_group(f"states/{key}")  # the leftover: one pack, garbage, no "complete"
    g.create_array("pack_float64", data=np.zeros(3))
    assert not store.has_state(key)
    _STATE_CACHE.data.clear()
    with pytest.raises(KeyError, match="no complete state"):
        store.get_state(key)
    assert store.put_state(d) == key and store.has_state(key)
    _STATE_CACHE.data.clear()
    back = store.get_state(key)  # hash checked against the key
    for k in d:
        np.testing.assert_array_equal(back[k], d[k])
    assert store.put_state(d) == key  # a complete state is not written again


def test_a_state_on_disk_is_read_through_a_group_that_does_not_see_it(tmp_path, prepared, caplog):
    """A state whose metadata on disk says complete is read even when the store's open group does
    not show it (the group is opened again, with a warning), and its hash is still checked."""
    import zarr

    from services.store import _STATE_CACHE

    store = RunStore(tmp_path / "store")
    d = prepared(40).to_dict()
    key = store.put_state(d)
    store.root = zarr.open_group(store=str(tmp_path / "elsewhere"), mode="a")  # a group blind to it
    _STATE_CACHE.data.clear()
    with caplog.at_level("WARNING", logger="services.store"):
        back = store.get_state(key)
    assert any("complete on disk but not through the open group" in r.getMessage() for r in caplog.records)
    for k in d:
        np.testing.assert_array_equal(back[k], d[k])
    _STATE_CACHE.data.clear()
    with pytest.raises(KeyError, match="no complete state"):
        store.get_state("0" * 64)


def test_store_size_matches_a_full_walk_as_the_store_grows(tmp_path, prepared):
    """size_bytes remembers complete states' sizes; it must still equal a plain walk of every
    file after new states, a half-written state later completed, history rows and a second
    store object writing beside it."""
    from pathlib import Path

    def walk(root):
        return sum(f.stat().st_size for f in Path(root).rglob("*") if f.is_file())

    root = tmp_path / "store"
    store = RunStore(root)
    assert store.size_bytes() == walk(root) > 0
    base = prepared(40).to_dict()
    store.create_run("r", {"x": 1})
    for i in range(3):
        d = dict(base, dem_steps=np.array(i + 1, dtype=np.int64))  # another content
        store.put_state(d)
        store.set_history_row("r", "a", i, np.float64(i))
        assert store.size_bytes() == walk(root)
    d = dict(base, dem_steps=np.array(99, dtype=np.int64))
    key = hash_arrays(d)
    g = store.root.create_group(f"states/{key}")  # a killed writer's leftover
    g.create_array("pack_float64", data=np.zeros(3))
    assert store.size_bytes() == walk(root)
    other = RunStore(root)  # another writer completes it
    other.put_state(d)
    assert store.size_bytes() == walk(root) == other.size_bytes()
    assert store.size_bytes() > store.state_nbytes(key) // 4  # states are compressed, not absent
    # an ended run's size is remembered; written again (a resume), it is walked again
    store.update_run("r", status="finished")
    assert store.size_bytes() == walk(root)
    assert "r" in store._run_bytes
    store.update_run("r", status="running")
    store.set_history_row("r", "a", 3, np.float64(3.0))
    assert store.size_bytes() == walk(root)
    store.set_history_row("r", "b", 0, np.zeros(100))
    store.update_run("r", status="failed")
    assert store.size_bytes() == walk(root)


def test_store_size_skips_a_file_renamed_during_the_walk(tmp_path):
    """zarr writes metadata to a temporary "*.partial" file and renames it: a walk on the writer
    thread (the checkpoint's size) can list such a file that is gone when it asks its size. It
    counts 0 for it instead of failing the run (seen once in CI: FileNotFoundError)."""
    from services.store import _tree_bytes

    class Vanished:
        path = str(tmp_path / "zarr.x.partial")

        def is_file(self, follow_symlinks=True):
            return True

        def is_dir(self, follow_symlinks=True):
            return False

        def stat(self, follow_symlinks=True):
            raise FileNotFoundError(2, "No such file or directory", self.path)

    assert _tree_bytes(Vanished()) == 0
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "f").write_bytes(b"12345")
    assert sum(_tree_bytes(e) for e in os.scandir(tmp_path)) == 5


def test_history_rows_written_together_read_back_row_by_row(tmp_path):
    """A step's rows written in one call (open handles, concurrent writes) read back exactly, by a
    fresh store too, alongside rows written one at a time; truncation and rewrites keep the row
    count; a row of the wrong shape is refused by name."""
    store = RunStore(tmp_path / "store")
    store.create_run("r", {"x": 1})
    rng = np.random.default_rng(3)
    want = {"a": [], "F": [], "n": []}
    for step in range(40):  # past the first chunk (16 rows) and two resizes
        row = {"a": np.float64(rng.normal()), "F": rng.normal(size=(4, 2, 2)), "n": np.int64(step * 7)}
        store.set_history_rows("r", step, row)
        store.set_history_row("r", "single", step, np.float64(-step))
        for k in want:
            want[k].append(row[k])
    for st in (store, RunStore(tmp_path / "store")):
        for k, rows in want.items():
            np.testing.assert_array_equal(st.history("r", k), np.array(rows))
        np.testing.assert_array_equal(st.history("r", "single"), -np.arange(40.0))
        # all of them read together: the same arrays, dtypes included
        together = st.histories("r")
        assert sorted(together) == ["F", "a", "n", "single"]
        for k in together:
            one = st.history("r", k)
            assert together[k].dtype == one.dtype
            np.testing.assert_array_equal(together[k], one)
        assert sorted(st.histories("r", ("a", "absent"))) == ["a"]
    store.truncate_history("r", 10)
    store.set_history_rows("r", 10, {"a": np.float64(5.0), "F": np.zeros((4, 2, 2)), "n": np.int64(1)})
    back = RunStore(tmp_path / "store")
    assert back.history("r", "a").shape == (11,) and back.history("r", "a")[10] == 5.0
    np.testing.assert_array_equal(back.history("r", "a")[:10], np.array(want["a"][:10]))
    # the row count of a truncated and rewritten history holds when read together too
    assert {k: v.shape[0] for k, v in back.histories("r", ("a", "F", "n")).items()} == {"a": 11, "F": 11, "n": 11}
    with pytest.raises(ValueError, match="history F"):
        store.set_history_rows("r", 11, {"F": np.zeros((3, 2, 2))})


def biaxial_tiny(**over):
    over["farm"] = {"twin": False, **over.get("farm", {})}
    return scene(
        name="biax-tiny",
        scene="biaxial",
        platen="smooth",
        loading={"strain": 0.002, "steps": 3},
        solver={"tol": 1e-3, "floor_tol": 1e-2},
        **over,
    )


@pytest.mark.parametrize(
    "over",
    [
        {},
        {"material": {"cells": 2}, "tangent": {"newton": "condensed", "detq_every": 2}},
    ],
    ids=["default", "ensemble-condensed-newton"],
)
@pytest.mark.slow
def test_resume_after_interruption_gives_the_same_history(tmp_path, over):
    spec = parse_scene(biaxial_tiny(**over))
    ref_store = RunStore(tmp_path / "ref")
    ref = fe2.run_scene(spec, ref_store, "r", executor=SerialExecutor())
    assert ref["status"] == "finished" and len(ref["newton"]) == 4 and max(ref["newton"]) > 0
    store = RunStore(tmp_path / "store")
    calls = {"n": 0}

    def stop():  # interrupt in the middle of the third step's Newton iterations
        calls["n"] += 1
        return calls["n"] > 2 + sum(ref["newton"][:2]) + 2

    with pytest.raises(fe2.Cancelled):
        fe2.run_scene(spec, store, "r", executor=SerialExecutor(), should_stop=stop)
    assert store.run_attrs("r")["status"] == "cancelled"
    doc = fe2.run_scene(None, store, "r", executor=SerialExecutor(), resume=True)
    assert_same_histories(ref_store, store, "r")
    assert doc["curves"] == ref["curves"] and doc["newton"] == ref["newton"]
    assert doc["dem_steps"] == ref["dem_steps"]
    assert doc["noise"] == ref["noise"] and doc["accepted_at_noise"] == ref["accepted_at_noise"]
    if over:  # two cells per point: a noise per step, det Q at records 0 and 2 only
        assert doc["noise"] is not None and len(doc["noise"]["residual"]) == 4
        assert doc["detq"]["steps"] == [0, 2]
        for k in ("P_se", "eps", "eps_ratio"):
            np.testing.assert_array_equal(store.history("r", k), ref_store.history("r", k), err_msg=k)


def _interrupted_after(spec, store, record):
    """Runs ``spec`` serially and cancels it after its record ``record`` (before that record's
    checkpoint): the latest checkpoint is ``record - 1``."""
    seen = []
    with pytest.raises(fe2.Cancelled):
        fe2.run_scene(
            spec,
            store,
            "r",
            executor=SerialExecutor(),
            progress=lambda p: seen.append(p.step),
            should_stop=lambda: bool(seen) and seen[-1] >= record,
        )
    return store.read_checkpoint("r")


@pytest.mark.slow
def test_a_lost_committed_state_resumes_from_the_checkpoint_before(tmp_path, caplog):
    """A committed state that a checkpoint names but the store has lost (a damaged or partly
    copied store) makes that checkpoint unusable: the resume starts from the one before it,
    takes the lost step again, stores its state again, and ends with every history equal, bit for
    bit, to an uninterrupted run's."""
    import shutil

    from services.store import _STATE_CACHE

    spec = parse_scene(scene(loading={"strain": 0.004, "steps": 4}, farm={"twin": False}))
    ref_store = RunStore(tmp_path / "ref")
    ref = fe2.run_scene(spec, ref_store, "r", executor=SerialExecutor())
    store = RunStore(tmp_path / "store")
    step, _, cattrs = _interrupted_after(spec, store, 3)
    assert step == 2
    lost = cattrs["committed_keys"][0]
    before = store.read_checkpoint("r", 1)[2]["committed_keys"]
    assert lost not in before and all(store.has_state(k) for k in before)
    shutil.rmtree(os.path.join(store.url, "states", lost))
    _STATE_CACHE.data.clear()
    assert not store.has_state(lost)
    with caplog.at_level("WARNING", logger="services.fe2"):
        doc = fe2.run_scene(None, store, "r", executor=SerialExecutor(), resume=True)
    assert any("checkpoint 2 is not usable" in r.getMessage() and lost in r.getMessage() for r in caplog.records)
    assert doc["status"] == "finished" and store.has_state(lost)
    assert_same_histories(ref_store, store, "r")
    assert doc["curves"] == ref["curves"] and doc["newton"] == ref["newton"]


def test_a_resume_with_no_usable_checkpoint_and_no_sample_says_so(tmp_path):
    import shutil

    from services.store import _STATE_CACHE

    spec = parse_scene(scene(loading={"strain": 0.002, "steps": 2}, farm={"twin": False}))
    store = RunStore(tmp_path / "store")
    _interrupted_after(spec, store, 1)
    for key in set(store.root["states"].group_keys()):
        shutil.rmtree(os.path.join(store.url, "states", key))
    _STATE_CACHE.data.clear()
    with pytest.raises(ValueError, match="no checkpoint to resume from and its sample state .* is not in the store"):
        fe2.run_scene(None, store, "r", executor=SerialExecutor(), resume=True)


def test_a_flushed_state_that_did_not_land_is_written_again(tmp_path, monkeypatch, caplog):
    """The checkpoint names the committed states a flush wrote: each is checked in the store from
    the driver's side, and one that is not there (its write lost) is written again from the
    worker's memory before the checkpoint names it."""
    from services import tasks

    real = tasks.write_state_task
    calls = []

    def losing_first(store_url, base, task_key):
        calls.append(task_key)
        if len(calls) == 1:
            return {"state_key": base["state_key"]}  # claims the write, writes nothing
        return real(store_url, base, task_key)

    monkeypatch.setattr(tasks, "write_state_task", losing_first)
    store = RunStore(tmp_path / "store")
    spec = parse_scene(scene(farm={"twin": False}))
    with caplog.at_level("WARNING", logger="services.material"):
        doc = fe2.run_scene(spec, store, "r", executor=SerialExecutor())
    assert doc["status"] == "finished"
    assert calls[0].endswith("-write") and calls[1] == calls[0][: -len("write")] + "write-again"
    assert any("written but not in the store" in r.getMessage() for r in caplog.records)
    for step in store.checkpoint_steps("r"):
        assert all(store.has_state(k) for k in store.read_checkpoint("r", step)[2]["committed_keys"])


def test_a_flush_whose_state_never_lands_fails_the_run(tmp_path, monkeypatch):
    from services import tasks

    monkeypatch.setattr(tasks, "write_state_task", lambda store_url, base, task_key: {"state_key": base["state_key"]})
    store = RunStore(tmp_path / "store")
    with pytest.raises(RuntimeError, match="is not in the store .* after two writes"):
        fe2.run_scene(parse_scene(scene(farm={"twin": False})), store, "r", executor=SerialExecutor())
    assert store.run_attrs("r")["status"] == "failed"


def test_state_cache_is_safe_across_threads():
    """The workers of an in-process cluster share the state cache: a state in it is found by
    every thread at once (a get takes it out and puts it back: without the lock, another
    thread's get in between missed it, 130 000 times in 400 000 here)."""
    import sys

    from services.store import _LRU

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        c = _LRU(size=8)
        c.put("k", {"a": np.zeros(1)})
        misses = []

        def reader():
            misses.append(sum(c.get("k") is None for _ in range(50_000)))

        ts = [threading.Thread(target=reader) for _ in range(4)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
    finally:
        sys.setswitchinterval(old)
    assert misses == [0, 0, 0, 0]


@pytest.mark.slow
def test_a_failed_store_write_fails_the_run_with_its_error(tmp_path, monkeypatch):
    """The history rows and checkpoints are written on a thread of their own while the run goes
    on; a write that fails there still stops the run, with the write's error as its message,
    and the steps written before it stay readable."""
    store = RunStore(tmp_path / "store")
    real = RunStore.set_history_rows

    def failing(self, run_id, step, rows):
        if step == 2:
            raise OSError("disk full (test)")
        return real(self, run_id, step, rows)

    monkeypatch.setattr(RunStore, "set_history_rows", failing)
    with pytest.raises(OSError, match="disk full"):
        fe2.run_scene(parse_scene(biaxial_tiny()), store, "r", executor=SerialExecutor())
    attrs = store.run_attrs("r")
    assert attrs["status"] == "failed" and "disk full (test)" in attrs["error"]
    assert store.history("r", "load").shape[0] == 2  # steps 0 and 1, written before the failure


def test_ordered_writer_runs_in_order_and_stops_at_a_failure():
    from services.store import OrderedWriter

    done = []

    def slow_fail():
        time.sleep(0.2)
        raise OSError("write failed (test)")

    w = OrderedWriter()
    for k in range(5):
        w.submit(done.append, k)
    w.drain()
    assert done == [0, 1, 2, 3, 4]
    w.submit(slow_fail)
    w.submit(done.append, 99)  # queued before the failure shows: must not run after it
    with pytest.raises(OSError, match="write failed"):
        w.drain()
    with pytest.raises(OSError, match="write failed"):  # nor anything submitted later
        w.submit(done.append, 100)
        w.drain()
    w._pool.shutdown()
    assert done == [0, 1, 2, 3, 4]


def test_concurrent_attribute_updates_of_one_run_are_all_kept(tmp_path, monkeypatch):
    """A run's driver and the manager's heartbeat update one run's attributes from two threads,
    through two RunStore objects on one URL (the manager's own, the driver's open_store). zarr
    writes the attributes as one document (read, merge, write back): each update must land,
    none overwritten by the other thread's stale copy. The store is made slow between reading
    a run's group and writing it, so without the store's lock the updates would interleave."""
    from services.store import open_store

    real = RunStore.run_group

    def slow_group(self, run_id):
        g = real(self, run_id)
        time.sleep(0.002)
        return g

    monkeypatch.setattr(RunStore, "run_group", slow_group)
    manager_side = RunStore(tmp_path / "s")
    manager_side.create_run("r", {"scene": "t"})
    driver_side = open_store(str(tmp_path / "s"))
    n = 40

    def updates(st, prefix):
        for i in range(n):
            st.update_run("r", **{f"{prefix}{i}": i})

    threads = [
        threading.Thread(target=updates, args=(manager_side, "lock")),
        threading.Thread(target=updates, args=(driver_side, "step")),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    attrs = RunStore(tmp_path / "s").run_attrs("r")
    missing = [f"{p}{i}" for p in ("lock", "step") for i in range(n) if attrs.get(f"{p}{i}") != i]
    assert missing == []
    assert attrs["status"] == "queued" and json.loads(attrs["spec"]) == {"scene": "t"}


def _recording(monkeypatch):
    from services import tasks

    runs, written = [], []
    base_run, write = tasks.base_run_task, tasks.write_state_task

    def counting_base(*a):
        r = base_run(*a)
        runs.append(r["state_key"])
        return r

    def recording_write(*a):
        r = write(*a)
        written.append(r["state_key"])
        return r

    monkeypatch.setattr(tasks, "base_run_task", counting_base)
    monkeypatch.setattr(tasks, "write_state_task", recording_write)
    return runs, written


@pytest.mark.slow
@pytest.mark.parametrize("every", [1, 2])
def test_only_checkpointed_committed_states_are_written(tmp_path, monkeypatch, every):
    """Base states of Newton iterations that did not converge stay in memory and are never
    written; committed states are written at checkpoints only (every step by default), and the
    run's results do not depend on where they were kept."""
    runs, written = _recording(monkeypatch)
    store = RunStore(tmp_path / "store")
    doc = fe2.run_scene(
        parse_scene(biaxial_tiny(farm={"checkpoint_every": every})), store, "w", executor=SerialExecutor()
    )
    assert doc["status"] == "finished" and sum(doc["newton"]) > 0
    # the prepared sample and the run's copy of it (the run's DEM parameters, same arrays)
    sample = {v["state_key"] for v in store.prepared().values()} | set(store.run_attrs("w")["samples"])
    stored = set(store.root["states"].group_keys())
    assert stored == sample | set(written)
    assert len(written) == len(set(written)) and set(runs) - set(written), "non-converged bases are not written"
    _, _, attrs = store.read_checkpoint("w")
    assert set(attrs["committed_keys"]) <= stored
    # records 0, 1, 2, 3 (step 0 and three steps): checkpoints at every k-th and the last
    if every == 1:
        assert len(written) >= len(doc["newton"])
    else:
        ref_store = RunStore(tmp_path / "ref")
        fe2.run_scene(parse_scene(biaxial_tiny()), ref_store, "w", executor=SerialExecutor())
        assert_same_histories(ref_store, store, "w")
        n_ref = len(set(ref_store.root["states"].group_keys()))
        assert len(stored) < n_ref, (len(stored), n_ref)  # record 1 was never written


TWIN_CALLS = []  # twin tasks run (the in-process workers share this module)
_TWIN_TASK = fe2.twin_task


def counted_twin_task(*a):
    TWIN_CALLS.append(a[-1])
    return _TWIN_TASK(*a)


@pytest.mark.distributed
def test_the_twin_is_stored_once_done_and_kept_by_an_interrupted_run(tmp_path, inproc_client, monkeypatch):
    """The direct-DEM twin runs in the background on the farm; the run stores it as soon as it
    is done. A run interrupted after that keeps it: its resume does not compute it again and
    ends with the same twin."""
    TWIN_CALLS.clear()
    calls = TWIN_CALLS
    monkeypatch.setattr(fe2, "twin_task", counted_twin_task)
    store = RunStore(tmp_path / "store")
    spec = parse_scene(scene(loading={"strain": 0.01, "steps": 10}))
    with pytest.raises(fe2.Cancelled):
        fe2.run_scene(
            spec, store, "r", executor=DaskExecutor(inproc_client), should_stop=lambda: "twin" in store.run_attrs("r")
        )
    attrs = store.run_attrs("r")
    assert attrs["status"] == "cancelled" and attrs["step"] < 10
    stored = json.loads(attrs["twin"])
    assert len(calls) == 1 and stored["test"] == fe2.TWIN_TEST[spec.scene]
    doc = fe2.run_scene(None, store, "r", executor=DaskExecutor(inproc_client), resume=True)
    assert doc["status"] == "finished" and len(calls) == 1
    assert doc["twin"] == stored["curves"]


class _KeyLog(DaskExecutor):
    """A DaskExecutor that remembers every key it submitted."""

    def __init__(self, client):
        super().__init__(client)
        self.submitted_keys: set = set()

    def _submit_batch(self, jobs):
        self.submitted_keys.update(j.key for j in jobs)
        super()._submit_batch(jobs)


@pytest.mark.distributed
def test_a_run_that_ends_lets_the_cluster_forget_its_tasks(tmp_path, inproc_client):
    """At its end a run releases the futures of its last step (their states are in the store):
    the scheduler forgets every task of the run, and the executor keeps no callback of it
    (regression: they used to stay until the garbage collector broke the executor's cycle with
    the run)."""
    store = RunStore(tmp_path / "store")
    ex = _KeyLog(inproc_client)
    spec = parse_scene(
        scene(material={"kind": "dem", "samples": "shared", "dem": {"n": 40, "seed": 3}}, farm={"twin": False})
    )
    doc = fe2.run_scene(spec, store, "r", executor=ex)
    assert doc["status"] == "finished" and ex.submitted_keys
    assert ex.futures == {} and ex.jobs == {} and ex.on_progress is None

    def held(dask_scheduler, keys):
        return [k for k in keys if k in dask_scheduler.tasks]

    keys = sorted(ex.submitted_keys)
    deadline = time.time() + 10.0
    while (left := inproc_client.run_on_scheduler(held, keys=keys)) and time.time() < deadline:
        time.sleep(0.05)
    assert left == [], f"{len(left)} of {len(keys)} tasks still held by the scheduler"
    # the states the run committed are in the store: nothing was lost by letting them go
    _, _, cattrs = store.read_checkpoint("r")
    assert cattrs["committed_keys"] and store.missing_states(cattrs["committed_keys"]) == []


@pytest.mark.distributed
def test_killing_a_worker_loses_nothing(tmp_path, serial_oedo):
    from services.cluster import start_local_cluster

    s_store, s_doc = serial_oedo
    cluster, client = start_local_cluster(2, dashboard=False)
    try:
        store = RunStore(tmp_path / "store")
        out = {}
        spec = parse_scene(scene(farm={"twin": False}))
        ex = DaskExecutor(client)

        def go():
            try:
                out["doc"] = fe2.run_scene(spec, store, "oedo", executor=ex)
            except Exception as exc:  # pragma: no cover - reported below
                out["exc"] = exc

        th = threading.Thread(target=go)
        th.start()
        pids = client.run(os.getpid)
        # wait until a Gauss-point task of the run (not the sample's preparation) is running on a
        # worker, then kill that worker's process (it was started here)
        deadline = time.time() + 120
        victim = None
        while time.time() < deadline and victim is None:
            for addr, keys in client.processing().items():
                if any(not str(k).startswith("prepare-") for k in keys):
                    victim, running = addr, list(keys)
                    break
            else:
                time.sleep(0.02)
        assert victim is not None and th.is_alive()  # the run is in progress when its worker dies
        os.kill(pids[victim], signal.SIGKILL)
        th.join(timeout=300)
        assert not th.is_alive()
        assert "exc" not in out, out.get("exc")
        # the killed worker's tasks ran again (rescheduled by dask or resubmitted by the executor)
        # and the run ended with the serial run's bits
        assert ex.counts.retried >= 1, (ex.counts, running)
        assert_same_histories(s_store, store, "oedo")
    finally:
        client.close()
        cluster.close()


@pytest.mark.distributed
def test_killing_the_worker_holding_an_unstored_committed_state(tmp_path, serial_oedo):
    """With checkpoints every 3 steps, the state committed at step 1 lives only in a worker's
    memory; that worker is killed right after the commit: dask recomputes it from its lineage
    (the stored step-0 state) and the run ends with the serial run's bits."""
    from services.cluster import start_local_cluster

    s_store, _ = serial_oedo
    cluster, client = start_local_cluster(2, dashboard=False)
    try:
        store = RunStore(tmp_path / "store")
        ex = DaskExecutor(client)
        pids = client.run(os.getpid)
        killed = []

        def progress(p):
            if p.step == 1 and not killed:
                held = [f for f in ex.futures.values() if f.status == "finished"]
                holders = sorted(set().union(*client.who_has(held).values()))
                assert holders, "the committed state is held by a worker"
                killed.append(pids[holders[0]])
                os.kill(pids[holders[0]], signal.SIGKILL)

        spec = parse_scene(scene(farm={"twin": False, "checkpoint_every": 3}))
        doc = fe2.run_scene(spec, store, "oedo", executor=ex, progress=progress)
        assert killed and doc["status"] == "finished"
        # records 0 and 2 (the checkpoints) were stored, record 1 never was
        assert len(list(store.root["states"].group_keys())) == len(list(s_store.root["states"].group_keys())) - 1
        assert_same_histories(s_store, store, "oedo")
    finally:
        client.close()
        cluster.close()


@pytest.mark.parametrize(
    "over,msg",
    [
        ({"material": {"dem": {"n": 1}}}, "material.dem"),
        ({"material": {"dem": {"bogus": 1}}}, "material.dem"),
        ({"mesh": {"nx": 0}}, "mesh.nx"),
        ({"loading": {"steps": 0}}, "loading.steps"),
        ({"tangent": {"eps": -1.0}}, "tangent.eps"),
    ],
)
def test_bad_scene_refused_before_any_task(over, msg, tmp_path):
    with pytest.raises(ValueError, match=msg):
        fe2.validate(scene(**over))


def test_unwritable_store_refused(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o500)
    try:
        if os.geteuid() == 0:
            target = "/proc/rvefarm-store"  # root can write anywhere but /proc
        else:
            target = str(ro / "store")
        with pytest.raises(ValueError, match="writable|cannot open"):
            RunStore(target)
    finally:
        os.chmod(ro, 0o700)


@pytest.mark.slow
def test_second_run_reuses_the_prepared_sample(tmp_path):
    store = RunStore(tmp_path / "store")
    spec = parse_scene(scene(loading={"steps": 1}, farm={"twin": False}))
    a = fe2.run_scene(spec, store, "a", executor=SerialExecutor())
    b = fe2.run_scene(spec, store, "b", executor=SerialExecutor())
    assert b["tasks"]["submitted"] == a["tasks"]["submitted"] - 1  # no preparation task
    assert all(v.get("reused") for v in b["samples"].values())
    assert store.run_attrs("a")["samples"] == store.run_attrs("b")["samples"]
    np.testing.assert_array_equal(store.history("a", "P"), store.history("b", "P"))


def _standin_problem(steps=3):
    """A 1-element neo-Hookean-shaped biaxial problem (4 points) for the stand-in farm material."""
    from macro.scenes import problem_from_spec

    d = scene(
        name="sb",
        scene="biaxial",
        platen="smooth",
        loading={"strain": 0.004, "steps": steps},
        solver={"tol": 1e-8, "floor_tol": 1e-6},
    )
    return problem_from_spec(parse_scene(d)), parse_scene(d).solver


def _standin_run(tmp_path, keys, cells=1, **kw):
    from macro.solver import solve
    from services.material import FarmMaterial
    from worker import gauss

    problem, opts = _standin_problem()
    store = RunStore(tmp_path / "store")
    mat = FarmMaterial(SerialExecutor(), store.url, "standin", keys, gauss.GaussOptions(), cells=cells, **kw)
    return solve(problem, mat, opts), mat


def test_an_ensemble_of_identical_cells_gives_the_single_cells_bits(tmp_path):
    """M cells that are the same state: P and D are their means, computed so that they equal the
    single cell's bits, every step; the standard error of P is 0, so no step is accepted at the
    noise; the identical cells' tasks are deduplicated (one cell's work per point)."""
    from worker import standin

    store = RunStore(tmp_path / "store")
    key = store.put_state(standin.initial_state().to_dict())
    one, m1 = _standin_run(tmp_path, [key] * 4)
    four, m4 = _standin_run(tmp_path, [key] * 16, cells=4)
    assert one.finished and four.finished and len(one.steps) == len(four.steps) == 4
    for a, b in zip(one.steps, four.steps):
        assert a.P.tobytes() == b.P.tobytes() and a.D.tobytes() == b.D.tobytes()
        assert a.residuals == b.residuals
        assert b.P_se is not None and not b.P_se.any() and b.noise_residual == 0.0
        assert b.accepted_by in ("initial", "tol")
    assert m4.executor.counts.submitted == m1.executor.counts.submitted


def test_an_ensemble_of_different_cells_averages_and_measures_its_noise(tmp_path):
    """Four different cells per point (the stand-in at four friction coefficients): P is their
    mean, P_se their sample standard deviation over 2, both checked against the cells run alone."""
    from services.material import FarmMaterial
    from worker import gauss, standin

    store = RunStore(tmp_path / "store")
    keys = [
        store.put_state(standin.initial_state(standin.StandinParams(friction=f)).to_dict())
        for f in (0.4, 0.5, 0.6, 0.7)
    ]
    F = np.tile(np.eye(2), (1, 1, 1))
    F[0, 1, 1] = 0.99
    F[0, 0, 0] = 1.004
    mat = FarmMaterial(SerialExecutor(), store.url, "standin", keys, gauss.GaussOptions(), cells=4)
    r = mat.evaluate(F, need_tangent=True)
    singles = [
        FarmMaterial(SerialExecutor(), store.url, "standin", [k], gauss.GaussOptions()).evaluate(F, True) for k in keys
    ]
    Ps = np.array([x.P[0] for x in singles])
    Ds = np.array([x.D[0] for x in singles])
    np.testing.assert_allclose(r.P[0], Ps.mean(axis=0), rtol=1e-14, atol=1e-9)
    np.testing.assert_allclose(r.D[0], Ds.mean(axis=0), rtol=1e-14, atol=1e-3)
    np.testing.assert_allclose(r.P_se[0], Ps.std(axis=0, ddof=1) / 2.0, rtol=1e-12, atol=1e-9)
    assert r.P_se[0].max() > 0


def test_condensed_newton_records_the_rate_tangent_at_every_kth_committed_step(tmp_path):
    """tangent.newton = condensed, method rate, detq_every 2: the Newton iterations use the
    condensed operator (the stand-in's elastic tangent: exact while it stays elastic, as here), the
    records 0 and 2 carry the rate tangent of the committed state, the same bits as
    evaluate_point's with that state's increment, and the others none; the same answer as a rate
    Newton run to the tolerance."""
    from worker import gauss, standin

    store = RunStore(tmp_path / "store")
    key = store.put_state(standin.initial_state().to_dict())
    cond, mat = _standin_run(tmp_path, [key] * 4, newton="condensed", detq_every=2)
    rate, _ = _standin_run(tmp_path, [key] * 4)
    assert cond.finished and rate.finished
    assert [r.D is not None for r in cond.steps] == [True, False, True, False]
    for a, b in zip(cond.steps, rate.steps):
        np.testing.assert_allclose(a.sigma, b.sigma, rtol=1e-7, atol=1e-9)
    # the recorded tangent at record 2: evaluate_point from record 1's committed state
    from services.keys import grid_F

    F1, F2 = (grid_F(cond.steps[k].F[0], 1e-12) for k in (1, 2))  # the material runs at the gridded F
    r1 = gauss.evaluate_point(
        "standin", standin.initial_state(), np.eye(2), F1, gauss.GaussOptions(), need_tangent=False
    )
    r2 = gauss.evaluate_point("standin", r1.state, F1, F2, gauss.GaussOptions())
    assert r2.D.tobytes() == cond.steps[2].D[0].tobytes()
