"""``rvefarm serve``: the REST service and dashboard on a dask cluster (docs/design.md section 4).

Embedded default: a local dask cluster (scheduler and its dashboard on 127.0.0.1), the run manager
on a local zarr directory store, and the FastAPI app under uvicorn on 127.0.0.1:8000. At scale:
``--scheduler ADDRESS`` connects to an existing scheduler instead and ``--store`` names a shared
store. Runs survive a restart: the manager, constructed again on the same store, resumes them.

Security: with ``RVEFARM_TOKEN`` set, mutating requests need ``Authorization: Bearer <token>``;
without one, ``serve`` refuses to bind a non-loopback address. The token guards the REST API
only: whoever reaches the dask scheduler can run any code on the workers, so keep it on
127.0.0.1 or a private network (or use TLS, docs/service.md).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import socket
import sys
import threading

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "serve",
        help="start the REST service and dashboard (with a local dask cluster by default)",
        description="Start a local dask cluster (or connect to --scheduler), the run manager on --store "
        "and the REST API + dashboard under uvicorn. Prints the API, dashboard and dask "
        "dashboard addresses. Environment: RVEFARM_TOKEN (bearer token for mutating "
        "requests; required to bind a non-loopback address), RVEFARM_MAX_DISCS, "
        "RVEFARM_MAX_ELEMENTS, RVEFARM_MAX_STEPS, RVEFARM_MAX_BODY_BYTES (size limits).",
    )
    p.add_argument("--host", default=None, help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port to bind (default 8000; 0: any free port)")
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=int, default=None, metavar="N", help="workers of the embedded local dask cluster (default 2)"
    )
    where.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="connect to this dask scheduler (e.g. tcp://scheduler:8786) instead",
    )
    where.add_argument(
        "--cluster",
        default=None,
        metavar="FILE",
        help="a cluster spec (TOML): local, an address, or SLURM / PBS through dask-jobqueue (docs/deploy.md)",
    )
    p.add_argument(
        "--store",
        default=None,
        metavar="URL",
        help="zarr store of the runs: a directory or fsspec URL (default ./rvefarm-store)",
    )
    p.add_argument(
        "--max-concurrent",
        type=int,
        default=None,
        metavar="N",
        help="runs executing at once, the others queued (default 2)",
    )
    p.set_defaults(func=run)


KEEP_ALIVE_S = 30


def _bind(host: str, port: int) -> socket.socket:
    """Bind the listening socket ourselves, so that port 0 works and the printed port is the real one."""
    info = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    family, kind, proto, _, addr = info[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(addr)
    except OSError as exc:
        sock.close()
        raise ValueError(f"cannot bind {host}:{port}: {exc.strerror}") from None
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def _server(app):
    """A uvicorn server that stops on SIGINT/SIGTERM and then returns (uvicorn would re-raise the
    signal after its own shutdown, killing the process before the run manager and the dask cluster
    are closed)."""
    import uvicorn

    class Server(uvicorn.Server):
        @contextlib.contextmanager
        def capture_signals(self):
            if threading.current_thread() is not threading.main_thread():
                yield
                return
            previous = {sig: signal.signal(sig, self.handle_exit) for sig in (signal.SIGINT, signal.SIGTERM)}
            try:
                yield
            finally:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)

    # idle keep-alive connections are held 30 s (uvicorn's default is 5 s: a client that reuses a
    # connection after 5 s of quiet, as httpx may, met a connection closed under it)
    return Server(
        uvicorn.Config(app, log_level="warning", lifespan="on", access_log=False, timeout_keep_alive=KEEP_ALIVE_S)
    )


def _url(host: str, port: int) -> str:
    shown = "127.0.0.1" if host in ("0.0.0.0", "") else ("[::1]" if host == "::" else host)
    if ":" in shown and not shown.startswith("["):
        shown = f"[{shown}]"
    return f"http://{shown}:{port}"


def connect(settings):
    """(cluster or None, client) for the settings: a cluster spec, an existing scheduler or a
    local cluster."""
    if settings.cluster:
        from services.cluster import start_from_file

        return start_from_file(settings.cluster)
    if settings.scheduler:
        from distributed import Client

        try:
            client = Client(settings.scheduler, timeout="20s")
        except OSError as exc:
            raise ValueError(f"cannot reach the dask scheduler at {settings.scheduler}: {exc}") from None
        return None, client
    from services.cluster import start_local_cluster

    return start_local_cluster(settings.workers)


def make_manager(client, settings):
    """The run manager on the settings' store (it resumes the runs it finds there)."""
    from services.manager import RunManager

    limits = {k: v for k, v in settings.limits.items() if k != "max_body_bytes"}
    return RunManager(client, settings.store, max_concurrent=settings.max_concurrent, limits=limits)


def run(args: argparse.Namespace) -> int:
    from ..app import create_app
    from ..settings import Settings, check_bind

    settings = Settings.from_env(
        host=args.host,
        port=args.port,
        workers=args.workers,
        scheduler=args.scheduler,
        cluster=args.cluster,
        store=args.store,
        max_concurrent=args.max_concurrent,
    )
    check_bind(settings)  # before anything starts: no token, no public address
    sock = _bind(settings.host, settings.port)
    port = sock.getsockname()[1]

    cluster = client = manager = None
    try:
        cluster, client = connect(settings)
        dask_dashboard = settings.dask_dashboard or getattr(client, "dashboard_link", None)
        settings = settings.model_copy(update={"port": port, "dask_dashboard": dask_dashboard})
        manager = make_manager(client, settings)
        app = create_app(manager, settings, close_manager=False)  # closed below, once
        api = _url(settings.host, port)
        lines = [
            f"rvefarm serve: API        {api}  (OpenAPI {api}/openapi.json, docs {api}/docs)",
            f"rvefarm serve: dashboard  {api}/",
            f"rvefarm serve: dask       {dask_dashboard or '(no dashboard)'}  (scheduler {client.scheduler.address})",
            f"rvefarm serve: store      {settings.store}",
            f"rvefarm serve: token      {'required on mutating requests' if settings.token_value else 'none (loopback only)'}",
        ]
        print("\n".join(lines), flush=True)
        _server(app).run(sockets=[sock])
    finally:
        sock.close()
        if manager is not None:
            try:
                manager.close()
            except Exception:
                log.exception("closing the run manager failed")
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    print("rvefarm serve: stopped", file=sys.stderr, flush=True)
    return 0
