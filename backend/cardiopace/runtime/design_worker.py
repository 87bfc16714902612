"""The deadline-bound H∞ synthesis worker: the executor the service injects into the core.

``design_hinf(executor=WORKER_EXECUTOR)`` (:mod:`cardiopace.science.hinf`) runs the pure
synthesis (:func:`~cardiopace.science.hinf.synthesize`) here, under a wall-clock bound.
SLICOT (``SB10AD``) cannot be interrupted inside a thread (``mixsyn`` has been seen to run
for minutes on a bad problem); only a process can be killed.

How it works
------------
One persistent warm worker per process: a plain ``python -c`` subprocess in its own
session that imports python-control once and serves design requests one at a time over a
socketpair (pickled messages through a multiprocessing ``Connection``; safe from threads
and asyncio). It is not a multiprocessing 'spawn' or 'forkserver' child: those re-import
the parent's ``__main__`` in the child, which breaks any caller script without an
``if __name__ == "__main__"`` guard, and forkserver leaves a server process behind.

- Start-up takes about 1.1-1.3 s on an idle machine (more under load): importing
  python-control, then one warm-up synthesis of the mean model (about 0.4 s, the lazy
  set-up of SLICOT and python-control that a fresh process's first synthesis pays), so
  that a ready worker's first real design is as fast as the ones after (about 15 ms).
  It never
  blocks a design call beyond its deadline: a call that finds no ready worker starts one
  in the background (non-blocking ``Popen``; readiness is a ``"ready"`` message on the
  pipe), waits for it only for what is left of its deadline, and otherwise raises
  :class:`DesignError` ("... still starting ...") and leaves the starting worker alive
  for a later call. :func:`start_worker` is the explicit blocking warm-up.
- A worker not ready within :data:`_STARTUP_TIMEOUT_S` of its start is killed and reaped
  by the next call that looks at it; the child also arms ``SIGALRM`` for the same limit
  during its boot, so it ends itself even if no call comes.
- On a synthesis timeout the worker is terminated (then killed) and reaped, no thread is
  left behind, and its replacement is started in the background at once.
- :func:`shutdown_worker` stops it (registered with :mod:`atexit`); the worker also exits
  when its pipe closes (its parent died). The worker belongs to the process that started
  it; a forked child starts its own.

The child's boot code imports :func:`~cardiopace.science.hinf.synthesize` and
:func:`~cardiopace.science.hinf.warmup_request` and hands them to :func:`_worker_main`.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from cardiopace.science.errors import DesignError, ScienceError
from cardiopace.science.hinf import SynthesisRequest
from cardiopace.science.hinf_loop import HinfDesign

__all__ = [
    "WORKER_EXECUTOR",
    "WorkerExecutor",
    "design_via_worker",
    "shutdown_worker",
    "start_worker",
]

_STARTUP_TIMEOUT_S: float = 120.0
"""Longest a worker may take to become ready; after that it is killed and reaped."""

_JOIN_TIMEOUT_S: float = 2.0
"""Wait for a graceful exit (and again after SIGTERM) before escalating."""

# SIGALRM's default action ends the child if its boot (imports) outlives the start-up
# limit, whether or not the parent is still looking; _worker_main disarms it.
_BOOT = (
    "import signal, sys\n"
    "signal.alarm(int(sys.argv[2]))\n"
    "from cardiopace.runtime.design_worker import _worker_main\n"
    "from cardiopace.science.hinf import SynthesisRequest, synthesize, warmup_request\n"
    "_worker_main(int(sys.argv[1]), synthesize, SynthesisRequest, warmup_request())\n"
)
_BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
_SRC_ROOT = str(Path(__file__).resolve().parents[2])  # the directory holding cardiopace/


def _worker_main(
    fd: int,
    design: Callable[[Any], object],
    request_type: type,
    warmup: SynthesisRequest | None = None,
) -> None:
    """Entry point of the worker process: serve requests until EOF or ``None``.

    ``design`` is ``hinf.synthesize`` and ``request_type`` is ``hinf.SynthesisRequest``;
    a request arrives as ``(request, hang_s)``. ``warmup`` (``hinf.warmup_request()``), if
    given, is designed once before the worker
    says it is ready, still under the start-up limit, and its result is thrown away. The
    ready message carries its wall time, ms (``("ready", pid, warmup_ms)``), or None
    when there was none or it failed (the failure is printed to the worker's stderr; the
    worker still serves, and the real designs report their own errors).
    """
    # Ctrl-C in the terminal is for the parent; the worker dies when its pipe closes.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    conn = Connection(fd)
    warmup_ms: float | None = None
    if warmup is not None:
        t0 = time.perf_counter()
        try:
            design(warmup)
        except Exception as exc:
            sys.stderr.write(f"cardiopace H-infinity worker: warm-up failed: {exc!r}\n")
        else:
            warmup_ms = (time.perf_counter() - t0) * 1e3
    signal.alarm(0)  # booted and warm: the start-up limit no longer applies
    conn.send(("ready", os.getpid(), warmup_ms))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break
        if not (isinstance(msg, tuple) and len(msg) == 2 and isinstance(msg[0], request_type)):
            break
        req, hang_s = msg
        if hang_s > 0.0:  # test hook (design_via_worker's hang_s): a hung synthesis
            time.sleep(hang_s)
        reply: tuple[str, object]
        try:
            reply = ("ok", design(req))
        except ScienceError as exc:
            reply = ("err", exc)
        except Exception as exc:  # anything else is a design failure too
            reply = ("err", DesignError(f"synthesis failed: {type(exc).__name__}: {exc}"))
        try:
            conn.send(reply)
        except OSError:
            break
    conn.close()


class _Worker:
    """One synthesis process and its pipe, owned by the process that started it.

    The constructor only starts the process (it does not wait for it); :meth:`wait_ready`
    waits for its ``"ready"`` message. All methods are called with ``_LOCK`` held.
    """

    def __init__(self) -> None:
        parent_sock, child_sock = socket.socketpair()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (_SRC_ROOT, env.get("PYTHONPATH", "")) if p)
        # The problems are tiny: threaded BLAS only adds contention (seen: SB10AD 3.5 ms
        # single-threaded, 12-170 ms with OpenBLAS threads on a loaded 2-core machine).
        env.update({k: "1" for k in _BLAS_THREAD_VARS})
        self.owner_pid = os.getpid()
        self.ready = False
        self.warmup_ms: float | None = None  # the boot's warm-up synthesis (None: failed)
        self.started = time.monotonic()
        alarm_s = str(max(1, math.ceil(_STARTUP_TIMEOUT_S)))
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", _BOOT, str(child_sock.fileno()), alarm_s],
                pass_fds=(child_sock.fileno(),),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                env=env,
                start_new_session=True,
            )
        except OSError as exc:
            parent_sock.close()
            raise DesignError(f"could not start the H-infinity worker process: {exc}") from exc
        finally:
            child_sock.close()
        self.conn = Connection(parent_sock.detach())

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for readiness; False if still starting.

        Raises DesignError (and kills and reaps the process) if it exited during start-up
        or is not ready :data:`_STARTUP_TIMEOUT_S` after it was started.
        """
        if self.ready:
            return True
        limit = self.started + _STARTUP_TIMEOUT_S
        wait = max(0.0, min(timeout_s, limit - time.monotonic()))
        try:
            msg = self.conn.recv() if self.conn.poll(wait) else None
        except (EOFError, OSError):
            self.close(graceful=False)
            raise DesignError(
                f"the H-infinity worker process exited during start-up "
                f"(exit status {self.proc.returncode})"
            ) from None
        if isinstance(msg, tuple) and msg and msg[0] == "ready":
            self.ready = True
            if len(msg) > 2 and isinstance(msg[2], float):
                self.warmup_ms = msg[2]
            return True
        if msg is not None:
            self.close(graceful=False)
            raise DesignError(f"unexpected start-up message from the H-infinity worker: {msg!r}")
        if time.monotonic() >= limit:
            self.close(graceful=False)
            raise DesignError(
                f"the H-infinity worker process did not start within {_STARTUP_TIMEOUT_S:g} s"
            )
        return False

    def request(
        self, req: SynthesisRequest, timeout_s: float, deadline_s: float, hang_s: float
    ) -> HinfDesign:
        """Run one synthesis on a ready worker, killing it if it takes over ``timeout_s``."""
        try:
            self.conn.send((req, hang_s))
            ready = self.conn.poll(timeout_s)
        except (EOFError, OSError) as exc:
            self.close(graceful=False)
            raise DesignError("the H-infinity worker process died") from exc
        if not ready:
            self.close(graceful=False)
            raise DesignError(f"H-infinity synthesis timed out after {deadline_s:g} s")
        try:
            kind, payload = self.conn.recv()
        except (EOFError, OSError) as exc:
            self.close(graceful=False)
            raise DesignError("the H-infinity worker process died during synthesis") from exc
        if kind == "ok" and isinstance(payload, HinfDesign):
            # Re-run __post_init__ so the arrays are read-only again after unpickling.
            return dataclasses.replace(payload)
        if isinstance(payload, ScienceError):
            raise payload
        raise DesignError(f"unexpected reply from the H-infinity worker: {kind!r}")

    def alive(self) -> bool:
        return not self.conn.closed and self.proc.poll() is None

    def close(self, *, graceful: bool = True) -> None:
        """Stop the process and reap it; never leaves it running."""
        if graceful and self.ready and self.proc.poll() is None and not self.conn.closed:
            with contextlib.suppress(OSError):
                self.conn.send(None)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(_JOIN_TIMEOUT_S)
        if self.proc.poll() is None:
            self.proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(_JOIN_TIMEOUT_S)
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if not self.conn.closed:
            self.conn.close()


