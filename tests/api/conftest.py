"""Fixtures of the API tests: scene specs, apps on the stub manager, a live uvicorn server, and
helpers to start and stop subprocesses by PID (for the deployment and restart tests)."""

from __future__ import annotations

import copy
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from stub_manager import StubManager  # noqa: E402

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def load_spec(name: str = "oedometer-small", kind: str = "neo-hookean", **loading) -> dict:
    """A scene file of scenes/ as the REST body, material switched to ``kind`` (neo-hookean: no DEM)."""
    with open(ROOT / "scenes" / f"{name}.toml", "rb") as fh:
        spec = tomllib.load(fh)
    spec["material"]["kind"] = kind
    spec["loading"].update(loading)
    return spec


@pytest.fixture
def spec():
    return copy.deepcopy(load_spec())


@pytest.fixture
def make_app():
    """make_app(manager=None, **settings) -> a FastAPI app on the stub manager (by default)."""
    from api.app import create_app
    from api.settings import Settings

    def make(manager=None, **settings):
        return create_app(manager if manager is not None else StubManager(step_s=0.02), Settings(**settings))

    return make


@pytest.fixture
def client(make_app):
    """A TestClient on the stub manager, token configured."""
    from fastapi.testclient import TestClient

    with TestClient(make_app(token=TOKEN), base_url="http://127.0.0.1") as c:
        yield c


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    """uvicorn serving an app in a thread on 127.0.0.1 (for the browser test)."""

    def __init__(self, app):
        import uvicorn

        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self):
        self.thread.start()
        deadline = time.monotonic() + 15
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc):
        self.server.should_exit = True
        self.thread.join(timeout=10)


@pytest.fixture
def live_server():
    return LiveServer


def wait_for(predicate, timeout: float, what: str, interval: float = 0.1):
    """Poll ``predicate()`` until it returns a truthy value; fail naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    last_exc = None
    while time.monotonic() < deadline:
        try:
            value = predicate()
            if value:
                return value
        except Exception as exc:  # a server still starting: keep polling
            last_exc = exc
        time.sleep(interval)
    raise AssertionError(
        f"timed out after {timeout} s waiting for {what}" + (f" (last error: {last_exc!r})" if last_exc else "")
    )


class Processes:
    """Subprocesses started by a test, each in its own session, stopped by PID (process group)."""

    def __init__(self, tmp: Path):
        self.tmp, self.procs = tmp, []

    def start(self, name: str, argv: list[str], env: dict | None = None) -> subprocess.Popen:
        full_env = dict(os.environ, **(env or {}))
        full_env.setdefault("PYTHONUNBUFFERED", "1")
        log = open(self.tmp / f"{name}.log", "wb")
        proc = subprocess.Popen(
            argv,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=full_env,
            cwd=self.tmp,
            start_new_session=True,
        )
        proc.name, proc.logfile = name, self.tmp / f"{name}.log"
        self.procs.append(proc)
        return proc

    def log(self, proc) -> str:
        return proc.logfile.read_text(errors="replace")

    def logs(self) -> str:
        return "\n".join(
            f"----- {p.name} (pid {p.pid}, rc {p.poll()}) -----\n{self.log(p)[-4000:]}" for p in self.procs
        )

    def stop(self, proc, timeout: float = 15.0, sig=signal.SIGTERM) -> None:
        """SIGTERM (or ``sig``) to the process group we created, SIGKILL after ``timeout``."""
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                pass
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                pass
        try:  # children (dask nannies, workers) left in the group
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        if proc.poll() is None:
            proc.wait(timeout=5)

    def stop_all(self) -> None:
        for proc in reversed(self.procs):
            self.stop(proc)


@pytest.fixture
def processes(tmp_path):
    procs = Processes(tmp_path)
    try:
        yield procs
    finally:
        procs.stop_all()


def rvefarm_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "api.cli", *args]


def http_json(method: str, url: str, **kw):
    """One HTTP request with a bounded timeout; returns (status, json or text)."""
    import httpx

    r = httpx.request(method, url, timeout=kw.pop("timeout", 10.0), **kw)
    try:
        return r.status_code, r.json()
    except ValueError:
        return r.status_code, r.text


def wait_http_ok(url: str, timeout: float, what: str, procs: Processes | None = None, proc=None):
    """Wait for ``GET url`` to answer 200; fail early, with the logs, if ``proc`` died."""
    import httpx

    def ok():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{what}: process exited with {proc.returncode}\n" + (procs.logs() if procs else ""))
        try:
            return httpx.get(url, timeout=2.0).status_code == 200
        except httpx.HTTPError:
            return False

    try:
        wait_for(ok, timeout, what, 0.2)
    except AssertionError as exc:
        if procs is not None and "process exited" not in str(exc):
            raise AssertionError(f"{exc}\n{procs.logs()}") from None
        raise


def wait_run(base: str, run_id: str, timeout: float, until=("finished", "failed", "cancelled")) -> dict:
    """Poll GET /runs/{id} until its status is in ``until``; returns the run."""

    def done():
        code, body = http_json("GET", f"{base}/runs/{run_id}")
        assert code == 200, body
        return body if body["status"] in until else None

    return wait_for(done, timeout, f"run {run_id} to reach {until}", 0.2)


def progressed(base: str, run_id: str, steps: int, timeout: float = 60) -> dict:
    """The run (GET /runs/{id}) once it has committed ``steps`` steps, or ended."""

    def check():
        body = http_json("GET", f"{base}/runs/{run_id}")[1]
        return body if body["step"] >= steps or body["status"] in ("finished", "failed", "cancelled") else None

    return wait_for(check, timeout, f"run {run_id} to commit {steps} steps", 0.05)


def uninterrupted_curves(spec: dict, store_dir=None) -> dict:
    """Curves of a spec solved in this process in one go, as JSON would carry them: a neo-hookean
    one by the FEM alone, a DEM one by the FE2 driver with the serial executor (the farm gives
    its bits) on a store in ``store_dir``."""
    import json

    from macro.run import run_scene
    from macro.spec import parse_scene

    parsed = parse_scene(spec)
    if parsed.material.kind != "dem":
        return json.loads(json.dumps(run_scene(parsed, store_fields=False).curves()))
    from services import fe2
    from services.executor import SerialExecutor
    from services.store import RunStore

    doc = fe2.run_scene(parsed, RunStore(store_dir), "reference", executor=SerialExecutor())
    return json.loads(json.dumps(doc["curves"]))
