"""The ``cardiopace`` command.

Subcommands print JSON with ``--json`` and readable text otherwise. Bad input (a missing
file or column, NaN in data, orders out of range) ends with a one-line error on stderr
and exit status 2; an internal failure of a computation (a design that fails) exits 1.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
from numpy.typing import NDArray

from cardiopace import __version__
from cardiopace.science._checks import finite_or_none
from cardiopace.science.controller_names import CONTROLLER_NAMES
from cardiopace.science.errors import InvalidInputError, ScienceError

__all__ = ["main"]


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


# ---------------------------------------------------------------- helpers


def _header(path: str) -> list[str]:
    """The header row of a CSV file (stripped names)."""
    return list(_read_columns(path, [], header_only=True))


def _read_columns(
    path: str, columns: Sequence[str], *, header_only: bool = False
) -> dict[str, list[str]]:
    """Read the named columns of a CSV file with a header row, as strings.

    With ``header_only`` the keys are every column of the header and no row is read.
    """
    p = Path(path)
    if not p.is_file():
        raise CliError(f"{path}: no such file")
    try:
        with p.open(newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            header = [h.strip() for h in (reader.fieldnames or [])]
            reader.fieldnames = header
            if header_only:
                return {h: [] for h in header}
            missing = [c for c in columns if c not in header]
            if missing:
                raise CliError(
                    f"{path}: missing column(s) {', '.join(missing)}; "
                    f"the header has {', '.join(header) or 'nothing'}"
                )
            out: dict[str, list[str]] = {c: [] for c in columns}
            for row in reader:
                for c in columns:
                    out[c].append((row.get(c) or "").strip())
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise CliError(f"{path}: cannot read CSV ({exc})") from exc
    return out


def _floats(values: list[str], column: str, path: str) -> NDArray[np.float64]:
    out = np.empty(len(values))
    for i, v in enumerate(values):
        try:
            x = float(v)
        except ValueError:
            raise CliError(
                f"{path}: column {column}, data row {i + 1}: not a number: {v!r}"
            ) from None
        if not math.isfinite(x):
            raise CliError(f"{path}: column {column}, data row {i + 1}: not finite: {v!r}")
        out[i] = x
    return out


def _parse_orders(text: str) -> list[int]:
    try:
        if "-" in text:
            lo_s, hi_s = text.split("-", 1)
            lo, hi = int(lo_s), int(hi_s)
            orders = list(range(lo, hi + 1))
        else:
            orders = [int(x) for x in text.split(",")]
    except ValueError:
        raise CliError(f"--orders must look like 1-5 or 1,2,3, got {text!r}") from None
    if not orders or min(orders) < 1 or max(orders) > 20:
        raise CliError(f"--orders must name orders between 1 and 20, got {text!r}")
    return orders


def _json_safe(obj: Any) -> Any:
    """Replace NaN and infinities (not JSON) by None, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    return obj


def _emit(obj: dict[str, Any], as_json: bool, text: str) -> None:
    if as_json:
        print(json.dumps(_json_safe(obj), indent=2, allow_nan=False))
    else:
        print(text)


# ---------------------------------------------------------------- identify


def _split_bouts(
    labels: list[str], y: NDArray[np.float64], u: NDArray[np.float64], path: str
) -> tuple[list[NDArray[np.float64]], list[NDArray[np.float64]]]:
    """Split rows into bouts at each change of the ``bout`` label.

    A bout is one contiguous run of rows: a label that comes back after another bout, or an
    empty label, is an error (a regression row must never straddle two experiments).
    """
    seen: set[str] = set()
    starts: list[int] = []
    for i, lab in enumerate(labels):
        if lab == "":
            raise CliError(f"{path}: column bout, data row {i + 1}: empty bout label")
        if i == 0 or lab != labels[i - 1]:
            if lab in seen:
                raise CliError(
                    f"{path}: column bout, data row {i + 1}: bout {lab!r} appears again after "
                    "another bout; each bout must be one contiguous block of rows"
                )
            seen.add(lab)
            starts.append(i)
    edges = [*starts, len(labels)]
    ys = [y[a:b] for a, b in itertools.pairwise(edges)]
    us = [u[a:b] for a, b in itertools.pairwise(edges)]
    return ys, us


