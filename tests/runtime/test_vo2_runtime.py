"""The VO2 and PRBS protocols in the session runtime: a real SQLite file, the real
simulator, the real runner (in-process, time_scale 50).

Independent references: the protocol's phase table (targets, PRBS bits and levels), the
exercise's band, the thesis's SBF rule (``cues.sbf_cue`` re-derived here from the ±5 %
thresholds) and, for VO2_est, the Hammerstein preset run offline on the logged inputs.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cardiopace.science.physiology import hr_max, vo2_max, vo2_rest
from cardiopace.science.presets import exercise_spec
from cardiopace.science.vo2_control import Vo2ModelController
from cardiopace.science.vo2_presets import vo2_preset
from tests.runtime.conftest import Run, run_session

pytestmark = pytest.mark.slow

SIM = {"kind": "simulated", "subject": "S1", "exercise": "cycling"}
SUBJECT = {"age": 40, "sex": "male", "mass_kg": 75.0, "height_cm": 178.0}
VO2_PHASES = [
    {"name": "rest", "duration_s": 120.0},
    {"name": "high", "duration_s": 400.0, "target_vo2": 20.0},
    {"name": "low", "duration_s": 400.0, "target_vo2": 10.0},
]


def _exercising(log: list[dict[str, object]]) -> list[dict[str, object]]:
    return [r for r in log if r["phase"] != "rest" and r["cue"] is not None]


def _check_vo2_replay(run: Run, min_complete: float = 0.75) -> None:
    """Every exercise row's VO2_est, missed ticks' rows included, is the Hammerstein
    preset run offline on the logged inputs (the independent reference). At least
    ``min_complete`` of the rows have both HR and RespR, so that the replay runs the
    model's dynamics rather than held inputs (a loaded machine at time_scale 50 leaves a
    tick without a mean now and then: a CI worker beside the browser tests had 71 of 81)."""
    hr_rest = run.snapshot["hr_rest"]
    resp_rest = run.snapshot["resp_rest"]
    assert hr_rest is not None
    if resp_rest is None:
        # on a loaded machine the belt's first rates may come after the rest: the
        # estimator then takes 12 breaths/min, and says so
        assert "resp_rest_unknown" in run.alarm_kinds()
        resp_rest = 12.0
    hmax = hr_max(40)
    v_rest = vo2_rest("male", 40, 75.0, 178.0)
    v_max = vo2_max(40, hr_rest)
    ctl = [r for r in run.log if r["phase"] != "rest"]
    # a tick without one of the inputs holds its last value (the rest's at first), as
    # science/vo2.py's estimator documents; a loaded machine may drop a tick's HR or RespR
    last = {"er_est": 0.0, "resp_rate": resp_rest, "hr": hr_rest}
    rows_u = []
    for r in ctl:
        for key in last:
            if r[key] is not None:
                last[key] = r[key]
        rows_u.append(
            [last["er_est"], last["resp_rate"] - resp_rest, (last["hr"] - hr_rest) / hmax]
        )
    u = np.array(rows_u, dtype=float)
    complete = sum(r["hr"] is not None and r["resp_rate"] is not None for r in ctl)
    assert complete >= min_complete * len(ctl), (complete, len(ctl))
    d_pct = vo2_preset("cycling").simulate(u, initial=np.zeros(3))
    # floored at VO2rest (runtime/session/vo2.py docstring)
    expected = np.maximum(v_rest + v_max * d_pct, v_rest)
    np.testing.assert_allclose([r["vo2_est"] for r in ctl], expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("protocol", ["vo2-sbf", "vo2-control"])
def test_vo2_protocols_log_vo2_and_cue_inside_the_band(tmp_path: Path, protocol: str) -> None:
    run = run_session(
        tmp_path, SIM, phases=VO2_PHASES, protocol=protocol, subject=SUBJECT, time_scale=50
    )
    assert run.final == "finished"
    lo, hi = exercise_spec("cycling").band
    rows = _exercising(run.log)
    # ticks the runtime could not start in time (a loaded machine at time_scale 50) are
    # logged as missed, with no cue, and not replayed (a CI worker beside the browser
    # tests missed 11 of 92). Their timing is tests/runtime/test_tick_safety.py's
    # subject; here most of the 80 exercise ticks must run, for the checks to bite
    missed = [r for r in run.log if r["reason"] == "tick_missed" and r["phase"] != "rest"]
    assert len(rows) + len(missed) == 80 and len(rows) >= 60, (len(rows), len(missed))
    # the rest logs no VO2 (HR_rest is not known yet); every tick after it does
    assert all(r["vo2_est"] is None for r in run.log if r["phase"] == "rest")
    assert all(r["vo2_est"] is not None and math.isfinite(r["vo2_est"]) for r in rows)
    for r in rows:
        assert lo - 1e-9 <= r["er_target"] <= hi + 1e-9
        # the tick at t logs the period (t - 10, t]: its target is that period's phase
        t_prof = r["t"] - 120.0
        # (the first control tick logs the rest's last period: no target)
        expected = None if t_prof - 10 < 0 else 20.0 if t_prof - 10 < 400 else 10.0
        assert r["vo2_target"] == expected, r
        assert r["hr_target"] is None
    _check_vo2_replay(run)
    if protocol == "vo2-sbf":
        # the thesis's rule: speed up below 95 % of the target, slow down above 105 %;
        # the cue of tick t follows the VO2_est of that tick. The rate limit (0.1 Hz per
        # tick) may soften a command to MAINTAIN, never turn it into its opposite.
        opposite = 0
        for r in rows:
            if r["reason"] != "control":
                continue
            v, target = r["vo2_est"], 20.0 if r["t"] - 120.0 < 400 else 10.0
            rule = (
                "speed_up"
                if v < 0.95 * target
                else "slow_down"
                if v > 1.05 * target
                else "maintain"
            )
            pair = {rule, r["cue"]}
            opposite += pair == {"speed_up", "slow_down"}
        assert opposite == 0


def test_the_vo2_controller_goes_on_from_the_cue_the_rules_gave(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A clinician's HR ceiling of 90 bpm (50 % of HRmax at 40, the lowest allowed) under
    a VO2 target of 20 ml/min/kg: the ceiling rule lowers the cue while the controller
    asks for more. The runtime tells the controller the cue given (``applied``), so each
    of its answers is within its rate limit (0.1 Hz) of the cue before; untold, it went
    on from its own last answer, up at the band's top."""
    answers: list[tuple[float, float]] = []  # (profile time, ER_T asked)
    update = Vo2ModelController.update

    def recorded(self: Vo2ModelController, *args: Any, **kwargs: Any) -> float:
        u = update(self, *args, **kwargs)
        answers.append((float(args[2]), u))
        return u

    monkeypatch.setattr(Vo2ModelController, "update", recorded)
    phases = [
        {"name": "rest", "duration_s": 120.0},
        {"name": "high", "duration_s": 600.0, "target_vo2": 20.0},
    ]
    run = run_session(
        tmp_path,
        SIM,
        phases=phases,
        protocol="vo2-control",
        subject=SUBJECT,
        hr_ceiling_bpm=90.0,
    )
    assert run.final == "finished"
    assert "hr_ceiling" in run.alarm_kinds()
    cued = [r for r in run.log if r["er_target"] is not None and r["phase"] != "rest"]
    lowered = [r for r in cued if r["reason"] != "control"]
    assert len(lowered) >= 3, [(r["t"], r["reason"]) for r in cued]
    checked = 0
    for t_prof, u in answers:
        before = [r for r in cued if r["t"] < t_prof + 120.0 - 1e-9]
        if not before:
            continue
        assert abs(u - before[-1]["er_target"]) <= 0.1 + 1e-9, (t_prof, u, before[-1])
        checked += 1
    assert checked >= 30


