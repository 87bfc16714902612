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
import sys
import tempfile
from collections.abc import Callable, Coroutine, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cardiopace.bench.load_client import drive
from cardiopace.bench.load_report import (
    load_table,
    stored_counts,
    summarise,
)
from cardiopace.bench.service import (
    REST_S,
    LoadBenchError,
    Server,
    create_clinician,
    free_port,
    start_server,
    stop_server,
)

__all__ = ["DEFAULT_DURATION_S", "SETUPS", "main", "run_load"]

DEFAULT_DURATION_S = 300.0
"""Session seconds of the default shortened protocol (rest and exercise), s."""
SETUPS = ("sqlite", "cluster")
"""The set-ups :func:`run_load` measures: one process on SQLite, or two processes on
PostgreSQL and Redis."""

_MAX_SESSIONS = 500
_MAX_TIME_SCALE = 1000.0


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
    protocol, short_s, session_s = _check_load(
        n_sessions, time_scale, duration_s, full, setup, port
    )
    _need_dev_extras()
    own_dir = data_dir is None
    root = Path(tempfile.mkdtemp(prefix="cardiopace-load-")) if data_dir is None else Path(data_dir)
    try:
        root.mkdir(parents=True, exist_ok=True)
        # other work on the machine skews every figure: the report says how busy it was
        load_before = os.getloadavg()[0]
        run, stored, processes = _measure(
            root, setup, port, n_sessions, time_scale, short_s, session_s
        )
        report = summarise(n_sessions, time_scale, session_s, protocol, run, stored)
        report["setup"] = setup
        report["processes"] = processes
        report["loadavg_1m_before"] = load_before
        return report
    finally:
        if own_dir:
            shutil.rmtree(root, ignore_errors=True)


def _measure(
    root: Path,
    setup: str,
    port: int | None,
    n_sessions: int,
    time_scale: float,
    short_s: float | None,
    session_s: float,
) -> tuple[dict[str, Any], dict[int, dict[str, int]], int]:
    """Run the sessions on fresh servers; the run's figures, the rows stored, the servers."""
    # a fresh account each run, so that a kept data directory can be used again
    email = f"load-{secrets.token_hex(4)}@example.org"
    password = secrets.token_urlsafe(18)
    with contextlib.ExitStack() as stack:
        store = _cluster_store(stack) if setup == "cluster" else _sqlite_store(root)
        create_clinician(root, email, password, store.env)
        dirs = [root] if setup == "sqlite" else [root / "a", root / "b"]
        run = _run_servers(
            dirs,
            port,
            store,
            lambda servers: drive(
                servers, n_sessions, email, password, time_scale, short_s, session_s, store.pids
            ),
        )
        run["other_names"] = store.names
        sids = [w.session_id for w in run["watches"]]
        return run, stored_counts(store.url, sids), len(dirs)


def _check_load(
    n_sessions: int,
    time_scale: float,
    duration_s: float | None,
    full: bool,
    setup: str,
    port: int | None,
) -> tuple[str, float | None, float]:
    """Check :func:`run_load`'s arguments; the protocol, the shortened length and the length."""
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

        return "hr-thesis", None, get_protocol("hr-thesis").duration_s
    session_s = DEFAULT_DURATION_S if duration_s is None else float(duration_s)
    lo, hi = REST_S + 10.0, REST_S + 7200.0
    if not (math.isfinite(session_s) and lo <= session_s <= hi):
        raise ValueError(
            f"duration_s must satisfy {lo:g} <= duration_s <= {hi:g} s, got {duration_s}"
        )
    return "constant", session_s, session_s


def _need_dev_extras() -> None:
    """Raise LoadBenchError if a client library of the dev extras is missing."""
    try:
        for module in ("httpx2", "psutil", "websockets"):
            importlib.import_module(module)
    except ImportError as exc:
        raise LoadBenchError(
            f"the load benchmark needs the dev extras (pip install -e '.[dev]'): {exc}"
        ) from exc


@dataclass(frozen=True, slots=True)
class _Store:
    """Where the servers keep their data: the database URL, their environment, and the
    processes of the store and the bus (pids and names) whose CPU is measured too."""

    url: str
    env: dict[str, str]
    pids: list[int]
    names: list[str]


def _sqlite_store(root: Path) -> _Store:
    """One server's SQLite file in ``root``."""
    return _Store(f"sqlite:///{root / 'cardiopace.db'}", {}, [], [])


def _cluster_store(stack: contextlib.ExitStack) -> _Store:
    """A throwaway PostgreSQL and Redis (stopped when ``stack`` closes) for two servers."""
    from cardiopace.bench.servers import LocalServerError, postgres_server, redis_server

    try:
        pg = stack.enter_context(postgres_server())
        rd = stack.enter_context(redis_server())
    except LocalServerError as exc:
        raise LoadBenchError(str(exc)) from exc
    url = pg.create_database("loadbench")
    env = {
        "CARDIOPACE_DATABASE_URL": url,
        "CARDIOPACE_REDIS_URL": rd.url,
        "CARDIOPACE_SECRET_KEY": secrets.token_urlsafe(48),
    }
    return _Store(url, env, [pg.postmaster_pid(), rd.proc.pid], ["postgres", "redis"])


def _run_servers(
    dirs: Sequence[Path],
    port: int | None,
    store: _Store,
    drive: Callable[[list[Server]], Coroutine[Any, Any, dict[str, Any]]],
) -> dict[str, Any]:
    """Start a server per data directory, run ``drive`` on them, stop them."""
    servers: list[Server] = []
    try:
        for i, d in enumerate(dirs):
            servers.append(start_server(d, (port + i) if port else free_port(), store.env))
        return asyncio.run(drive(servers))
    except LoadBenchError as exc:
        tails = "\n".join(s.log_tail() for s in servers)
        raise LoadBenchError(f"{exc}\nserver log:\n{tails}") from exc
    finally:
        for srv in servers:
            stop_server(srv)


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
    print(load_table(reports))  # noqa: T201
    if args.json:
        _write_json(args.json, "runs", reports)
    bad = any(r["samples_lost"] or r["errors"] or set(r["states"]) != {"finished"} for r in reports)
    return 1 if bad else 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