def _cmd_identify_session(args: argparse.Namespace) -> int:
    from cardiopace.serve import identify_session_command

    if args.csv or args.input or args.output:
        raise CliError("--session reads the service's database: leave out --csv/--input/--output")
    try:
        models = identify_session_command(args.session, args.data_dir)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    lines = [f"session {args.session}: {len(models)} personal model(s) stored"]
    for pm in models:
        fit = ", ".join(f"{k} {v}" for k, v in (pm["fit"] or {}).items())
        lines.append(
            f"  #{pm['id']} {pm['kind']} ({pm['exercise']}), subject {pm['subject_id']}: {fit}"
        )
    _emit({"models": models}, args.json, "\n".join(lines))
    return 0


def _cmd_identify(args: argparse.Namespace) -> int:
    from cardiopace.science.arx import fit_orders

    if args.session is not None:
        return _cmd_identify_session(args)
    missing = [
        o
        for o, v in (("--csv", args.csv), ("--input", args.input), ("--output", args.output))
        if not v
    ]
    if missing:
        raise CliError(f"give {', '.join(missing)} (or --session ID)")
    cols = [args.input, args.output]
    has_bout = "bout" in _header(args.csv)
    data = _read_columns(args.csv, [*cols, "bout"] if has_bout else cols)
    u = _floats(data[args.input], args.input, args.csv)
    y = _floats(data[args.output], args.output, args.csv)
    if u.size == 0:
        raise CliError(f"{args.csv}: no data rows")
    orders = _parse_orders(args.orders)
    if args.nk < 0:
        raise CliError(f"--nk must be >= 0, got {args.nk}")
    if not (args.ts > 0 and math.isfinite(args.ts)):
        raise CliError(f"--ts must be > 0 s, got {args.ts}")
    if has_bout:
        ys, us = _split_bouts(data["bout"], y, u, args.csv)
    else:
        ys, us = [y], [u]
    fits = fit_orders(ys, us, orders=orders, nk=args.nk, ts=args.ts)

    def row(f: Any) -> dict[str, Any]:
        return {
            "na": f.model.na,
            "nb": f.model.nb,
            "nk": f.model.nk,
            "aic": f.aic,
            "mdl": f.mdl,
            "a": list(f.model.a),
            "b": list(f.model.b),
            "fit_r2": f.r2,
        }

    rows = [row(f) for f in fits]
    best = min(range(len(fits)), key=lambda i: fits[i].aic)
    obj = {"orders": rows, "best": rows[best]}
    lines = [
        f"{len(ys)} bout(s), {fits[0].n} regression rows",
        "  na nb nk       AIC       MDL     R2",
    ]
    for r in rows:
        mark = " <- best (AIC)" if r is rows[best] else ""
        lines.append(
            f"  {r['na']:2d} {r['nb']:2d} {r['nk']:2d} {r['aic']:9.2f} {r['mdl']:9.2f} "
            f"{r['fit_r2']:6.4f}{mark}"
        )
    b = rows[best]
    lines.append("best: a = " + ", ".join(f"{v:.4f}" for v in b["a"]))
    lines.append("      b = " + ", ".join(f"{v:.4f}" for v in b["b"]))
    _emit(obj, args.json, "\n".join(lines))
    return 0


# ---------------------------------------------------------------- er-estimate


def _cmd_er_estimate(args: argparse.Namespace) -> int:
    from cardiopace.science.exercise_rate import estimate_er
    from cardiopace.science.presets import exercise_spec

    cols = [c.strip() for c in args.columns.split(",")]
    if len(cols) != 3:
        raise CliError(f"--columns must name 3 columns (x,y,z), got {args.columns!r}")
    if not (args.fs > 0 and math.isfinite(args.fs)):
        raise CliError(f"--fs must be > 0 Hz, got {args.fs}")
    band = exercise_spec(args.exercise).band
    data = _read_columns(args.csv, cols)
    acc = np.column_stack([_floats(data[c], c, args.csv) for c in cols])
    if acc.shape[0] == 0:
        raise CliError(f"{args.csv}: no data rows")
    t, er = estimate_er(acc, args.fs, band)
    out = sys.stdout
    out.write("t,er_hz\n")
    for ti, ei in zip(t.tolist(), er.tolist(), strict=True):
        out.write(f"{ti:.3f},{ei:.5f}\n")
    return 0


# ---------------------------------------------------------------- design


def _parse_model(text: str) -> tuple[float, float, float, float]:
    if text.strip().lower() == "mean":
        from cardiopace.science.presets import MEAN_MODEL

        return MEAN_MODEL
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        raise CliError(f"--model must be a1,a2,b1,b2 (or 'mean'), got {text!r}") from None
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
        raise CliError(f"--model must be four finite numbers a1,a2,b1,b2, got {text!r}")
    return vals[0], vals[1], vals[2], vals[3]