_LOCK = threading.Lock()  # guards _WORKER and serialises its pipe
_WORKER: _Worker | None = None


def _current_worker() -> _Worker:
    """This process's worker, ready or starting; starts one if there is none (_LOCK held)."""
    global _WORKER
    w = _WORKER
    if w is not None and (w.owner_pid != os.getpid() or not w.alive()):
        if w.owner_pid == os.getpid():
            w.close(graceful=False)
        # else: inherited across fork; it belongs to the parent, leave it alone.
        w = _WORKER = None
    if w is None:
        w = _WORKER = _Worker()
    return w


def _drop_if_dead(worker: _Worker) -> None:
    """Forget ``worker`` if it is no longer alive (_LOCK held)."""
    global _WORKER
    if _WORKER is worker and not worker.alive():
        worker.close(graceful=False)  # reaps it if it died by itself
        _WORKER = None


def design_via_worker(
    req: SynthesisRequest, deadline_s: float, *, hang_s: float = 0.0
) -> HinfDesign:
    """Run ``hinf.synthesize(req)`` in the worker; the whole call takes <= ``deadline_s``.

    The deadline covers waiting for another caller's design, the worker's start-up and
    the synthesis. Raises DesignError on a timeout at any of these stages. ``hang_s`` is
    a test hook: the worker sleeps that long before the synthesis, as a hung SLICOT call.
    """
    global _WORKER
    t_end = time.monotonic() + deadline_s
    if not _LOCK.acquire(timeout=deadline_s):
        raise DesignError(
            f"H-infinity worker busy with another design for the whole deadline of {deadline_s:g} s"
        )
    try:
        worker = _current_worker()
        try:
            if not worker.wait_ready(t_end - time.monotonic()):
                raise DesignError(
                    f"H-infinity worker still starting: not ready within the deadline of "
                    f"{deadline_s:g} s (call start_worker() first to wait for it)"
                )
            remaining = t_end - time.monotonic()
            if remaining <= 0.0:
                # Sending now would only time out and kill a healthy worker.
                raise DesignError(
                    f"H-infinity synthesis not started: the deadline of {deadline_s:g} s "
                    f"passed while waiting for the worker"
                )
            return worker.request(req, remaining, deadline_s, hang_s)
        finally:
            was_ready = worker.ready
            _drop_if_dead(worker)
            if _WORKER is None and was_ready:
                # The ready worker was killed (timeout) or died: start its replacement now
                # so that the next call does not wait for a whole start-up.
                with contextlib.suppress(DesignError):
                    _WORKER = _Worker()
    finally:
        _LOCK.release()