def test_missed_first_exercise_ticks_still_log_vo2(tmp_path: Path) -> None:
    """The event loop held up across the rest's end (0.8 s of wall time, 40 session
    seconds): the first exercise tick is missed, and the rest closes at the first of
    them, so their rows have VO2_est like every exercise row (a CI run logged None)."""
    import time

    async def during(runner: object) -> None:
        # (up to 27 session s late, 0.54 wall s, it still comes before the tick of 120 s,
        # due at 127 s)
        await runner.clock.sleep_until(100.0)  # type: ignore[attr-defined]
        time.sleep(0.8)  # to t = 140 s: the ticks of 100 to 120 s are missed

    phases = [
        {"name": "rest", "duration_s": 120.0},
        {"name": "high", "duration_s": 240.0, "target_vo2": 20.0},
    ]
    run = run_session(
        tmp_path, SIM, phases=phases, protocol="vo2-sbf", subject=SUBJECT, during=during
    )
    assert run.final == "finished"
    exercise = [r for r in run.log if r["phase"] != "rest"]
    first = exercise[0]
    assert first["t"] == 120.0 and first["reason"] == "tick_missed", first
    assert all(r["vo2_est"] is not None and math.isfinite(r["vo2_est"]) for r in exercise), [
        (r["t"], r["reason"], r["vo2_est"]) for r in exercise
    ]
    # the stall's records come late and are left out of the 10-s means until the simulator
    # has caught up: a few ticks, more on a loaded machine, have no HR
    _check_vo2_replay(run, min_complete=0.5)


def test_walking_has_no_vo2_preset_so_no_vo2_estimate(tmp_path: Path) -> None:
    phases = [
        {"name": "rest", "duration_s": 60.0, "target_bpm": None},
        {"name": "exercise", "duration_s": 120.0, "target_bpm": 100.0},
    ]
    sim = {**SIM, "exercise": "walking"}
    run = run_session(tmp_path, sim, exercise="walking", phases=phases, subject=SUBJECT)
    assert run.final == "finished"
    assert all(r["vo2_est"] is None for r in run.log)


