"""``GET /api/config``: the rules the pages show, from the science core, and only there."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from fastapi.testclient import TestClient

from cardiopace.science.presets import Exercise, exercise_spec
from cardiopace.science.safety import CEILING_FRACTION, CEILING_GUARD_RAILS, SafetyConfig
from tests.api.conftest import Account

FRONTEND = Path(__file__).resolve().parents[2] / "frontend" / "js"
CLINICIAN_SCRIPTS = ("api.js", "index.js", "new-session.js", "session.js", "subjects.js")


def test_the_config_is_the_science_cores(client: TestClient, clinician_a: Account) -> None:
    got = client.get("/api/config", headers=clinician_a.headers)
    assert got.status_code == 200, got.text
    body = got.json()
    defaults = {f.name: f.default for f in dataclasses.fields(SafetyConfig)}
    assert body == {
        "exercises": {e.value: {"band_hz": list(exercise_spec(e).band)} for e in Exercise},
        "max_step_hz": defaults["max_step_hz"],
        "cue_ttl_s": defaults["cue_ttl_s"],
        "hr_ceiling_fraction": CEILING_FRACTION,
        "hr_ceiling_range": list(CEILING_GUARD_RAILS),
    }
    # the values the thesis and the rules give (docs/thesis.md, "ER bandwidth"; the rules)
    assert body["exercises"]["rowing"]["band_hz"] == [0.27, 0.666]
    assert (body["max_step_hz"], body["cue_ttl_s"]) == (0.1, 15.0)


def test_the_config_needs_a_clinician(client: TestClient) -> None:
    assert client.get("/api/config").status_code == 401


def test_the_pages_keep_no_copy_of_the_rules() -> None:
    """The bands, the cue's lifetime and the ceiling's fractions are read from the service;
    no script of the clinician's pages writes them. (They had their own bands and a 15-s
    cue lifetime, which a change in the science core would have left behind.) The cue
    screen takes each cue's lifetime from the cue itself."""
    numbers = [
        *(str(x) for e in Exercise for x in exercise_spec(e).band),
        str(CEILING_FRACTION),
        str(CEILING_GUARD_RAILS[1]),
    ]
    found = []
    for name in CLINICIAN_SCRIPTS:
        text = (FRONTEND / name).read_text()
        for n in numbers:
            # a number alone, not a digit run inside a longer one
            for m in re.finditer(rf"(?<![\d.]){re.escape(n)}(?![\d])", text):
                found.append(f"{name}:{text[: m.start()].count(chr(10)) + 1}: {n}")
        found += [f"{name}: a cue lifetime" for _ in re.finditer(r"TTL_S\s*=\s*\d", text)]
    assert found == []
