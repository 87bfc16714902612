"""The load benchmark, run small: 2 sessions of a 2-min protocol at time_scale 10.

One real run (a server subprocess, real WebSockets, a real SQLite file) through ``main``
with ``--json``, shared by the tests of this module; it takes about 15 s. The argument
checks need no server.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path
from typing import Any

import pytest

from cardiopace.bench.load import main, run_load
from cardiopace.bench.load_report import LATENCY_BUDGET_MS

pytestmark = pytest.mark.slow

_KEYS = {
    "sessions",
    "wall_s",
    "health_p50_ms",
    "health_p99_ms",
    "latency_p50_ms",
    "latency_p99_ms",
    "cpu_mean_pct",
    "peak_rss_mb",
    "samples_emitted",
    "samples_stored",
    "samples_lost",
    "ws_rr_missing",
    "states",
    "errors",
}


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, str, dict[str, Any]]:
    out = tmp_path_factory.mktemp("loadbench") / "load.json"
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        rc = main(["--sessions", "2", "--duration", "120", "--json", str(out)])
    return rc, text.getvalue(), json.loads(out.read_text())


def test_report_has_every_figure(bench: tuple[int, str, dict[str, Any]]) -> None:
    rc, _, doc = bench
    assert rc == 0
    assert doc["machine"]["cpus"] >= 1
    (r,) = doc["runs"]
    assert set(r) >= _KEYS
    assert r["sessions"] == 2
    assert r["states"] == {"finished": 2}
    assert r["errors"] == []
    # 120 session s at time_scale 10: 12 s of wall time, and not much more
    assert 11.0 < r["wall_s"] < 30.0
    for key in ("health_p50_ms", "health_p99_ms", "latency_p50_ms", "latency_p99_ms"):
        assert math.isfinite(r[key]) and r[key] > 0, key
    assert r["health_p50_ms"] <= r["health_p99_ms"]
    assert r["latency_p50_ms"] <= r["latency_p99_ms"]
    # ~12 s of 10 polls a second, and a samples message per session second per session
    assert r["health_polls"] > 60
    assert r["latency_messages"] > 150
    assert r["cpu_mean_pct"] > 0
    assert r["peak_rss_mb"] > 30


def test_no_sample_was_lost(bench: tuple[int, str, dict[str, Any]]) -> None:
    (r,) = bench[2]["runs"]
    # 2 sessions x 120 s of a 50 Hz accelerometer, a 25 Hz belt and ~1 beat a second
    acc = r["streams"]["acc"]
    assert acc["emitted"] >= 2 * 120 * 50
    assert r["streams"]["resp"]["emitted"] >= 2 * 120 * 25
    assert r["streams"]["rr"]["emitted"] >= 2 * 100
    assert r["samples_emitted"] == sum(s["emitted"] for s in r["streams"].values())
    for stream in r["streams"].values():
        assert stream["stored"] == stream["emitted"]
        # every stored sample was acknowledged: a flush in flight at the session's end
        # is awaited, never cancelled
        assert stream["acknowledged"] == stream["stored"]
    assert r["samples_stored"] == r["samples_emitted"]
    assert r["samples_lost"] == 0
    assert r["ws_rr_missing"] == 0


def test_table_is_printed(bench: tuple[int, str, dict[str, Any]]) -> None:
    _, text, doc = bench
    lines = text.splitlines()
    assert lines[0].split()[:4] == ["setup", "N", "wall", "s"]
    assert lines[1].split()[:2] == ["sqlite", "2"]
    (r,) = doc["runs"]
    assert str(r["samples_emitted"]) in lines[1]
    budget = f"p99 < {LATENCY_BUDGET_MS:g} ms"
    verdict = next(line for line in lines if budget in line)
    assert verdict.endswith(": 2" if r["latency_p99_ms"] < LATENCY_BUDGET_MS else "run")


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"n_sessions": 0}, "n_sessions"),
        ({"n_sessions": 2.5}, "n_sessions"),
        ({"n_sessions": 2, "time_scale": 0.0}, "time_scale"),
        ({"n_sessions": 2, "time_scale": math.nan}, "time_scale"),
        ({"n_sessions": 2, "duration_s": 30.0}, "duration_s"),
        ({"n_sessions": 2, "duration_s": 120.0, "full": True}, "duration_s"),
        ({"n_sessions": 2, "port": 70000}, "port"),
        ({"n_sessions": 2, "setup": "mongodb"}, "setup"),
    ],
)
def test_bad_arguments_are_refused(kwargs: dict[str, Any], word: str, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=word):
        run_load(**kwargs, data_dir=tmp_path / "data")
    assert not (tmp_path / "data").exists()  # refused before anything was started


@pytest.mark.parametrize("value", ["", "ten", "0,10", "10,,x"])
def test_bad_sessions_option_exits_2(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["--sessions", value])
    assert info.value.code == 2
    assert "--sessions" in capsys.readouterr().err


def test_cluster_setup_runs_two_processes_and_loses_nothing(
    pg_server: Any, redis: Any, tmp_path: Path
) -> None:
    # pg_server and redis only make sure the binaries are there (skip or fail as the suite
    # requires): the benchmark starts servers of its own
    r = run_load(2, duration_s=120.0, setup="cluster", data_dir=tmp_path / "data")
    assert r["setup"] == "cluster" and r["processes"] == 2
    assert r["states"] == {"finished": 2}, r["errors"]
    assert r["samples_emitted"] > 0 and r["samples_lost"] == 0
    # every sample was watched through the process that did not run its session
    assert r["ws_rr_missing"] == 0 and r["latency_messages"] > 0
    parts = r["cpu_by_part_pct"]
    assert set(parts) == {"server-1", "server-2", "postgres", "redis"}
    # both processes ran a session: each burnt CPU on its own, not only on the bus
    assert parts["server-1"] > 1.0 and parts["server-2"] > 1.0
    assert r["cpu_mean_pct"] == pytest.approx(parts["server-1"] + parts["server-2"])


@pytest.mark.parametrize("value", ["5", "601", "nan"])
def test_a_flood_out_of_range_exits_2_before_anything_starts(
    value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as info:
        main(["--flood", value])
    assert info.value.code == 2
    assert "flood_s must satisfy 10 <= flood_s <= 600" in capsys.readouterr().err
