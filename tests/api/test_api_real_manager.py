"""The REST API on the real run manager (services.manager.RunManager on dask + zarr).

- the REST flow on an in-process dask cluster: submit, poll to finished, det Q and curves,
  cancel, 404, 401, 422;
- a restart of ``rvefarm serve`` mid-run: the run resumes from the store and finishes, and its
  curves equal those of an uninterrupted run of the same spec (nothing lost, nothing doubled).

Scenes use the neo-hookean stand-in (no DEM: seconds per run).
"""

from __future__ import annotations

import copy
import os
import signal
import time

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
from fastapi.testclient import TestClient

import services.manager  # noqa: E402,F401 - the project's own module: a missing one fails, never skips

pytestmark = [pytest.mark.distributed]

TERMINAL = ("finished", "failed", "cancelled")


@pytest.fixture(scope="module")
def dask_client():
    from services.cluster import start_local_cluster

    cluster, client = start_local_cluster(1, processes=False, dashboard=False)
    try:
        yield client
    finally:
        client.close()
        cluster.close()


@pytest.fixture
def real_app(dask_client, tmp_path):
    from api.app import create_app
    from api.settings import Settings
    from services.manager import RunManager

    manager = RunManager(dask_client, str(tmp_path / "store"), max_concurrent=2)
    return create_app(manager, Settings(token=TOKEN, store=str(tmp_path / "store")))


def _poll(c: TestClient, run_id: str, timeout: float, until=TERMINAL) -> dict:
    def done():
        r = c.get(f"/runs/{run_id}")
        assert r.status_code == 200, r.text
        return r.json() if r.json()["status"] in until else None

    return wait_for(done, timeout, f"run {run_id} to reach {until}", 0.1)


def _check_histories(c: TestClient, run_id: str, spec: dict) -> tuple[dict, dict]:
    steps = spec["loading"]["steps"]
    curves = c.get(f"/runs/{run_id}/curves")
    assert curves.status_code == 200, curves.text
    cv = curves.json()["curves"]
    assert len(cv["E"]) == len(cv["sigma"]) == steps + 1, {k: len(v) for k, v in cv.items()}
    detq = c.get(f"/runs/{run_id}/detq")
    assert detq.status_code == 200, detq.text
    dq = detq.json()
    n_gp = 4 * spec["mesh"]["nx"] * spec["mesh"]["ny"]
    assert len(dq["load"]) == len(dq["min"]) == len(dq["unstable"])
    assert all(len(row) == n_gp for row in dq["min"])
    return cv, dq


def test_rest_flow_on_the_real_manager(real_app):
    spec = load_spec("oedometer-small")
    with TestClient(real_app, base_url="http://127.0.0.1") as c:
        assert c.post("/runs", json=spec).status_code == 401
        bad = copy.deepcopy(spec)
        bad["mesh"]["width"] = 0
        r = c.post("/runs", json=bad, headers=AUTH)
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "mesh", "width"]
        bad = copy.deepcopy(spec)
        bad["material"] = {"kind": "dem", "dem": {"n": 30, "frobnicate": 1}}
        r = c.post("/runs", json=bad, headers=AUTH)
        assert r.status_code == 422 and "frobnicate" in r.text

        r = c.post("/runs", json=spec, headers=AUTH)
        assert r.status_code == 202, r.text
        run_id = r.json()["id"]
        assert run_id in [x["id"] for x in c.get("/runs").json()["runs"]]
        info = _poll(c, run_id, 90)
        assert info["status"] == "finished", info
        assert info["step"] == info["steps"] == spec["loading"]["steps"] and info["progress"] == 1.0
        # a finished run's last record is checkpointed: a resume would find everything
        assert info["checkpoint_step"] == info["step"], info
        _check_histories(c, run_id, spec)

        assert c.get("/runs/no-such-run").status_code == 404
        assert c.get("/runs/no-such-run/detq").status_code == 404
        assert c.delete("/runs/no-such-run", headers=AUTH).status_code == 404
        assert c.delete(f"/runs/{run_id}", headers=AUTH).status_code == 409  # finished: nothing to cancel


