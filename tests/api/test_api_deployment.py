"""The compose deployment without a container engine: its three commands as local processes.

``dask scheduler``, ``dask worker tcp://...`` and ``rvefarm serve --scheduler tcp://... --store ...``
(with RVEFARM_TOKEN) run as separate processes on 127.0.0.1, on free ports; runs are pushed through
the REST API and finish, a DEM one's tasks computed by the worker process (the scheduler's record
says so); the healthcheck URLs of docker-compose.yml answer; then the API process is killed
(SIGKILL, a crash) in the middle of a DEM run and started again against the same scheduler and
store (once the dead service's lock on the run is stale), and the run resumes on the worker and
ends with the bits of an uninterrupted serial run. Every process is stopped by PID (its process group) in a finally block.
"""

from __future__ import annotations

import shutil
import signal
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import (
    AUTH,
    ROOT,
    TOKEN,
    free_port,
    http_json,
    load_spec,
    progressed,
    rvefarm_argv,
    uninterrupted_curves,
    wait_http_ok,
    wait_run,
)


def _lock_timeout() -> float:
    import inspect

    from services.manager import RunManager

    return float(inspect.signature(RunManager).parameters["lock_timeout"].default)


def _compute_seconds_on_workers(address: str) -> dict:
    """Seconds of task compute the scheduler at ``address`` has recorded, per task prefix (its
    workers' compute: the scheduler runs none)."""
    from distributed import Client

    def per_prefix(dask_scheduler=None):
        return {n: float(tp.all_durations.get("compute", 0.0)) for n, tp in dask_scheduler.task_prefixes.items()}

    with Client(address, timeout=30) as client:
        return client.run_on_scheduler(per_prefix)


def _dask_cli() -> str | None:
    local = Path(sys.executable).with_name("dask")
    return str(local) if local.exists() else shutil.which("dask")


def test_compose_file_runs_the_projects_commands():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    svc = compose["services"]
    assert svc["scheduler"]["command"][:2] == ["dask", "scheduler"]
    assert svc["worker"]["command"][:3] == ["dask", "worker", "tcp://scheduler:8786"]
    assert svc["api"]["command"] == [
        "rvefarm",
        "serve",
        "--host",
        "0.0.0.0",
        "--scheduler",
        "tcp://scheduler:8786",
        "--store",
        "/data/store",
    ]
    assert "RVEFARM_TOKEN" in svc["api"]["environment"] and ":?" in svc["api"]["environment"]["RVEFARM_TOKEN"]
    for name in ("scheduler", "worker", "api"):
        assert "healthcheck" in svc[name], name
        assert "store:/data" in compose["x-rvefarm"]["volumes"]
    # the scheduler and its dashboard stay on the internal network
    assert "ports" not in svc["scheduler"] and "ports" not in svc["worker"]
    assert svc["api"]["ports"] == ["8000:8000"]


def test_compose_dask_settings_are_the_local_clusters():
    """The scheduler and workers of the compose file get, through dask's environment variables,
    the same quiet settings as the local cluster rvefarm starts."""
    import copy

    import dask

    from services.cluster import QUIET_DASK

    svc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    for name in ("scheduler", "worker"):
        env = svc[name]["environment"]
        assert all(k.startswith("DASK_") for k in env), env
        cfg = dask.config.update(copy.deepcopy(dask.config.config), dask.config.collect_env(env))
        got = {k: dask.config.get(k, config=cfg) for k in QUIET_DASK}
        assert got == QUIET_DASK, (name, got)
        assert len(env) == len(QUIET_DASK)


def test_serve_refuses_a_public_address_without_a_token(processes):
    proc = processes.start(
        "serve-public", rvefarm_argv("serve", "--host", "0.0.0.0", "--port", "0"), env={"RVEFARM_TOKEN": ""}
    )  # empty: no token
    assert proc.wait(timeout=60) == 2
    assert "refusing to bind '0.0.0.0'" in processes.log(proc) and "RVEFARM_TOKEN" in processes.log(proc)


def _start_scheduler(processes, name: str, port: int, dash: int):
    proc = processes.start(
        name,
        [
            _dask_cli(),
            "scheduler",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--dashboard-address",
            f"127.0.0.1:{dash}",
        ],
    )
    wait_http_ok(f"http://127.0.0.1:{dash}/health", 60, f"the {name}'s /health", processes, proc)
    return proc


