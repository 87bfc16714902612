"""Tests of the ``cardiopace`` command line (identify, design, er-estimate, errors)."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.signal import lfilter

from cardiopace.cli import main
from cardiopace.science.arx import ArxModel, simulate

# a clearly second-order model (complex poles 0.75 ± 0.37j), so that order 2 is identifiable
TRUE = ArxModel((-1.5, 0.7), (2.0, 1.0))


def _write_bouts(path: Path, rng: np.random.Generator, with_nan: bool = False) -> None:
    lines = ["bout,er,dhr"]
    for bout in ("a", "b"):
        u = rng.choice([0.8, 1.2], 300)
        # ARX data: white equation error e, A(q) y = B(q) u + e (what AIC assumes)
        e = rng.normal(0, 0.1, u.size)
        y = lfilter([1.0], [1.0, *TRUE.a], e) + simulate(TRUE, u)
        for k, (ui, yi) in enumerate(zip(u, y, strict=True)):
            val = "nan" if with_nan and k == 7 else f"{yi:.6f}"
            lines.append(f"{bout},{ui:.4f},{val}")
    path.write_text("\n".join(lines) + "\n")


def test_identify_json_keys_and_recovery(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "bouts.csv"
    _write_bouts(f, np.random.default_rng(0))
    rc = main(["identify", "--csv", str(f), "--input", "er", "--output", "dhr", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"orders", "best"}
    keys = {"na", "nb", "nk", "aic", "mdl", "a", "b", "fit_r2"}
    assert [set(o) for o in out["orders"]] == [keys] * 5
    assert [o["na"] for o in out["orders"]] == [1, 2, 3, 4, 5]
    best = out["best"]
    # the data came from TRUE (the reference), order 2
    assert best["na"] == 2
    np.testing.assert_allclose(best["a"] + best["b"], TRUE.theta, rtol=0.05, atol=0.02)


def test_identify_text_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "bouts.csv"
    _write_bouts(f, np.random.default_rng(1))
    assert main(["identify", "--csv", str(f), "--input", "er", "--output", "dhr"]) == 0
    text = capsys.readouterr().out
    assert "2 bout(s)" in text and "<- best (AIC)" in text


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--csv", "{missing}", "--input", "er", "--output", "dhr"], "no such file"),
        (["--csv", "{good}", "--input", "cadence", "--output", "dhr"], "missing column(s) cadence"),
        (["--csv", "{nan}", "--input", "er", "--output", "dhr"], "row 8: not finite"),
        (["--csv", "{good}", "--input", "er", "--output", "dhr", "--orders", "0-3"], "--orders"),
        (["--csv", "{good}", "--input", "er", "--output", "dhr", "--orders", "x"], "--orders"),
    ],
)
def test_identify_bad_input_is_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    good, nan = tmp_path / "good.csv", tmp_path / "nan.csv"
    _write_bouts(good, np.random.default_rng(2))
    _write_bouts(nan, np.random.default_rng(2), with_nan=True)
    paths = {"missing": str(tmp_path / "nope.csv"), "good": str(good), "nan": str(nan)}
    argv = [a.format(**paths) for a in argv]
    rc = main(["identify", *argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err
    assert err.count("\n") == 1


def test_design_json(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["design", "--model", "-0.9698,0.1119,9.1032,-1.4981", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    required = {"gamma", "num", "den", "stable", "overshoot_pct", "settling_s", "design_ms"}
    assert required <= set(out)
    # the thesis's specification for the mean model: stable, no overshoot, settling <= 200 s
    assert out["stable"] is True
    assert out["overshoot_pct"] <= 1.0
    assert out["settling_s"] <= 200.0
    assert out["den"][0] == pytest.approx(1.0)


def test_design_bad_model(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["design", "--model", "1,2,3"]) == 2
    assert "four finite numbers" in capsys.readouterr().err


def test_console_script_is_installed() -> None:
    exe = shutil.which("cardiopace", path=str(Path(sys.executable).parent))
    assert exe is not None
    res = subprocess.run([exe, "--help"], capture_output=True, text=True, check=False)
    assert res.returncode == 0
    for cmd in ("identify", "er-estimate", "design", "bench-core"):
        assert cmd in res.stdout


def test_er_estimate_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cardiopace.sim.accelerometer import cadence_constant, synth_rhythmic_acc

    # reference: the generator's true cadence, 0.9 Hz (54 pedal revolutions per minute)
    rec = synth_rhythmic_acc(cadence_constant(0.9, 30.0, 50.0), 50.0, np.random.default_rng(5))
    f = tmp_path / "acc.csv"
    rows = ["time,ax,ay,az"] + [
        f"{i / 50:.2f},{a[0]:.5f},{a[1]:.5f},{a[2]:.5f}" for i, a in enumerate(rec.acc)
    ]
    f.write_text("\n".join(rows) + "\n")
    assert main(["er-estimate", "--csv", str(f), "--exercise", "cycling"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0] == "t,er_hz"
    t, er = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]]).T
    assert np.all(np.diff(t) > 0) and t[-1] <= 30.0
    late = er[t > 10]
    assert np.median(np.abs(late - 0.9)) / 0.9 < 0.01

    assert main(["er-estimate", "--csv", str(f), "--columns", "x,y,z"]) == 2
    assert "missing column(s) x, y, z" in capsys.readouterr().err


def test_identify_repeated_or_empty_bout_labels_are_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "bouts.csv"
    rows = ["bout,er,dhr"] + [f"{b},1.0,{i}" for i, b in enumerate("AAAABBBBAAAA")]
    f.write_text("\n".join(rows) + "\n")
    assert main(["identify", "--csv", str(f), "--input", "er", "--output", "dhr"]) == 2
    assert "bout 'A' appears again" in capsys.readouterr().err
    rows = ["bout,er,dhr"] + [f"{b},1.0,{i}" for i, b in enumerate(["A", "A", "", "A"])]
    f.write_text("\n".join(rows) + "\n")
    assert main(["identify", "--csv", str(f), "--input", "er", "--output", "dhr"]) == 2
    assert "empty bout label" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        (["0.9,1.0", "1.1,2.0", "0.9,3.0"], "regression rows"),  # too few for order 5
        # y non-zero only in the first 5 samples: every regression row's output is 0
        (
            [f"{0.8 + 0.4 * (i % 2)},{i + 1 if i < 5 else 0}" for i in range(40)],
            "nothing to fit",
        ),
    ],
)
def test_identify_unfittable_data_exit_1_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], rows: list[str], message: str
) -> None:
    f = tmp_path / "d.csv"
    f.write_text("\n".join(["er,dhr", *rows]) + "\n")
    rc = main(["identify", "--csv", str(f), "--input", "er", "--output", "dhr", "--json"])
    err = capsys.readouterr().err
    assert rc == 1
    assert message in err and err.count("\n") == 1


def test_er_estimate_bad_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["er-estimate", "--csv", str(tmp_path / "none.csv")]) == 2
    assert "no such file" in capsys.readouterr().err
    f = tmp_path / "nan.csv"
    f.write_text("ax,ay,az\n0,0,9.8\n0,nan,9.8\n")
    assert main(["er-estimate", "--csv", str(f)]) == 2
    assert "column ay, data row 2: not finite" in capsys.readouterr().err


def test_design_failure_is_exit_1_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    # an unstable model (pole at z = 1.2) is refused by the design: exit 1, one line
    assert main(["design", "--model", "-1.2,0.0,9.0,0.0"]) == 1
    err = capsys.readouterr().err
    assert "failed:" in err and err.count("\n") == 1


def test_design_json_keys_are_exactly_the_specified_ones(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["design", "--model", "mean", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"gamma", "num", "den", "stable", "overshoot_pct", "settling_s", "design_ms"}


def test_bench_core_smoke(capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["bench-core", "--er-seconds", "20", "--designs", "2", "--no-accuracy", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["er_data_s"] == 20.0 and out["er_wall_s"] > 0
    assert out["designs"] == 2 and out["design_median_ms"] > 0
    # the worker's start-up (its warm-up synthesis included) and the first design after it
    assert out["design_startup_ms"] >= 0 and out["design_first_ms"] > 0


def test_simulate_json_keys_and_band(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_file = tmp_path / "run.json"
    rc = main(
        [
            "simulate",
            "--subject",
            "S2",
            "--exercise",
            "rowing",
            "--controller",
            "pi",
            "--json",
            str(out_file),
        ]
    )
    assert rc == 0
    assert "RMSE" in capsys.readouterr().out
    out = json.loads(out_file.read_text())
    keys = {
        "rmse_bpm",
        "overshoot_pct",
        "d_er_rms",
        "r_er",
        "er_min_hz",
        "er_max_hz",
        "rejected_designs",
        "postponed_designs",
        "wall_s",
        "series",
    }
    assert set(out) == keys
    # rowing band (docs/thesis.md): 0.27-0.666 Hz
    assert 0.27 <= out["er_min_hz"] <= out["er_max_hz"] <= 0.666
    assert len(out["series"]["er_target"]) == 180


PLANT_MODULE = '''
class FirstOrderSubject:
    """A researcher's own plant: ΔHR' = (K ER - ΔHR) / tau, integrated exactly."""

    def __init__(self):
        self.hr_rest = 65.0
        self.y = 0.0

    @property
    def true_hr(self):
        return self.hr_rest + self.y

    def reset(self, seed=None):
        self.y = 0.0
        return self.hr_rest

    def step(self, er_hz, dt):
        import math
        a = math.exp(-dt / 60.0)
        self.y = a * self.y + (1 - a) * 50.0 * er_hz
        return self.true_hr


def make():
    return FirstOrderSubject()
'''


def test_simulate_with_a_user_plant(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "my_subject.py").write_text(PLANT_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    rc = main(["simulate", "--plant", "my_subject:make", "--controller", "pi", "--json", "-"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    s = out["series"]
    # the user's plant was used: HR_rest 65 bpm, tracked to each target at the end of
    # each 10-minute segment (a first-order plant with gain 50 bpm/Hz is within reach)
    for seg in range(3):
        end = seg * 60 + 59
        assert abs(s["hr_true"][end] - s["hr_target"][end]) < 1.0
    assert main(["simulate", "--plant", "no_such_module_xyz:make"]) == 2
    assert "cannot import module" in capsys.readouterr().err
    # a factory that takes arguments (found by an exploratory review: a TypeError traceback)
    assert main(["simulate", "--plant", "os:system", "--controller", "pi"]) == 2
    err = capsys.readouterr().err
    assert "--plant: os:system() failed (TypeError" in err and err.count("\n") == 1, err


def test_argparse_errors_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["design"])  # --model missing
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "the following arguments are required" in err and err.count("\n") == 1
    # identify takes --csv/--input/--output or --session: checked after parsing
    assert main(["identify", "--input", "er"]) == 2
    err = capsys.readouterr().err
    assert "give --csv, --output (or --session ID)" in err and err.count("\n") == 1


# the cheapest bench: the PI controller on the clean variant, no floor search
_BENCH = ["bench", "--variants", "clean", "--controllers", "pi", "--no-oracle"]


def _bench_json(tmp_path: Path, *more: str) -> Any:
    out = tmp_path / "bench.json"
    assert main([*_BENCH, *more, "--json", str(out)]) == 0
    return json.loads(out.read_text())


def test_bench_json_records_the_rate_limit(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = _bench_json(tmp_path, "--max-step-hz", "0.1")
    assert data["max_step_hz"] == 0.1
    assert len(data["cases"]) == 6  # the six thesis cases, one controller, one variant
    assert "rate limited to 0.1 Hz per tick" in capsys.readouterr().out
    assert main([*_BENCH, "--max-step-hz", "0"]) == 2
    assert "max_step_hz" in capsys.readouterr().err
    # a fall with its own limit, as the service's HR protocols have it
    data = _bench_json(tmp_path, "--max-step-hz", "0.1", "--max-fall-hz", "1.04")
    assert data["max_step_hz"] == 0.1 and data["max_fall_hz"] == 1.04
    assert "a rise of 0.1 and a fall of 1.04 Hz per tick" in capsys.readouterr().out
    assert main([*_BENCH, "--max-fall-hz", "1.04"]) == 2  # without --max-step-hz
    assert "needs max_step_hz" in capsys.readouterr().err
    # the floor search limits a fall like a rise: with the oracle, a fall limit is refused
    with_oracle = ["bench", "--variants", "clean", "--controllers", "pi"]
    assert main([*with_oracle, "--max-step-hz", "0.1", "--max-fall-hz", "1.04"]) == 2
    assert "for the controllers only" in capsys.readouterr().err


def test_bench_json_keeps_the_cohort_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = _bench_json(tmp_path, "--cohort", "1")
    names = sorted({c["controller"] for c in data["cases"]})
    assert names == ["pi"]
    runs = data["cohort"]["runs"]
    assert len(runs) == 3  # one subject per exercise, one controller
    assert {r["exercise"] for r in runs} == {"walking", "cycling", "rowing"}
    assert all(len(r["theta"]) == 4 and len(r["segment_overshoot_pct"]) == 3 for r in runs)
    (summary,) = data["cohort"]["summary"]
    assert summary["overshoot_p95_pct"] >= summary["overshoot_median_pct"] >= 0
    text = capsys.readouterr().out
    assert "overshoot median" in text
    assert main([*_BENCH, "--references", "--reference-horizon", "0"]) == 2
    assert "reference_horizon" in capsys.readouterr().err


def test_bench_cases_and_references(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    more = ["--cases", "S1:walking", "--references", "--reference-horizon", "1"]
    cases = _bench_json(tmp_path, *more)["cases"]
    assert {(c["subject"], c["exercise"]) for c in cases} == {("S1", "walking")}
    assert sorted(c["controller"] for c in cases) == ["oracle-rh", "oracle-rh-causal", "pi"]
    assert "oracle-rh-causal" in capsys.readouterr().out
    assert main([*_BENCH, "--cases", "S1:jogging"]) == 2
    assert "S1:walking" in capsys.readouterr().err  # the message names the known cases


def test_bench_references_with_a_fixed_first_er(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the references cue the given ER first: the row of the same controller run directly
    # (KnownPlantRecedingController(first_er=...)) has the same RMSE
    from cardiopace.sim.loop import run_closed_loop
    from cardiopace.sim.receding import KnownPlantRecedingController
    from cardiopace.sim.subjects import switch_model

    more = ["--cases", "S2:rowing", "--references", "--reference-horizon", "2"]
    cases = _bench_json(tmp_path, *more, "--reference-first-er", "0.5")["cases"]
    rows = {c["controller"]: c for c in cases}
    assert sorted(rows) == ["oracle-rh-causal-first-0.5", "oracle-rh-first-0.5", "pi"]
    direct = run_closed_loop(
        switch_model("S2", "rowing"),
        KnownPlantRecedingController(switch_model("S2", "rowing"), horizon=2, first_er=0.5),
        band=(0.27, 0.666),
    )
    assert direct.er_target[0] == 0.5
    assert rows["oracle-rh-first-0.5"]["rmse_bpm"] == pytest.approx(direct.rmse_bpm, rel=1e-12)
    # outside the rowing band, or without --references: refused with the reason
    assert main([*_BENCH, *more, "--reference-first-er", "0.7"]) == 2
    assert "inside the band [0.27, 0.666] Hz of S2 rowing" in capsys.readouterr().err
    assert main([*_BENCH, "--reference-first-er", "0.5"]) == 2
    assert "needs references" in capsys.readouterr().err


def _can_sign_in(data_dir: Path, email: str, password: str) -> bool:
    from cardiopace.api.accounts import authenticate
    from cardiopace.cli.serve import make_settings
    from cardiopace.store.db import make_engine, make_sessionmaker

    engine = make_engine(make_settings(data_dir=str(data_dir)).database_url)
    try:
        with make_sessionmaker(engine)() as db:
            return authenticate(db, email, password) is not None
    finally:
        engine.dispose()


def test_create_clinician_reads_a_password_that_starts_with_a_dash_from_stdin(
    tmp_path: Path,
) -> None:
    # a random password (secrets.token_urlsafe) starts with "-" once in 64: after
    # --password argparse took it for an option, and the load bench failed on it
    password = "-Xq3_long-enough-password"
    cmd = [sys.executable, "-m", "cardiopace.cli", "create-clinician", "--email", "a@b.org"]
    res = subprocess.run(
        [*cmd, "--password-stdin", "--data-dir", str(tmp_path)],
        input=password + "\n",
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    assert _can_sign_in(tmp_path, "a@b.org", password)
    assert not _can_sign_in(tmp_path, "a@b.org", password + "\n")
    # the same on the command line, as --password=...
    res = subprocess.run(
        [*cmd[:-1], "c@d.org", f"--password={password}", "--data-dir", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    assert _can_sign_in(tmp_path, "c@d.org", password)


def test_create_clinician_without_a_password_is_a_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    base = ["create-clinician", "--email", "a@b.org", "--data-dir", str(tmp_path)]
    monkeypatch.setattr(sys, "stdin", io.StringIO(""))  # not a terminal, and empty
    assert main(base) == 2
    assert "give --password, or --password-stdin" in capsys.readouterr().err
    assert main([*base, "--password-stdin"]) == 2
    assert "standard input is empty" in capsys.readouterr().err
    assert main([*base, "--password", "0123456789", "--password-stdin"]) == 2
    assert "not both" in capsys.readouterr().err
    assert not (tmp_path / "cardiopace.db").exists() or not _can_sign_in(
        tmp_path, "a@b.org", "0123456789"
    )


def test_commands_on_a_services_data_refuse_a_data_directory_without_a_database(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # found by an exploratory review: a mistyped --data-dir got a new, empty database,
    # and the command then said the session did not exist
    typo = tmp_path / "no-such-data"
    out = tmp_path / "x.tcx"
    assert main(["report", "3", "--format", "tcx", "--out", str(out), "--data-dir", str(typo)]) == 2
    err = capsys.readouterr().err
    assert "no database at" in err and "data directory" in err and err.count("\n") == 1, err
    assert main(["identify", "--session", "3", "--data-dir", str(typo)]) == 2
    assert "no database at" in capsys.readouterr().err
    assert not typo.exists() and not out.exists()


def test_a_new_sqlite_database_is_readable_by_its_owner_only(tmp_path: Path) -> None:
    from cardiopace.store.db import make_engine, upgrade_to_head

    url = f"sqlite:///{tmp_path / 'fresh' / 'cardiopace.db'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    with engine.connect() as conn:  # a write opens the WAL file
        conn.exec_driver_sql("CREATE TABLE t (x INTEGER)")
        conn.commit()
        files = sorted((tmp_path / "fresh").iterdir())
        assert {f.name for f in files} >= {"cardiopace.db", "cardiopace.db-wal"}
        for f in files:
            assert f.stat().st_mode & 0o777 == 0o600, (f.name, oct(f.stat().st_mode))
    engine.dispose()