def _cmd_design(args: argparse.Namespace) -> int:
    from cardiopace.runtime.design_worker import WORKER_EXECUTOR, start_worker
    from cardiopace.science.hinf import design_hinf

    theta = _parse_model(args.model)
    if not (args.ts > 0 and math.isfinite(args.ts)):
        raise CliError(f"--ts must be > 0 s, got {args.ts}")
    if not (args.deadline > 0 and math.isfinite(args.deadline)):
        raise CliError(f"--deadline must be > 0 s, got {args.deadline}")
    t_start = time.perf_counter()
    start_worker()  # the deadline-bound worker process; its start-up is reported apart
    startup_ms = (time.perf_counter() - t_start) * 1000.0
    t0 = time.perf_counter()
    d = design_hinf(theta, ts=args.ts, deadline_s=args.deadline, executor=WORKER_EXECUTOR)
    ms = (time.perf_counter() - t0) * 1000.0
    c = d.checks
    obj = {
        "gamma": d.gamma,
        "num": [float(x) for x in d.num],
        "den": [float(x) for x in d.den],
        "stable": bool(c.stable),
        "overshoot_pct": c.overshoot_pct,
        "settling_s": finite_or_none(c.settling_s),
        "design_ms": ms,
    }
    text = "\n".join(
        [
            f"model a1,a2,b1,b2 = {', '.join(f'{v:g}' for v in theta)}  (Ts = {args.ts:g} s)",
            f"gamma = {d.gamma:.4f}   design {ms:.1f} ms (worker start-up {startup_ms:.0f} ms)",
            "K(z) num = " + ", ".join(f"{x:.6g}" for x in d.num),
            "     den = " + ", ".join(f"{x:.6g}" for x in d.den),
            f"closed loop: stable={c.stable}  overshoot={c.overshoot_pct:.2f} %  "
            f"settling(2 %)={c.settling_s:.0f} s  e_ss={c.steady_state_error:.2e}",
            f"margins: gain {c.gain_margin_db:.1f} dB, phase {c.phase_margin_deg:.1f} deg",
        ]
    )
    _emit(obj, args.json, text)
    return 0


# ---------------------------------------------------------------- bench-core


def _cmd_bench_core(args: argparse.Namespace) -> int:
    from cardiopace.sim.bench_core import run_bench_core

    res = run_bench_core(
        er_seconds=args.er_seconds,
        designs=args.designs,
        seed=args.seed,
        accuracy=not args.no_accuracy,
    )
    lines = []
    for acc in res.get("er_accuracy", []):
        lines.append(
            f"ER accuracy at {acc['snr_db']:.0f} dB ({acc['runs']:.0f} runs, "
            f"{acc['steps']:.0f} steps): median error {acc['median_err_pct']:.2f} %, "
            f"95th percentile {acc['p95_err_pct']:.2f} %, octave errors "
            f"{acc['octave_err_pct']:.2f} %; locked (±{acc['lock_tol_pct']:.0f} %) "
            "within 5 s: start "
            f"{acc['start_locked_within_5s_pct']:.0f} %, 20 % steps "
            f"{acc['step_locked_within_5s_pct']:.0f} % (median {acc['step_lock_median_s']:.1f} s)"
        )
    cmp = res.get("thesis_controller")
    if cmp:
        lines.append(
            f"vs thesis Eq18 on the mean model: |K| ratio ours/thesis {cmp['k_ratio_1e-3']:.2f} "
            f"at 1e-3 rad/s, {cmp['k_ratio_1e-1']:.2f} at 0.1 rad/s; overshoot "
            f"{cmp['ours_overshoot_pct']:.2f} % vs {cmp['thesis_overshoot_pct']:.2f} %, settling "
            f"{cmp['ours_settling_s']:.0f} s vs {cmp['thesis_settling_s']:.0f} s, e_ss "
            f"{cmp['ours_e_ss']:.1e} vs {cmp['thesis_e_ss']:.1e}; closed-loop step RMS "
            f"difference {cmp['step_rms_diff']:.3f}"
        )
    text = "\n".join(
        [
            *lines,
            f"ER estimator: {res['er_data_s']:.0f} s of 50 Hz 3-axis data in "
            f"{res['er_wall_s']:.2f} s  ({res['er_realtime_x']:.0f}x real time; "
            f"one hour would take {res['er_wall_s_per_hour']:.2f} s; walking/cycling band "
            f"{res['er_wall_s_cycling_band']:.2f} s, rowing band "
            f"{res['er_wall_s_rowing_band']:.2f} s)",
            f"H-infinity design: median {res['design_median_ms']:.1f} ms, "
            f"p95 {res['design_p95_ms']:.1f} ms over {res['designs']} designs "
            f"(worker start-up with its warm-up synthesis, not counted: "
            f"{res['design_startup_ms']:.0f} ms; the first design after it: "
            f"{res['design_first_ms']:.1f} ms)",
        ]
    )
    _emit(res, args.json, text)
    return 0