def _start_worker(processes, name: str, scheduler: str, dash: int, tmp_path):
    proc = processes.start(
        name,
        [
            _dask_cli(),
            "worker",
            scheduler,
            "--nthreads",
            "1",
            "--host",
            "127.0.0.1",
            "--dashboard-address",
            f"127.0.0.1:{dash}",
            "--local-directory",
            str(tmp_path / "dask-worker"),
        ],
    )
    wait_http_ok(f"http://127.0.0.1:{dash}/health", 60, f"the {name}'s /health", processes, proc)
    return proc


def _serve_argv(api_port: int, scheduler: str, store) -> list[str]:
    return rvefarm_argv(
        "serve", "--host", "127.0.0.1", "--port", str(api_port), "--scheduler", scheduler, "--store", str(store)
    )


def _small_dem_run(steps: int = 8) -> dict:
    """A DEM run of a few seconds: 30-disc cells, no twin."""
    spec = load_spec("oedometer-small", kind="dem", steps=steps)
    spec["material"]["dem"] = {"n": 30, "seed": 1}
    spec["farm"] = {"twin": False}
    return spec


@pytest.mark.distributed
@pytest.mark.skipif(_dask_cli() is None, reason="the dask command line is not installed")
def test_scheduler_worker_and_serve_as_separate_processes(processes, tmp_path):
    s_port, s_dash, w_dash, api_port = (free_port() for _ in range(4))
    scheduler = f"tcp://127.0.0.1:{s_port}"
    base = f"http://127.0.0.1:{api_port}"
    _start_scheduler(processes, "scheduler", s_port, s_dash)
    _start_worker(processes, "worker", scheduler, w_dash, tmp_path)

    argv = _serve_argv(api_port, scheduler, tmp_path / "store")
    env = {"RVEFARM_TOKEN": TOKEN}
    api = processes.start("api-1", argv, env=env)
    wait_http_ok(f"{base}/health", 60, "rvefarm serve's /health", processes, api)
    printed = processes.log(api)
    assert f"{base}/" in printed and "dask" in printed and scheduler in printed, printed

    spec = load_spec("shear-small", steps=8)
    code, _ = http_json("POST", f"{base}/runs", json=spec)
    assert code == 401
    code, body = http_json("POST", f"{base}/runs", json=spec, headers=AUTH)
    assert code == 202, body
    info = wait_run(base, body["id"], 90)
    assert info["status"] == "finished", (info, processes.logs())
    code, detq = http_json("GET", f"{base}/runs/{body['id']}/detq")
    assert code == 200 and len(detq["min"]) == len(detq["load"])
    code, curves = http_json("GET", f"{base}/runs/{body['id']}/curves")
    assert code == 200 and len(curves["curves"]["E"]) == 9
    code, page = http_json("GET", f"{base}/")
    assert code == 200 and "/static/app.js" in page

    # a DEM scene's Gauss-point tasks run on the separate worker process (the neo-Hookean runs
    # above are evaluated in the service's driver and never reach a worker)
    computed_before = _compute_seconds_on_workers(scheduler)
    dem_spec = load_spec("oedometer-small", kind="dem", steps=2)
    code, body = http_json("POST", f"{base}/runs", json=dem_spec, headers=AUTH)
    assert code == 202, body
    # on a fresh numba cache the worker process compiles the DEM kernels first (this test runs
    # early in the suite): minutes on a loaded 2-core machine, where the run itself takes seconds
    info = wait_run(base, body["id"], 900)
    assert info["status"] == "finished", (info, processes.logs())
    computed = _compute_seconds_on_workers(scheduler)
    ran = {k: v - computed_before.get(k, 0.0) for k, v in computed.items() if v > computed_before.get(k, 0.0)}
    assert ran and sum(ran.values()) > 0.0, (computed_before, computed)

    # a crash of the API service mid-run (SIGKILL: no shutdown at all); scheduler, worker and store
    # stay. The run is a DEM one (30-disc cells, its tasks on the worker process).
    long_spec = _small_dem_run()
    code, body = http_json("POST", f"{base}/runs", json=long_spec, headers=AUTH)
    assert code == 202, body
    run_id = body["id"]
    before = progressed(base, run_id, 3)
    assert before["status"] == "running", before
    processes.stop(api, sig=signal.SIGKILL)
    # The dead service's lock on the run goes stale after the manager's lock_timeout; the manager
    # takes runs over when it starts, so start the new service once the lock is stale.
    time.sleep(_lock_timeout() + 1.0)
    api = processes.start("api-2", argv, env=env)
    wait_http_ok(f"{base}/health", 60, "rvefarm serve (after the crash) to answer /health", processes, api)
    info = wait_run(base, run_id, 240)
    assert info["status"] == "finished" and info["step"] == 8, (info, processes.logs())
    _, curves = http_json("GET", f"{base}/runs/{run_id}/curves")
    assert len(curves["curves"]["E"]) == 9
    loads = curves["curves"]["load"]
    assert all(b > a for a, b in zip(loads, loads[1:])), loads  # no step lost or doubled
    # the run resumed on the worker process ends with the bits of an uninterrupted serial run
    ref = uninterrupted_curves(long_spec, tmp_path / "reference")
    assert all(curves["curves"][k] == ref[k] for k in ("E", "sigma", "p", "q", "E_v"))


