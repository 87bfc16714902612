"""The TCX export (Garmin Training Center XML v2), which training apps import.

One ``Activity`` (``Sport`` ``Biking`` for cycling, ``Other`` for walking and rowing: the
schema's ``Sport_t`` knows only Running, Biking and Other, and walking is not running), one
``Lap`` per protocol phase that ran (``TotalTimeSeconds`` the time it ran, distance and
calories 0 since neither is measured, ``Intensity`` ``Resting`` for the rest phase and
``Active`` otherwise, ``TriggerMethod`` ``Time``, average and maximum HR), and one
``Trackpoint`` per session second with a stored HR sample: ``Time`` = the session's start +
``t`` (session seconds, ISO 8601 UTC), ``HeartRateBpm`` the 1-Hz HR rounded to an integer
(1-255, the schema's ``positiveByte``), and ``Cadence`` the mean ER_est of that second in
the exercise's unit per minute (ER Hz × 60: pedal revolutions, steps or strokes per
minute), rounded and clipped to the schema's 0-254; no cadence when no ER_est fell in the
second. The second ``k`` holds the samples of ``(k - 1, k]``.

References
----------
Garmin, Training Center Database v2 schema,
http://www.garmin.com/xmlschemas/TrainingCenterDatabasev2.xsd (``tests/data/tcx``).
"""

from __future__ import annotations

import datetime as dt
import math
import xml.etree.ElementTree as ET

import numpy as np

from cardiopace.reports.model import Report, ReportError

__all__ = ["TCX_NS", "report_tcx", "trackpoint_seconds"]

TCX_NS = "http://www.garmin.com/xmlschemas/TrainingCenterDatabase/v2"
"""The TCX v2 namespace."""
_SPORT = {"cycling": "Biking", "walking": "Other", "rowing": "Other"}


def _iso(x: dt.datetime) -> str:
    return x.astimezone(dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.") + f"{x.microsecond // 1000:03d}Z"


def trackpoint_seconds(report: Report) -> dict[int, float]:
    """HR per session second ``k`` (mean of the finite, positive samples in ``(k-1, k]``)."""
    s = report.series
    ok = np.isfinite(s.hr_1hz) & (s.hr_1hz > 0) & np.isfinite(s.hr_1hz_t)
    sums: dict[int, list[float]] = {}
    for t, v in zip(s.hr_1hz_t[ok], s.hr_1hz[ok], strict=True):
        sums.setdefault(math.ceil(float(t)), []).append(float(v))
    return {k: sum(v) / len(v) for k, v in sorted(sums.items())}


def _sub(parent: ET.Element, tag: str, text: str | None = None) -> ET.Element:
    el = ET.SubElement(parent, f"{{{TCX_NS}}}{tag}")
    if text is not None:
        el.text = text
    return el


def _hr_el(parent: ET.Element, tag: str, bpm: float) -> None:
    _sub(_sub(parent, tag), "Value", str(int(min(max(round(bpm), 1), 255))))


def report_tcx(report: Report) -> bytes:
    """The session as a TCX v2 document (see the module docstring).

    Parameters
    ----------
    report : Report

    Returns
    -------
    bytes
        UTF-8 XML.

    Raises
    ------
    ReportError
        The session never started (no start time to put on the trackpoints).
    """
    start = report.started_at
    if start is None:
        raise ReportError(f"session {report.session_id} never started: nothing to export")
    ET.register_namespace("", TCX_NS)
    root = ET.Element(f"{{{TCX_NS}}}TrainingCenterDatabase")
    acts = _sub(root, "Activities")
    act = _sub(acts, "Activity")
    act.set("Sport", _SPORT.get(report.exercise, "Other"))
    _sub(act, "Id", _iso(start))
    hr = trackpoint_seconds(report)
    s = report.series
    er = {int(k): float(v) for k, v in zip(s.er_1hz_t, s.er_1hz, strict=True) if math.isfinite(v)}
    ran = [p for p in report.phases if p.reached]
    if not ran:
        raise ReportError(f"session {report.session_id} has no data: nothing to export")
    for i, p in enumerate(ran):
        last = i == len(ran) - 1
        secs = [k for k in hr if p.start_s <= k < p.end_s or (last and k >= p.end_s)]
        lap = _sub(act, "Lap")
        lap.set("StartTime", _iso(start + dt.timedelta(seconds=p.start_s)))
        _sub(lap, "TotalTimeSeconds", f"{p.run_s:.1f}")
        _sub(lap, "DistanceMeters", "0")
        _sub(lap, "Calories", "0")
        if secs:
            vals = [hr[k] for k in secs]
            _hr_el(lap, "AverageHeartRateBpm", sum(vals) / len(vals))
            _hr_el(lap, "MaximumHeartRateBpm", max(vals))
        _sub(lap, "Intensity", "Resting" if i == 0 and p.target is None else "Active")
        _sub(lap, "TriggerMethod", "Time")
        if secs:
            track = _sub(lap, "Track")
            for k in secs:
                tp = _sub(track, "Trackpoint")
                _sub(tp, "Time", _iso(start + dt.timedelta(seconds=k)))
                _hr_el(tp, "HeartRateBpm", hr[k])
                if k in er:
                    cad = int(min(max(round(er[k] * 60.0), 0), 254))
                    _sub(tp, "Cadence", str(cad))
        _sub(lap, "Notes", f"phase {p.name}")
    _sub(
        act,
        "Notes",
        f"cardiopace session {report.session_id}: {report.exercise}, protocol "
        f"{report.protocol}, controller {report.controller}, state {report.state}",
    )
    body: bytes = ET.tostring(root, encoding="utf-8", xml_declaration=True)
    return body