# ---------------------------------------------------------------- simulate


def _cmd_simulate(args: argparse.Namespace) -> int:
    from cardiopace.runtime.design_worker import WORKER_EXECUTOR
    from cardiopace.science.presets import exercise_spec
    from cardiopace.science.registry import make_controller
    from cardiopace.sim.loop import run_closed_loop
    from cardiopace.sim.registry import make_plant

    band = exercise_spec(args.exercise).band
    controller = make_controller(args.controller, executor=WORKER_EXECUTOR)
    plant = make_plant(
        args.subject,
        args.exercise,
        noise=args.noise,
        human=args.human,
        sensors=args.sensors,
        plant=args.plant,
        seed=args.seed,
    )
    r = run_closed_loop(plant, controller, band=band, seed=args.seed)
    keys = ("rmse_bpm", "overshoot_pct", "d_er_rms", "r_er", "er_min_hz", "er_max_hz")
    summary = r.summary()
    obj: dict[str, Any] = {k: summary[k] for k in keys}
    obj["rejected_designs"] = r.rejected_designs
    obj["postponed_designs"] = r.postponed_designs
    obj["wall_s"] = r.wall_s
    obj["series"] = r.series()
    if args.json:
        text = json.dumps(_json_safe(obj), allow_nan=False)
        if args.json == "-":
            print(text)
        else:
            try:
                Path(args.json).write_text(text + "\n", encoding="utf-8")
            except OSError as exc:
                raise CliError(f"--json {args.json}: cannot write ({exc})") from exc
    if args.json != "-":
        who = args.plant or f"{args.subject} {args.exercise}"
        variant = ", ".join(
            n
            for n, on in (("noisy", args.noise), ("human", args.human), ("sensors", args.sensors))
            if on
        )
        print(
            f"{who} ({variant or 'clean'}), {args.controller}: RMSE {r.rmse_bpm:.2f} bpm, "
            f"overshoot {r.overshoot_pct:.1f} %, dER_T,rms {r.d_er_rms:.4f} Hz, "
            f"R(ER_T, ER_est) {r.r_er:.3f}, ER_T {r.er_min_hz:.3f}-{r.er_max_hz:.3f} Hz, "
            f"rejected designs {r.rejected_designs}, postponed {r.postponed_designs}, "
            f"{r.wall_s:.2f} s"
        )
    return 0


# ---------------------------------------------------------------- bench


