"""The load benchmark of the live service : N simulated sessions in one server.

This is a benchmark, not a test: :func:`run_load` starts the real service as a subprocess
(``python -m cardiopace.cli serve`` on a free loopback port and a temporary data
directory), creates a clinician, N subjects and N sessions on the simulator, connects one
clinician live WebSocket per session, starts every session, switches every loop on, and
reads each socket until its session ends. Meanwhile it measures, from outside the server
(nothing is added to the server for it):

- **health latency**: the round-trip time of ``GET /api/health`` polled every 100 ms on a
  connection of its own. It is a *proxy for the server's event-loop lag*: a request waits
  for the loop to accept, parse and answer it (and, ``/api/health`` being a plain ``def``
  route, for a hop through the thread pool), so a blocked or saturated loop shows up here
  as the same delay a clinician's request would see;
- **sample-to-websocket latency**: for every ``samples`` message, the client's receive time
  minus the message's ``received_at`` (when the server received the batch's first record);
  this includes the wait for the next 1-session-second watchdog pass, so at ``time_scale``
  10 about 100 ms of it is by design;
- **CPU and memory** of the server's process tree (the server and its H∞ design worker),
  with :mod:`psutil` every 0.5 s: mean CPU as a percentage of one core over the run, and the
  peak resident set;
- **sample loss**: the device's emitted count (from each session's final ``state``
  message) against the rows actually found in the SQLite file after the server has
  stopped (R-R, accelerometer and belt records); the server's own *acknowledged* count is
  reported beside them (it can fall short of the rows stored when the last periodic flush
  is cancelled at a session's end while its commit runs);
- **dropped WebSocket messages**: the R-R records the server received that never reached
  the clinician's socket (every R-R record is published exactly once in a ``samples``
  message, so a shortfall means the live bus dropped messages for a slow subscriber).

The benchmark's own CPU use (``client_cpu_pct``, % of one core) is reported too.

The default protocol is shortened to a 60-s rest and a 240-s exercise phase at 110 bpm
(300 session seconds: 30 s of wall time at ``time_scale`` 10); ``full=True`` (``--full``)
runs the 35-min ``hr-thesis`` protocol. The benchmark client runs on the same machine as
the server, so its own CPU use (JSON parsing of about 10 messages per second per session)
competes with the server's.

``main`` runs it for several N (``--sessions 10,25,50``), each in a fresh server, prints a
table and with ``--json FILE`` writes the reports.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib
import json
import math
import os
import platform
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "DEFAULT_DURATION_S",
    "LATENCY_BUDGET_MS",
    "REST_S",
    "SETUPS",
    "LoadBenchError",
    "main",
    "run_load",
]

DEFAULT_DURATION_S = 300.0
"""Session seconds of the default shortened protocol (rest and exercise), s."""
REST_S = 60.0
"""Rest phase of the shortened protocol (the shortest a protocol may have), s."""
SETUPS = ("sqlite", "cluster")
"""The set-ups :func:`run_load` measures: one process on SQLite, or two processes on
PostgreSQL and Redis."""
LATENCY_BUDGET_MS = 250.0
"""The sample-to-websocket p99 latency docs/measured.md's figure is quoted against, ms."""

_EXERCISE_BPM = 110.0
_HEALTH_PERIOD_S = 0.1
_PROC_PERIOD_S = 0.5
_STREAMS = ("rr", "acc", "resp")
_TABLES = {"rr": "rr_samples", "acc": "acc_samples", "resp": "resp_samples"}
_STARTUP_TIMEOUT_S = 60.0
_SHUTDOWN_TIMEOUT_S = 20.0
_STOP_GRACE_S = 20.0
_MAX_SESSIONS = 500
_MAX_TIME_SCALE = 1000.0


class LoadBenchError(RuntimeError):
    """The benchmark could not run (the server did not start, a request was refused)."""


# ---------------------------------------------------------------- server process


@dataclass
class _Server:
    proc: subprocess.Popen[bytes]
    base_url: str
    data_dir: Path
    log_path: Path

    def log_tail(self, n: int = 20) -> str:
        try:
            lines = self.log_path.read_text(encoding="utf-8", errors="replace").splitlines()
        except OSError:
            return "(no server log)"
        return "\n".join(lines[-n:])


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _env(extra: dict[str, str] | None = None) -> dict[str, str]:
    # The caller's CARDIOPACE_* variables (a database URL, a port) must not steer the
    # benchmark's server away from its own data directory.
    env = {k: v for k, v in os.environ.items() if not k.startswith("CARDIOPACE_")}
    return {**env, **(extra or {})}