def test_cancel_on_the_real_manager(real_app):
    spec = load_spec("oedometer-small", steps=5000)
    spec["name"] = "to-cancel"
    with TestClient(real_app, base_url="http://127.0.0.1") as c:
        run_id = c.post("/runs", json=spec, headers=AUTH).json()["id"]
        assert c.delete(f"/runs/{run_id}").status_code == 401
        r = c.delete(f"/runs/{run_id}", headers=AUTH)
        assert r.status_code == 200, r.text
        info = _poll(c, run_id, 30)
        assert info["status"] == "cancelled", info
        assert info["step"] < info["steps"]
        # the store is kept: what was committed stays readable
        assert c.get(f"/runs/{run_id}/curves").status_code == 200
        assert c.get(f"/runs/{run_id}/detq").status_code == 200


def test_resume_a_failed_run_with_more_iterations_on_the_real_manager(real_app):
    """A neo-Hookean biaxial whose last step needs 5 Newton iterations (the others 4) fails there
    with max_iter = 4; resumed over REST with max_iter = 20 it finishes, and its curves equal
    those of a run with max_iter = 20 from the start (tests/services/test_resume_solver.py)."""
    spec = {
        "name": "fail-at-the-last-step",
        "scene": "biaxial",
        "sigma0": 1.0e5,
        "mesh": {"nx": 2, "ny": 2},
        "loading": {"strain": 0.6, "steps": 6},
        "material": {"kind": "neo-hookean"},
        "solver": {"tol": 1e-9, "floor_tol": 1e-9, "max_cutbacks": 0, "predictor": "none", "max_iter": 4},
    }
    with TestClient(real_app, base_url="http://127.0.0.1") as c:
        run_id = c.post("/runs", json=spec, headers=AUTH).json()["id"]
        info = _poll(c, run_id, 60)
        assert info["status"] == "failed" and "no convergence in 4 iterations" in info["error"], info
        assert info["step"] == 5
        r = c.post(f"/runs/{run_id}/resume", json={"solver": {"max_iter": "20"}}, headers=AUTH)
        assert r.status_code == 422 and "solver.max_iter" in r.text, r.text  # strict: no string
        r = c.post(f"/runs/{run_id}/resume", json={"solver": {"fbar": True}}, headers=AUTH)
        assert r.status_code == 422 and "solver.fbar" in r.text, r.text
        r = c.post(f"/runs/{run_id}/resume", json={"solver": {"max_iter": 20}}, headers=AUTH)
        assert r.status_code == 202, r.text
        info = _poll(c, run_id, 60)
        assert info["status"] == "finished" and info["error"] is None, info
        curves = c.get(f"/runs/{run_id}/curves").json()["curves"]
        ref = uninterrupted_curves({**spec, "solver": {**spec["solver"], "max_iter": 20}})
        for key in ("E", "sigma", "p", "q", "E_v"):
            assert curves[key] == ref[key], key
        assert c.post(f"/runs/{run_id}/resume", headers=AUTH).status_code == 409  # finished


@pytest.mark.slow
def test_tiny_dem_run_through_the_api(real_app):
    """A real FE2 run: 30-disc cells at 4 Gauss points, 2 steps, with its direct-DEM twin."""
    spec = load_spec("oedometer-small", kind="dem", steps=2)
    spec["material"]["dem"] = {"n": 30, "seed": 1}
    spec["farm"] = {"twin_points": 5}
    with TestClient(real_app, base_url="http://127.0.0.1") as c:
        r = c.post("/runs", json=spec, headers=AUTH)
        assert r.status_code == 202, r.text
        info = _poll(c, r.json()["id"], 240)
        assert info["status"] == "finished", info
        assert info["tasks_submitted"] > 0
        _, dq = _check_histories(c, info["id"], spec)
        assert dq["load"] and all(v is not None for row in dq["min"] for v in row)
        twin = c.get(f"/runs/{info['id']}/curves").json()["twin"]
        assert twin is not None and len(twin["sigma"]) == len(twin["E"]) > 1


RESTART_STEPS = 30
NO_TOKEN = {"RVEFARM_TOKEN": ""}  # whatever the developer's environment says