def _cmd_bench(args: argparse.Namespace) -> int:
    from cardiopace.sim.bench import CASES, eta_text, run_bench, run_cohort, summarise_cohort

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    controllers = (
        [c.strip() for c in args.controllers.split(",") if c.strip()] if args.controllers else None
    )
    cases: tuple[tuple[str, str], ...] = CASES
    if args.cases:
        pairs = [c.strip().partition(":") for c in args.cases.split(",") if c.strip()]
        cases = tuple((subject, exercise) for subject, _, exercise in pairs)
    started = time.perf_counter()
    tty = sys.stderr.isatty()

    def progress(done: int, total: int, label: str) -> None:
        line = f"{eta_text(done, total, started)}  {label}"
        if tty:
            print(f"\r{line[:110]:<110}", end="", file=sys.stderr, flush=True)
        elif done == total or done % 10 == 0:
            print(line, file=sys.stderr, flush=True)

    rows = run_bench(
        controllers=controllers,
        variants=variants,
        cases=cases,
        oracle=not args.no_oracle,
        oracle_budget_s=args.oracle_budget,
        seed=args.seed,
        progress=progress,
        max_step_hz=args.max_step_hz,
        max_fall_hz=args.max_fall_hz,
        references=args.references,
        reference_horizon=args.reference_horizon,
        reference_first_er=args.reference_first_er,
    )
    cohort_runs = (
        run_cohort(
            args.cohort,
            controllers=controllers,
            seed=args.seed,
            progress=progress,
            max_step_hz=args.max_step_hz,
            max_fall_hz=args.max_fall_hz,
        )
        if args.cohort
        else []
    )
    if tty:
        print(file=sys.stderr)
    obj: dict[str, Any] = {
        "max_step_hz": args.max_step_hz,
        "max_fall_hz": args.max_fall_hz,
        "cases": [r.as_dict() for r in rows],
    }
    if cohort_runs:
        obj["cohort"] = {
            "n": args.cohort,
            "summary": summarise_cohort(cohort_runs),
            "runs": cohort_runs,
        }
    if args.json:
        try:
            Path(args.json).write_text(
                json.dumps(_json_safe(obj), indent=1, allow_nan=False) + "\n", encoding="utf-8"
            )
        except OSError as exc:
            raise CliError(f"--json {args.json}: cannot write ({exc})") from exc
    if args.html:
        from cardiopace.reports import bench_report_html

        page = bench_report_html(
            obj["cases"], cohort_summary=obj.get("cohort", {}).get("summary") or None
        )
        try:
            Path(args.html).write_text(page, encoding="utf-8")
        except OSError as exc:
            raise CliError(f"--html {args.html}: cannot write ({exc})") from exc
    width = max([21, *(len(r.controller) for r in rows)])
    head = (
        f"{'case':<13} {'variant':<8} {'controller':<{width}} {'RMSE':>6} {'/floor':>7} "
        f"{'/causal':>8} {'over%':>6} {'dER_T':>7} {'ER range (Hz)':>14} {'rej':>4} "
        f"{'stable':>6}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        d = r.as_dict()
        lines.append(
            f"{r.subject + ' ' + r.exercise:<13} {r.variant:<8} {r.controller:<{width}} "
            f"{r.rmse_bpm:6.2f} {d['ratio_floor']:7.2f} {d['ratio_causal_ref']:8.2f} "
            f"{r.overshoot_pct:6.1f} {r.d_er_rms:7.4f} "
            f"{r.er_min_hz:6.3f}-{r.er_max_hz:<7.3f} {r.rejected_designs:4d} "
            f"{'yes' if r.stable else 'NO':>6}"
        )
    for c in obj.get("cohort", {}).get("summary", []):
        lines.append(
            f"cohort {args.cohort} x 3 exercises, human+noisy, {c['controller']}: RMSE median "
            f"{c['rmse_median_bpm']:.2f}, p95 {c['rmse_p95_bpm']:.2f} bpm; overshoot median "
            f"{c['overshoot_median_pct']:.1f}, p95 {c['overshoot_p95_pct']:.1f} %; unstable "
            f"{c['unstable']}, final law unstable on the subject "
            f"{'n/a' if c['final_law_unstable'] is None else c['final_law_unstable']}, "
            f"out of band {c['out_of_band']}, rejected designs {c['rejected_designs']}, "
            f"postponed designs {c['postponed_designs']}"
        )
    if args.max_step_hz is not None:
        if args.max_fall_hz is None:
            limit = f"{args.max_step_hz:g} Hz per tick"
        else:
            limit = f"a rise of {args.max_step_hz:g} and a fall of {args.max_fall_hz:g} Hz per tick"
        lines.append(f"every cue after the first rate limited to {limit}")
    lines.append(f"wall time {time.perf_counter() - started:.1f} s")
    print("\n".join(lines))
    return 0


# ---------------------------------------------------------------- main


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (the usage is in ``--help``)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _seed_list(text: str) -> list[int]:
    try:
        if "-" in text:
            a, b = (int(x) for x in text.split("-", 1))
            seeds = list(range(a, b + 1))
        else:
            seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError as exc:
        raise CliError(f"--seeds must look like 0-4 or 0,3,7, got {text!r}") from exc
    if not seeds or any(x < 0 for x in seeds) or len(seeds) > 1000:
        raise CliError(f"--seeds must give 1 to 1000 seeds >= 0, got {text!r}")
    return seeds


def _cmd_bench_vo2(args: argparse.Namespace) -> int:
    from cardiopace.sim.vo2 import run_vo2_bench, summarise_vo2_bench

    seeds = _seed_list(args.seeds)
    t0 = time.perf_counter()
    summary = summarise_vo2_bench(run_vo2_bench(seeds=seeds))

    def fmt(x: Any, spec: str) -> str:
        return "   -  " if x is None else format(x, spec)

    lines = [
        f"VO2 self-biofeedback against model-based VO2 control, {len(seeds)} virtual "
        f"subjects per exercise ({time.perf_counter() - t0:.1f} s)",
        "exercise protocol     RMSE1  RMSE2  RMSE1true RMSE2true   TS_s  THL_s  unsettled",
    ]
    for r in summary:
        lines.append(
            f"{r['exercise']:8s} {r['protocol']:11s} {fmt(r['rmse_high'], '6.2f')} "
            f"{fmt(r['rmse_low'], '6.2f')}    {fmt(r['rmse_true_high'], '6.2f')}    "
            f"{fmt(r['rmse_true_low'], '6.2f')} {fmt(r['ts_s'], '6.0f')} "
            f"{fmt(r['thl_s'], '6.0f')}   {r['not_settled']}/{r['n']}"
        )
    _emit({"seeds": seeds, "rows": summary}, args.json, "\n".join(lines))
    return 0


def _cmd_bench_personal(args: argparse.Namespace) -> int:
    from cardiopace.sim.personal import run_personal_bench, summarise_personal

    if not 1 <= args.subjects <= 200:
        raise CliError(f"--subjects must satisfy 1 <= subjects <= 200, got {args.subjects}")
    t0 = time.perf_counter()
    rows = run_personal_bench(args.subjects, seed=args.seed, exercise=args.exercise)
    s = summarise_personal(rows)
    m, p = s["mean_start"], s["personal_start"]
    lines = [
        f"adaptive-hinf on {s['n']} {args.exercise} cohort subjects ({s['identified']} "
        f"identified), {time.perf_counter() - t0:.1f} s",
        "start        RMSE first 5 min   RMSE whole (bpm)",
        f"thesis mean  {m['rmse_first_bpm']:8.2f}           {m['rmse_bpm']:8.2f}",
        f"personal     {p['rmse_first_bpm']:8.2f}           {p['rmse_bpm']:8.2f}",
        f"personal better: {s['personal_better_first']} (first 5 min), "
        f"{s['personal_better_whole']} (whole) of {s['n']}",
        f"static gain error: personal {s['gain_abs_err_personal']:.2f}, mean model "
        f"{s['gain_abs_err_mean']:.2f} bpm/Hz",
    ]
    _emit({"summary": s, "rows": rows}, args.json, "\n".join(lines))
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from cardiopace.serve import report_command

    try:
        data = report_command(args.session_id, args.format, args.data_dir)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    try:
        Path(args.out).write_bytes(data)
    except OSError as exc:
        raise CliError(f"--out {args.out}: cannot write ({exc})") from exc
    print(
        f"session {args.session_id}: {args.format} report written to {args.out} ({len(data)} bytes)"
    )
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from cardiopace.serve import DataDirBusy, serve

    try:
        return serve(host=args.host, port=args.port, data_dir=args.data_dir, demo=args.demo)
    except DataDirBusy as exc:
        raise CliError(str(exc)) from exc
    except ValidationError as exc:  # a setting out of range (--port 99999, an env variable)
        raise CliError(_settings_errors(exc)) from exc


def _settings_errors(exc: Any) -> str:
    """A pydantic settings error in one line: ``port: Input should be ... ; ...``."""
    parts = []
    for err in exc.errors():
        where = ".".join(str(x) for x in err.get("loc", ())) or "settings"
        parts.append(f"{where}: {err.get('msg', 'invalid')}")
    return "; ".join(parts) or str(exc)


def _read_password(args: argparse.Namespace) -> str:
    """The new account's password: ``--password``, the first line of standard input
    (``--password-stdin``), or, at a terminal, typed twice without echo."""
    if args.password is not None and args.password_stdin:
        raise CliError("give --password or --password-stdin, not both")
    if args.password is not None:
        return str(args.password)
    if args.password_stdin:
        line = sys.stdin.readline()
        if not line:
            raise CliError("--password-stdin: standard input is empty")
        return line.rstrip("\r\n")
    if not sys.stdin.isatty():
        raise CliError("give --password, or --password-stdin to read it from standard input")
    import getpass

    first = getpass.getpass("password: ")
    if getpass.getpass("again: ") != first:
        raise CliError("the two passwords differ")
    return first


def _cmd_create_clinician(args: argparse.Namespace) -> int:
    from cardiopace.serve import create_clinician_command

    password = _read_password(args)
    try:
        return create_clinician_command(args.email, password, args.data_dir)
    except ValueError as exc:
        raise CliError(str(exc)) from exc


def _parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="cardiopace",
        description="Heart-rate and VO2 steered rhythmic exercise: the science core's tools.",
    )
    p.add_argument("--version", action="version", version=f"cardiopace {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    s = sub.add_parser(
        "identify",
        help="fit ARX models of several orders to a CSV record, or a subject's personal "
        "models to a recorded session (--session)",
    )
    s.add_argument("--session", type=int, help="a recorded session of the service's database")
    s.add_argument("--data-dir", default=None, help="with --session: the service's data directory")
    s.add_argument("--csv", help="CSV file with a header row")
    s.add_argument("--input", help="input column (e.g. ER in Hz)")
    s.add_argument("--output", help="output column (e.g. ΔHR in bpm)")
    s.add_argument("--orders", default="1-5", help="orders p of ARX(p,p,nk): 1-5 or 1,2,3")
    s.add_argument("--nk", type=int, default=1, help="input delay in samples (default 1)")
    s.add_argument("--ts", type=float, default=10.0, help="sample time in s (default 10)")
    s.add_argument("--json", action="store_true", help="print JSON")
    s.set_defaults(func=_cmd_identify)

    s = sub.add_parser("er-estimate", help="exercise rate from a 3-axis accelerometer CSV")
    s.add_argument("--csv", required=True)
    s.add_argument("--fs", type=float, default=50.0, help="sample rate in Hz (default 50)")
    s.add_argument("--columns", default="ax,ay,az", help="the three axis columns")
    s.add_argument("--exercise", default="cycling", choices=["walking", "cycling", "rowing"])
    s.set_defaults(func=_cmd_er_estimate)

    s = sub.add_parser("design", help="mixed-sensitivity H-infinity design for an ARX(2,2) model")
    s.add_argument("--model", required=True, help="a1,a2,b1,b2 (or 'mean' for the thesis mean)")
    s.add_argument("--ts", type=float, default=10.0, help="sample time in s (default 10)")
    s.add_argument("--deadline", type=float, default=5.0, help="design deadline in s")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_design)

    s = sub.add_parser(
        "simulate",
        help="run a controller on a virtual subject (closed loop); with --protocol, a VO2 "
        "protocol on a VO2 virtual subject",
    )
    # with --protocol, the options are parsed by cardiopace.simulate.main (see main below)
    s.add_argument("--protocol", choices=["vo2-sbf", "vo2-control"], help="a VO2 protocol")
    s.add_argument("--subject", default="S1", choices=["S1", "S2"])
    s.add_argument("--exercise", default="cycling", choices=["walking", "cycling", "rowing"])
    s.add_argument(
        "--controller",
        default="adaptive-hinf",
        choices=CONTROLLER_NAMES,
    )
    s.add_argument("--noise", action="store_true", help="the benchmark's HR measurement noise")
    s.add_argument("--human", action="store_true", help="a human who follows cues imperfectly")
    s.add_argument("--sensors", action="store_true", help="run the sensor pipeline in the loop")
    s.add_argument("--plant", help="module:factory returning your own Plant")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--json", metavar="FILE", help="write the result as JSON to FILE (- for stdout)")
    s.set_defaults(func=_cmd_simulate)

    s = sub.add_parser("bench", help="closed-loop benchmark: thesis cases x controllers")
    s.add_argument("--variants", default="clean,noisy,human", help="clean,noisy,human,sensors")
    s.add_argument("--controllers", help="comma-separated names (default: all)")
    s.add_argument(
        "--cases", help="thesis cases as subject:exercise, e.g. S1:walking,S2:rowing (default: all)"
    )
    s.add_argument("--cohort", type=int, default=0, help="also N sampled subjects per exercise")
    s.add_argument("--no-oracle", action="store_true", help="skip the floor search")
    s.add_argument("--oracle-budget", type=float, default=10.0, help="s per case's floor search")
    s.add_argument(
        "--max-step-hz",
        type=float,
        default=None,
        help="rate limit of every cue after the first, Hz per tick, for every controller "
        "and the floor (the service's safety supervisor uses 0.1); default none",
    )
    s.add_argument(
        "--max-fall-hz",
        type=float,
        default=None,
        help="with --max-step-hz: a different limit on a fall, Hz per tick, for the "
        "controllers (needs --no-oracle and no --references; the service's HR protocols "
        "use 0.5); default the same as --max-step-hz",
    )
    s.add_argument(
        "--references",
        action="store_true",
        help="add, on the clean variant, receding-horizon control that knows the plant, with "
        "preview (oracle-rh) and without (oracle-rh-causal: the causal reference of "
        "docs/thesis.md)",
    )
    s.add_argument(
        "--reference-horizon", type=int, default=30, help="their horizon in ticks (default 30)"
    )
    s.add_argument(
        "--reference-first-er",
        type=float,
        default=None,
        metavar="HZ",
        help="with --references: they cue this ER first and plan every later one (what the "
        "plant is worth from the second cue on)",
    )
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--json", metavar="FILE", help="write the rows as JSON to FILE")
    s.add_argument("--html", metavar="FILE", help="write the benchmark as a page to FILE")
    s.set_defaults(func=_cmd_bench)

    s = sub.add_parser("report", help="export a recorded session: html, pdf, csv (zip) or tcx")
    s.add_argument("session_id", type=int, metavar="SESSION_ID")
    s.add_argument("--format", required=True, choices=["html", "pdf", "csv", "tcx"])
    s.add_argument("--out", required=True, metavar="FILE", help="the file to write")
    s.add_argument("--data-dir", default=None, help="the service's data directory")
    s.set_defaults(func=_cmd_report)

    s = sub.add_parser(
        "bench-vo2", help="VO2 benchmark: self-biofeedback against model-based VO2 control"
    )
    s.add_argument("--seeds", default="0-4", help="virtual subjects' seeds: 0-4 or 0,3,7")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_bench_vo2)

    s = sub.add_parser(
        "bench-personal", help="personal-model start against the thesis mean-model start"
    )
    s.add_argument("--subjects", type=int, default=5, help="cohort subjects (default 5)")
    s.add_argument("--exercise", default="cycling", choices=["walking", "cycling", "rowing"])
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_bench_personal)

    s = sub.add_parser("serve", help="run the service (API, WebSockets, session runtime)")
    s.add_argument("--host", default=None, help="interface (default CARDIOPACE_HOST or 127.0.0.1)")
    s.add_argument("--port", type=int, default=None, help="TCP port (default 8000)")
    s.add_argument("--data-dir", default=None, help="database and secret key (default ./data)")
    s.add_argument(
        "--demo",
        action="store_true",
        help="create a demo clinician, subject and a live simulated session",
    )
    s.set_defaults(func=_cmd_serve)

    # its options are parsed by cardiopace.loadbench.main (see main below)
    sub.add_parser("bench-load", help="load benchmark: N simulated sessions in one server")

    s = sub.add_parser("create-clinician", help="create a clinician account")
    s.add_argument("--email", required=True)
    s.add_argument(
        "--password",
        help="the password (visible to other users of the machine in the process list; one "
        "that starts with '-' is given as --password=-...)",
    )
    s.add_argument(
        "--password-stdin",
        action="store_true",
        help="read the password from the first line of standard input",
    )
    s.add_argument("--data-dir", default=None, help="the service's data directory")
    s.set_defaults(func=_cmd_create_clinician)

    s = sub.add_parser("bench-core", help="ER estimator throughput and H-infinity design time")
    s.add_argument("--er-seconds", type=float, default=3600.0, help="seconds of data to process")
    s.add_argument("--designs", type=int, default=50, help="designs to time")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--no-accuracy", action="store_true", help="skip the accuracy runs")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_bench_core)
    return p