def _create_clinician(
    data_dir: Path, email: str, password: str, extra_env: dict[str, str] | None = None
) -> None:
    cmd = [sys.executable, "-m", "cardiopace.cli", "create-clinician"]
    # on standard input: a random password can start with "-", which argparse would take
    # for an option after --password (and argv is visible in the process list)
    cmd += ["--email", email, "--password-stdin", "--data-dir", str(data_dir)]
    try:
        res = subprocess.run(
            cmd,
            input=password + "\n",
            capture_output=True,
            text=True,
            timeout=120,
            env=_env(extra_env),
        )
    except subprocess.TimeoutExpired as exc:
        raise LoadBenchError("create-clinician did not finish within 120 s") from exc
    if res.returncode != 0:
        raise LoadBenchError(f"create-clinician failed ({res.returncode}): {res.stderr.strip()}")


def _start_server(data_dir: Path, port: int, extra_env: dict[str, str] | None = None) -> _Server:
    import httpx2

    data_dir.mkdir(parents=True, exist_ok=True)
    log_path = data_dir / "loadbench-server.log"
    cmd = [sys.executable, "-m", "cardiopace.cli", "serve"]
    cmd += ["--host", "127.0.0.1", "--port", str(port), "--data-dir", str(data_dir)]
    # a file, not a pipe: nobody reads a pipe during the run, and a full one would block
    # the server's logging
    with log_path.open("wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=_env(extra_env))
    server = _Server(proc, f"http://127.0.0.1:{port}", data_dir, log_path)
    deadline = time.monotonic() + _STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise LoadBenchError(
                f"the server exited with status {proc.returncode} at start:\n{server.log_tail()}"
            )
        with contextlib.suppress(httpx2.HTTPError):
            if httpx2.get(server.base_url + "/api/health", timeout=2.0).status_code == 200:
                return server
        time.sleep(0.1)
    _stop_server(server)
    raise LoadBenchError(
        f"the server did not answer /api/health within {_STARTUP_TIMEOUT_S:g} s:\n"
        f"{server.log_tail()}"
    )


def _stop_server(server: _Server) -> None:
    proc = server.proc
    if proc.poll() is None:
        proc.terminate()  # uvicorn shuts down gracefully on SIGTERM
        try:
            proc.wait(timeout=_SHUTDOWN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


# ---------------------------------------------------------------- process sampler


class _ProcSampler:
    """CPU and RSS of a process and its descendants, sampled in a thread every 0.5 s.

    CPU is the sum of each process's user + system time gained between samples; a child
    first seen during the run counts from its birth (it was born during the run, as the
    H∞ worker is).
    """

    def __init__(self, pid: int) -> None:
        import psutil  # type: ignore[import-untyped]  # no stubs installed

        self._psutil = psutil
        self._root = psutil.Process(pid)
        self._last: dict[int, float] = {pid: self._cpu(self._root)}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="loadbench-psutil", daemon=True)
        self.cpu_s = 0.0
        self.samples_pct: list[float] = []
        self.peak_rss = 0
        self.peak_root_rss = 0
        self._t0 = 0.0
        self._t1 = 0.0

    @staticmethod
    def _cpu(p: Any) -> float:
        t = p.cpu_times()
        return float(t.user + t.system)

    def start(self) -> None:
        self._t0 = time.monotonic()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._sample()
        self._t1 = time.monotonic()

    @property
    def cpu_mean_pct(self) -> float:
        wall = self._t1 - self._t0
        return 100.0 * self.cpu_s / wall if wall > 0 else math.nan

    def _loop(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(_PROC_PERIOD_S):
            gained = self._sample()
            now = time.monotonic()
            if now > last:
                self.samples_pct.append(100.0 * gained / (now - last))
            last = now

    def _sample(self) -> float:
        psutil = self._psutil
        try:
            procs = [self._root, *self._root.children(recursive=True)]
        except psutil.Error:
            return 0.0
        gained = 0.0
        rss = 0
        for p in procs:
            try:
                cpu = self._cpu(p)
                mem = int(p.memory_info().rss)
            except psutil.Error:
                continue  # ended between the listing and the read
            gained += max(cpu - self._last.get(p.pid, 0.0), 0.0)
            self._last[p.pid] = cpu
            rss += mem
            if p.pid == self._root.pid:
                self.peak_root_rss = max(self.peak_root_rss, mem)
        self.cpu_s += gained
        self.peak_rss = max(self.peak_rss, rss)
        return gained


# ---------------------------------------------------------------- the client


@dataclass
class _Watch:
    """What the live socket of one session showed."""

    session_id: int
    latencies_ms: list[float] = field(default_factory=list)
    ws_rr: int = 0
    messages: int = 0
    alarms: Counter[str] = field(default_factory=Counter)
    final: dict[str, Any] | None = None
    ended_at: float | None = None
    error: str | None = None
    setup_errors: list[str] = field(default_factory=list)


def _session_body(subject_id: int, i: int, time_scale: float, duration_s: float | None) -> Any:
    body: dict[str, Any] = {
        "subject_id": subject_id,
        "exercise": "cycling",
        "protocol": "hr-thesis",
        "controller": "adaptive-hinf",
        # both virtual subjects and a seed per session, so the sessions do not move in
        # lock-step (identical sessions would redesign their controllers at the same tick)
        "device": {
            "kind": "simulated",
            "subject": "S1" if i % 2 == 0 else "S2",
            "seed": i,
            "time_scale": time_scale,
        },
        "time_scale": time_scale,
    }
    if duration_s is not None:
        body["protocol"] = "constant"
        body["phases"] = [
            {"name": "rest", "duration_s": REST_S, "target_bpm": None},
            {"name": "exercise", "duration_s": duration_s - REST_S, "target_bpm": _EXERCISE_BPM},
        ]
    return body


async def _post(http: Any, path: str, body: Any, headers: dict[str, str], want: int) -> Any:
    r = await http.post(path, json=body, headers=headers)
    if r.status_code != want:
        raise LoadBenchError(f"POST {path} answered {r.status_code}: {r.text[:300]}")
    return r.json()


async def _poll_health(base_url: str, stop: asyncio.Event, out: list[float]) -> int:
    """Poll ``/api/health`` every 100 ms until ``stop``; latencies (ms) into ``out``."""
    import httpx2

    failures = 0
    async with httpx2.AsyncClient(base_url=base_url, timeout=10.0) as http:
        next_t = time.perf_counter()
        while not stop.is_set():
            t = time.perf_counter()
            try:
                r = await http.get("/api/health")
                if r.status_code == 200:
                    out.append(1000.0 * (time.perf_counter() - t))
                else:
                    failures += 1
            except httpx2.HTTPError:
                failures += 1
            # a fixed 100-ms grid; a late answer starts the next poll at once, not a burst
            next_t = max(next_t + _HEALTH_PERIOD_S, time.perf_counter())
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(next_t - time.perf_counter()):
                    await stop.wait()
    return failures


async def _read_live(conn: Any, watch: _Watch) -> None:
    from websockets.exceptions import ConnectionClosed

    try:
        async for raw in conn:
            now = time.time()
            watch.messages += 1
            msg = json.loads(raw)
            kind = msg.get("type")
            if kind == "samples":
                recv = msg.get("received_at")
                if isinstance(recv, int | float):
                    watch.latencies_ms.append(1000.0 * (now - recv))
                watch.ws_rr += len(msg.get("rr") or ())
            elif kind == "alarm" and msg.get("action") == "raised":
                watch.alarms[str(msg.get("kind"))] += 1
            elif kind == "state":
                watch.final = msg
                watch.ended_at = now
                return
    except ConnectionClosed as exc:
        watch.error = f"live socket closed before the session ended: {exc}"
        return
    watch.error = "live socket closed before the session ended"


async def _drive(
    servers: Sequence[_Server],
    n: int,
    email: str,
    password: str,
    time_scale: float,
    duration_s: float | None,
    session_s: float,
    extra_pids: Sequence[int] = (),
) -> dict[str, Any]:
    """Create, watch and run the sessions. With several servers, session ``i`` is started
    through server ``i mod k`` (which then runs it) and watched through the next one, so
    that every measured sample crosses the bus between processes."""
    import httpx2
    from websockets.asyncio.client import connect

    k = len(servers)
    clients = [httpx2.AsyncClient(base_url=s.base_url, timeout=60.0) for s in servers]
    async with contextlib.AsyncExitStack() as stack:
        for c in clients:
            await stack.enter_async_context(c)
        http = clients[0]
        token = (
            await _post(http, "/api/auth/login", {"email": email, "password": password}, {}, 200)
        )["access_token"]
        headers = {"Authorization": f"Bearer {token}"}
        sids: list[int] = []
        for i in range(n):
            subject = {
                "name": f"Load subject {i + 1}",
                "age": 30 + i % 30,
                "sex": "female" if i % 2 else "male",
                "mass_kg": 70.0,
                "height_cm": 175.0,
            }
            subject_id = (await _post(http, "/api/subjects", subject, headers, 201))["id"]
            body = _session_body(subject_id, i, time_scale, duration_s)
            sids.append(int((await _post(http, "/api/sessions", body, headers, 201))["id"]))

        # connected before the sessions start, so that every samples message is seen
        ws_bases = [s.base_url.replace("http://", "ws://", 1) for s in servers]
        conns = await asyncio.gather(
            *(
                # no client pings: a server that falls seconds behind must not have its
                # sockets closed for a late pong, which would be an artefact of the client
                connect(
                    f"{ws_bases[(i + 1) % k]}/ws/sessions/{sid}/live?token={token}",
                    open_timeout=30,
                    ping_interval=None,
                )
                for i, sid in enumerate(sids)
            )
        )
        try:
            for conn in conns:
                backfill = json.loads(await conn.recv())
                if backfill.get("type") != "backfill":
                    raise LoadBenchError(f"expected a backfill message, got {backfill!r:.200}")
            watches = [_Watch(sid) for sid in sids]
            readers = [
                asyncio.ensure_future(_read_live(c, w)) for c, w in zip(conns, watches, strict=True)
            ]
            stop_health = asyncio.Event()
            health: list[float] = []
            health_tasks = [
                asyncio.ensure_future(_poll_health(s.base_url, stop_health, health))
                for s in servers
            ]
            samplers = [_ProcSampler(s.proc.pid) for s in servers]
            others = [_ProcSampler(pid) for pid in extra_pids]
            for smp in (*samplers, *others):
                smp.start()
            t0 = time.time()
            cpu0 = time.process_time()
            for i, w in enumerate(watches):
                owner = clients[i % k]
                await _post(owner, f"/api/sessions/{w.session_id}/start", None, headers, 200)
                # right after its start: an overloaded server can take seconds per request,
                # and a loop-on sent after all N starts could find a session already ended.
                # A refusal is a finding of the run, not a reason to abandon it.
                try:
                    await _post(owner, f"/api/sessions/{w.session_id}/loop-on", None, headers, 200)
                except LoadBenchError as exc:
                    w.setup_errors.append(str(exc))

            # generous: an overloaded server runs late, and that is to be measured, not cut
            deadline = 3.0 * session_s / time_scale + 120.0
            _, pending = await asyncio.wait(readers, timeout=deadline)
            timed_out = bool(pending)
            if pending:
                for w in watches:
                    if w.final is None:
                        with contextlib.suppress(httpx2.HTTPError, LoadBenchError):
                            await _post(
                                http, f"/api/sessions/{w.session_id}/stop", None, headers, 200
                            )
                _, pending = await asyncio.wait(pending, timeout=_STOP_GRACE_S)
                for task in pending:
                    task.cancel()
                for w in watches:
                    if w.final is None and w.error is None:
                        w.error = "no final state within the deadline"
            ended = [w.ended_at for w in watches if w.ended_at is not None]
            t1 = max(ended) if ended else time.time()
            client_cpu_s = time.process_time() - cpu0
            stop_health.set()
            health_failures = sum(await asyncio.gather(*health_tasks))
            for smp in (*samplers, *others):
                smp.stop()
        finally:
            for conn in conns:
                with contextlib.suppress(Exception):
                    await conn.close()
    return {
        "watches": watches,
        "health": health,
        "health_failures": health_failures,
        "samplers": samplers,
        "others": others,
        "wall_s": t1 - t0,
        "client_cpu_s": client_cpu_s,
        "timed_out": timed_out,
    }


def _stored_counts(database_url: str, sids: Sequence[int]) -> dict[int, dict[str, int]]:
    """Rows per session and stream in the store (read after the servers stopped)."""
    import sqlalchemy as sa

    from cardiopace.store.db import make_engine

    out: dict[int, dict[str, int]] = {sid: dict.fromkeys(_STREAMS, 0) for sid in sids}
    engine = make_engine(database_url)
    try:
        with engine.connect() as con:
            for stream, table in _TABLES.items():
                # the table names are this module's constants, the ids are bound parameters
                query = sa.text(
                    f"SELECT session_id, COUNT(*) FROM {table} "
                    "WHERE session_id IN :ids GROUP BY session_id"
                ).bindparams(sa.bindparam("ids", expanding=True))
                for sid, count in con.execute(query, {"ids": list(sids)}):
                    out[int(sid)][stream] = int(count)
    finally:
        engine.dispose()
    return out


def _pct(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if values else None


def _summarise(
    n: int, time_scale: float, session_s: float, protocol: str, run: dict[str, Any], stored: Any
) -> dict[str, Any]:
    watches: list[_Watch] = run["watches"]
    samplers: list[_ProcSampler] = run["samplers"]
    others: list[_ProcSampler] = run.get("others", [])
    names: list[str] = run.get("other_names", [f"other-{i}" for i in range(len(others))])
    lat = [x for w in watches for x in w.latencies_ms]
    health: list[float] = run["health"]
    streams = {s: {"emitted": 0, "acknowledged": 0, "stored": 0} for s in _STREAMS}
    ws_rr_missing = 0
    states: Counter[str] = Counter()
    alarms: Counter[str] = Counter()
    errors: list[str] = []
    lost_by_session: dict[int, int] = {}
    for w in watches:
        alarms.update(w.alarms)
        errors.extend(f"session {w.session_id}: {e}" for e in w.setup_errors)
        if w.final is None:
            errors.append(f"session {w.session_id}: {w.error}")
            states["unknown"] += 1
            continue
        states[str(w.final.get("state"))] += 1
        device = w.final.get("device") or {}
        acked = w.final.get("acknowledged") or {}
        received = w.final.get("received") or {}
        lost = 0
        for s in _STREAMS:
            streams[s]["emitted"] += int(device.get(s, 0))
            streams[s]["acknowledged"] += int(acked.get(s, 0))
            streams[s]["stored"] += stored[w.session_id][s]
            lost += int(device.get(s, 0)) - stored[w.session_id][s]
        if lost:
            lost_by_session[w.session_id] = lost
        ws_rr_missing += max(int(received.get("rr", 0)) - w.ws_rr, 0)
    emitted = sum(v["emitted"] for v in streams.values())
    in_db = sum(v["stored"] for v in streams.values())
    cpu = sum(smp.cpu_mean_pct for smp in samplers)
    cpu_by_part = {f"server-{i + 1}": smp.cpu_mean_pct for i, smp in enumerate(samplers)}
    cpu_by_part.update({name: smp.cpu_mean_pct for name, smp in zip(names, others, strict=True)})
    acked_total = sum(v["acknowledged"] for v in streams.values())
    return {
        "sessions": n,
        "time_scale": time_scale,
        "protocol": protocol,
        "session_duration_s": session_s,
        "wall_s": run["wall_s"],
        "states": dict(states),
        "health_p50_ms": _pct(health, 50),
        "health_p99_ms": _pct(health, 99),
        "health_max_ms": max(health) if health else None,
        "health_polls": len(health),
        "health_failures": run["health_failures"],
        "latency_p50_ms": _pct(lat, 50),
        "latency_p99_ms": _pct(lat, 99),
        "latency_max_ms": max(lat) if lat else None,
        "latency_messages": len(lat),
        "cpu_mean_pct": cpu if math.isfinite(cpu) else None,
        "cpu_max_pct": max(
            (max(smp.samples_pct) for smp in samplers if smp.samples_pct), default=None
        ),
        "cpu_by_part_pct": {k: (v if math.isfinite(v) else None) for k, v in cpu_by_part.items()},
        "cpu_total_pct": sum(v for v in cpu_by_part.values() if math.isfinite(v)),
        "client_cpu_pct": 100.0 * run["client_cpu_s"] / run["wall_s"]
        if run["wall_s"] > 0
        else None,
        "peak_rss_mb": sum(smp.peak_rss for smp in samplers) / 2**20,
        "server_peak_rss_mb": max(smp.peak_root_rss for smp in samplers) / 2**20,
        "samples_emitted": emitted,
        "samples_acknowledged": acked_total,
        "samples_stored": in_db,
        "samples_lost": emitted - in_db,
        "lost_by_session": lost_by_session,
        "streams": streams,
        "ws_rr_missing": ws_rr_missing,
        "ws_messages": sum(w.messages for w in watches),
        "alarms": dict(alarms),
        "timed_out": run["timed_out"],
        "errors": errors,
    }


# ---------------------------------------------------------------- entry points


def run_load(
    n_sessions: int,
    *,
    time_scale: float = 10.0,
    duration_s: float | None = None,
    data_dir: str | os.PathLike[str] | None = None,
    port: int | None = None,
    full: bool = False,
    setup: str = "sqlite",
) -> dict[str, Any]:
    """Run ``n_sessions`` simulated sessions in one fresh server and measure it.

    With ``setup="cluster"``: two server processes on a throwaway PostgreSQL and a throwaway
    Redis (:mod:`cardiopace.bench.servers`), sessions started alternately through each (so
    each runs half) and every session watched through the *other* process, so every
    measured sample crosses the Redis bus. CPU then counts both servers (``cpu_mean_pct``),
    and ``cpu_by_part_pct`` adds PostgreSQL and Redis.

    Parameters
    ----------
    n_sessions : int
        Concurrent sessions, 1 to 500.
    time_scale : float
        Session seconds per wall second, in (0, 1000].
    duration_s : float or None, s (session time)
        Length of the shortened protocol: a 60-s rest, then ``duration_s - 60`` s of
        exercise at 110 bpm; between 70 and 7260 s. None for :data:`DEFAULT_DURATION_S`
        (300 s). Must be None with ``full``.
    data_dir : path, optional
        The server's data directory (kept afterwards). Default: a temporary directory,
        removed at the end.
    port : int, optional
        Loopback TCP port, 1-65535. Default: a free one.
    full : bool
        Run the 35-min ``hr-thesis`` protocol instead of the shortened one.
    setup : str
        ``"sqlite"`` (one process, the SQLite file, the in-process bus) or ``"cluster"``.

    Returns
    -------
    dict
        ``sessions``, ``wall_s`` (s, first start to last end), ``health_p50_ms`` and
        ``health_p99_ms`` (``GET /api/health`` round trip, a proxy for event-loop lag, ms),
        ``latency_p50_ms`` and ``latency_p99_ms`` (sample-to-websocket, ms),
        ``cpu_mean_pct`` (% of one core, server and its workers), ``peak_rss_mb`` (MiB),
        ``samples_emitted`` / ``samples_acknowledged`` / ``samples_stored`` /
        ``samples_lost`` (R-R, accelerometer and belt records; stored = rows in the
        database), ``ws_rr_missing`` (R-R records that never reached the live socket: the
        trace of dropped WebSocket messages), ``states``, ``alarms``, ``errors`` and a few
        more (see the module docstring).

    Raises
    ------
    ValueError
        If an argument is out of range.
    LoadBenchError
        If the server does not start or refuses a request of the setup.
    """
    if isinstance(n_sessions, bool) or not isinstance(n_sessions, int):
        raise ValueError(f"n_sessions must be an int, got {type(n_sessions).__name__}")
    if not 1 <= n_sessions <= _MAX_SESSIONS:
        raise ValueError(
            f"n_sessions must satisfy 1 <= n_sessions <= {_MAX_SESSIONS}, got {n_sessions}"
        )
    if not (math.isfinite(time_scale) and 0 < time_scale <= _MAX_TIME_SCALE):
        raise ValueError(
            f"time_scale must satisfy 0 < time_scale <= {_MAX_TIME_SCALE:g}, got {time_scale}"
        )
    if full and duration_s is not None:
        raise ValueError("duration_s must be None with full=True (the thesis protocol's own)")
    if setup not in SETUPS:
        raise ValueError(f"setup must be one of {SETUPS}, got {setup!r}")
    if port is not None and not 1 <= port <= 65535:
        raise ValueError(f"port must satisfy 1 <= port <= 65535, got {port}")
    if full:
        from cardiopace.runtime.protocols import get_protocol

        protocol, short_s, session_s = "hr-thesis", None, get_protocol("hr-thesis").duration_s
    else:
        session_s = DEFAULT_DURATION_S if duration_s is None else float(duration_s)
        lo, hi = REST_S + 10.0, REST_S + 7200.0
        if not (math.isfinite(session_s) and lo <= session_s <= hi):
            raise ValueError(
                f"duration_s must satisfy {lo:g} <= duration_s <= {hi:g} s, got {duration_s}"
            )
        protocol, short_s = "constant", session_s
    try:
        for module in ("httpx2", "psutil", "websockets"):
            importlib.import_module(module)
    except ImportError as exc:
        raise LoadBenchError(
            f"the load benchmark needs the dev extras (pip install -e '.[dev]'): {exc}"
        ) from exc

    own_dir = data_dir is None
    root = Path(tempfile.mkdtemp(prefix="cardiopace-load-")) if data_dir is None else Path(data_dir)
    try:
        root.mkdir(parents=True, exist_ok=True)
        # other work on the machine skews every figure: the report says how busy it was
        load_before = os.getloadavg()[0]
        # a fresh account each run, so that a kept data directory can be used again
        email = f"load-{secrets.token_hex(4)}@example.org"
        password = secrets.token_urlsafe(18)
        with contextlib.ExitStack() as stack:
            extra: dict[str, str] = {}
            pids: list[int] = []
            names: list[str] = []
            if setup == "cluster":
                from cardiopace.bench.servers import LocalServerError, postgres_server, redis_server

                try:
                    pg = stack.enter_context(postgres_server())
                    rd = stack.enter_context(redis_server())
                except LocalServerError as exc:
                    raise LoadBenchError(str(exc)) from exc
                url = pg.create_database("loadbench")
                extra = {
                    "CARDIOPACE_DATABASE_URL": url,
                    "CARDIOPACE_REDIS_URL": rd.url,
                    "CARDIOPACE_SECRET_KEY": secrets.token_urlsafe(48),
                }
                pids = [pg.postmaster_pid(), rd.proc.pid]
                names = ["postgres", "redis"]
            else:
                url = f"sqlite:///{root / 'cardiopace.db'}"
            _create_clinician(root, email, password, extra)
            dirs = [root] if setup == "sqlite" else [root / "a", root / "b"]
            servers: list[_Server] = []
            try:
                for i, d in enumerate(dirs):
                    servers.append(_start_server(d, (port + i) if port else _free_port(), extra))
                run = asyncio.run(
                    _drive(
                        servers, n_sessions, email, password, time_scale, short_s, session_s, pids
                    )
                )
            except LoadBenchError as exc:
                tails = "\n".join(s.log_tail() for s in servers)
                raise LoadBenchError(f"{exc}\nserver log:\n{tails}") from exc
            finally:
                for srv in servers:
                    _stop_server(srv)
            run["other_names"] = names
            sids = [w.session_id for w in run["watches"]]
            stored = _stored_counts(url, sids)
        report = _summarise(n_sessions, time_scale, session_s, protocol, run, stored)
        report["setup"] = setup
        report["processes"] = len(dirs)
        report["loadavg_1m_before"] = load_before
        return report
    finally:
        if own_dir:
            shutil.rmtree(root, ignore_errors=True)


def _parse_sessions(text: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--sessions must be comma-separated integers such as 10,25,50, got {text!r}"
        ) from None
    if not values or not all(1 <= v <= _MAX_SESSIONS for v in values):
        raise argparse.ArgumentTypeError(
            f"--sessions must list counts between 1 and {_MAX_SESSIONS}, got {text!r}"
        )
    return values


def _fmt(x: float | None, spec: str = ".0f") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, spec)


def _table(reports: Sequence[dict[str, Any]]) -> str:
    head = (
        f"{'setup':>8} {'N':>4} {'wall s':>7} {'health p50/p99 ms':>18} {'latency p50/p99 ms':>19} "
        f"{'CPU %':>6} {'RSS MB':>7} {'emitted':>9} {'stored':>9} {'lost':>5} {'ws drop':>7}"
    )
    lines = [head]
    for r in reports:
        health = f"{_fmt(r['health_p50_ms'], '.1f')}/{_fmt(r['health_p99_ms'], '.1f')}"
        lat = f"{_fmt(r['latency_p50_ms'])}/{_fmt(r['latency_p99_ms'])}"
        lines.append(
            f"{r.get('setup', 'sqlite'):>8} {r['sessions']:>4} {r['wall_s']:>7.1f} "
            f"{health:>18} {lat:>19} "
            f"{_fmt(r['cpu_mean_pct']):>6} {_fmt(r['peak_rss_mb']):>7} "
            f"{r['samples_emitted']:>9} {r['samples_stored']:>9} {r['samples_lost']:>5} "
            f"{r['ws_rr_missing']:>7}"
        )
    ok = [
        r["sessions"]
        for r in reports
        if r["latency_p99_ms"] is not None
        and r["latency_p99_ms"] < LATENCY_BUDGET_MS
        and r["samples_lost"] == 0
        and not r["errors"]
    ]
    lines.append(
        f"largest N with sample-to-websocket p99 < {LATENCY_BUDGET_MS:g} ms and no loss: "
        + (str(max(ok)) if ok else "none of those run")
    )
    for r in reports:
        if r["alarms"]:
            kinds = ", ".join(f"{k} x{v}" for k, v in sorted(r["alarms"].items()))
            lines.append(f"N={r['sessions']}: alarms raised: {kinds}")
        for e in r["errors"][:5]:
            lines.append(f"N={r['sessions']}: {e}")
    return "\n".join(lines)


def _machine() -> dict[str, Any]:
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
    }


def _write_json(path: str, key: str, value: Any) -> None:
    doc = {"machine": _machine(), key: value}
    Path(path).write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")


def _main_flood(p: argparse.ArgumentParser, seconds: float, json_path: str | None) -> int:
    from cardiopace.bench.flood import FLOOD_GET_P99_BUDGET_MS, flood_table, run_flood

    print(f"bench-load: flood for {seconds:g} s ...", file=sys.stderr, flush=True)  # noqa: T201
    try:
        report = run_flood(seconds)
    except ValueError as exc:
        p.error(str(exc))
    except LoadBenchError as exc:
        print(f"cardiopace bench-load: error: {exc}", file=sys.stderr)  # noqa: T201
        return 1
    print(flood_table(report))  # noqa: T201
    if json_path:
        _write_json(json_path, "flood", report)
    p99 = report["get_session_ms"][1]
    held = (
        report["server_errors"] == 0
        and report["other_ticks_missed"] == 0
        and not report["cue_expired"]
        and p99 is not None
        and p99 < FLOOD_GET_P99_BUDGET_MS
    )
    return 0 if held else 1


def main(argv: list[str] | None = None) -> int:
    """``cardiopace bench-load``: run the benchmark for each N and print a table.

    Returns 0 when every run ended with every session finished and no sample lost, 1
    otherwise (or when the benchmark could not run), 2 on bad arguments.
    """
    p = argparse.ArgumentParser(
        prog="cardiopace bench-load",
        description="N simulated sessions in one server (or two, --setup cluster): event-loop "
        "lag (health latency "
        "proxy), sample-to-websocket latency, CPU, memory and sample loss.",
    )
    p.add_argument(
        "--sessions",
        type=_parse_sessions,
        default=[10, 25, 50],
        help="comma-separated session counts, one fresh server each (default 10,25,50)",
    )
    p.add_argument("--time-scale", type=float, default=10.0, help="session s per wall s")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help=f"session s of the shortened protocol (60-s rest included; default "
        f"{DEFAULT_DURATION_S:g})",
    )
    p.add_argument("--full", action="store_true", help="the 35-min hr-thesis protocol")
    p.add_argument(
        "--setup",
        choices=SETUPS,
        default="sqlite",
        help="sqlite: one server on SQLite (default); cluster: two servers on a throwaway "
        "PostgreSQL and Redis, each session watched through the other process",
    )
    p.add_argument(
        "--flood",
        type=float,
        metavar="SECONDS",
        default=None,
        help="instead: one websocket device at the ingest limits for SECONDS (10-600) beside "
        "one live session at real time (cardiopace.bench.flood)",
    )
    p.add_argument("--json", metavar="FILE", help="write the reports as JSON to FILE")
    args = p.parse_args(argv)
    if args.full and args.duration is not None:
        p.error("--duration and --full exclude each other")
    if args.flood is not None:
        return _main_flood(p, args.flood, args.json)
    reports: list[dict[str, Any]] = []
    for n in args.sessions:
        print(f"bench-load: {n} sessions ...", file=sys.stderr, flush=True)  # noqa: T201
        try:
            reports.append(
                run_load(
                    n,
                    time_scale=args.time_scale,
                    duration_s=args.duration,
                    full=args.full,
                    setup=args.setup,
                )
            )
        except ValueError as exc:
            p.error(str(exc))
        except LoadBenchError as exc:
            print(f"cardiopace bench-load: error: {exc}", file=sys.stderr)  # noqa: T201
            return 1
    print(_table(reports))  # noqa: T201
    if args.json:
        _write_json(args.json, "runs", reports)
    bad = any(r["samples_lost"] or r["errors"] or set(r["states"]) != {"finished"} for r in reports)
    return 1 if bad else 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
