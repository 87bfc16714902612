"""Tests of the H∞ design worker (cardiopace.runtime.design_worker): processes, deadline."""

from __future__ import annotations

import math
import os
import threading
import time
from typing import Any

import numpy as np
import pytest

from cardiopace.bench.core_timing import benchmark_design
from cardiopace.runtime import design_worker
from cardiopace.runtime.design_worker import WORKER_EXECUTOR, shutdown_worker, start_worker
from cardiopace.science import hinf
from cardiopace.science.errors import DesignError
from cardiopace.science.hinf import HinfWeights, SynthesisRequest
from cardiopace.science.hinf_loop import HinfDesign
from cardiopace.science.presets import MEAN_MODEL, THESIS_MODELS, TS


@pytest.fixture(scope="module")
def mean_design() -> HinfDesign:
    return hinf.design_hinf(MEAN_MODEL)


@pytest.fixture(scope="module", autouse=True)
def _stop_worker_after_module() -> Any:
    yield
    shutdown_worker()


def design_hinf(theta: Any, deadline_s: float = 2.0) -> HinfDesign:
    """The service's design: through the worker."""
    return hinf.design_hinf(theta, deadline_s=deadline_s, executor=WORKER_EXECUTOR)


def test_bad_model_raises_design_error_through_worker() -> None:
    start_worker()  # the deadline covers start-up; this test is about the error
    with pytest.raises(DesignError, match="static gain"):
        design_hinf((-0.9698, 0.1119, 0.0, 0.0))


def _pid_gone(pid: int) -> bool:
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        pass  # already reaped: not our child any more
    else:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def _worker() -> Any:
    w = design_worker._WORKER
    assert w is not None
    return w


def test_worker_gives_the_in_process_design(mean_design: HinfDesign) -> None:
    start_worker()
    d = design_hinf(MEAN_MODEL)
    np.testing.assert_allclose(d.num, mean_design.num, rtol=1e-12)
    np.testing.assert_allclose(d.den, mean_design.den, rtol=1e-12)
    assert d.checks == mean_design.checks
    assert not d.A.flags.writeable


def test_the_worker_warms_up_with_the_mean_model_before_it_is_ready(
    mean_design: HinfDesign,
) -> None:
    # A fresh process's first synthesis pays a one-off set-up (about 0.5 s against 15 ms):
    # the boot designs the warm-up problem first, so a session's first design on a worker
    # that says it is ready is a fast one. The problem is the mean model with the default
    # weights and back-off (the design that mean_design makes in process), and the ready
    # message carries the warm-up's time: a boot that skipped it, or whose warm-up
    # failed, reports None.
    warm = hinf.warmup_request()
    assert warm == SynthesisRequest(
        theta=tuple(MEAN_MODEL), ts=TS, weights=HinfWeights(), gamma_backoff=0.01
    )
    np.testing.assert_allclose(hinf.synthesize(warm).num, mean_design.num, rtol=1e-12)
    shutdown_worker()
    start_worker()
    worker = _worker()
    assert worker.ready
    assert worker.warmup_ms is not None and worker.warmup_ms > 0.0
    assert design_hinf(MEAN_MODEL).checks.stable


def test_a_failed_warm_up_is_reported_and_the_worker_still_serves(monkeypatch: Any) -> None:
    # An unstable model cannot be designed for: as the warm-up, it must not stop the
    # worker from starting, and the ready message says that the warm-up did not happen.
    bad = (
        "SynthesisRequest(theta=(0.0, 2.0, 1.0, 0.0), ts=10.0, weights=HinfWeights(), "
        "gamma_backoff=0.01)"
    )
    boot = design_worker._BOOT.replace("warmup_request()", bad).replace(
        "import SynthesisRequest,", "import HinfWeights, SynthesisRequest,"
    )
    assert boot != design_worker._BOOT and bad in boot
    shutdown_worker()
    monkeypatch.setattr(design_worker, "_BOOT", boot)
    try:
        start_worker()
        assert _worker().ready and _worker().warmup_ms is None
        assert design_hinf(MEAN_MODEL).checks.stable
    finally:
        shutdown_worker()  # the next test's worker boots the real warm-up


def test_cold_call_respects_deadline_and_leaves_worker_starting() -> None:
    # The deadline bounds the whole call, worker start-up included (start-up takes ~1 s
    # or more: importing python-control in a fresh process). The worker started in the
    # background is kept, and the next call uses it.
    shutdown_worker()
    deadline = 0.05
    t0 = time.perf_counter()
    with pytest.raises(DesignError, match="still starting"):
        design_hinf(MEAN_MODEL, deadline_s=deadline)
    elapsed = time.perf_counter() - t0
    assert elapsed < deadline + 0.5  # slack: Popen and a busy machine
    worker = _worker()
    assert not worker.ready and worker.proc.poll() is None  # still starting, not killed
    pid = worker.proc.pid
    start_worker()  # blocking warm-up: waits for that same worker
    assert design_hinf(MEAN_MODEL).checks.stable
    assert _worker().proc.pid == pid