_VALUE_OPTIONS = ("--model",)


def _join_negative_values(argv: Sequence[str]) -> list[str]:
    """Let ``--model -0.97,0.11,...`` through: argparse would take the value for an option."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a in _VALUE_OPTIONS:
            nxt = next(it, None)
            if nxt is None:
                out.append(a)
            elif (nxt.startswith("-") and nxt[1:2].isdigit()) or nxt.startswith("-."):
                out.append(f"{a}={nxt}")
            else:
                out.extend([a, nxt])
        else:
            out.append(a)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    raw = list(sys.argv[1:] if argv is None else argv)
    if raw[:1] == ["bench-load"]:
        from cardiopace.loadbench import main as load_main

        return load_main(raw[1:])
    if raw[:1] == ["simulate"] and any(
        a == "--protocol" or a.startswith("--protocol=") for a in raw
    ):
        from cardiopace.simulate import main as simulate_main

        return simulate_main(raw[1:])
    parser = _parser()
    args = parser.parse_args(_join_negative_values(sys.argv[1:] if argv is None else argv))
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        rc: int = args.func(args)
    except (CliError, InvalidInputError) as exc:
        print(f"cardiopace {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except ScienceError as exc:
        print(f"cardiopace {args.command}: failed: {_one_line(exc)}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # the reader of stdout went away (``cardiopace er-estimate ... | head``)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    return rc


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


if __name__ == "__main__":
    raise SystemExit(main())