def start_worker() -> None:
    """Start the synthesis worker and wait until it is ready (idempotent; blocking).

    Start-up (importing python-control in a fresh process, then one warm-up synthesis)
    takes about 1.1-1.3 s on an idle machine and is waited for up to 120 s
    (``_STARTUP_TIMEOUT_S``). A design call does not wait past its own deadline for a
    starting worker (it raises :class:`DesignError` instead), so callers that need the
    first design to succeed, such as a session start, call this first. If a worker is
    already ready this returns at once.

    Raises
    ------
    DesignError
        If the worker cannot be started, exits during start-up, or is not ready within
        the start-up limit (it is then killed and reaped).
    """
    with _LOCK:
        worker = _current_worker()
        try:
            while not worker.wait_ready(_STARTUP_TIMEOUT_S):
                pass  # wait_ready raises once the start-up limit has passed
        finally:
            _drop_if_dead(worker)


def shutdown_worker() -> None:
    """Stop and reap the synthesis worker, ready or starting, if any (idempotent).

    Registered with :mod:`atexit`.
    """
    global _WORKER
    with _LOCK:
        w = _WORKER
        _WORKER = None
        if w is not None and w.owner_pid == os.getpid():
            w.close()


atexit.register(shutdown_worker)


class WorkerExecutor:
    """The :class:`~cardiopace.science.hinf.DesignExecutor` of the warm worker process."""

    def start(self) -> None:
        """Start the worker and wait until it is ready (:func:`start_worker`)."""
        start_worker()

    def __call__(self, request: SynthesisRequest, deadline_s: float) -> HinfDesign:
        """Design ``request`` in the worker within ``deadline_s`` (:func:`design_via_worker`)."""
        return design_via_worker(request, deadline_s)


WORKER_EXECUTOR = WorkerExecutor()
"""The executor that sessions, the benchmarks and the CLI inject into the H∞ designs."""
