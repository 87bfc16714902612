"""``cardiopace simulate --protocol vo2-sbf|vo2-control``: one VO2 run on a virtual subject.

Prints a readable summary; ``--json FILE`` writes the metrics (keys ``rmse_high``,
``rmse_low``, ``rmse_true_high``, ``rmse_true_low``, ``ts_s``, ``thl_s``, ``er_min_hz``,
``er_max_hz`` and more; a time never reached is ``null``). See :mod:`cardiopace.sim.vo2`.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import NoReturn

from cardiopace.science.errors import ScienceError
from cardiopace.sim.vo2 import PROTOCOLS, run_vo2

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cardiopace simulate", description="VO2 control on a virtual subject")
    p.add_argument("--protocol", required=True, choices=PROTOCOLS)
    p.add_argument("--exercise", required=True, choices=("cycling", "rowing"))
    p.add_argument("--seed", type=int, default=0, help="virtual subject and noise (>= 0)")
    p.add_argument("--json", metavar="FILE", help="write the metrics as JSON")
    return p


def _fmt(x: object, unit: str) -> str:
    return "not reached" if x is None else f"{x:.2f} {unit}" if isinstance(x, float) else str(x)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``simulate`` subcommand; returns the exit code."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    try:
        res = run_vo2(args.protocol, args.exercise, args.seed)
    except ScienceError as exc:
        sys.stderr.write(f"cardiopace simulate: error: {exc}\n")
        return 1
    s = res.summary()
    lines = [
        f"{args.protocol} on {args.exercise}, subject seed {args.seed} "
        f"(HR_rest {s['hr_rest']:.1f} bpm, VO2max {s['vo2_max']:.1f} ml/min/kg)",
        f"  RMSE1 high (VO2_est vs target): {_fmt(s['rmse_high'], 'ml/min/kg')}",
        f"  RMSE2 low  (VO2_est vs target): {_fmt(s['rmse_low'], 'ml/min/kg')}",
        f"  RMSE1 high (true VO2):          {_fmt(s['rmse_true_high'], 'ml/min/kg')}",
        f"  RMSE2 low  (true VO2):          {_fmt(s['rmse_true_low'], 'ml/min/kg')}",
        f"  TS   (time to steady state):    {_fmt(s['ts_s'], 's')}",
        f"  T_HL (high-to-low transition):  {_fmt(s['thl_s'], 's')}",
        f"  ER_T range: {s['er_min_hz']:.3f} - {s['er_max_hz']:.3f} Hz",
    ]
    sys.stdout.write("\n".join(lines) + "\n")
    if args.json:
        try:
            with open(args.json, "w", encoding="utf-8") as fh:
                json.dump(s, fh, indent=2)
        except OSError as exc:
            sys.stderr.write(f"cardiopace simulate: error: cannot write {args.json}: {exc}\n")
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