def test_worker_not_ready_within_startup_limit_is_killed(monkeypatch: Any) -> None:
    shutdown_worker()
    monkeypatch.setattr(design_worker, "_STARTUP_TIMEOUT_S", 0.05)
    with pytest.raises(DesignError, match="did not start within"):
        start_worker()
    assert design_worker._WORKER is None
    with pytest.raises(DesignError, match="still starting"):
        design_hinf(MEAN_MODEL, deadline_s=0.01)
    worker = _worker()
    pid = worker.proc.pid
    time.sleep(0.1)  # past the (patched) start-up limit: the next call kills it
    with pytest.raises(DesignError, match="did not start within"):
        design_hinf(MEAN_MODEL, deadline_s=10.0)
    assert _pid_gone(pid)
    monkeypatch.undo()
    start_worker()
    assert design_hinf(MEAN_MODEL).checks.stable


def test_hanging_synthesis_times_out_and_leaves_nothing_running() -> None:
    start_worker()
    worker = _worker()
    pid = worker.proc.pid
    req = SynthesisRequest(
        theta=tuple(MEAN_MODEL), ts=TS, weights=HinfWeights(), gamma_backoff=0.01
    )
    deadline = 0.5
    threads_before = threading.active_count()
    t0 = time.perf_counter()
    with pytest.raises(DesignError, match=r"timed out after 0\.5 s"):
        design_worker.design_via_worker(req, deadline, hang_s=60.0)
    elapsed = time.perf_counter() - t0
    assert deadline <= elapsed < deadline + 3.0  # slack: terminate + reap on a busy machine
    assert worker.proc.poll() is not None
    assert _pid_gone(pid)
    assert threading.active_count() == threads_before  # no watchdog thread left behind
    # its replacement is already starting in the background, and the next design uses it
    fresh = _worker()
    assert fresh is not worker and fresh.proc.pid != pid and fresh.proc.poll() is None
    start_worker()
    assert design_hinf(MEAN_MODEL).checks.stable
    assert _worker() is fresh


def test_deadline_covers_waiting_for_a_busy_worker() -> None:
    start_worker()
    slow = SynthesisRequest(
        theta=tuple(MEAN_MODEL), ts=TS, weights=HinfWeights(), gamma_backoff=0.01
    )
    holder = threading.Thread(
        target=design_worker.design_via_worker, args=(slow, 30.0), kwargs={"hang_s": 1.0}
    )
    holder.start()
    time.sleep(0.2)  # let it take the worker
    t0 = time.perf_counter()
    with pytest.raises(DesignError, match="busy"):
        design_hinf(MEAN_MODEL, deadline_s=0.1)
    assert time.perf_counter() - t0 < 0.1 + 0.5
    holder.join(30)
    assert not holder.is_alive()
    assert design_hinf(MEAN_MODEL).checks.stable  # the worker survived


def test_killed_worker_is_replaced() -> None:
    start_worker()
    worker = _worker()
    worker.proc.kill()
    worker.proc.wait()
    # a deadline long enough for the replacement's start-up, which it now includes
    assert design_hinf(MEAN_MODEL, deadline_s=60.0).checks.stable
    assert _worker() is not worker


def test_shutdown_worker_reaps_and_is_idempotent() -> None:
    start_worker()
    pid = _worker().proc.pid
    shutdown_worker()
    shutdown_worker()
    assert design_worker._WORKER is None
    assert _pid_gone(pid)


def test_shutdown_worker_stops_a_starting_worker() -> None:
    shutdown_worker()
    with pytest.raises(DesignError, match="still starting"):
        design_hinf(MEAN_MODEL, deadline_s=0.01)
    pid = _worker().proc.pid
    shutdown_worker()
    assert design_worker._WORKER is None
    assert _pid_gone(pid)


def test_concurrent_callers_share_the_worker() -> None:
    results: list[HinfDesign] = []
    errors: list[BaseException] = []

    def run(theta: Any) -> None:
        try:
            results.append(design_hinf(theta))
        except BaseException as exc:  # collected for the assertion below
            errors.append(exc)

    start_worker()
    threads = [threading.Thread(target=run, args=(m.theta,)) for m in THESIS_MODELS[:4]]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors
    assert len(results) == 4 and all(r.checks.stable for r in results)


def test_benchmark_design_reports_times() -> None:
    out = benchmark_design(5)
    assert set(out) >= {"n", "startup_ms", "first_ms", "median_ms", "p95_ms"}
    assert out["n"] == 5 and 0 < out["median_ms"] <= out["p95_ms"] <= out["max_ms"]
    assert math.isfinite(out["first_ms"]) and out["first_ms"] > 0
    print(f"\nbenchmark (5 calls, not asserted): {out}")
