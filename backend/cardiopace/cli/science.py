"""``cardiopace identify``, ``er-estimate`` and ``design``: the science core on data."""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cardiopace.cli.common import CliError, emit
from cardiopace.science._checks import finite_or_none

__all__ = ["PARSERS"]


# ---------------------------------------------------------------- CSV input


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
    """The strings of one CSV column as finite floats."""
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
    """``--orders``: ``1-5`` or ``1,2,3``, each between 1 and 20."""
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
    from cardiopace.cli.serve import identify_session_command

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
    emit({"models": models}, args.json, "\n".join(lines))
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
    emit(obj, args.json, "\n".join(lines))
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
    """``--model``: ``a1,a2,b1,b2`` or ``mean`` (the thesis's mean model)."""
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
    emit(obj, args.json, text)
    return 0


# ---------------------------------------------------------------- arguments


def _add_identify(sub: Any) -> None:
    """Add ``identify`` to the subcommands ``sub``."""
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


def _add_er_estimate(sub: Any) -> None:
    """Add ``er-estimate`` to the subcommands ``sub``."""
    s = sub.add_parser("er-estimate", help="exercise rate from a 3-axis accelerometer CSV")
    s.add_argument("--csv", required=True)
    s.add_argument("--fs", type=float, default=50.0, help="sample rate in Hz (default 50)")
    s.add_argument("--columns", default="ax,ay,az", help="the three axis columns")
    s.add_argument("--exercise", default="cycling", choices=["walking", "cycling", "rowing"])
    s.set_defaults(func=_cmd_er_estimate)


def _add_design(sub: Any) -> None:
    """Add ``design`` to the subcommands ``sub``."""
    s = sub.add_parser(
        "design",
        help="mixed-sensitivity H-infinity design for an ARX(2,2) model",
        joined=("--model",),
    )
    s.add_argument("--model", required=True, help="a1,a2,b1,b2 (or 'mean' for the thesis mean)")
    s.add_argument("--ts", type=float, default=10.0, help="sample time in s (default 10)")
    s.add_argument("--deadline", type=float, default=5.0, help="design deadline in s")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_design)


PARSERS: dict[str, Callable[[Any], None]] = {
    "identify": _add_identify,
    "er-estimate": _add_er_estimate,
    "design": _add_design,
}
"""What adds each subcommand of this group to the ``cardiopace`` parser, by name."""
