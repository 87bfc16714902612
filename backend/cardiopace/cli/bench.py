"""The benchmarks: ``cardiopace bench``, ``bench-core``, ``bench-vo2``, ``bench-personal`` and
``bench-load`` (whose options :mod:`cardiopace.bench.load` reads)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cardiopace.cli.common import CliError, emit, json_safe

__all__ = ["PARSERS"]

Progress = Callable[[int, int, str], None]

# ---------------------------------------------------------------- bench


def _cmd_bench(args: argparse.Namespace) -> int:
    """Every thesis case x controller x variant: run, write the files asked for, print."""
    variants, controllers, cases = _bench_selection(args)
    started = time.perf_counter()
    tty = sys.stderr.isatty()
    rows, cohort_runs = _run_bench(args, variants, controllers, cases, _progress(started, tty))
    if tty:
        print(file=sys.stderr)
    obj = _bench_result(args, rows, cohort_runs)
    _write_bench_files(args, obj)
    print("\n".join(_bench_table(args, rows, obj, started)))
    return 0


def _bench_selection(
    args: argparse.Namespace,
) -> tuple[list[str], list[str] | None, tuple[tuple[str, str], ...]]:
    """The variants, controllers (None: all) and thesis cases the options name."""
    from cardiopace.bench.closed_loop import CASES

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    controllers = (
        [c.strip() for c in args.controllers.split(",") if c.strip()] if args.controllers else None
    )
    cases: tuple[tuple[str, str], ...] = CASES
    if args.cases:
        pairs = [c.strip().partition(":") for c in args.cases.split(",") if c.strip()]
        cases = tuple((subject, exercise) for subject, _, exercise in pairs)
    return variants, controllers, cases


def _progress(started: float, tty: bool) -> Progress:
    """A progress line on stderr: rewritten in place at a terminal, every tenth run else."""
    from cardiopace.bench.closed_loop import eta_text

    def progress(done: int, total: int, label: str) -> None:
        line = f"{eta_text(done, total, started)}  {label}"
        if tty:
            print(f"\r{line[:110]:<110}", end="", file=sys.stderr, flush=True)
        elif done == total or done % 10 == 0:
            print(line, file=sys.stderr, flush=True)

    return progress


def _run_bench(
    args: argparse.Namespace,
    variants: list[str],
    controllers: list[str] | None,
    cases: tuple[tuple[str, str], ...],
    progress: Progress,
) -> tuple[list[Any], list[dict[str, Any]]]:
    """The thesis cases' rows, and the cohort's runs (none without ``--cohort``)."""
    from cardiopace.bench.closed_loop import run_bench, run_cohort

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
    return rows, cohort_runs


def _bench_result(
    args: argparse.Namespace, rows: list[Any], cohort_runs: list[dict[str, Any]]
) -> dict[str, Any]:
    """The benchmark as the JSON of ``--json``: the rate limits, the cases, the cohort."""
    from cardiopace.bench.closed_loop import summarise_cohort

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
    return obj


def _write_bench_files(args: argparse.Namespace, obj: dict[str, Any]) -> None:
    """Write ``--json`` and ``--html``, when given."""
    if args.json:
        try:
            Path(args.json).write_text(
                json.dumps(json_safe(obj), indent=1, allow_nan=False) + "\n", encoding="utf-8"
            )
        except OSError as exc:
            raise CliError(f"--json {args.json}: cannot write ({exc})") from exc
    if args.html:
        from cardiopace.bench.html import bench_report_html

        page = bench_report_html(
            obj["cases"], cohort_summary=obj.get("cohort", {}).get("summary") or None
        )
        try:
            Path(args.html).write_text(page, encoding="utf-8")
        except OSError as exc:
            raise CliError(f"--html {args.html}: cannot write ({exc})") from exc


def _bench_table(
    args: argparse.Namespace, rows: list[Any], obj: dict[str, Any], started: float
) -> list[str]:
    """The printed table: a line per row, the cohort's summaries, the rate limit, the time."""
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
    return lines


# ---------------------------------------------------------------- bench-core


def _cmd_bench_core(args: argparse.Namespace) -> int:
    """ER-estimator accuracy and throughput, H-infinity design time."""
    from cardiopace.bench.core import run_bench_core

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
    emit(res, args.json, text)
    return 0


# ---------------------------------------------------------------- bench-vo2, bench-personal


def _seed_list(text: str) -> list[int]:
    """``--seeds``: ``0-4`` or ``0,3,7``, 1 to 1000 seeds >= 0."""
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
    """Self-biofeedback against model-based VO2 control on the same virtual subjects."""
    from cardiopace.bench.vo2 import run_vo2_bench, summarise_vo2_bench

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
    emit({"seeds": seeds, "rows": summary}, args.json, "\n".join(lines))
    return 0


def _cmd_bench_personal(args: argparse.Namespace) -> int:
    """Adaptive H-infinity from a personal model against the thesis mean-model start."""
    from cardiopace.bench.personal import run_personal_bench, summarise_personal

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
    emit({"summary": s, "rows": rows}, args.json, "\n".join(lines))
    return 0


# ---------------------------------------------------------------- bench-load


def _bench_load(argv: list[str]) -> int:
    """``bench-load ...``: :func:`cardiopace.bench.load.main` on the arguments."""
    from cardiopace.bench.load import main as load_main

    return load_main(argv)


# ---------------------------------------------------------------- arguments


def _add_bench_core(sub: Any) -> None:
    """Add ``bench-core`` to the subcommands ``sub``."""
    s = sub.add_parser("bench-core", help="ER estimator throughput and H-infinity design time")
    s.add_argument("--er-seconds", type=float, default=3600.0, help="seconds of data to process")
    s.add_argument("--designs", type=int, default=50, help="designs to time")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--no-accuracy", action="store_true", help="skip the accuracy runs")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_bench_core)


def _add_bench_vo2(sub: Any) -> None:
    """Add ``bench-vo2`` to the subcommands ``sub``."""
    s = sub.add_parser(
        "bench-vo2", help="VO2 benchmark: self-biofeedback against model-based VO2 control"
    )
    s.add_argument("--seeds", default="0-4", help="virtual subjects' seeds: 0-4 or 0,3,7")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_bench_vo2)


def _add_bench_personal(sub: Any) -> None:
    """Add ``bench-personal`` to the subcommands ``sub``."""
    s = sub.add_parser(
        "bench-personal", help="personal-model start against the thesis mean-model start"
    )
    s.add_argument("--subjects", type=int, default=5, help="cohort subjects (default 5)")
    s.add_argument("--exercise", default="cycling", choices=["walking", "cycling", "rowing"])
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_bench_personal)


def _add_bench_load(sub: Any) -> None:
    """Add ``bench-load`` to the subcommands ``sub``."""
    # every option, --help too, is parsed by cardiopace.bench.load.main (_bench_load)
    sub.add_parser(
        "bench-load",
        help="load benchmark: N simulated sessions in one server",
        hand_over=_bench_load,
    )


def _add_bench(sub: Any) -> None:
    """Add ``bench`` to the subcommands ``sub``."""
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


PARSERS: dict[str, Callable[[Any], None]] = {
    "bench": _add_bench,
    "bench-core": _add_bench_core,
    "bench-vo2": _add_bench_vo2,
    "bench-personal": _add_bench_personal,
    "bench-load": _add_bench_load,
}
"""What adds each subcommand of this group to the ``cardiopace`` parser, by name."""
