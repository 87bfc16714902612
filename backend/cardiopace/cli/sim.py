"""``cardiopace simulate``: one closed loop on a virtual subject, or (``--protocol``) one VO2
protocol, whose options :mod:`cardiopace.bench.simulate` reads."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cardiopace.cli.common import CliError, json_safe
from cardiopace.science.controller_names import CONTROLLER_NAMES

__all__ = ["PARSERS"]


def _vo2_protocol(argv: list[str]) -> int:
    """``simulate --protocol ...``: :func:`cardiopace.bench.simulate.main` on the arguments."""
    from cardiopace.bench.simulate import main as simulate_main

    return simulate_main(argv)


def _cmd_simulate(args: argparse.Namespace) -> int:
    """One closed loop on a virtual subject."""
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
        text = json.dumps(json_safe(obj), allow_nan=False)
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


def _add_simulate(sub: Any) -> None:
    """Add ``simulate`` to the subcommands ``sub``."""
    s = sub.add_parser(
        "simulate",
        help="run a controller on a virtual subject (closed loop); with --protocol, a VO2 "
        "protocol on a VO2 virtual subject",
        hand_over=_vo2_protocol,
        hand_over_on="--protocol",
    )
    # with --protocol, every option is parsed by cardiopace.bench.simulate.main (_vo2_protocol)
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


PARSERS: dict[str, Callable[[Any], None]] = {
    "simulate": _add_simulate,
}
"""What adds each subcommand of this group to the ``cardiopace`` parser, by name."""