def test_hr_protocol_logs_vo2_beside_hr(tmp_path: Path) -> None:
    phases = [
        {"name": "rest", "duration_s": 60.0, "target_bpm": None},
        {"name": "exercise", "duration_s": 200.0, "target_bpm": 105.0},
    ]
    run = run_session(tmp_path, SIM, phases=phases, subject=SUBJECT)
    rows = _exercising(run.log)
    assert rows and all(r["vo2_est"] is not None for r in rows)
    assert all(r["vo2_target"] is None and r["hr_target"] == 105.0 for r in rows[1:])


def test_prbs_cues_the_bits_levels_open_loop(tmp_path: Path) -> None:
    bits = [1, 0, 0, 1, 1, 0]
    low, high = 48 / 60, 60 / 60
    phases = [{"name": "rest", "duration_s": 60.0}] + [
        {"name": f"bit {i + 1}", "duration_s": 40.0, "er_hz": high if b else low, "bit": b}
        for i, b in enumerate(bits)
    ]
    run = run_session(tmp_path, SIM, phases=phases, protocol="prbs", subject=SUBJECT)
    assert run.final == "finished"
    rows = _exercising(run.log)
    # a tick the runtime could not start in time (a loaded machine at time_scale 50) is
    # logged as missed, with no cue, and not replayed (a CI worker beside the browser
    # tests missed 7 of 24); the checks below skip the bits a missed tick delayed, and
    # need at least one bit of each level whole
    missed = [r for r in run.log if r["reason"] == "tick_missed" and r["phase"] != "rest"]
    assert len(rows) + len(missed) == 6 * 4 and len(rows) >= 12, (len(rows), len(missed))
    bits_missed = {int((r["t"] - 60.0) // 40) for r in missed}  # the bit its cue was for
    for r in rows:
        k = int((r["t"] - 60.0 - 10.0) // 40)  # the bit of the period (t - 10, t]
        assert r["prbs_bit"] == (bits[k] if k >= 0 else None), r
    # the cue of tick t is for the next period: ER_T moves to the next bit's level at
    # most 0.1 Hz per tick (the supervisor's rate limit), then holds it exactly
    for r in rows:
        k_next = int((r["t"] - 60.0) // 40)
        if k_next >= len(bits) or k_next in bits_missed:
            continue  # (a missed tick delays the level: a CI run missed the first, t = 60 s)
        level = high if bits[k_next] else low
        held = abs(r["er_target"] - level) < 1e-9
        one_step = abs(r["er_target"] - level) <= 0.2 + 1e-9
        assert held or one_step
    settled = [
        r
        for r in rows
        if (r["t"] - 60.0) % 40 >= 20
        and r["t"] - 60 < 240
        and int((r["t"] - 60) // 40) not in bits_missed  # a missed tick delays the level
    ]
    assert {bits[int((r["t"] - 60) // 40)] for r in settled} == {0, 1}, settled
    assert all(
        abs(r["er_target"] - (high if bits[int((r["t"] - 60) // 40)] else low)) < 1e-9
        for r in settled
    )
    cue_bits = [c.get("prbs_bit") for c in run.cues if c.get("cue") not in ("rest", None)]
    assert {0, 1} <= set(cue_bits)
    assert all(r["vo2_target"] is None and r["hr_target"] is None for r in rows)


def test_a_vo2_controller_that_cannot_start_leaves_a_safe_session_and_an_alarm(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import cardiopace.runtime.session.modes as session_mod

    class _Broken(session_mod.SbfController):  # type: ignore[misc,name-defined]
        def reset(self, context: object) -> None:
            raise RuntimeError("injected: the VO2 controller's reset failed")

    monkeypatch.setattr(session_mod, "SbfController", _Broken)
    phases = [{"name": "rest", "duration_s": 60.0}, *VO2_PHASES[1:2]]
    phases[1] = {**phases[1], "duration_s": 120.0}
    run = run_session(
        tmp_path, SIM, phases=phases, protocol="vo2-sbf", subject=SUBJECT, time_scale=50
    )
    # the session ran to its end, and the clinician was told, at high priority
    assert run.final == "finished"
    alarms = [a for a in run.alarms if a["kind"] == "vo2_unavailable"]
    assert alarms and alarms[0]["priority"] == "high"
    assert "could not start" in alarms[0]["message"]
    # the exercise was cued at the band's midpoint (or held by the rules), never beyond it
    lo, hi = exercise_spec("cycling").band
    rows = _exercising(run.log)
    assert rows
    assert all(r["er_target"] <= 0.5 * (lo + hi) + 1e-9 for r in rows)
