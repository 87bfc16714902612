"""Tests of ``cardiopace simulate`` (cardiopace.bench.simulate)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cardiopace.bench.simulate import main

KEYS = {
    "rmse_high",
    "rmse_low",
    "rmse_true_high",
    "rmse_true_low",
    "ts_s",
    "thl_s",
    "er_min_hz",
    "er_max_hz",
}


def test_json_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r.json"
    assert (
        main(["--protocol", "vo2-sbf", "--exercise", "cycling", "--seed", "2", "--json", str(out)])
        == 0
    )
    data = json.loads(out.read_text())
    assert set(data) >= KEYS
    assert 0.36 <= data["er_min_hz"] <= data["er_max_hz"] <= 1.4
    assert "RMSE1" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv",
    [
        ["--protocol", "nope", "--exercise", "cycling"],
        ["--protocol", "vo2-sbf", "--exercise", "walking"],
        ["--protocol", "vo2-sbf", "--exercise", "rowing", "--seed", "-1"],
    ],
)
def test_bad_arguments_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]


@pytest.mark.slow
def test_subprocess(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "cardiopace.bench.simulate",
            "--protocol",
            "vo2-control",
            "--exercise",
            "rowing",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert set(json.loads(out.read_text())) >= KEYS
