"""The VO2 command line: ``simulate --protocol``, ``bench-vo2``, ``bench-personal``,
``identify --session``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from cardiopace.cli import main
from tests.runtime.conftest import run_session


def test_simulate_protocol_goes_to_the_vo2_simulator(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r.json"
    rc = main(
        ["simulate", "--protocol", "vo2-control", "--exercise", "cycling", "--json", str(out)]
    )
    assert rc == 0
    obj = json.loads(out.read_text())
    keys = ("rmse_high", "rmse_low", "rmse_true_high", "rmse_true_low", "ts_s", "thl_s")
    assert set(keys) | {"er_min_hz", "er_max_hz"} <= set(obj)
    assert 0.36 <= obj["er_min_hz"] <= obj["er_max_hz"] <= 1.4  # inside the cycling band
    # without --protocol, simulate is still the HR closed loop
    assert main(["simulate", "--controller", "pi", "--json", "-"]) == 0
    assert "rmse_bpm" in json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_simulate_protocol_bad_exercise_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--protocol", "vo2-sbf", "--exercise", "swimming"])
    assert exc.value.code == 2


@pytest.mark.slow
def test_bench_vo2_and_personal_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench-vo2", "--seeds", "0", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert {(r["exercise"], r["protocol"]) for r in obj["rows"]} == {
        (e, p) for e in ("cycling", "rowing") for p in ("vo2-sbf", "vo2-control")
    }
    assert main(["bench-personal", "--subjects", "1", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["summary"]["n"] == 1 and len(obj["rows"]) == 1
    assert main(["bench-vo2", "--seeds", "x"]) == 2
    assert "--seeds must look like" in capsys.readouterr().err


@pytest.mark.slow
def test_identify_session_stores_the_personal_model(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    phases = [
        {"name": "rest", "duration_s": 120.0, "target_bpm": None},
        {"name": "exercise", "duration_s": 600.0, "target_bpm": 105.0},
    ]
    sim = {"kind": "simulated", "subject": "S1", "exercise": "cycling"}
    run = run_session(tmp_path, sim, phases=phases)
    assert run.final == "finished"
    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(tmp_path / "runtime.db", data / "cardiopace.db")
    assert main(["identify", "--session", "1", "--data-dir", str(data), "--json"]) == 0
    models = json.loads(capsys.readouterr().out)["models"]
    assert [m["kind"] for m in models] == ["hr-arx"]  # no measured VO2: no VO2 model
    assert models[0]["fit"]["static_gain"] > 0 and len(models[0]["params"]["theta"]) == 4
    # a session that does not exist, or a CSV option beside --session: one line, exit 2
    assert main(["identify", "--session", "99", "--data-dir", str(data)]) == 2
    assert "session 99 does not exist" in capsys.readouterr().err
    assert main(["identify", "--session", "1", "--csv", "x.csv", "--data-dir", str(data)]) == 2
    assert main(["identify", "--input", "er"]) == 2
    assert "give --csv, --output (or --session ID)" in capsys.readouterr().err