@pytest.mark.distributed
@pytest.mark.skipif(_dask_cli() is None, reason="the dask command line is not installed")
def test_a_scheduler_restart_mid_run_is_waited_for_and_the_run_resumes_with_its_bits(processes, tmp_path):
    """The dask scheduler killed (SIGKILL) under a running DEM run, its worker gone with it, and
    started again on the same address 25 s later: longer than the service's dask client keeps
    reconnecting (20 s), so the service needs a client of its own making. The run is never
    failed meanwhile; it resumes from its checkpoint and ends with the uninterrupted run's bits."""
    s_port, s_dash, w_dash, api_port = (free_port() for _ in range(4))
    scheduler = f"tcp://127.0.0.1:{s_port}"
    base = f"http://127.0.0.1:{api_port}"
    sched = _start_scheduler(processes, "scheduler-1", s_port, s_dash)
    worker = _start_worker(processes, "worker-1", scheduler, w_dash, tmp_path)
    api = processes.start("api", _serve_argv(api_port, scheduler, tmp_path / "store"), env={"RVEFARM_TOKEN": TOKEN})
    wait_http_ok(f"{base}/health", 60, "rvefarm serve's /health", processes, api)

    spec = _small_dem_run()
    code, body = http_json("POST", f"{base}/runs", json=spec, headers=AUTH)
    assert code == 202, body
    run_id = body["id"]
    # a fresh numba cache: the worker compiles the DEM kernels first (minutes on a loaded machine)
    before = progressed(base, run_id, 3, timeout=900)
    assert before["status"] == "running", before
    processes.stop(sched, sig=signal.SIGKILL)
    t_lost = time.monotonic()
    while time.monotonic() - t_lost < 25.0:  # the scheduler away: the run waits, never failed
        code, info = http_json("GET", f"{base}/runs/{run_id}")
        assert code == 200 and info["status"] == "running", (info.get("error"), processes.log(api), info)
        time.sleep(1.0)
    processes.stop(worker)  # a worker that lost its scheduler ends by itself; this one surely
    _start_scheduler(processes, "scheduler-2", s_port, s_dash)
    _start_worker(processes, "worker-2", scheduler, w_dash, tmp_path)
    info = wait_run(base, run_id, 240)
    assert info["status"] == "finished" and info["step"] == 8, (info, processes.logs())
    log = processes.log(api)
    assert "the dask scheduler was lost" in log and "a new dask client" in log, log
    _, curves = http_json("GET", f"{base}/runs/{run_id}/curves")
    loads = curves["curves"]["load"]
    assert len(loads) == 9 and all(b > a for a, b in zip(loads, loads[1:])), loads
    ref = uninterrupted_curves(spec, tmp_path / "reference")
    assert all(curves["curves"][k] == ref[k] for k in ("E", "sigma", "p", "q", "E_v"))
    # the service goes on taking runs on the new client
    code, body = http_json("POST", f"{base}/runs", json=load_spec("shear-small", steps=2), headers=AUTH)
    assert code == 202 and wait_run(base, body["id"], 60)["status"] == "finished"