def test_restart_of_serve_mid_run_resumes_and_loses_nothing(processes, tmp_path):
    store = tmp_path / "store"
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    argv = rvefarm_argv("serve", "--port", str(port), "--workers", "1", "--store", str(store))

    serve = processes.start("serve-1", argv, env=NO_TOKEN)
    wait_http_ok(f"{base}/health", 60, "rvefarm serve to answer /health", processes, serve)
    spec = load_spec("oedometer-small", steps=RESTART_STEPS)
    code, body = http_json("POST", f"{base}/runs", json=spec)
    assert code == 202, body
    run_id = body["id"]

    before = progressed(base, run_id, 3)
    assert before["status"] == "running", (
        f"the run ended ({before['status']}) before the restart: raise RESTART_STEPS",
        before,
    )
    processes.stop(serve)  # SIGTERM, as Ctrl-C: the service goes away mid-run

    serve = processes.start("serve-2", argv, env=NO_TOKEN)
    wait_http_ok(f"{base}/health", 60, "rvefarm serve (restarted) to answer /health", processes, serve)
    code, again = http_json("GET", f"{base}/runs/{run_id}")
    assert code == 200, again
    assert again["status"] in ("queued", "running", "finished"), again
    # the committed steps survived the restart (histories are in the store) ...
    code, partial = http_json("GET", f"{base}/runs/{run_id}/curves")
    assert code == 200 and len(partial["curves"]["E"]) >= before["step"] + 1, (before, partial)
    # ... and the run goes on from there, not from step 0
    progressed(base, run_id, before["step"] + 1, timeout=60)
    info = wait_run(base, run_id, 120)
    assert info["status"] == "finished", (info, processes.logs())
    assert info["step"] == RESTART_STEPS

    # nothing lost, nothing doubled: the resumed run's curves equal, bit for bit, those of an
    # uninterrupted solve of the same spec (the FE2 driver with the analytic material is the FEM's
    # own Newton on the same numbers)
    code, curves = http_json("GET", f"{base}/runs/{run_id}/curves")
    assert code == 200
    ref = uninterrupted_curves(spec)
    for key in ("E", "sigma", "p", "q", "E_v"):
        assert len(curves["curves"][key]) == RESTART_STEPS + 1, key
        assert curves["curves"][key] == ref[key], key
    code, dq = http_json("GET", f"{base}/runs/{run_id}/detq")
    assert code == 200 and len(dq["load"]) == len(dq["min"])


@pytest.mark.slow
def test_sigterm_during_dem_work_stops_serve_within_seconds_and_leaves_the_run_resumable(processes, tmp_path):
    """SIGTERM of `serve` while a worker is inside a relaxation that would never end (tolerance
    1e-300, the bounds raised on purpose) hung for more than 60 s. The shutdown goes through the
    driver's stop check and the task cancellation: measured 2.6 s here; the run stays running,
    to be resumed by the next service on the store."""
    from services.store import RunStore

    store = tmp_path / "store"
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    env = {**NO_TOKEN, "RVEFARM_MIN_DEM_TOL": "1e-301", "RVEFARM_MAX_RELAX_STEPS": str(10**13)}
    argv = rvefarm_argv("serve", "--port", str(port), "--workers", "1", "--store", str(store))
    serve = processes.start("serve", argv, env=env)
    wait_http_ok(f"{base}/health", 60, "rvefarm serve to answer /health", processes, serve)
    spec = load_spec("oedometer-small", kind="dem", steps=2)
    spec["material"]["dem"] = {"n": 40, "seed": 1}
    spec["tangent"] = {"tol": 1e-300, "max_relax_steps": 10**12}
    spec["farm"] = {"twin": False}
    code, body = http_json("POST", f"{base}/runs", json=spec)
    assert code == 202, body
    run_id = body["id"]
    info = progressed(base, run_id, 0, timeout=120)
    t0 = time.time()
    while time.time() - t0 < 120 and not (info["status"] == "running" and info["tasks_submitted"] > 0):
        time.sleep(0.2)
        _, info = http_json("GET", f"{base}/runs/{run_id}")
    assert info["status"] == "running" and info["tasks_submitted"] > 0, info
    time.sleep(2.0)  # inside the relaxation
    t_term = time.time()
    os.killpg(serve.pid, signal.SIGTERM)
    serve.wait(timeout=30)
    took = time.time() - t_term
    assert took < 10.0, (took, processes.logs())
    a = RunStore(store).run_attrs(run_id)
    assert a["status"] == "running" and RunStore(store).run_lock(run_id).get("owner") is None, a
