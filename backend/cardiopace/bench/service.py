"""The service a benchmark measures: a ``cardiopace serve`` subprocess and its process tree.

Shared by the load bench (:mod:`cardiopace.bench.load`) and the flood
(:mod:`cardiopace.bench.flood`): a clinician created with ``cardiopace create-clinician``,
the server started on a loopback port of a data directory and stopped, the CPU and memory
of its process tree sampled with :mod:`psutil`, and the HTTP helpers of their clients.
"""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cardiopace.bench.servers import free_port

__all__ = [
    "REST_S",
    "LoadBenchError",
    "ProcSampler",
    "Server",
    "create_clinician",
    "free_port",
    "pct",
    "post",
    "start_server",
    "stop_server",
]

REST_S = 60.0
"""Rest phase of the benches' shortened protocols (the shortest a protocol may have), s."""

_PROC_PERIOD_S = 0.5
_STARTUP_TIMEOUT_S = 60.0
_SHUTDOWN_TIMEOUT_S = 20.0


class LoadBenchError(RuntimeError):
    """The benchmark could not run (the server did not start, a request was refused)."""


# ---------------------------------------------------------------- server process


@dataclass
class Server:
    """A running ``cardiopace serve`` subprocess: its process, URL, data directory, log."""

    proc: subprocess.Popen[bytes]
    base_url: str
    data_dir: Path
    log_path: Path

    def log_tail(self, n: int = 20) -> str:
        """The last ``n`` lines of the server's log."""
        try:
            lines = self.log_path.read_text(encoding="utf-8", errors="replace").splitlines()
        except OSError:
            return "(no server log)"
        return "\n".join(lines[-n:])


def _env(extra: dict[str, str] | None = None) -> dict[str, str]:
    # The caller's CARDIOPACE_* variables (a database URL, a port) must not steer the
    # benchmark's server away from its own data directory.
    env = {k: v for k, v in os.environ.items() if not k.startswith("CARDIOPACE_")}
    return {**env, **(extra or {})}


def create_clinician(
    data_dir: Path, email: str, password: str, extra_env: dict[str, str] | None = None
) -> None:
    """Create a clinician with ``cardiopace create-clinician`` in ``data_dir``."""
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


def start_server(data_dir: Path, port: int, extra_env: dict[str, str] | None = None) -> Server:
    """Start ``cardiopace serve`` on ``port`` of ``data_dir``; return once it answers."""
    import httpx2

    data_dir.mkdir(parents=True, exist_ok=True)
    log_path = data_dir / "loadbench-server.log"
    cmd = [sys.executable, "-m", "cardiopace.cli", "serve"]
    cmd += ["--host", "127.0.0.1", "--port", str(port), "--data-dir", str(data_dir)]
    # a file, not a pipe: nobody reads a pipe during the run, and a full one would block
    # the server's logging
    with log_path.open("wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=_env(extra_env))
    server = Server(proc, f"http://127.0.0.1:{port}", data_dir, log_path)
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
    stop_server(server)
    raise LoadBenchError(
        f"the server did not answer /api/health within {_STARTUP_TIMEOUT_S:g} s:\n"
        f"{server.log_tail()}"
    )


def stop_server(server: Server) -> None:
    """Stop the server (SIGTERM, then SIGKILL after the shutdown timeout)."""
    proc = server.proc
    if proc.poll() is None:
        proc.terminate()  # uvicorn shuts down gracefully on SIGTERM
        try:
            proc.wait(timeout=_SHUTDOWN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


# ---------------------------------------------------------------- process sampler


class ProcSampler:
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


# ---------------------------------------------------------------- the client's helpers


async def post(http: Any, path: str, body: Any, headers: dict[str, str], want: int) -> Any:
    """POST ``body`` to ``path``; its JSON, or LoadBenchError unless the status is ``want``."""
    r = await http.post(path, json=body, headers=headers)
    if r.status_code != want:
        raise LoadBenchError(f"POST {path} answered {r.status_code}: {r.text[:300]}")
    return r.json()


def pct(values: Sequence[float], q: float) -> float | None:
    """The ``q``-th percentile of ``values``, or None if there are none."""
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if values else None
