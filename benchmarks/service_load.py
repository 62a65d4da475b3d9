"""The REST service (``rvefarm serve``) under load, and its resident memory over many runs.

    python3 benchmarks/service_load.py --load [--seconds 60] [--pollers 50] [--submitters 20]
                                       [--steps 10] [--think 0] [--out out/service_load/load.json]
    python3 benchmarks/service_load.py --rss [--runs 1000] [--steps 2] [--in-flight 4]
                                       [--every 50] [--warmup 100] [--max-seconds S]
                                       [--listing full|page] [--out out/service_load/rss.json]

Both parts start ``python3 -m api.cli serve --host 127.0.0.1 --port <free port> --workers 1
--store <tmpdir>/store`` in its own process group, with ``RVEFARM_TOKEN`` set (mutating requests
carry ``Authorization: Bearer <token>`` and ``Content-Type: application/json``), wait for
``GET /health`` to answer 200, and stop it at the end with SIGTERM to its process group (SIGKILL
after 15 s). The runs are the scene ``scenes/oedometer-small.toml`` with ``material.kind =
"neo-hookean"`` (no DEM: each run is solved in a driver thread of the serve process, the dask
worker stays idle), built as the API tests build their bodies (tests/api/conftest.py ``load_spec``).

``--load``: for ``--seconds``, ``--pollers`` polling clients (each in a loop: ``GET /runs/{id}``
of a random run submitted so far, and with probability ``--list-share`` ``GET /runs`` instead,
then ``--think`` seconds of pause) and ``--submitters`` submitting clients (each in a loop:
``POST /runs``, then ``GET /runs/{id}`` every ``--submit-poll`` seconds until the run has ended).
All clients are asyncio tasks of this process sharing one httpx connection pool (idle connections
reused for ``--keepalive-expiry`` seconds). Reported:
requests per route, answers outside 2xx and exceptions (timeouts included; each listed with its
request, status and body), latency percentiles (p50/p90/p99/max) per route, runs submitted,
finished, failed and still open at the end, the run manager's ``max_concurrent`` (runs beyond it
queue) and the most runs seen ``running`` at once in a ``GET /runs`` answer.

``--rss``: ``--runs`` short runs (``loading.steps = --steps``), ``--in-flight`` submitted at a
time, each awaited until it ends. Every ``--every`` ended runs, the resident memory (VmRSS of
/proc/<pid>/status) of the serve process, and separately the sum over its descendant processes
(the dask worker and multiprocessing's resource tracker; the nanny and the scheduler run in the
serve process), the wall time of one ``GET /runs`` (the whole listing with ``--listing full``,
the default, as a client of the form before pages asks; ``--listing page``: ``?limit=1``, whose
``total`` gives the runs listed) and the run rate of the last block; ``--max-seconds`` stops submitting after that wall time (the
runs done so far are reported). Reported: the series, the serve RSS after ``--warmup`` runs
and at the end and their difference, against the target: flat within 10 MB after warm-up.

Both print a JSON summary and write it to ``--out`` (out/ is not versioned). The latencies are
measured in the client, on the same machine as the server: they include the client's own event
loop delays.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from collections import Counter, defaultdict
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ENDED = ("finished", "failed", "cancelled")
DEFAULT_MAX_CONCURRENT = 2  # api.settings.Settings.max_concurrent, when --max-concurrent is not given


# ---------------------------------------------------------------------------------------------- server
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scene_body(steps: int | None) -> dict:
    """oedometer-small as the REST body, neo-Hookean (as tests/api/conftest.py load_spec builds it)."""
    with open(ROOT / "scenes" / "oedometer-small.toml", "rb") as fh:
        spec = tomllib.load(fh)
    spec["material"]["kind"] = "neo-hookean"
    if steps is not None:
        spec["loading"]["steps"] = int(steps)
    return spec


class Server:
    """``rvefarm serve`` as a subprocess in its own session (process group), on 127.0.0.1."""

    def __init__(self, tmp: Path, max_concurrent: int | None = None, workers: int = 1):
        self.tmp = tmp
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.token = secrets.token_hex(16)  # 32 characters
        self.log_path = tmp / "serve.log"
        self.max_concurrent = max_concurrent
        self.workers = workers
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 180.0) -> None:
        argv = [
            sys.executable,
            "-m",
            "api.cli",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--workers",
            str(self.workers),
            "--store",
            str(self.tmp / "store"),
        ]
        if self.max_concurrent is not None:
            argv += ["--max-concurrent", str(self.max_concurrent)]
        env = dict(os.environ, RVEFARM_TOKEN=self.token, PYTHONUNBUFFERED="1")
        self.log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            argv,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            cwd=ROOT,
            start_new_session=True,
        )
        t0 = time.monotonic()
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"serve exited with {self.proc.returncode}:\n{self.log_tail()}")
            try:
                if httpx.get(f"{self.base}/health", timeout=2.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() - t0 > timeout:
                raise RuntimeError(f"serve did not answer /health within {timeout} s:\n{self.log_tail()}")
            time.sleep(0.2)
        self.startup_s = time.monotonic() - t0

    @property
    def headers(self) -> dict:
        return {"Authorization": f"Bearer {self.token}", "Content-Type": "application/json"}

    def log_tail(self, n: int = 6000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def log_findings(self) -> dict:
        """Lines of the serve log that look like errors (the service logs at WARNING and above)."""
        text = self.log_path.read_text(errors="replace") if self.log_path.exists() else ""
        lines = text.splitlines()
        bad = [ln for ln in lines if any(w in ln for w in ("Traceback", "ERROR", "Error", "WARNING", "Exception"))]
        return {"lines": len(lines), "error_like_lines": len(bad), "first_error_like_lines": bad[:30]}

    def stop(self, timeout: float = 15.0) -> dict:
        """SIGTERM to the process group, SIGKILL after ``timeout``; returns how it ended."""
        out = {"signal": "none"}
        if self.proc is None:
            return out
        t0 = time.monotonic()
        if self.proc.poll() is None:
            out["signal"] = "SIGTERM"
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                out["signal"] = "SIGKILL after SIGTERM timed out"
        try:  # anything left in the group (the dask worker)
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        if self.proc.poll() is None:
            self.proc.wait(timeout=5)
        out.update(returncode=self.proc.returncode, stop_s=round(time.monotonic() - t0, 2))
        self.log.close()
        return out


# ---------------------------------------------------------------------------------------------- memory
def vm_rss_kb(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def descendants(pid: int) -> list[int]:
    """PIDs of every process below ``pid`` (by /proc/*/stat parent links)."""
    children = defaultdict(list)
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as fh:
                stat = fh.read()
            ppid = int(stat[stat.rindex(")") + 2 :].split()[1])
        except (OSError, ValueError):
            continue
        children[ppid].append(int(d))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for c in children.get(p, []):
            out.append(c)
            todo.append(c)
    return sorted(out)


def cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read().replace(b"\0", b" ").decode(errors="replace").strip()[:160]
    except OSError:
        return ""


def memory_sample(pid: int) -> dict:
    kids = [{"pid": c, "rss_kb": vm_rss_kb(c), "cmd": cmdline(c)} for c in descendants(pid)]
    return {
        "serve_rss_mb": round((vm_rss_kb(pid) or 0) / 1024, 1),
        "children_rss_mb": round(sum(k["rss_kb"] or 0 for k in kids) / 1024, 1),
        "children": [{"pid": k["pid"], "rss_mb": round((k["rss_kb"] or 0) / 1024, 1), "cmd": k["cmd"]} for k in kids],
    }


# ---------------------------------------------------------------------------------------------- stats
def pct(values: list[float]) -> dict:
    """Latency summary [ms]: count, p50, p90, p99, max, mean."""
    if not values:
        return {"n": 0}
    a = np.asarray(values) * 1e3
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {
        "n": int(a.size),
        "p50_ms": round(float(p50), 1),
        "p90_ms": round(float(p90), 1),
        "p99_ms": round(float(p99), 1),
        "max_ms": round(float(a.max()), 1),
        "mean_ms": round(float(a.mean()), 1),
    }


class Recorder:
    """Latencies per route, answers outside 2xx and exceptions, with the request that got them."""

    def __init__(self):
        self.lat: dict[str, list[float]] = defaultdict(list)
        self.lat_by_kind: dict[str, list[float]] = defaultdict(list)
        self.counts: Counter = Counter()
        self.statuses: dict[str, Counter] = defaultdict(Counter)
        self.bad: list[dict] = []
        self.exceptions: list[dict] = []

    async def request(self, client: httpx.AsyncClient, route: str, kind: str, method: str, url: str, **kw):
        """One request; returns the response (None after an exception)."""
        t0 = time.perf_counter()
        try:
            r = await client.request(method, url, **kw)
        except Exception as exc:  # timeouts, refused connections, protocol errors
            dt = time.perf_counter() - t0
            self.counts[route] += 1
            self.exceptions.append(
                {
                    "request": f"{method} {url}",
                    "route": route,
                    "exception": repr(exc),
                    "after_s": round(dt, 3),
                    "at": time.time(),
                }
            )
            return None
        dt = time.perf_counter() - t0
        self.counts[route] += 1
        self.statuses[route][r.status_code] += 1
        self.lat[route].append(dt)
        self.lat_by_kind[f"{route} ({kind})"].append(dt)
        if not 200 <= r.status_code < 300:
            self.bad.append(
                {
                    "request": f"{method} {url}",
                    "route": route,
                    "status": r.status_code,
                    "body": r.text[:2000],
                    "latency_s": round(dt, 3),
                    "at": time.time(),
                }
            )
        return r


# ---------------------------------------------------------------------------------------------- --load
async def load_clients(srv: Server, args) -> dict:
    rec = Recorder()
    body = json.dumps(scene_body(args.steps))
    known: list[str] = []
    runs: dict[str, dict] = {}  # id -> {submitted, ended, status, error}
    max_running_seen = [0]
    deadline = time.monotonic() + args.seconds
    limits = httpx.Limits(
        max_connections=args.pollers + args.submitters + 10,
        max_keepalive_connections=args.pollers + args.submitters + 10,
        keepalive_expiry=args.keepalive_expiry,
    )
    async with httpx.AsyncClient(base_url=srv.base, timeout=args.timeout, limits=limits) as client:

        async def poller(i: int) -> None:
            rng = random.Random(i)
            while time.monotonic() < deadline:
                if not known:
                    await asyncio.sleep(0.05)
                    continue
                if rng.random() < args.list_share:
                    r = await rec.request(client, "GET /runs", "poller", "GET", "/runs")
                    if r is not None and r.status_code == 200:
                        running = sum(1 for x in r.json()["runs"] if x["status"] == "running")
                        max_running_seen[0] = max(max_running_seen[0], running)
                else:
                    rid = rng.choice(known)
                    await rec.request(client, "GET /runs/{id}", "poller", "GET", f"/runs/{rid}")
                if args.think > 0:
                    await asyncio.sleep(args.think)

        async def submitter(i: int) -> None:
            while time.monotonic() < deadline:
                r = await rec.request(
                    client, "POST /runs", "submitter", "POST", "/runs", content=body, headers=srv.headers
                )
                if r is None or r.status_code != 202:
                    await asyncio.sleep(0.5)
                    continue
                rid = r.json()["id"]
                runs[rid] = {"submitted": time.time(), "status": "queued"}
                known.append(rid)
                while time.monotonic() < deadline:
                    await asyncio.sleep(args.submit_poll)
                    g = await rec.request(client, "GET /runs/{id}", "submitter", "GET", f"/runs/{rid}")
                    if g is not None and g.status_code == 200:
                        info = g.json()
                        runs[rid]["status"] = info["status"]
                        if info["status"] in ENDED:
                            runs[rid].update(
                                ended=time.time(), error=info.get("error"), wall_time_s=info.get("wall_time_s")
                            )
                            break

        t0 = time.monotonic()
        await asyncio.gather(
            *(poller(i) for i in range(args.pollers)), *(submitter(1000 + i) for i in range(args.submitters))
        )
        elapsed = time.monotonic() - t0

        # the final status of every run this session submitted (outside the measured window)
        final = {}
        try:
            r = await client.get("/runs", timeout=60.0)
            final = {x["id"]: x for x in r.json()["runs"]} if r.status_code == 200 else {}
        except Exception as exc:
            final = {"_error": repr(exc)}

    status_end = Counter(runs[rid]["status"] for rid in runs)
    final_status = Counter(final[rid]["status"] for rid in runs if rid in final)
    failed = [
        {"id": rid, "error": final.get(rid, {}).get("error") or runs[rid].get("error")}
        for rid in runs
        if final.get(rid, {}).get("status") == "failed" or runs[rid]["status"] == "failed"
    ]
    wall = [runs[r]["ended"] - runs[r]["submitted"] for r in runs if "ended" in runs[r]]
    solve = [runs[r]["wall_time_s"] for r in runs if runs[r].get("wall_time_s") is not None]
    total = sum(rec.counts.values())
    return {
        "elapsed_s": round(elapsed, 1),
        "requests": dict(rec.counts),
        "requests_total": total,
        "requests_per_s": round(total / elapsed, 1) if elapsed else None,
        "statuses": {k: {str(s): n for s, n in v.items()} for k, v in rec.statuses.items()},
        "non_2xx": len(rec.bad),
        "exceptions": len(rec.exceptions),
        "non_2xx_list": rec.bad[:50],
        "exceptions_list": rec.exceptions[:50],
        "latency": {k: pct(v) for k, v in rec.lat.items()},
        "latency_by_client": {k: pct(v) for k, v in rec.lat_by_kind.items()},
        "runs_submitted": len(runs),
        "runs_ended_in_window": sum(1 for r in runs.values() if "ended" in r),
        "runs_finished_in_window": status_end.get("finished", 0),
        "runs_status_at_window_end": dict(status_end),
        "runs_status_after_window": dict(final_status),
        "runs_failed": failed,
        "run_submit_to_end_s": pct(wall)
        and {k.replace("_ms", "_s"): (round(v / 1e3, 2) if k != "n" else v) for k, v in pct(wall).items()},
        "run_wall_time_s_server": {
            k.replace("_ms", "_s"): (round(v / 1e3, 3) if k != "n" else v) for k, v in pct(solve).items()
        },
        "max_running_seen_in_GET_runs": max_running_seen[0],
    }


def run_load(args) -> dict:
    config = {
        "seconds": args.seconds,
        "pollers": args.pollers,
        "submitters": args.submitters,
        "steps": args.steps,
        "think_s": args.think,
        "list_share": args.list_share,
        "submit_poll_s": args.submit_poll,
        "timeout_s": args.timeout,
    }

    def measure(srv: Server) -> dict:
        out = {"memory_before": memory_sample(srv.proc.pid)}
        out.update(asyncio.run(load_clients(srv, args)))
        out["memory_after"] = memory_sample(srv.proc.pid)
        return out

    return with_server(args, "load", config, measure)


def with_server(args, part: str, config: dict, measure) -> dict:
    """Start serve on a fresh store, ``measure(srv)`` against it, stop it; the part's summary
    (configuration, machine load, serve's start-up and stop, error-like log lines)."""
    with tempfile.TemporaryDirectory(prefix=f"service_{part}-") as tmp:
        srv = Server(Path(tmp), args.max_concurrent)
        summary: dict = {
            "part": part,
            "config": {
                **config,
                "workers": 1,
                "keepalive_expiry_s": args.keepalive_expiry,
                "scene": "oedometer-small, material.kind = neo-hookean",
            },
            "max_concurrent": args.max_concurrent or DEFAULT_MAX_CONCURRENT,
            "max_concurrent_source": "--max-concurrent" if args.max_concurrent else "serve's default",
            "cpus": os.cpu_count(),
            "loadavg_before": os.getloadavg(),
        }
        try:
            srv.start()
            summary["serve_startup_s"] = round(srv.startup_s, 1)
            summary.update(measure(srv))
            summary["loadavg_after"] = os.getloadavg()
        finally:
            summary["serve_stop"] = srv.stop()
            summary["serve_log"] = srv.log_findings()
            if summary["serve_log"]["error_like_lines"]:
                summary["serve_log_tail"] = srv.log_tail(4000)
            if getattr(args, "keep_store", None):  # after serve has stopped: a store at rest
                shutil.copytree(Path(tmp) / "store", args.keep_store, dirs_exist_ok=True)
                summary["kept_store"] = str(args.keep_store)
    return summary


# ---------------------------------------------------------------------------------------------- --rss
async def rss_runs(srv: Server, args) -> dict:
    rec = Recorder()
    body = json.dumps(scene_body(args.steps))
    series: list[dict] = []
    ended: Counter = Counter()
    failed: list[dict] = []
    done = [0]
    next_sample = [args.every]
    block_t = [time.monotonic()]
    t_start = time.monotonic()
    lock = asyncio.Lock()
    limits = httpx.Limits(
        max_connections=args.in_flight + 4,
        max_keepalive_connections=args.in_flight + 4,
        keepalive_expiry=args.keepalive_expiry,
    )
    async with httpx.AsyncClient(base_url=srv.base, timeout=args.timeout, limits=limits) as client:

        async def sample(n: int) -> None:
            t0 = time.perf_counter()
            path = "/runs" if args.listing == "full" else "/runs?limit=1"
            r = await rec.request(client, "GET /runs", "sampler", "GET", path)
            list_s = time.perf_counter() - t0
            now = time.monotonic()
            mem = memory_sample(srv.proc.pid)
            entry = {
                "runs": n,
                "t_s": round(now - t_start, 1),
                "serve_rss_mb": mem["serve_rss_mb"],
                "children_rss_mb": mem["children_rss_mb"],
                "children": [{"rss_mb": c["rss_mb"], "cmd": c["cmd"][-60:]} for c in mem["children"]],
                "GET_runs_s": round(list_s, 3),
                "runs_listed": r.json()["total"] if r is not None and r.status_code == 200 else None,
                "block_runs_per_s": round(args.every / (now - block_t[0]), 2),
            }
            block_t[0] = now
            series.append(entry)
            print(json.dumps({k: v for k, v in entry.items() if k != "children"}), flush=True)

        async def one_run() -> bool:
            r = await rec.request(client, "POST /runs", "submitter", "POST", "/runs", content=body, headers=srv.headers)
            if r is None or r.status_code != 202:
                return False
            rid = r.json()["id"]
            t0 = time.monotonic()
            while True:
                await asyncio.sleep(args.poll)
                g = await rec.request(client, "GET /runs/{id}", "submitter", "GET", f"/runs/{rid}")
                if g is not None and g.status_code == 200 and g.json()["status"] in ENDED:
                    info = g.json()
                    ended[info["status"]] += 1
                    if info["status"] != "finished":
                        failed.append({"id": rid, "status": info["status"], "error": info.get("error")})
                    return True
                if time.monotonic() - t0 > args.run_timeout:
                    failed.append({"id": rid, "status": "not ended", "error": f"after {args.run_timeout} s"})
                    return True

        submitted = [0]
        stopped_early = [False]

        async def lane() -> None:
            while True:
                async with lock:
                    if submitted[0] >= args.runs:
                        return
                    if args.max_seconds and time.monotonic() - t_start > args.max_seconds:
                        stopped_early[0] = True
                        return
                    submitted[0] += 1
                if not await one_run():
                    await asyncio.sleep(0.5)
                async with lock:
                    done[0] += 1
                    n = done[0]
                    due = n >= next_sample[0]
                    if due:
                        next_sample[0] += args.every
                if due:
                    await sample(n)

        await sample(0)
        await asyncio.gather(*(lane() for _ in range(args.in_flight)))
        if series[-1]["runs"] != done[0]:
            await sample(done[0])  # the last ended run, when the count is no multiple of --every
        elapsed = time.monotonic() - t_start

    warm = next((s for s in series if s["runs"] >= args.warmup), series[0])
    end = series[-1]
    after = [s["serve_rss_mb"] for s in series if s["runs"] >= warm["runs"]]
    diff = round(end["serve_rss_mb"] - warm["serve_rss_mb"], 1)
    return {
        "elapsed_s": round(elapsed, 1),
        "runs_requested": args.runs,
        "runs_done": done[0],
        "stopped_at_max_seconds": stopped_early[0],
        "runs_ended": dict(ended),
        "runs_not_finished": failed[:50],
        "requests": dict(rec.counts),
        "non_2xx": len(rec.bad),
        "exceptions": len(rec.exceptions),
        "non_2xx_list": rec.bad[:50],
        "exceptions_list": rec.exceptions[:50],
        "latency": {k: pct(v) for k, v in rec.lat.items()},
        "warmup_at_runs": warm["runs"],
        "serve_rss_mb_after_warmup": warm["serve_rss_mb"],
        "serve_rss_mb_end": end["serve_rss_mb"],
        "serve_rss_mb_end_minus_warmup": diff,
        "serve_rss_mb_range_after_warmup": [min(after), max(after)],
        "children_rss_mb_after_warmup": warm["children_rss_mb"],
        "children_rss_mb_end": end["children_rss_mb"],
        "target": "serve RSS flat within 10 MB after warm-up",
        "target_met": abs(diff) <= 10.0 and max(after) - min(after) <= 10.0,
        "series": series,
    }


def run_rss(args) -> dict:
    config = {
        "runs": args.runs,
        "steps": args.steps,
        "in_flight": args.in_flight,
        "every": args.every,
        "warmup": args.warmup,
        "poll_s": args.poll,
        "max_seconds": args.max_seconds,
    }
    return with_server(args, "rss", config, lambda srv: asyncio.run(rss_runs(srv, args)))


# ---------------------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    part = p.add_mutually_exclusive_group(required=True)
    part.add_argument("--load", action="store_true", help="concurrent pollers and submitters for --seconds")
    part.add_argument("--rss", action="store_true", help="serve RSS over --runs short runs")
    p.add_argument("--out", default=None, help="JSON summary (default out/service_load/{load,rss}.json)")
    p.add_argument(
        "--keep-store",
        default=None,
        metavar="DIR",
        help="copy serve's store there once serve has stopped (e.g. for rss_layers.py --layer listing)",
    )
    p.add_argument("--max-concurrent", type=int, default=None, help="passed to serve (default: serve's own, 2)")
    p.add_argument("--timeout", type=float, default=30.0, help="per-request timeout [s] (default 30)")
    p.add_argument(
        "--keepalive-expiry",
        type=float,
        default=5.0,
        help="seconds an idle pooled connection is reused (default 5, httpx's own; uvicorn closes "
        "idle connections after 5 s)",
    )
    g = p.add_argument_group("--load")
    g.add_argument("--seconds", type=float, default=60.0, help="duration [s] (default 60)")
    g.add_argument("--pollers", type=int, default=50, help="polling clients (default 50)")
    g.add_argument("--submitters", type=int, default=20, help="submitting clients (default 20)")
    g.add_argument("--think", type=float, default=0.0, help="pause of a poller between requests [s] (default 0)")
    g.add_argument("--list-share", type=float, default=0.05, help="share of a poller's requests that are GET /runs")
    g.add_argument("--submit-poll", type=float, default=0.2, help="a submitter's poll period of its run [s]")
    g = p.add_argument_group("--rss")
    g.add_argument("--runs", type=int, default=1000, help="runs (default 1000)")
    g.add_argument("--in-flight", type=int, default=4, help="runs submitted at a time (default 4)")
    g.add_argument("--every", type=int, default=50, help="sample every this many ended runs (default 50)")
    g.add_argument("--warmup", type=int, default=100, help="runs of warm-up (default 100)")
    g.add_argument("--poll", type=float, default=0.1, help="poll period of a run [s] (default 0.1)")
    g.add_argument(
        "--listing", choices=("full", "page"), default="full", help="a sample's GET /runs: all runs, or ?limit=1"
    )
    g.add_argument(
        "--max-seconds", type=float, default=None, help="submit no new run after this wall time [s] (default: no bound)"
    )
    g.add_argument("--run-timeout", type=float, default=300.0, help="give up waiting for one run after [s]")
    p.add_argument(
        "--steps", type=int, default=None, help="loading.steps of each run (default: 10 for --load, 2 for --rss)"
    )
    args = p.parse_args(argv)
    if args.steps is None:
        args.steps = 10 if args.load else 2
    out = Path(args.out or ROOT / "out" / "service_load" / ("load.json" if args.load else "rss.json"))
    summary = run_load(args) if args.load else run_rss(args)
    summary["command"] = " ".join([Path(sys.executable).name, *sys.argv])
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=2) + "\n")
    shown = {k: v for k, v in summary.items() if k not in ("series", "serve_log_tail")}
    if "series" in summary:
        shown["series"] = [{k: v for k, v in s.items() if k != "children"} for s in summary["series"]]
    print(json.dumps(shown, indent=2))
    print(f"written {out}", file=sys.stderr)
    return 0 if summary.get("non_2xx", 1) == 0 and summary.get("exceptions", 1) == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
