"""The load bench's report: the rows stored, the figures of a run, and their table.

:func:`summarise` turns what :mod:`cardiopace.bench.load` measured into the report of one
run (its keys: :func:`cardiopace.bench.load.run_load`); :func:`load_table` prints several.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from cardiopace.bench.service import ProcSampler, pct

__all__ = [
    "LATENCY_BUDGET_MS",
    "STREAMS",
    "Watch",
    "load_table",
    "stored_counts",
    "summarise",
]

LATENCY_BUDGET_MS = 250.0
"""The sample-to-websocket p99 latency docs/measured.md's figure is quoted against, ms."""
STREAMS = ("rr", "acc", "resp")
"""The device's streams a run counts: R-R, accelerometer and belt records."""
_TABLES = {"rr": "rr_samples", "acc": "acc_samples", "resp": "resp_samples"}


@dataclass
class Watch:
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


def stored_counts(database_url: str, sids: Sequence[int]) -> dict[int, dict[str, int]]:
    """Rows per session and stream in the store (read after the servers stopped)."""
    import sqlalchemy as sa

    from cardiopace.store.db import make_engine

    out: dict[int, dict[str, int]] = {sid: dict.fromkeys(STREAMS, 0) for sid in sids}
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


class _Tally:
    """Per-stream counts, states, alarms, errors and losses over every session's watch."""

    def __init__(self, watches: Sequence[Watch], stored: Any) -> None:
        self.streams = {s: {"emitted": 0, "acknowledged": 0, "stored": 0} for s in STREAMS}
        self.ws_rr_missing = 0
        self.states: Counter[str] = Counter()
        self.alarms: Counter[str] = Counter()
        self.errors: list[str] = []
        self.lost_by_session: dict[int, int] = {}
        for w in watches:
            self.alarms.update(w.alarms)
            self.errors.extend(f"session {w.session_id}: {e}" for e in w.setup_errors)
            if w.final is None:
                self.errors.append(f"session {w.session_id}: {w.error}")
                self.states["unknown"] += 1
                continue
            self.states[str(w.final.get("state"))] += 1
            device = w.final.get("device") or {}
            acked = w.final.get("acknowledged") or {}
            received = w.final.get("received") or {}
            lost = 0
            for s in STREAMS:
                self.streams[s]["emitted"] += int(device.get(s, 0))
                self.streams[s]["acknowledged"] += int(acked.get(s, 0))
                self.streams[s]["stored"] += stored[w.session_id][s]
                lost += int(device.get(s, 0)) - stored[w.session_id][s]
            if lost:
                self.lost_by_session[w.session_id] = lost
            self.ws_rr_missing += max(int(received.get("rr", 0)) - w.ws_rr, 0)


def summarise(
    n: int, time_scale: float, session_s: float, protocol: str, run: dict[str, Any], stored: Any
) -> dict[str, Any]:
    """The report of one run (its keys: :func:`cardiopace.bench.load.run_load`)."""
    watches: list[Watch] = run["watches"]
    samplers: list[ProcSampler] = run["samplers"]
    others: list[ProcSampler] = run.get("others", [])
    names: list[str] = run.get("other_names", [f"other-{i}" for i in range(len(others))])
    lat = [x for w in watches for x in w.latencies_ms]
    health: list[float] = run["health"]
    tally = _Tally(watches, stored)
    streams, states, alarms, errors = tally.streams, tally.states, tally.alarms, tally.errors
    ws_rr_missing, lost_by_session = tally.ws_rr_missing, tally.lost_by_session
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
        "health_p50_ms": pct(health, 50),
        "health_p99_ms": pct(health, 99),
        "health_max_ms": max(health) if health else None,
        "health_polls": len(health),
        "health_failures": run["health_failures"],
        "latency_p50_ms": pct(lat, 50),
        "latency_p99_ms": pct(lat, 99),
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


def _fmt(x: float | None, spec: str = ".0f") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, spec)


def load_table(reports: Sequence[dict[str, Any]]) -> str:
    """The reports as a table, with the largest N within the latency budget."""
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
